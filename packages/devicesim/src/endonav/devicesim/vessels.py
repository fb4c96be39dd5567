"""Vessel walls as a union of radius-swept tubes, with a uniform-grid acceleration structure.

The lumen is the union of cone-capsules, one per centerline segment (p0, p1, r0, r1). The
signed distance to one tube is approximated by ``|p - c(t)| - r(t)`` with ``c(t)`` the closest
point on the axis segment and ``r(t)`` the radius interpolated there (exact for cylinders,
close for the slowly tapering segments of a centerline). The distance to the union is the
minimum over tubes, so bifurcations are respected without special cases.

Per vasculature a uniform grid stores, for every cell near the wall, the few tubes that can be
the nearest one anywhere in that cell (a tube is kept if its distance at the cell centre is
within a cell diagonal of the best one: the distance is 1-Lipschitz), in increasing order of
their distance at the centre, so that a query stops at the first one that cannot be nearer than
the best so far (contact_kernels.wall_hit). Cells deep inside the lumen are marked so that a
query there costs one lookup. The cost of a query therefore does not
grow with the size of the tree. Points outside the grid, or in cells with no tube near (a
vertex that escaped), fall back to a scan of that vasculature's tubes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEEP_INSIDE = -1  # cell_count value: the whole cell is inside the lumen by more than the margin


@dataclass(frozen=True)
class TubeSet:
    """Cone-capsule segments of one vasculature (mm)."""

    p0: np.ndarray  # (k, 3)
    p1: np.ndarray  # (k, 3)
    r0: np.ndarray  # (k,)
    r1: np.ndarray  # (k,)
    insertion_point: np.ndarray  # (3,)
    insertion_direction: np.ndarray  # (3,) unit, pointing into the vessel
    name: str = "vasculature"

    def __post_init__(self) -> None:
        k = len(self.p0)
        if k == 0:
            raise ValueError(f"vasculature {self.name!r}: no tube segments")
        for key in ("p0", "p1"):
            a = getattr(self, key)
            if a.shape != (k, 3):
                raise ValueError(f"vasculature {self.name!r}: {key} has shape {a.shape}, "
                                 f"expected ({k}, 3)")
        for key in ("r0", "r1"):
            a = getattr(self, key)
            if a.shape != (k,):
                raise ValueError(f"vasculature {self.name!r}: {key} has shape {a.shape}, "
                                 f"expected ({k},)")
            if np.any(~np.isfinite(a)) or np.any(a <= 0):
                i = int(np.flatnonzero(~np.isfinite(a) | (a <= 0))[0])
                raise ValueError(f"vasculature {self.name!r}: radius {key}[{i}] = {a[i]} "
                                 "is not a positive number")
        for key in ("p0", "p1", "insertion_point", "insertion_direction"):
            a = np.asarray(getattr(self, key))
            if not np.all(np.isfinite(a)):
                raise ValueError(f"vasculature {self.name!r}: {key} holds non-finite values")
        n = float(np.linalg.norm(self.insertion_direction))
        if abs(n - 1.0) > 1e-6:
            raise ValueError(f"vasculature {self.name!r}: insertion_direction is not a unit "
                             f"vector (norm {n})")

    @property
    def n_segments(self) -> int:
        return len(self.p0)

    @staticmethod
    def from_polyline(points, radii, name: str = "tube") -> TubeSet:
        """One tube along a polyline, inserted at points[0] along the first segment."""
        points = np.asarray(points, dtype=np.float64)
        radii = np.asarray(radii, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError(f"vasculature {name!r}: points must be (n >= 2, 3)")
        if radii.shape != (len(points),):
            raise ValueError(f"vasculature {name!r}: radii must be ({len(points)},)")
        d = points[1] - points[0]
        return TubeSet(points[:-1], points[1:], radii[:-1], radii[1:], points[0].copy(),
                       d / np.linalg.norm(d), name)

    @staticmethod
    def from_vessel_tree(tree, name: str | None = None) -> TubeSet:
        """All branches of an ``endonav.vessel_builder.tree.VesselTree`` as one tube set."""
        p0, p1, r0, r1 = [], [], [], []
        for br in tree.branches:
            pts = np.asarray(br.points, dtype=np.float64)
            rad = np.asarray(br.radii, dtype=np.float64)
            if len(pts) < 2:
                raise ValueError(f"branch {br.name!r}: fewer than two centerline points")
            p0.append(pts[:-1])
            p1.append(pts[1:])
            r0.append(rad[:-1])
            r1.append(rad[1:])
        return TubeSet(np.concatenate(p0), np.concatenate(p1), np.concatenate(r0),
                       np.concatenate(r1), np.asarray(tree.insertion_point, np.float64),
                       np.asarray(tree.insertion_direction, np.float64),
                       name or getattr(tree, "name", "vasculature"))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Reference (brute-force NumPy) distance of points (n, 3) to the union's wall."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(points), np.inf)
        for lo in range(0, self.n_segments, 256):
            sl = slice(lo, lo + 256)
            out = np.minimum(out, _tube_sd(points[:, None, :], self.p0[None, sl],
                                           self.p1[None, sl], self.r0[None, sl],
                                           self.r1[None, sl]).min(axis=1))
        return out


def _tube_sd(p, p0, p1, r0, r1):
    e = p1 - p0
    ee = np.maximum((e * e).sum(-1), 1e-12)
    t = np.clip(((p - p0) * e).sum(-1) / ee, 0.0, 1.0)
    c = p0 + t[..., None] * e
    return np.linalg.norm(p - c, axis=-1) - (r0 + t * (r1 - r0))


@dataclass(frozen=True)
class TubeGrid:
    """The acceleration grid of one vasculature (CSR lists of tube indices per cell)."""

    origin: np.ndarray  # (3,)
    cell_size: float
    dims: np.ndarray  # (3,) int
    cell_begin: np.ndarray  # (ncells,) int32, into items
    cell_count: np.ndarray  # (ncells,) int32, DEEP_INSIDE, 0 (no tube near) or a count
    items: np.ndarray  # (nitems,) int32 tube indices (local to the vasculature)
    # (nitems,) float32: each item's signed distance at its cell's centre; a cell's items are
    # in increasing order of it, so a query can stop at the first that cannot be nearer
    item_sd: np.ndarray


def taper_lipschitz(tubes: TubeSet) -> float:
    """How fast the signed distance to the union of ``tubes`` can change per mm: the gradient
    of one tube's distance has norm sqrt(1 + s^2) where its radius changes by s per mm of axis
    (1.165 for the Slicer patient, whose steepest tube has s = 0.59; about 1.006 for the
    synthetic ones), and a minimum of functions changes no faster than the fastest of them."""
    if tubes.n_segments == 0:
        return 1.0
    length = np.maximum(np.linalg.norm(tubes.p1 - tubes.p0, axis=1), 1e-9)
    slope = np.abs(tubes.r1 - tubes.r0) / length
    return float(np.sqrt(1.0 + slope.max() ** 2))


def lipschitz_bound(tubes: TubeSet) -> float:
    """taper_lipschitz, at least 1.1: the bound the contact kernels use (``Walls.lipschitz``)."""
    return max(1.1, taper_lipschitz(tubes))


def build_grid(tubes: TubeSet, margin: float, cell_size: float = 2.0,
               max_cells: int = 4_000_000) -> TubeGrid:
    """Grid over the tubes' bounding box. ``margin``: the largest device radius plus slack."""
    lo = np.minimum(tubes.p0 - tubes.r0[:, None], tubes.p1 - tubes.r1[:, None]).min(0)
    hi = np.maximum(tubes.p0 + tubes.r0[:, None], tubes.p1 + tubes.r1[:, None]).max(0)
    h = float(cell_size)
    while True:
        origin = lo - 2 * h
        dims = np.ceil((hi + 2 * h - origin) / h).astype(np.int64)
        if int(np.prod(dims)) <= max_cells:
            break
        h *= 1.25
    ncells = int(np.prod(dims))
    # a point of the cell is at most half_diag from its centre, so its distance to a tube
    # differs from the centre's by at most lip * half_diag
    half_diag = 0.5 * np.sqrt(3.0) * h * taper_lipschitz(tubes)
    reach = half_diag + margin
    rmax = np.maximum(tubes.r0, tubes.r1)
    seg_lo = np.floor((np.minimum(tubes.p0, tubes.p1) - (rmax + reach)[:, None] - origin) / h)
    seg_hi = np.floor((np.maximum(tubes.p0, tubes.p1) + (rmax + reach)[:, None] - origin) / h)
    seg_lo = np.clip(seg_lo, 0, dims - 1).astype(np.int64)
    seg_hi = np.clip(seg_hi, 0, dims - 1).astype(np.int64)

    def cells_of(k):
        ax = [np.arange(seg_lo[k, a], seg_hi[k, a] + 1) for a in range(3)]
        ijk = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
        centre = origin + (ijk + 0.5) * h
        sd = _tube_sd(centre, tubes.p0[k], tubes.p1[k], tubes.r0[k], tubes.r1[k])
        flat = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        return flat, sd

    # pass 1: the union's distance at every cell centre touched by some tube
    best = np.full(ncells, np.inf)
    for k in range(tubes.n_segments):
        flat, sd = cells_of(k)
        np.minimum.at(best, flat, sd)
    # pass 2: keep tubes that can be the nearest somewhere in the cell, for cells near the wall
    near_wall = best + half_diag >= -margin
    pairs_cell, pairs_tube, pairs_sd = [], [], []
    for k in range(tubes.n_segments):
        flat, sd = cells_of(k)
        keep = (sd <= best[flat] + 2 * half_diag) & near_wall[flat] & (sd - half_diag <= reach)
        pairs_cell.append(flat[keep])
        pairs_tube.append(np.full(int(keep.sum()), k, dtype=np.int64))
        pairs_sd.append(sd[keep])
    pc = np.concatenate(pairs_cell)
    pt = np.concatenate(pairs_tube)
    psd = np.concatenate(pairs_sd)
    order = np.lexsort((pt, psd, pc))  # by cell, then distance at the cell's centre
    pc, pt, psd = pc[order], pt[order], psd[order]
    count = np.bincount(pc, minlength=ncells).astype(np.int32)
    begin = np.zeros(ncells, dtype=np.int64)
    begin[1:] = np.cumsum(count)[:-1]
    count[np.isfinite(best) & ~near_wall] = DEEP_INSIDE
    return TubeGrid(origin, h, dims.astype(np.int32), begin.astype(np.int32), count,
                    pt.astype(np.int32), psd.astype(np.float32))
