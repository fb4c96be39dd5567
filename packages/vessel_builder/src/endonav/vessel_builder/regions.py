"""Start and finish regions of the five navigation subtasks, as branch + arc-length intervals.

A region is a list of :class:`Interval` (a branch name and an arc-length range along it, mm from
the branch's start). The derivation from the labels is :func:`task_regions`; the definitions are
in the package README ("Task regions").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TASKS = ("A1", "A2L", "A2R", "A3L", "A3R")


@dataclass(frozen=True)
class Interval:
    """The part of branch ``branch`` between arc lengths ``s0`` and ``s1`` (mm, s0 <= s1)."""

    branch: str
    s0: float
    s1: float

    @property
    def length(self) -> float:
        return self.s1 - self.s0


@dataclass(frozen=True)
class TaskRegion:
    """Where a subtask starts (devices pre-inserted to a point here) and where its target lies."""

    task: str
    start: tuple[Interval, ...]
    finish: tuple[Interval, ...]

    def sample(self, tree, which: str, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """``n`` points drawn uniformly by arc length from the ``start`` or ``finish`` region."""
        ivs = self.start if which == "start" else self.finish
        lengths = np.array([iv.length for iv in ivs])
        if lengths.sum() <= 0:
            raise ValueError(f"task {self.task}: {which} region is empty")
        k = rng.choice(len(ivs), size=n, p=lengths / lengths.sum())
        u = rng.random(n)
        out = np.empty((n, 3))
        for j in range(n):
            iv = ivs[k[j]]
            out[j] = tree.branch(iv.branch).point_at(iv.s0 + u[j] * iv.length)
        return out
