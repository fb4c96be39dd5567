"""The environment-factory interface through which pef trains and evaluates any task.

    make_env(configurations, split, seed, num_envs, **kwargs) -> gymnasium.vector.VectorEnv

`configurations` is the node's configuration set, one dict per configuration holding the value
of every pyramid dimension and the reserved key "task_id" (its global index for the multi-task
embedding), e.g. [{"vasculature": "patient_003", "task": "A2L", "task_id": 2}, ...].
`split` is "train" (training episodes: augmentation, training timeout), "eval" (the periodic
evaluation during training: no augmentation, evaluation time limit) or "test" (the final
evaluation: held-out targets, evaluation time limit). `kwargs` come from the experiment config's
[env.kwargs] table. The factory decides which configuration each sub-environment runs at each
reset (round robin is the expected choice) and reports it.

The vector environment must
- have Box single observation and action spaces; actions are given in [-1, 1] (the agents'
  tanh range) and the environment scales them to its own limits;
- autoreset in gymnasium's SAME_STEP mode: when sub-environment e ends an episode, step()
  returns the first observation of its next episode, with the last observation of the ended
  one in info["final_obs"][e] and its info in info["final_info"] (a dict of arrays, row e);
- put these arrays of shape [num_envs] in the info of reset() and of every step(), describing
  the current episode of each sub-environment (after any autoreset):
    "task_id"           int    task id of the current episode (from its configuration)
    "config_index"      int    index into `configurations` of the current episode
    "success"           bool   the target has been reached (tip within one vessel diameter)
    "distance"          float  distance to the target now (for PR: d_T), e.g. along centerlines
    "initial_distance"  float  the distance at the start of the episode (d_0)
  Extra boolean keys named "success_<name>" (e.g. "success_lower_branch" for A2L) are recorded
  as further success measures;
- carry metadata["control_dt"] (seconds per step, for procedure time; 1.0 if absent).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from typing import Protocol

import gymnasium as gym

REQUIRED_INFO = ("task_id", "config_index", "success", "distance", "initial_distance")
SPLITS = ("train", "eval", "test")


class EnvInterfaceError(TypeError):
    """An environment factory or the environment it made breaks the interface above."""


class EnvFactory(Protocol):
    def __call__(self, configurations: Sequence[Mapping], split: str, seed: int, num_envs: int,
                 **kwargs) -> gym.vector.VectorEnv: ...


def load_env_factory(path: str) -> EnvFactory:
    """Import "package.module:function"."""
    if ":" not in path:
        raise EnvInterfaceError(f"env factory {path!r} must read 'package.module:function'")
    module, attr = path.split(":", 1)
    try:
        mod = importlib.import_module(module)
    except ImportError as err:
        raise EnvInterfaceError(f"env factory {path!r}: cannot import {module!r} ({err})") from None
    fn = getattr(mod, attr, None)
    if not callable(fn):
        raise EnvInterfaceError(f"env factory {path!r}: {module} has no callable {attr!r}")
    return fn


def make_env(factory: str, configurations: Sequence[Mapping], split: str, seed: int,
             num_envs: int, kwargs: Mapping | None = None) -> gym.vector.VectorEnv:
    """Build an environment through `factory` and check the parts of the interface that can be
    checked before stepping it."""
    if split not in SPLITS:
        raise EnvInterfaceError(f"split {split!r} is not one of {SPLITS}")
    env = load_env_factory(factory)(list(configurations), split, int(seed), int(num_envs),
                                    **dict(kwargs or {}))
    for name in ("single_observation_space", "single_action_space", "num_envs"):
        if not hasattr(env, name):
            raise EnvInterfaceError(f"{factory}: the environment has no {name} "
                                    "(a gymnasium.vector.VectorEnv is expected)")
    if env.num_envs != num_envs:
        raise EnvInterfaceError(f"{factory}: asked for {num_envs} environments, got {env.num_envs}")
    for space in (env.single_observation_space, env.single_action_space):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise EnvInterfaceError(f"{factory}: spaces must be 1-D Box spaces, got {space}")
    return env


def check_info(info: Mapping, num_envs: int, where: str) -> None:
    missing = [k for k in REQUIRED_INFO if k not in info]
    if missing:
        raise EnvInterfaceError(f"{where}: info lacks {missing} (see endonav.pef.envs)")
