"""Reference policies: random actions, and a scripted policy that cheats with the geometry.

The scripted policy knows, for every sub-environment, the chain of branches from the insertion
to the target and where the guidewire tip is on the tree (the environment's own pathlength
location). Its rule, per step:

- tip on the way (a branch of the chain, not past the target): push the wire (and let the
  catheter follow ``catheter_gap_mm`` behind); within ``approach_mm`` of the branch's end,
  where the chain turns into a side branch, push slower and *aim* the angled tip: turn the
  wire so that the tip's bend direction (the distal segment's direction less its component
  along the shaft 6 mm behind) points at the centreline point ``aim_mm`` into the next branch
  of the chain (rotation speed proportional to the signed angle about the shaft);
- tip in a wrong branch, or past the target: pull back while turning until the tip is on the
  way again, then ``retract_steps`` more steps, so the next attempt starts proximal of the
  bifurcation. (Without aiming and the extra pull-back, A2L / A2R episodes spent all 450 steps
  going aorta -> left subclavian -> aorta: in the arch the wire hugs the outer curve, where
  the LSA leaves first.)
- the search: each new wrong turn draws, per environment, an offset uniform in
  +-``retry_spread`` (default pi) about the shaft that the next attempts' aim is turned by, so
  a failed approach is not repeated exactly (sixth session: with it the scripted pair's tips
  passed the LSA into the aortic arch in 8 of 8 A2L envs of patient_002, 0 of 8 without).
  ``seed`` seeds the draws; ``retry_spread=0`` is the deterministic policy of before.
- ``catheter_lead`` (off; experimental): near a turn the wire is drawn ``lead_gap_mm`` inside
  the catheter and the catheter's curved tip is aimed and pushed instead (it did not get past
  the LSA either).

It shows what the simulator allows (a subtask it cannot solve is suspicious: physics or task)
and gives a reference success rate per subtask; it is not a controller for the real robot.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from endonav.devicesim.env import MAX_TRANSLATION_MM_S, NavVecEnv
from endonav.devicesim.solver import CONTROL_DT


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
                 catheter_gap_mm: float = 10.0, aim: bool = True, aim_mm: float = 10.0,
                 retract_steps: int = 4, catheter_lead: bool = False,
                 lead_gap_mm: float = -1.0, retry_spread: float = math.pi, seed: int = 0) -> None:
        self.push, self.slow, self.pull, self.turn = push, slow, pull, turn
        self.approach_mm, self.catheter_gap_mm = approach_mm, catheter_gap_mm
        self.catheter_lead, self.lead_gap_mm = bool(catheter_lead), float(lead_gap_mm)
        # after each wrong turn the next attempt aims this far off (uniform in +-retry_spread
        # rad about the shaft, per env): a search instead of the same attempt again
        self.retry_spread = float(retry_spread)
        self._gen = torch.Generator().manual_seed(int(seed))
        self._offset: torch.Tensor | None = None
        self.aim, self.aim_mm, self.retract_steps = bool(aim), float(aim_mm), int(retract_steps)
        self._plan_env: NavVecEnv | None = None
        self._retract: torch.Tensor | None = None  # per env: extra pull-back steps left

    def _plan(self, env: NavVecEnv) -> None:
        """Per target branch (global index over the env's vasculatures): which global branches
        lie on the insertion -> target chain, and for each such branch whether the chain
        continues into a child at its end (a bifurcation to take). Built once per env; each
        step then looks its rows up by the env's current target branch, on the device."""
        n_b = int(env.tables.branch_offset[-1])
        on_path = np.zeros((n_b, n_b), bool)
        turn_at_end = np.zeros((n_b, n_b), bool)
        aim_point = np.zeros((n_b, n_b, 3), np.float32)
        avoid_point = np.zeros((n_b, n_b, 3), np.float32)
        has_avoid = np.zeros((n_b, n_b), bool)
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
                        aim_point[off + b, off + bi] = _point_on(graph, chain[k - 1],
                                                                 self.aim_mm)
                        others = [c for c in np.flatnonzero(
                            graph.branch_start == graph.branch_end[bi]) if c != chain[k - 1]]
                        if others:
                            avoid_point[off + b, off + bi] = np.mean(
                                [_point_on(graph, c, self.aim_mm) for c in others], axis=0)
                            has_avoid[off + b, off + bi] = True
        dev = env.torch_device
        self._on_path = torch.as_tensor(on_path, device=dev)
        self._turn_at_end = torch.as_tensor(turn_at_end, device=dev)
        self._aim_point = torch.as_tensor(aim_point, device=dev)
        self._avoid_point = torch.as_tensor(avoid_point, device=dev)
        self._has_avoid = torch.as_tensor(has_avoid, device=dev)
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
        wrong = ~(on & ~past)
        if self._retract is None or self._retract.shape[0] != env.num_envs:
            self._retract = torch.zeros(env.num_envs, dtype=torch.int64, device=env.torch_device)
        r = torch.where(env._steps == 0, 0, self._retract)  # a new episode starts fresh
        if self._offset is None or self._offset.shape[0] != env.num_envs:
            self._offset = torch.zeros(env.num_envs, device=env.torch_device)
        off = torch.where(env._steps == 0, 0.0, self._offset)
        if self.retry_spread > 0:  # a new wrong turn: the next attempt aims elsewhere
            new_wrong = wrong & (r == 0)
            draw = (torch.rand(env.num_envs, generator=self._gen) * 2.0 - 1.0).to(off.device)
            off = torch.where(new_wrong, draw * self.retry_spread, off)
        self._offset = off
        # in a wrong branch: arm the extra pull-back; back on the way: count it down
        r = torch.where(wrong, self.retract_steps, (r - 1).clamp_min(0))
        self._retract = r
        forward = ~wrong & (r == 0)
        search = torch.full_like(s, self.turn)
        aim_at = (self._aim_point[tb, b], self._avoid_point[tb, b], self._has_avoid[tb, b])
        if self.aim:
            search = self._aim_turn(env, *aim_at, env._wire, off)
        wire_t = torch.where(forward, torch.where(near_turn, self.slow, self.push), self.pull)
        wire_r = torch.where(forward, torch.where(near_turn, search, 0.0),
                             torch.full_like(s, self.turn))
        a = torch.zeros((env.num_envs, 4), device=env.torch_device)
        a[:, 0] = wire_t
        a[:, 1] = wire_r
        if len(env.specs) > 1:
            gap = env._ins[:, 0] - env._ins[:, 1]
            a[:, 2] = torch.where(gap > self.catheter_gap_mm, wire_t.clamp_min(0.0) + 0.2,
                                  torch.minimum(wire_t, torch.zeros_like(wire_t)))
            if self.catheter_lead:
                # at a turn the catheter leads: the wire is kept lead_gap_mm behind its tip
                # (inside it) and the catheter's curved tip is aimed and pushed
                lead = forward & near_turn
                nc = env.specs[1].n_vertices
                first = env.model.vertex_offsets[1]
                c_turn = self._aim_turn(env, *aim_at, slice(first, first + nc), off)
                step_mm = MAX_TRANSLATION_MM_S * CONTROL_DT  # one control step at speed 1
                w_lead = (self.slow + (self.lead_gap_mm - gap) / step_mm).clamp(-1.0, 1.0)
                a[:, 0] = torch.where(lead, w_lead, a[:, 0])
                a[:, 1] = torch.where(lead, 0.0, a[:, 1])
                a[:, 2] = torch.where(lead, self.slow, a[:, 2])
                a[:, 3] = torch.where(lead, c_turn, 0.0)
        return a

    def _aim_turn(self, env: NavVecEnv, aim: torch.Tensor, avoid: torch.Tensor,
                  has_avoid: torch.Tensor, device: slice,
                  offset: torch.Tensor | None = None) -> torch.Tensor:
        """Rotation action in [-1, 1] turning the angled tip of ``device`` (its vertex slice)
        towards ``aim`` [E, 3] and away from ``avoid`` (the sibling branches' points, where
        ``has_avoid``): directions taken normal to the shaft, unit length, then added; the
        target direction turned by ``offset`` [E] rad about the shaft if given."""
        x = env._pos[:, device]
        u = env._mat[:, device]
        k = torch.searchsorted(u.contiguous(), torch.full_like(u[:, :1], 6.0)).clamp(
            1, u.shape[1] - 2)[:, 0]
        rows = torch.arange(x.shape[0], device=x.device)
        t_tip = torch.nn.functional.normalize(x[:, 0] - x[:, 1], dim=1)
        t_shaft = torch.nn.functional.normalize(x[rows, k] - x[rows, k + 1], dim=1)
        bend = t_tip - (t_tip * t_shaft).sum(1, keepdim=True) * t_shaft
        def lateral(p):
            w = p - x[:, 0]
            return torch.nn.functional.normalize(
                w - (w * t_shaft).sum(1, keepdim=True) * t_shaft, dim=1)

        want = lateral(aim) - has_avoid[:, None].to(x.dtype) * lateral(avoid)
        ang = torch.atan2((t_shaft * torch.cross(bend, want, dim=1)).sum(1),
                          (bend * want).sum(1))
        if offset is not None:
            ang = torch.remainder(ang + offset + torch.pi, 2.0 * torch.pi) - torch.pi
        return (ang / (0.5 * torch.pi)).clamp(-1.0, 1.0)


def _point_on(graph, branch: int, s: float) -> np.ndarray:
    """The centreline point ``s`` mm along ``branch`` of a CenterlineGraph (clamped)."""
    segs = np.flatnonzero(graph.seg_branch == branch)
    lens = np.linalg.norm(graph.p1[segs] - graph.p0[segs], axis=1)
    s = float(np.clip(s, 0.0, lens.sum()))
    i = int(np.clip(np.searchsorted(graph.seg_s0[segs] + lens, s), 0, len(segs) - 1))
    j = segs[i]
    t = (s - graph.seg_s0[j]) / max(lens[i], 1e-12)
    return graph.p0[j] + np.clip(t, 0.0, 1.0) * (graph.p1[j] - graph.p0[j])
