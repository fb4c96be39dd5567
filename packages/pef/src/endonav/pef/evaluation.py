"""The paper's evaluation protocol and metrics (section "Evaluation").

- Success rate SR: percentage of episodes that reach the target.
- Procedure time PT: seconds from the start of navigation to the target, successful episodes.
- Path ratio PR = 100 (d_0 - d_T) / d_0, failed episodes (d: distance to the target).
Methods are compared with two-sided independent-samples Student t-tests (equal variances),
p < 0.05 significant: SR on the per-episode success indicators (0 or 100), PT and PR on the
per-episode values."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from scipy import stats

from .agent import uses_task
from .envs import EnvInterfaceError, check_info


@dataclass
class Episode:
    config_index: int
    task_id: int
    success: bool
    steps: int
    time_s: float
    initial_distance: float
    final_distance: float
    extra_success: dict[str, bool] = field(default_factory=dict)

    @property
    def path_ratio(self) -> float:
        """PR = 100 (d_0 - d_T) / d_0 (paper, section "Evaluation")."""
        if self.initial_distance <= 0:
            return 100.0
        return 100.0 * (self.initial_distance - self.final_distance) / self.initial_distance

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> Episode:
        return cls(**d)


def run_episodes(agent, env, episodes: int, seed: int) -> list[Episode]:
    """Run exactly `episodes` evaluation episodes (the policy in eval mode). Each sub-environment
    runs a fixed quota of episodes, so short (successful) episodes are not over-represented.
    The environment and torch's generator (MPPI samples) are seeded with `seed`, torch's state
    outside is left as it was: the same agent on the same seed scores the same."""
    device = torch.device(getattr(agent, "device", "cpu"))
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        return _run_episodes(agent, env, episodes, seed)


def _run_episodes(agent, env, episodes: int, seed: int) -> list[Episode]:
    n = env.num_envs
    quota = np.full(n, episodes // n)
    quota[: episodes % n] += 1
    finished = np.zeros(n, np.int64)
    dt = float(getattr(env, "metadata", {}).get("control_dt", 1.0))
    obs, info = env.reset(seed=seed)
    check_info(info, n, "reset()")
    state = agent.new_acting_state(n)
    first = np.ones(n, bool)
    task = np.asarray(info["task_id"])
    steps = np.zeros(n, np.int64)
    out: list[Episode] = []
    multi = uses_task(agent)
    while (finished < quota).any():
        action = agent.act(obs, first, state, task=task if multi else None, eval_mode=True)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        ended = np.asarray(terminated) | np.asarray(truncated)
        if ended.any():
            fin = info.get("final_info")
            if fin is None:
                raise EnvInterfaceError("step(): an episode ended but info has no 'final_info' "
                                        "(SAME_STEP autoreset is required)")
            for e in np.flatnonzero(ended):
                if finished[e] < quota[e]:
                    out.append(Episode(
                        config_index=int(fin["config_index"][e]), task_id=int(fin["task_id"][e]),
                        success=bool(fin["success"][e]), steps=int(steps[e]),
                        time_s=float(steps[e] * dt),
                        initial_distance=float(fin["initial_distance"][e]),
                        final_distance=float(fin["distance"][e]),
                        extra_success={k[len("success_"):]: bool(fin[k][e]) for k in fin
                                       if k.startswith("success_")}))
                finished[e] += 1
            steps[ended] = 0
        first = ended
        task = np.asarray(info["task_id"])
    return out


def _mean_std(x: Sequence[float]) -> tuple[float | None, float | None]:
    if len(x) == 0:
        return None, None
    a = np.asarray(x, np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


@dataclass
class Metrics:
    episodes: int
    sr: float
    sr_std: float
    pt: float | None
    pt_std: float | None
    pr: float | None
    pr_std: float | None
    extra_sr: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)


def success_indicators(eps: Iterable[Episode], measure: str | None = None) -> np.ndarray:
    return np.array([100.0 * (e.success if measure is None else e.extra_success.get(measure, False))
                     for e in eps])


def procedure_times(eps: Iterable[Episode]) -> np.ndarray:
    return np.array([e.time_s for e in eps if e.success])


def path_ratios(eps: Iterable[Episode]) -> np.ndarray:
    return np.array([e.path_ratio for e in eps if not e.success])


def metrics(eps: Sequence[Episode]) -> Metrics:
    if not eps:
        raise ValueError("no episodes to summarise")
    sr, sr_std = _mean_std(success_indicators(eps))
    pt, pt_std = _mean_std(procedure_times(eps))
    pr, pr_std = _mean_std(path_ratios(eps))
    names = sorted({k for e in eps for k in e.extra_success})
    extra = {k: float(success_indicators(eps, k).mean()) for k in names}
    return Metrics(len(eps), sr, sr_std, pt, pt_std, pr, pr_std, extra)


def t_test(a: Sequence[float], b: Sequence[float]) -> dict:
    """Two-sided independent-samples Student t-test (equal variances), as in the paper.
    Returns t, p and whether p < 0.05; NaN where either sample has fewer than 2 values or both
    are constant and equal."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 2 or len(b) < 2:
        return {"t": math.nan, "p": math.nan, "significant": False, "n": [len(a), len(b)]}
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (nearly) constant samples
        res = stats.ttest_ind(a, b, equal_var=True, alternative="two-sided")
    t, p = float(res.statistic), float(res.pvalue)
    return {"t": t, "p": p, "significant": bool(p < 0.05), "n": [len(a), len(b)]}


def compare(eps_a: Sequence[Episode], eps_b: Sequence[Episode]) -> dict:
    """t-tests of SR, PT and PR between two methods' episodes on one task."""
    return {"sr": t_test(success_indicators(eps_a), success_indicators(eps_b)),
            "pt": t_test(procedure_times(eps_a), procedure_times(eps_b)),
            "pr": t_test(path_ratios(eps_a), path_ratios(eps_b))}
