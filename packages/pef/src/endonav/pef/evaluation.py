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
from scipy import stats

from endonav.agents.loop import TorchVecEnv
from endonav.agents.loop import run_episodes as agent_run_episodes

from .agent import uses_task
from .envs import EnvInterfaceError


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
    """Run exactly `episodes` evaluation episodes (the policy in eval mode) through the agents'
    shared evaluation (`endonav.agents.loop.run_episodes`): each sub-environment runs a fixed
    quota, so short (successful) episodes are not over-represented, and a sub-environment past
    its quota is ignored. The environment and torch's generator (MPPI samples) are seeded with
    `seed`, torch's state outside is left as it was: the same agent on the same seed scores the
    same."""
    tenv = env if isinstance(env, TorchVecEnv) else TorchVecEnv(env, getattr(agent, "device",
                                                                              "cpu"))
    dt = float(tenv.metadata.get("control_dt", 1.0))
    rows = agent_run_episodes(agent, tenv, episodes, seed, task_from_info=uses_task(agent))
    out = []
    for r in rows:
        missing = [k for k in ("config_index", "task_id", "success", "initial_distance",
                               "distance") if k not in r]
        if missing:
            raise EnvInterfaceError(f"step(): an episode ended but its final_info lacks "
                                    f"{missing} (SAME_STEP autoreset with the info keys of "
                                    "endonav.pef.envs is required)")
        out.append(Episode(
            config_index=int(r["config_index"]), task_id=int(r["task_id"]),
            success=bool(r["success"]), steps=int(r["steps"]), time_s=float(r["steps"] * dt),
            initial_distance=float(r["initial_distance"]), final_distance=float(r["distance"]),
            extra_success={k[len("success_"):]: bool(v) for k, v in r.items()
                           if k.startswith("success_")}))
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
