"""A cheap stand-in for the navigation environment: 2D point reaching, batched in NumPy.

It follows the interface of `endonav.pef.envs` exactly, so the whole pyramid (training, fusion,
evaluation, reports) runs on a laptop CPU in seconds while the guidewire environment is built.
Its observation mirrors the navigation one, [p_t, p_{t-1}, p_goal, a_{t-1}] with a 2D "tip":
8 numbers. What depends on the configuration:
- the vasculature value sets a per-vasculature gain and a rotation of the action (as a
  vasculature changes how pushing and twisting move the tip), drawn from a hash of its name;
- the task value sets the direction of the target region; each episode draws a target inside
  it ("train" and "eval" targets come from one half of the region, "test" targets from the
  other: held-out targets).
Reward: -0.00015 - 0.001 * 100 * (d_t - d_{t-1}) + 1 on success (the paper's form, distances
scaled so that a unit of the plane counts like 100 mm). Success: within `radius` of the target.
"""

from __future__ import annotations

import hashlib
import os
import signal
from collections.abc import Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

FAIL_ON = "PEF_STAND_IN_FAIL_ON"
KILL_ON = "PEF_STAND_IN_KILL_ON"


def _fault_injection(configurations: Sequence[Mapping], split: str) -> None:
    """For crash tests, outside anything a node hash sees: with $PEF_STAND_IN_FAIL_ON (or
    $PEF_STAND_IN_KILL_ON) set to "v0/A1", building a training env whose configuration set is
    exactly that one configuration (values joined by "/") raises (or SIGKILLs this process)."""
    if split != "train" or len(configurations) != 1:
        return
    key = "/".join(str(v) for k, v in configurations[0].items() if k != "task_id")
    if os.environ.get(FAIL_ON) == key:
        raise RuntimeError(f"stand-in environment: injected failure for {key}")
    if os.environ.get(KILL_ON) == key:
        os.kill(os.getpid(), signal.SIGKILL)


def _unit_hash(text: str) -> float:
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF


class PointReachVectorEnv(gym.vector.VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "control_dt": 0.1333}

    def __init__(self, configurations: Sequence[Mapping], split: str, seed: int, num_envs: int,
                 max_steps: int = 50, speed: float = 0.15, radius: float = 0.2,
                 distance: float = 0.6):
        if not configurations:
            raise ValueError("PointReachVectorEnv needs at least one configuration")
        _fault_injection(configurations, split)
        self.configurations = [dict(c) for c in configurations]
        self.split, self.num_envs, self.max_steps = split, int(num_envs), int(max_steps)
        self.speed, self.radius, self.distance = speed, radius, distance
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        n = self.num_envs
        # per configuration: gain and action rotation (vasculature), target direction (task)
        vas = [str(c.get("vasculature", "")) for c in self.configurations]
        task = [str(c.get("task", "")) for c in self.configurations]
        self._gain = np.array([0.6 + 0.8 * _unit_hash("gain" + v) for v in vas])
        self._rot = np.array([(_unit_hash("rot" + v) - 0.5) * 1.2 for v in vas])
        self._dir = np.array([2 * np.pi * _unit_hash("dir" + t) for t in task])
        self._task_id = np.array([int(c.get("task_id", 0)) for c in self.configurations])
        self._rng = np.random.default_rng(seed)
        self._next_config = np.arange(n) % len(self.configurations)
        self.pos, self.prev, self.goal = (np.zeros((n, 2)) for _ in range(3))
        self.last_action = np.zeros((n, 2))
        self.cfg = np.zeros(n, np.int64)
        self.t = np.zeros(n, np.int64)
        self.d0 = np.ones(n)

    # --- helpers -------------------------------------------------------------------------------
    def _start(self, envs: np.ndarray) -> None:
        k = len(envs)
        self.cfg[envs] = self._next_config[envs]
        self._next_config[envs] = (self._next_config[envs] + self.num_envs) % len(
            self.configurations)
        half = 1.0 if self.split == "test" else 0.0  # held-out targets in the other half
        offset = (half + self._rng.random(k)) * 0.25 - 0.25
        angle = self._dir[self.cfg[envs]] + offset
        self.goal[envs] = self.distance * np.stack([np.cos(angle), np.sin(angle)], -1)
        self.pos[envs] = self._rng.normal(0, 0.05, (k, 2))
        self.prev[envs] = self.pos[envs]
        self.last_action[envs] = 0.0
        self.t[envs] = 0
        self.d0[envs] = np.linalg.norm(self.goal[envs] - self.pos[envs], axis=-1)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.prev, self.goal, self.last_action], -1).astype(
            np.float32)

    def _info(self) -> dict:
        d = np.linalg.norm(self.goal - self.pos, axis=-1)
        return {"task_id": self._task_id[self.cfg].copy(), "config_index": self.cfg.copy(),
                "success": d < self.radius, "distance": d, "initial_distance": self.d0.copy()}

    # --- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._next_config = np.arange(self.num_envs) % len(self.configurations)
        self._start(np.arange(self.num_envs))
        return self._obs(), self._info()

    def step(self, actions):
        a = np.clip(np.asarray(actions, np.float64).reshape(self.num_envs, 2), -1.0, 1.0)
        rot, gain = self._rot[self.cfg], self._gain[self.cfg]
        c, s = np.cos(rot), np.sin(rot)
        move = np.stack([c * a[:, 0] - s * a[:, 1], s * a[:, 0] + c * a[:, 1]], -1)
        d_before = np.linalg.norm(self.goal - self.pos, axis=-1)
        self.prev = self.pos.copy()
        self.pos = self.pos + self.speed * gain[:, None] * move
        self.last_action = a
        self.t += 1
        d_after = np.linalg.norm(self.goal - self.pos, axis=-1)
        success = d_after < self.radius
        reward = -0.00015 - 0.1 * (d_after - d_before) + success.astype(np.float64)
        terminated = success
        truncated = (self.t >= self.max_steps) & ~terminated
        obs, info = self._obs(), self._info()
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            info["final_obs"] = obs.copy()
            info["final_info"] = {k: v.copy() for k, v in info.items()}
            info["_final_obs"] = terminated | truncated
            self._start(done)
            obs, fresh = self._obs(), self._info()
            for k in fresh:
                info[k] = fresh[k]
        return obs, reward.astype(np.float32), terminated, truncated, info


def make_env(configurations: Sequence[Mapping], split: str, seed: int, num_envs: int,
             train_steps: int = 50, eval_steps: int = 80, **kwargs) -> PointReachVectorEnv:
    """The stand-in environment factory: training timeout `train_steps`, evaluation limit
    `eval_steps` (the navigation environment uses 200 and 450)."""
    max_steps = train_steps if split == "train" else eval_steps
    return PointReachVectorEnv(configurations, split, seed, num_envs, max_steps=max_steps, **kwargs)
