"""The vessel tree: branches of arterial centerline with a radius per point, joined at nodes.

A :class:`VesselTree` is a rooted tree. The root node is where the devices enter (the femoral
access); every :class:`Branch` runs *away* from the root, from its ``start_node`` to its
``end_node``, so ``points[0]`` sits on ``nodes[start_node]`` and ``points[-1]`` on
``nodes[end_node]``. Units are millimetres throughout.

The tree is validated when it is built: finite coordinates, radius > 0, at least two points per
branch, branch ends on their nodes, one incoming branch per non-root node, every node reachable
from the root (connected and acyclic). A failure raises :class:`TreeError` naming the branch and
the point.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

# Branch ends must coincide with their node to this distance (mm).
NODE_TOLERANCE_MM = 1e-6


class TreeError(ValueError):
    """A vessel tree (or the file it came from) is malformed; the message says where and why."""


class Label(enum.StrEnum):
    """Anatomical labels of arterial branches (R/L prefixes: the patient's right and left)."""

    AORTA = "aorta"
    BCT = "BCT"  # brachiocephalic trunk
    RSA = "RSA"  # right subclavian
    LSA = "LSA"  # left subclavian
    RCCA = "RCCA"  # common carotids
    LCCA = "LCCA"
    RICA = "RICA"  # internal carotids
    LICA = "LICA"
    RECA = "RECA"  # external carotids
    LECA = "LECA"
    RVA = "RVA"  # vertebrals
    LVA = "LVA"
    BA = "BA"  # basilar
    RCIA = "RCIA"  # common iliacs
    LCIA = "LCIA"
    REIA = "REIA"  # external iliacs
    LEIA = "LEIA"
    RIIA = "RIIA"  # internal iliacs
    LIIA = "LIIA"
    RFA = "RFA"  # common femorals
    LFA = "LFA"
    OTHER = "other"  # any vessel without one of the names above (cerebral, visceral, ...)


@dataclass(frozen=True)
class CoordinateFrame:
    """How file coordinates relate to the patient.

    ``system`` is the convention the numbers were written in (``"LPS"`` as 3D Slicer and DICOM
    use, or ``"RAS"``). ``superior``, ``left`` and ``anterior`` are unit vectors, in those same
    coordinates, pointing to the patient's head, left and front. For a scan in its scanner frame
    they are the axes of the convention itself; for centerlines that were rotated on the way (as
    the stEVE benchmark's are) they are whatever the data imply.
    """

    system: str = "LPS"
    superior: tuple[float, float, float] = (0.0, 0.0, 1.0)
    left: tuple[float, float, float] = (1.0, 0.0, 0.0)
    anterior: tuple[float, float, float] = (0.0, -1.0, 0.0)

    def __post_init__(self) -> None:
        if self.system not in ("LPS", "RAS"):
            raise TreeError(f"coordinate system must be 'LPS' or 'RAS', not {self.system!r}")
        axes = np.array([self.superior, self.left, self.anterior], dtype=float)
        if not np.all(np.isfinite(axes)) or not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6):
            raise TreeError("patient axes (superior, left, anterior) must be orthonormal")

    @classmethod
    def standard(cls, system: str = "LPS") -> CoordinateFrame:
        """The convention's own axes: LPS has +x left, +y posterior, +z superior; RAS flips x, y."""
        if system == "RAS":
            return cls("RAS", (0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
        return cls(system)

    def matrix(self) -> np.ndarray:
        """Rows (superior, left, anterior): ``matrix() @ p`` gives patient coordinates of p."""
        return np.array([self.superior, self.left, self.anterior], dtype=float)


@dataclass(frozen=True, eq=False)
class Branch:
    """One arterial segment between two nodes: a polyline with a radius at each point (mm)."""

    name: str
    label: str
    points: np.ndarray  # (n, 3) float64, mm
    radii: np.ndarray  # (n,) float64, mm
    start_node: int
    end_node: int

    def __post_init__(self) -> None:
        pts = np.array(self.points, dtype=np.float64)
        rad = np.array(self.radii, dtype=np.float64).reshape(-1)
        pts.setflags(write=False)
        rad.setflags(write=False)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "radii", rad)

    @property
    def arc_length(self) -> np.ndarray:
        """Cumulative arc length at each point, starting at 0 (mm)."""
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        """Centerline length (mm)."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def point_at(self, s: float | np.ndarray) -> np.ndarray:
        """Centerline position at arc length ``s`` from the start (clamped to the branch)."""
        arc = self.arc_length
        s = np.clip(np.asarray(s, dtype=float), 0.0, arc[-1])
        return np.stack([np.interp(s, arc, self.points[:, k]) for k in range(3)], axis=-1)

    def radius_at(self, s: float | np.ndarray) -> np.ndarray:
        """Radius at arc length ``s`` from the start (clamped to the branch)."""
        arc = self.arc_length
        return np.interp(np.clip(s, 0.0, arc[-1]), arc, self.radii)

    def same_as(self, other: Branch) -> bool:
        """Exact equality of every field (arrays compared element by element)."""
        return (
            self.name == other.name
            and self.label == other.label
            and self.start_node == other.start_node
            and self.end_node == other.end_node
            and self.points.shape == other.points.shape
            and bool(np.array_equal(self.points, other.points))
            and bool(np.array_equal(self.radii, other.radii))
        )


@dataclass(frozen=True, eq=False)
class VesselTree:
    """A rooted tree of arterial branches with the insertion point and the patient frame."""

    branches: tuple[Branch, ...]
    nodes: np.ndarray  # (m, 3) float64, mm
    insertion_point: np.ndarray  # (3,) mm, on the root node
    insertion_direction: np.ndarray  # (3,) unit vector, into the vessel
    frame: CoordinateFrame = field(default_factory=CoordinateFrame)
    name: str = "patient"
    metadata: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        nodes = np.array(self.nodes, dtype=np.float64).reshape(-1, 3)
        nodes.setflags(write=False)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "branches", tuple(self.branches))
        ins = np.array(self.insertion_point, dtype=np.float64).reshape(3)
        d = np.array(self.insertion_direction, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(d))
        if norm > 0 and np.isfinite(norm):
            d = d / norm
        ins.setflags(write=False)
        d.setflags(write=False)
        object.__setattr__(self, "insertion_point", ins)
        object.__setattr__(self, "insertion_direction", d)
        object.__setattr__(self, "metadata", dict(self.metadata))
        self._validate()

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        where = f"tree {self.name!r}"
        if not self.branches:
            raise TreeError(f"{where}: has no branches")
        m = len(self.nodes)
        if not np.all(np.isfinite(self.nodes)):
            bad = int(np.argwhere(~np.isfinite(self.nodes))[0, 0])
            raise TreeError(f"{where}: node {bad} has a non-finite coordinate")
        seen: set[str] = set()
        incoming = np.zeros(m, dtype=int)
        for b in self.branches:
            bw = f"{where}, branch {b.name!r}"
            if b.name in seen:
                raise TreeError(f"{bw}: duplicate branch name")
            seen.add(b.name)
            if b.points.ndim != 2 or b.points.shape[1] != 3:
                raise TreeError(f"{bw}: points must be an (n, 3) array, got {b.points.shape}")
            if len(b.points) < 2:
                raise TreeError(f"{bw}: needs at least 2 points, has {len(b.points)}")
            if b.radii.shape != (len(b.points),):
                raise TreeError(f"{bw}: {len(b.points)} points but {b.radii.size} radii")
            bad = np.flatnonzero(~np.all(np.isfinite(b.points), axis=1))
            if bad.size:
                raise TreeError(f"{bw}, point {bad[0]}: non-finite coordinate {b.points[bad[0]]}")
            bad = np.flatnonzero(~np.isfinite(b.radii) | (b.radii <= 0))
            if bad.size:
                raise TreeError(f"{bw}, point {bad[0]}: radius must be finite and > 0, "
                                f"got {b.radii[bad[0]]}")
            for end, idx in (("start", b.start_node), ("end", b.end_node)):
                if not 0 <= idx < m:
                    raise TreeError(f"{bw}: {end} node {idx} does not exist ({m} nodes)")
            if b.start_node == b.end_node:
                raise TreeError(f"{bw}: starts and ends on the same node {b.start_node}")
            for k, idx in ((0, b.start_node), (-1, b.end_node)):
                gap = float(np.linalg.norm(b.points[k] - self.nodes[idx]))
                if gap > NODE_TOLERANCE_MM:
                    pt = 0 if k == 0 else len(b.points) - 1
                    raise TreeError(f"{bw}, point {pt}: is {gap:.3g} mm from its node {idx}")
            incoming[b.end_node] += 1
        roots = np.flatnonzero(incoming == 0)
        if len(self.branches) != m - 1 or len(roots) != 1 or np.any(incoming > 1):
            multi = np.flatnonzero(incoming > 1)
            if multi.size:
                names = [b.name for b in self.branches if b.end_node == multi[0]]
                raise TreeError(f"{where}: node {multi[0]} is reached by several branches "
                                f"{names} (a cycle, or branches not oriented away from the root)")
            raise TreeError(f"{where}: not one connected tree ({m} nodes, {len(self.branches)} "
                            f"branches, {len(roots)} nodes without a parent branch)")
        root = int(roots[0])
        reach = {root}
        frontier = [root]
        out = self._out_edges()
        while frontier:
            n = frontier.pop()
            for bi in out.get(n, []):
                e = self.branches[bi].end_node
                if e not in reach:
                    reach.add(e)
                    frontier.append(e)
        if len(reach) != m:
            lost = sorted(set(range(m)) - reach)
            names = [b.name for b in self.branches if b.start_node in lost]
            raise TreeError(f"{where}: nodes {lost[:5]} are not reachable from the root "
                            f"(branches {names[:5]} form a detached cycle)")
        ins, d = self.insertion_point, self.insertion_direction
        if not (np.all(np.isfinite(ins)) and np.all(np.isfinite(d))
                and abs(np.linalg.norm(d) - 1) < 1e-9):
            raise TreeError(f"{where}: insertion point/direction must be finite and the "
                            "direction non-zero")
        gap = float(np.linalg.norm(self.insertion_point - self.nodes[root]))
        r0 = max(b.radii[0] for b in self.branches if b.start_node == root)
        if gap > r0 + NODE_TOLERANCE_MM:
            raise TreeError(f"{where}: insertion point is {gap:.3g} mm from the root node, "
                            f"outside the vessel (radius {r0:.3g} mm)")
        object.__setattr__(self, "_root", root)

    def _out_edges(self) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for i, b in enumerate(self.branches):
            out.setdefault(b.start_node, []).append(i)
        return out

    # ------------------------------------------------------------------ queries
    @property
    def root_node(self) -> int:
        """The node at the insertion (the only node without a parent branch)."""
        return self._root  # type: ignore[attr-defined]

    def branch(self, name: str) -> Branch:
        """The branch called ``name`` (KeyError listing the names if there is none)."""
        for b in self.branches:
            if b.name == name:
                return b
        raise KeyError(f"tree {self.name!r} has no branch {name!r}; it has "
                       f"{[b.name for b in self.branches]}")

    def branch_index(self, name: str) -> int:
        for i, b in enumerate(self.branches):
            if b.name == name:
                return i
        raise KeyError(f"tree {self.name!r} has no branch {name!r}")

    def children(self, name: str) -> list[Branch]:
        """Branches that start where ``name`` ends."""
        end = self.branch(name).end_node
        return [b for b in self.branches if b.start_node == end]

    def parent(self, name: str) -> Branch | None:
        """The branch that ends where ``name`` starts (None for a branch leaving the root)."""
        start = self.branch(name).start_node
        for b in self.branches:
            if b.end_node == start:
                return b
        return None

    def path_from_root(self, name: str) -> list[Branch]:
        """Branches from the root to ``name`` inclusive, in order."""
        path = [self.branch(name)]
        while (p := self.parent(path[-1].name)) is not None:
            path.append(p)
        return path[::-1]

    def with_label(self, label: str) -> list[Branch]:
        """Branches carrying ``label``, ordered from the root outwards."""
        depth = {b.name: len(self.path_from_root(b.name)) for b in self.branches}
        return sorted((b for b in self.branches if b.label == label), key=lambda b: depth[b.name])

    def subtree(self, name: str) -> list[Branch]:
        """``name`` and every branch downstream of it."""
        out, stack = [], [self.branch(name)]
        while stack:
            b = stack.pop()
            out.append(b)
            stack.extend(self.children(b.name))
        return out

    def leaves(self) -> list[Branch]:
        starts = {b.start_node for b in self.branches}
        return [b for b in self.branches if b.end_node not in starts]

    @property
    def labels(self) -> list[str]:
        return sorted({b.label for b in self.branches})

    @property
    def total_length(self) -> float:
        """Sum of all centerline lengths (mm)."""
        return float(sum(b.length for b in self.branches))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box of the lumen (centerlines padded by the radius), mm."""
        lo = np.min([np.min(b.points - b.radii[:, None], axis=0) for b in self.branches], axis=0)
        hi = np.max([np.max(b.points + b.radii[:, None], axis=0) for b in self.branches], axis=0)
        return lo, hi

    def segments(self) -> dict[str, np.ndarray]:
        """All centerline segments as flat arrays, for simulators and spatial queries.

        Returns ``p0, p1`` (k, 3), ``r0, r1`` (k,), ``branch`` (k,) index into ``branches`` and
        ``s0`` (k,) arc length of ``p0`` along its branch.
        """
        p0, p1, r0, r1, bi, s0 = [], [], [], [], [], []
        for i, b in enumerate(self.branches):
            p0.append(b.points[:-1])
            p1.append(b.points[1:])
            r0.append(b.radii[:-1])
            r1.append(b.radii[1:])
            bi.append(np.full(len(b.points) - 1, i))
            s0.append(b.arc_length[:-1])
        return {"p0": np.concatenate(p0), "p1": np.concatenate(p1), "r0": np.concatenate(r0),
                "r1": np.concatenate(r1), "branch": np.concatenate(bi), "s0": np.concatenate(s0)}

    def same_as(self, other: VesselTree) -> bool:
        """Exact equality of the graph, geometry, labels, insertion and frame."""
        return (
            self.name == other.name
            and self.frame == other.frame
            and len(self.branches) == len(other.branches)
            and all(a.same_as(b) for a, b in zip(self.branches, other.branches, strict=True))
            and bool(np.array_equal(self.nodes, other.nodes))
            and bool(np.array_equal(self.insertion_point, other.insertion_point))
            and bool(np.array_equal(self.insertion_direction, other.insertion_direction))
        )

    # ------------------------------------------------------------------ transforms
    def transformed(self, matrix: np.ndarray, origin: np.ndarray | None = None,
                    radius_scale: float | np.ndarray | None = None,
                    name: str | None = None) -> VesselTree:
        """Apply ``p -> origin + matrix @ (p - origin)`` to every point.

        Radii are multiplied by ``radius_scale``: a scalar, or a callable-free per-branch rule is
        not supported; by default the cube root of ``|det(matrix)|`` (volume-preserving mean).
        The insertion direction is mapped by ``matrix`` and renormalised.
        """
        a = np.asarray(matrix, dtype=float).reshape(3, 3)
        o = np.zeros(3) if origin is None else np.asarray(origin, dtype=float)
        rs = float(abs(np.linalg.det(a)) ** (1 / 3)) if radius_scale is None else radius_scale

        def tf(p: np.ndarray) -> np.ndarray:
            return o + (p - o) @ a.T

        branches = tuple(replace(b, points=tf(b.points), radii=b.radii * rs) for b in self.branches)
        return replace(self, branches=branches, nodes=tf(self.nodes),
                       insertion_point=tf(self.insertion_point),
                       insertion_direction=self.insertion_direction @ a.T,
                       name=self.name if name is None else name)

    def split_branch(self, name: str, index: int, names: tuple[str, str] | None = None,
                     labels: tuple[str, str] | None = None) -> VesselTree:
        """Cut branch ``name`` at its point ``index`` into two branches joined by a new node.

        The first piece keeps points ``[0..index]``, the second ``[index..]``; children stay on
        the second. Default names are ``name + "_a"`` / ``name + "_b"``; labels default to the
        original's.
        """
        b = self.branch(name)
        if not 0 < index < len(b.points) - 1:
            raise TreeError(f"tree {self.name!r}, branch {name!r}: cannot split at point {index} "
                            f"(needs 0 < index < {len(b.points) - 1})")
        n_a, n_b = names or (f"{name}_a", f"{name}_b")
        l_a, l_b = labels or (b.label, b.label)
        new_node = len(self.nodes)
        a = Branch(n_a, l_a, b.points[: index + 1], b.radii[: index + 1], b.start_node, new_node)
        c = Branch(n_b, l_b, b.points[index:], b.radii[index:], new_node, b.end_node)
        branches: list[Branch] = []
        for other in self.branches:
            branches.extend((a, c) if other.name == name else (other,))
        return replace(self, branches=tuple(branches),
                       nodes=np.vstack([self.nodes, b.points[index]]))

    def relabelled(self, labels: Mapping[str, str]) -> VesselTree:
        """A copy with the labels of the named branches replaced."""
        unknown = set(labels) - {b.name for b in self.branches}
        if unknown:
            raise KeyError(f"tree {self.name!r} has no branches {sorted(unknown)}")
        return replace(self, branches=tuple(replace(b, label=labels.get(b.name, b.label))
                                            for b in self.branches))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def tube(cls, points: Sequence[Sequence[float]] | np.ndarray,
             radii: float | Sequence[float] | np.ndarray, name: str = "tube",
             label: str = Label.OTHER) -> VesselTree:
        """A one-branch tree; devices enter at ``points[0]`` along the first segment."""
        pts = np.asarray(points, dtype=float)
        rad = np.broadcast_to(np.asarray(radii, dtype=float), (len(pts),)).copy()
        br = Branch(name=name, label=label, points=pts, radii=rad, start_node=0, end_node=1)
        return cls(branches=(br,), nodes=np.stack([pts[0], pts[-1]]), insertion_point=pts[0],
                   insertion_direction=pts[1] - pts[0], name=name)

    @classmethod
    def from_rooted_polylines(cls, polylines: Iterable[tuple[str, str, np.ndarray, np.ndarray,
                                                              str | None]],
                              insertion_direction: np.ndarray | None = None,
                              frame: CoordinateFrame | None = None, name: str = "patient",
                              metadata: Mapping[str, object] | None = None) -> VesselTree:
        """Build a tree from ``(name, label, points, radii, parent_name)`` records.

        Each polyline starts at its parent's *last* point (``parent_name=None`` for the one root
        branch, whose first point is the insertion). Node ids are assigned here. Used by the
        synthetic generator and by fusion, which produce branches in that form.
        """
        recs = list(polylines)
        node_of_end: dict[str, int] = {}
        nodes: list[np.ndarray] = []
        branches: list[Branch] = []
        pending = recs
        roots = [r for r in recs if r[4] is None]
        if len(roots) != 1:
            raise TreeError(f"tree {name!r}: needs exactly one root branch, has {len(roots)}")
        while pending:
            progressed, rest = False, []
            for nm, lab, pts, rad, parent in pending:
                pts = np.asarray(pts, dtype=float)
                if parent is None:
                    nodes.append(pts[0].copy())
                    start = len(nodes) - 1
                elif parent in node_of_end:
                    start = node_of_end[parent]
                else:
                    rest.append((nm, lab, pts, rad, parent))
                    continue
                pts = pts.copy()
                pts[0] = nodes[start]  # the child leaves exactly from the parent's end node
                nodes.append(pts[-1].copy())
                node_of_end[nm] = len(nodes) - 1
                branches.append(Branch(nm, lab, pts, np.asarray(rad, dtype=float), start,
                                       len(nodes) - 1))
                progressed = True
            if not progressed:
                raise TreeError(f"tree {name!r}: branches {[r[0] for r in rest]} name parents "
                                "that do not exist")
            pending = rest
        root_pts = branches[0].points
        d = root_pts[1] - root_pts[0] if insertion_direction is None else insertion_direction
        return cls(branches=tuple(branches), nodes=np.array(nodes), insertion_point=root_pts[0],
                   insertion_direction=d, frame=frame or CoordinateFrame(), name=name,
                   metadata=metadata or {})
