"""Reference policies: random actions, and a scripted policy that cheats with the geometry.

The scripted policy knows, for every sub-environment, the chain of branches from the insertion
to the target and where the guidewire tip is on the tree (the environment's own pathlength
location). Its rule, per step:

- tip on the way (a branch of the chain, not past the target): push the wire (and let the
  catheter follow ``catheter_gap_mm`` behind); within ``approach_mm`` of the branch's end,
  where the chain turns into a side branch, push slower while turning the wire (searching the
  orientation whose angled tip catches the ostium);
- tip in a wrong branch, or past the target: pull back while turning, so the next attempt at
  the bifurcation comes with another orientation.

It shows what the simulator allows (a subtask it cannot solve is suspicious: physics or task)
and gives a reference success rate per subtask; it is not a controller for the real robot.
"""

from __future__ import annotations

import numpy as np
import torch

from endonav.devicesim.env import NavVecEnv


class RandomPolicy:
    """Uniform actions in [-1, 1]."""

    def __init__(self, seed: int = 0) -> None:
        self.gen = torch.Generator().manual_seed(int(seed))

    def __call__(self, obs: torch.Tensor, env: NavVecEnv) -> torch.Tensor:
        a = torch.rand((env.num_envs, 4), generator=self.gen) * 2.0 - 1.0
        return a.to(obs.device)


class ScriptedPolicy:
    """Follow the centerline path, search rotations at bifurcations (module docstring)."""

    def __init__(self, push: float = 0.8, slow: float = 0.35, pull: float = -0.6,
                 turn: float = 0.5, approach_mm: float = 15.0,
                 catheter_gap_mm: float = 10.0) -> None:
        self.push, self.slow, self.pull, self.turn = push, slow, pull, turn
        self.approach_mm, self.catheter_gap_mm = approach_mm, catheter_gap_mm
        self._plan_env: NavVecEnv | None = None

    def _plan(self, env: NavVecEnv) -> None:
        """Per target branch (global index over the env's vasculatures): which global branches
        lie on the insertion -> target chain, and for each such branch whether the chain
        continues into a child at its end (a bifurcation to take). Built once per env; each
        step then looks its rows up by the env's current target branch, on the device."""
        n_b = int(env.tables.branch_offset[-1])
        on_path = np.zeros((n_b, n_b), bool)
        turn_at_end = np.zeros((n_b, n_b), bool)
        for g, graph in enumerate(env.graphs):
            off = int(env.tables.branch_offset[g])
            parents = {int(x): i for i, x in enumerate(graph.branch_end)}
            for b in range(len(graph.branch_length)):
                chain = [b]
                while int(graph.branch_start[chain[-1]]) in parents:
                    chain.append(parents[int(graph.branch_start[chain[-1]])])
                for k, bi in enumerate(chain):
                    on_path[off + b, off + bi] = True
                    if k > 0:  # the chain goes on into chain[k - 1] at this branch's end
                        siblings = np.sum(graph.branch_start == graph.branch_end[bi])
                        turn_at_end[off + b, off + bi] = siblings > 1
        dev = env.torch_device
        self._on_path = torch.as_tensor(on_path, device=dev)
        self._turn_at_end = torch.as_tensor(turn_at_end, device=dev)
        self._branch_length = torch.as_tensor(np.concatenate(
            [g.branch_length for g in env.graphs]), dtype=torch.float32, device=dev)
        self._plan_env = env

    def __call__(self, obs: torch.Tensor, env: NavVecEnv) -> torch.Tensor:
        if self._plan_env is not env:
            self._plan(env)
        tb = env._target_branch.long()
        b = env._loc_branch.long().clamp_min(0)
        s = env._loc_s
        on = self._on_path[tb, b]
        past = (b == tb) & (s > env._target_s + 2.0)
        near_turn = self._turn_at_end[tb, b] & (self._branch_length[b] - s < self.approach_mm)
        forward = on & ~past
        wire_t = torch.where(forward, torch.where(near_turn, self.slow, self.push), self.pull)
        wire_r = torch.where(forward & ~near_turn, 0.0, self.turn)
        a = torch.zeros((env.num_envs, 4), device=env.torch_device)
        a[:, 0] = wire_t
        a[:, 1] = wire_r
        if len(env.specs) > 1:
            gap = env._ins[:, 0] - env._ins[:, 1]
            a[:, 2] = torch.where(gap > self.catheter_gap_mm, wire_t.clamp_min(0.0) + 0.2,
                                  torch.minimum(wire_t, torch.zeros_like(wire_t)))
        return a
