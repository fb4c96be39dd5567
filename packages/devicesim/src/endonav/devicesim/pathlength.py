"""Pathlength: the distance from the guidewire tip to the target along the arterial centerlines.

The paper's reward (eq. R) and path ratio use it. Two steps, both on the device for the whole
batch in one Warp launch:

1. **Locate** the tip on the tree: the centerline segment whose tube (cone-capsule of the
   lumen) holds the point deepest, i.e. the minimum of ``|p - c(t)| - r(t)`` over the
   vasculature's segments (``c(t)`` the closest axis point). Using the tube distance rather
   than the bare centerline distance keeps a tip that has just entered a narrow branch in that
   branch, although the aorta's centerline may be as close. The result is a branch and an arc
   length along it.
2. **Walk** the graph: in a tree, the path from a point on branch ``b`` at arc ``s`` to the
   target at ``(b_t, s_t)`` is ``|s - s_t|`` when ``b == b_t``, otherwise it leaves ``b``
   through one of its end nodes: ``min(s + T[start(b)], L_b - s + T[end(b)])``, where ``T[n]``
   is the distance from node ``n`` to the target. ``T`` is computed once per episode (when the
   target is drawn) from a per-vasculature table of node-to-node distances.

:class:`CenterlineGraph` is one vasculature in NumPy (also the reference implementation the
tests compare against); :class:`PathLengthTables` packs many of them for the batched kernel.
"""

# ruff: noqa: UP018  (float(0.0) / int(-1) declare mutable Warp variables)
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

# no adjoint code, as in rod_kernels (why: there)
wp.set_module_options({"enable_backward": False})


@dataclass(frozen=True)
class CenterlineGraph:
    """One vasculature's centerlines as segments on branches joined at nodes (mm)."""

    p0: np.ndarray  # (k, 3) segment starts
    p1: np.ndarray  # (k, 3) segment ends
    r0: np.ndarray  # (k,) radius at p0
    r1: np.ndarray  # (k,)
    seg_branch: np.ndarray  # (k,) branch index of each segment
    seg_s0: np.ndarray  # (k,) arc length of p0 along its branch
    branch_names: tuple[str, ...]
    branch_length: np.ndarray  # (B,)
    branch_start: np.ndarray  # (B,) node ids
    branch_end: np.ndarray  # (B,)
    node_distance: np.ndarray  # (M, M) distance along the tree between nodes

    @classmethod
    def from_tree(cls, tree) -> CenterlineGraph:
        seg = tree.segments()
        names = tuple(b.name for b in tree.branches)
        length = np.array([b.length for b in tree.branches])
        start = np.array([b.start_node for b in tree.branches], dtype=np.int64)
        end = np.array([b.end_node for b in tree.branches], dtype=np.int64)
        m = len(tree.nodes)
        # all pairs on a tree: a traversal from every node (m is tens of nodes)
        adj: list[list[tuple[int, float]]] = [[] for _ in range(m)]
        for a, b, ell in zip(start, end, length, strict=True):
            adj[a].append((int(b), float(ell)))
            adj[b].append((int(a), float(ell)))
        dist = np.full((m, m), np.inf)
        for src in range(m):
            dist[src, src] = 0.0
            stack = [src]
            while stack:
                n = stack.pop()
                for nb, ell in adj[n]:
                    if not np.isfinite(dist[src, nb]):
                        dist[src, nb] = dist[src, n] + ell
                        stack.append(nb)
        r0, r1 = _hide_inside_hosts(seg, start, end)
        return cls(seg["p0"], seg["p1"], r0, r1, seg["branch"].astype(np.int64),
                   seg["s0"], names, length, start, end, dist)

    @property
    def n_segments(self) -> int:
        return len(self.p0)

    @property
    def n_nodes(self) -> int:
        return len(self.node_distance)

    def branch_index(self, name: str) -> int:
        try:
            return self.branch_names.index(name)
        except ValueError:
            raise KeyError(f"no branch {name!r}; branches are {list(self.branch_names)}") from None

    def locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Branch index, arc length and lumen radius where each point (n, 3) lies (step 1)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        e = self.p1 - self.p0
        ee = np.maximum((e * e).sum(-1), 1e-12)
        t = np.clip(((p[:, None] - self.p0[None]) * e[None]).sum(-1) / ee[None], 0.0, 1.0)
        c = self.p0[None] + t[..., None] * e[None]
        r = self.r0[None] + t * (self.r1 - self.r0)[None]
        depth = np.linalg.norm(p[:, None] - c, axis=-1) - r
        k = np.argmin(depth, axis=1)
        tk = t[np.arange(len(p)), k]
        s = self.seg_s0[k] + tk * np.sqrt(ee[k])
        return self.seg_branch[k], s, r[np.arange(len(p)), k]

    def node_distance_to(self, branch: int, s: float) -> np.ndarray:
        """``T[n]``: distance along the tree from every node to the point ``(branch, s)``."""
        a, b = self.branch_start[branch], self.branch_end[branch]
        return np.minimum(self.node_distance[:, a] + s,
                          self.node_distance[:, b] + self.branch_length[branch] - s)

    def distance(self, branch: np.ndarray, s: np.ndarray, target_branch: int,
                 target_s: float) -> np.ndarray:
        """Pathlength from points at ``(branch, s)`` to the target (step 2), reference code."""
        branch = np.asarray(branch, dtype=np.int64)
        s = np.asarray(s, dtype=np.float64)
        tn = self.node_distance_to(target_branch, target_s)
        via = np.minimum(s + tn[self.branch_start[branch]],
                         self.branch_length[branch] - s + tn[self.branch_end[branch]])
        return np.where(branch == target_branch, np.abs(s - target_s), via)

    def pathlength(self, points: np.ndarray, target_branch: int, target_s: float) -> np.ndarray:
        """Locate then walk: the reference for the batched kernel."""
        b, s, _ = self.locate(points)
        return self.distance(b, s, target_branch, target_s)

    def path_points(self, branch: int, s: float) -> np.ndarray:
        """The centerline polyline from the root node to ``(branch, s)`` (for pre-insertion)."""
        out = []
        b = int(branch)
        parents = {int(e): i for i, e in enumerate(self.branch_end)}
        chain = [b]
        while int(self.branch_start[chain[-1]]) in parents:
            chain.append(parents[int(self.branch_start[chain[-1]])])
        for i, bi in enumerate(reversed(chain)):
            segs = np.flatnonzero(self.seg_branch == bi)
            pts = np.vstack([self.p0[segs], self.p1[segs[-1:]]])
            arc = np.concatenate([self.seg_s0[segs], [self.branch_length[bi]]])
            if bi == b:
                keep = arc < s
                end = np.array([np.interp(s, arc, pts[:, k]) for k in range(3)])
                pts = np.vstack([pts[keep], end])
            out.append(pts if i == 0 else pts[1:])
        return np.vstack(out)


@wp.kernel
def locate_and_measure(
    points: wp.array(dtype=wp.vec3),
    env_graph: wp.array(dtype=wp.int32),
    seg_start: wp.array(dtype=wp.int32),  # per graph: first segment
    seg_count: wp.array(dtype=wp.int32),
    p0: wp.array(dtype=wp.vec3),
    p1: wp.array(dtype=wp.vec3),
    r0: wp.array(dtype=float),
    r1: wp.array(dtype=float),
    seg_branch: wp.array(dtype=wp.int32),  # global branch index
    seg_s0: wp.array(dtype=float),
    branch_length: wp.array(dtype=float),
    branch_start: wp.array(dtype=wp.int32),  # local node ids
    branch_end: wp.array(dtype=wp.int32),
    target_branch: wp.array(dtype=wp.int32),  # global branch index, per env
    target_s: wp.array(dtype=float),
    target_node_distance: wp.array2d(dtype=float),  # [env, node]: T of the docstring
    out_branch: wp.array(dtype=wp.int32),
    out_s: wp.array(dtype=float),
    out_radius: wp.array(dtype=float),
    out_pathlength: wp.array(dtype=float),
    mask: wp.array(dtype=wp.int32),  # [env] with use_mask: 0 = leave this env's outputs
    use_mask: int,
):
    e = wp.tid()
    if use_mask != 0:
        if mask[e] == 0:
            return
    g = env_graph[e]
    p = points[e]
    best = float(1.0e30)
    best_k = int(-1)
    best_t = float(0.0)
    best_r = float(0.0)
    first = seg_start[g]
    for k in range(first, first + seg_count[g]):
        a = p0[k]
        d = p1[k] - a
        dd = wp.max(wp.dot(d, d), 1.0e-12)
        t = wp.clamp(wp.dot(p - a, d) / dd, 0.0, 1.0)
        r = r0[k] + t * (r1[k] - r0[k])
        depth = wp.length(p - (a + t * d)) - r
        if depth < best:
            best = depth
            best_k = k
            best_t = t
            best_r = r
    if best_k < 0 or not wp.isfinite(best):
        out_branch[e] = -1
        out_s[e] = 0.0
        out_radius[e] = 0.0
        out_pathlength[e] = 0.0
        return
    d = p1[best_k] - p0[best_k]
    b = seg_branch[best_k]
    s = seg_s0[best_k] + best_t * wp.length(d)
    out_branch[e] = b
    out_s[e] = s
    out_radius[e] = best_r
    if b == target_branch[e]:
        out_pathlength[e] = wp.abs(s - target_s[e])
    else:
        via_start = s + target_node_distance[e, branch_start[b]]
        via_end = branch_length[b] - s + target_node_distance[e, branch_end[b]]
        out_pathlength[e] = wp.min(via_start, via_end)


HIDDEN_RADIUS = -1.0e3  # a hidden segment's radius: its "depth" never wins the location
HOST_RATIO = 1.5  # a branch leaving a vessel this much wider is a side branch of it


def _hide_inside_hosts(seg, start, end):
    """Radii for locating. A side branch's first segments can lie wholly inside the lumen of
    the much wider vessel it leaves (an LSA of radius 4 starts on the axis of an aorta of
    radius 10.5: its first 9 mm are inside the aorta), and the deepest-tube rule then put a tip
    lying in the aorta under the ostium "in the LSA, 9 mm along it", a 9 mm jump of the
    pathlength (and of the reward) for no motion. Segments of a branch whose both ends are
    inside a host -- the parent or a sibling leaving the same node, at least ``HOST_RATIO``
    times wider there -- get ``HIDDEN_RADIUS`` so they never win; arc lengths are unchanged.
    Continuations of similar width (aorta -> arch) are not hidden."""
    r0 = np.array(seg["r0"], dtype=np.float64)
    r1 = np.array(seg["r1"], dtype=np.float64)
    sb = np.asarray(seg["branch"], dtype=np.int64)
    p0, p1 = np.asarray(seg["p0"], np.float64), np.asarray(seg["p1"], np.float64)
    rad_start, rad_end = {}, {}
    for k in np.unique(sb):
        ks = np.flatnonzero(sb == k)
        rad_start[int(k)], rad_end[int(k)] = r0[ks[0]], r1[ks[-1]]

    def depth(points, ks):
        a, d = p0[ks][None], (p1[ks] - p0[ks])[None]
        t = np.clip(((points[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12),
                    0.0, 1.0)
        r = r0[ks][None] + t * (r1[ks] - r0[ks])[None]
        return (np.linalg.norm(points[:, None] - (a + t[..., None] * d), axis=-1) - r).min(1)

    out0, out1 = r0.copy(), r1.copy()
    for b in rad_start:
        mine = np.flatnonzero(sb == b)
        width = HOST_RATIO * rad_start[b]
        hosts = [h for h in rad_start if h != b and (
            (end[h] == start[b] and rad_end[h] >= width)
            or (start[h] == start[b] and rad_start[h] >= width))]
        hs = np.flatnonzero(np.isin(sb, hosts))
        if len(hs) == 0:
            continue
        inside = (depth(p0[mine], hs) < 0.0) & (depth(p1[mine], hs) < 0.0)
        out0[mine[inside]] = HIDDEN_RADIUS
        out1[mine[inside]] = HIDDEN_RADIUS
    return out0, out1


class PathLengthTables:
    """Many :class:`CenterlineGraph` packed into Warp arrays for :func:`locate_and_measure`.

    Branch indices on the device are *global* (``branch_offset[g] + local``); node tables per
    environment are padded to the largest graph's node count.
    """

    def __init__(self, graphs: Sequence[CenterlineGraph], device: str) -> None:
        self.graphs = tuple(graphs)
        self.device = device
        g = self.graphs
        self.branch_offset = np.concatenate([[0], np.cumsum([len(x.branch_length) for x in g])])
        self.max_nodes = max(x.n_nodes for x in g)
        seg_counts = [x.n_segments for x in g]

        def arr(values, dtype):
            np_dtype = {float: np.float32, wp.int32: np.int32, wp.vec3: np.float32}[dtype]
            return wp.array(np.ascontiguousarray(values, dtype=np_dtype), dtype=dtype,
                            device=device)

        self.seg_start = arr(np.concatenate([[0], np.cumsum(seg_counts)[:-1]]), wp.int32)
        self.seg_count = arr(seg_counts, wp.int32)
        self.p0 = arr(np.concatenate([x.p0 for x in g]), wp.vec3)
        self.p1 = arr(np.concatenate([x.p1 for x in g]), wp.vec3)
        self.r0 = arr(np.concatenate([x.r0 for x in g]), float)
        self.r1 = arr(np.concatenate([x.r1 for x in g]), float)
        self.seg_branch = arr(np.concatenate([x.seg_branch + self.branch_offset[i]
                                              for i, x in enumerate(g)]), wp.int32)
        self.seg_s0 = arr(np.concatenate([x.seg_s0 for x in g]), float)
        self.branch_length = arr(np.concatenate([x.branch_length for x in g]), float)
        self.branch_start = arr(np.concatenate([x.branch_start for x in g]), wp.int32)
        self.branch_end = arr(np.concatenate([x.branch_end for x in g]), wp.int32)

    def target_row(self, graph: int, branch: int, s: float) -> np.ndarray:
        """One row of the per-environment table ``T`` (padded with +inf)."""
        row = np.full(self.max_nodes, np.inf, dtype=np.float32)
        t = self.graphs[graph].node_distance_to(branch, s)
        row[: len(t)] = t
        return row

    def launch(self, points, env_graph, target_branch, target_s, target_node_distance,
               out_branch, out_s, out_radius, out_pathlength, stream=None,
               mask=None) -> None:
        """Locate every environment's point and measure its pathlength (all Warp arrays);
        with ``mask`` (int32 [env]) only the environments where it is nonzero."""
        if mask is None:
            if getattr(self, "_no_mask", None) is None:
                self._no_mask = wp.zeros(1, dtype=wp.int32, device=self.device)
            mask, use = self._no_mask, 0
        else:
            use = 1
        wp.launch(locate_and_measure, dim=points.shape[0], device=self.device, stream=stream,
                  inputs=[points, env_graph, self.seg_start, self.seg_count, self.p0, self.p1,
                          self.r0, self.r1, self.seg_branch, self.seg_s0, self.branch_length,
                          self.branch_start, self.branch_end, target_branch, target_s,
                          target_node_distance, out_branch, out_s, out_radius,
                          out_pathlength, mask, use])
