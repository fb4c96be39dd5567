"""Start and finish regions of the five navigation subtasks, as branch + arc-length intervals.

A region is a list of :class:`Interval` (a branch name and an arc-length range along it, mm from
the branch's start). :func:`task_regions` derives them from the labels. Lengths are measured
along *chains*: the consecutive branches carrying one label on the way from the insertion.

- A1: from the insertion-side common iliac and the lowest ``A1_START_MM`` of the aorta to the
  top of the descending aorta (the last ``DA_TOP_MM`` below the LSA origin);
- A2L: from A1's finish to the LCCA, fraction ``CCA_STABLE`` of its length (a stable base);
- A2R: from A1's finish to the RCCA (reached through the BCT), same fraction;
- A3L: from A2L's finish to the LICA, ``ICA_TARGET_MM`` past the carotid bifurcation;
- A3R: from A2R's finish to the RICA, same.

The top of the descending aorta is the origin of the LSA (or, without one, of the first arch
branch met coming up from the insertion). A2L is also scored as *lower branch*: its ``entry``
region is the LCCA from ``ENTRY_MM`` past its origin up to the finish region; reaching it counts
as entering the LCCA. The same entry region is given for A2R (RCCA) for symmetry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tree import Branch, Label, TreeError, VesselTree

TASKS = ("A1", "A2L", "A2R", "A3L", "A3R")
A1_START_MM = 100.0  # how far up the aorta A1 may start
DA_TOP_MM = 40.0  # length of the "top of the descending aorta" finish region
CCA_STABLE = (0.4, 0.8)  # fraction of the CCA's length where A2 targets lie
ICA_TARGET_MM = (10.0, 80.0)  # A3 targets: this far past the carotid bifurcation (clamped)
ENTRY_MM = 5.0  # A2 "lower branch": this far into the CCA counts as entered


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
    entry: tuple[Interval, ...] = ()  # A2 "lower branch" (any entry into the CCA); else empty

    def sample(self, tree, which: str, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """``n`` points drawn uniformly by arc length from the ``start`` or ``finish`` region."""
        ivs = {"start": self.start, "finish": self.finish, "entry": self.entry}[which]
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


def _chain(tree: VesselTree, label: str) -> list[Branch]:
    """Consecutive branches labelled ``label`` from the insertion outwards (the deepest path)."""
    hits = tree.with_label(label)
    if not hits:
        return []
    deepest = max(hits, key=lambda b: len(tree.path_from_root(b.name)))
    chain = [b for b in tree.path_from_root(deepest.name) if b.label == label]
    return chain


def _cut(chain: list[Branch], a: float, b: float) -> tuple[Interval, ...]:
    """Intervals covering chain arc lengths [a, b] (clamped to the chain)."""
    out, offset = [], 0.0
    for br in chain:
        lo, hi = max(a - offset, 0.0), min(b - offset, br.length)
        if hi > lo:
            out.append(Interval(br.name, float(lo), float(hi)))
        offset += br.length
    return tuple(out)


def _length(chain: list[Branch]) -> float:
    return float(sum(b.length for b in chain))


def descending_aorta_top(tree: VesselTree) -> tuple[list[Branch], float]:
    """The aortic branches from the insertion to the top of the descending aorta, and the chain
    length there (mm along the aorta from where the aorta begins)."""
    aorta_names = {b.name for b in tree.with_label(Label.AORTA)}
    if not aorta_names:
        raise TreeError(f"tree {tree.name!r}: no aorta-labelled branch, cannot place task regions "
                        "(the tasks run up the aorta and through the arch into the carotids)")
    # arch branches leaving the aorta: their origin nodes, in order along the aortic path
    arch_kids = [b for b in tree.branches if b.name not in aorta_names
                 and tree.parent(b.name) is not None and tree.parent(b.name).name in aorta_names
                 and b.label not in (Label.RCIA, Label.LCIA, Label.RIIA, Label.LIIA, Label.REIA,
                                     Label.LEIA, Label.RFA, Label.LFA)]
    if not arch_kids:
        raise TreeError(f"tree {tree.name!r}: no branch leaves the aorta, cannot find the arch "
                        "(the task regions are placed from it)")
    lsa = [b for b in arch_kids if b.label == Label.LSA]
    pick = lsa or arch_kids
    first = min(pick, key=lambda b: len(tree.path_from_root(b.name)))
    parent = tree.parent(first.name)
    chain = [b for b in tree.path_from_root(parent.name) if b.name in aorta_names]
    return chain, _length(chain)


def task_regions(tree: VesselTree) -> dict[str, TaskRegion]:
    """The five subtasks' regions derived from the labels (see the module docstring).

    A task whose vessels are missing (no LICA, say) is left out of the result; a tree without an
    aorta or arch branches raises :class:`TreeError`.
    """
    chain, top = descending_aorta_top(tree)
    da_top = _cut(chain, max(0.0, top - DA_TOP_MM), top)
    side = {b.label for b in tree.path_from_root(chain[0].name)} & {Label.RCIA, Label.LCIA}
    iliac = [b for b in tree.path_from_root(chain[0].name) if b.label in side]
    a1_start = tuple(Interval(b.name, 0.0, b.length) for b in iliac) + \
        _cut(chain, 0.0, min(A1_START_MM, 0.5 * top))
    regions = {"A1": TaskRegion("A1", a1_start, da_top)}
    for s in ("L", "R"):
        cca = _chain(tree, f"{s}CCA")
        if not cca:
            continue
        L = _length(cca)
        stable = _cut(cca, CCA_STABLE[0] * L, CCA_STABLE[1] * L)
        entry = _cut(cca, ENTRY_MM, CCA_STABLE[0] * L)
        regions[f"A2{s}"] = TaskRegion(f"A2{s}", da_top, stable, entry)
        ica = _chain(tree, f"{s}ICA")
        if ica:
            Li = _length(ica)
            fin = _cut(ica, min(ICA_TARGET_MM[0], 0.1 * Li), min(ICA_TARGET_MM[1], 0.8 * Li))
            regions[f"A3{s}"] = TaskRegion(f"A3{s}", stable, fin)
    return {t: regions[t] for t in TASKS if t in regions}
