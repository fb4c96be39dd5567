"""The lumen surface: the union of the radius-swept tubes of every branch, made with manifold3d.

Each branch is cut into convex pieces, one per centerline segment: the convex hull of the two
polygonal rings at the segment's ends (a frustum). Consecutive frustums share their ring, placed
in the mitre plane (the plane bisecting the two segments' directions) and stretched across the
bend by ``1 / cos(bend / 2)``, so a smooth bend is covered without gaps or wedges. Where a bend
is sharper than :data:`MAX_MITRE_DEG` the chain is broken: both frustums end in rings
perpendicular to their own segment and a sphere fills the joint. A sphere also fills every node
where branches meet. manifold3d unions the convex pieces exactly, so overlaps (the inner side
of a tight bend, a vessel looping onto itself, branches crossing at a bifurcation) are resolved
and the result is watertight whatever the centerline does.

The ring polygon has ``segments_per_circle`` vertices at ``r * sqrt(2 pi / (n sin(2 pi / n)))``,
the radius at which an n-gon has the area ``pi r^2`` of the lumen's circle: a straight tube's
volume is then ``pi r^2 L`` exactly, at any resolution.

The tube ends at the root node (the insertion) and at every leaf are flat caps: the union is a
closed solid, its open ends capped. A simulator that needs them open can drop the faces on those
cap planes.
"""

from __future__ import annotations

import math

import numpy as np

from .tree import TreeError, VesselTree

# Bends sharper than this (degrees) are not mitred: the stretch 1/cos(bend/2) would blow up.
MAX_MITRE_DEG = 60.0
# Rings per lofted piece at most: the self-crossing check is quadratic in it.
MAX_LOFT_RINGS = 64


def _perpendicular(d: np.ndarray) -> np.ndarray:
    """Some unit vector perpendicular to the unit vector ``d``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(d, a)
    return u / np.linalg.norm(u)


def _resample(points: np.ndarray, radii: np.ndarray, max_edge_mm: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Drop repeated points; split segments longer than ``max_edge_mm`` evenly."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    if not keep[-1] and keep.sum() > 1:  # keep the exact end point, drop its near-duplicate
        last = np.flatnonzero(keep)[-1]
        keep[last], keep[-1] = False, True
    points, radii = points[keep], radii[keep]
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if len(points) < 2:
        return points, radii
    pieces = np.maximum(1, np.ceil(seg / max_edge_mm).astype(int))
    if np.all(pieces == 1):
        return points, radii
    t = np.concatenate([k + np.arange(n) / n for k, n in enumerate(pieces)] + [[len(seg)]])
    idx = np.minimum(t.astype(int), len(seg) - 1)
    f = (t - idx)[:, None]
    pts = points[idx] * (1 - f) + points[idx + 1] * f
    rad = radii[idx] * (1 - f[:, 0]) + radii[idx + 1] * f[:, 0]
    return pts, rad


def _branch_rings(points: np.ndarray, radii: np.ndarray, n: int, area_scale: float
                  ) -> tuple[list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]],
                             list[tuple[np.ndarray, float]]]:
    """The rings of one branch, as runs broken at sharp bends, plus the joint spheres.

    A ring is ``(centre, plane normal, (n, 3) vertices)``; within a run consecutive rings
    share the tube between them. The vertices go counter-clockwise seen from the normal's tip.
    """
    d = np.diff(points, axis=0)
    d /= np.linalg.norm(d, axis=1)[:, None]
    k = len(d)
    phi = 2 * np.pi * np.arange(n) / n
    cos, sin = np.cos(phi)[:, None], np.sin(phi)[:, None]
    cos_max = math.cos(math.radians(MAX_MITRE_DEG))
    u = _perpendicular(d[0])  # ring frame, parallel-transported along the branch

    def ring(centre, normal, r, bend_dir=None, stretch=1.0):
        nonlocal u
        u = u - np.dot(u, normal) * normal
        nu = np.linalg.norm(u)
        u = u / nu if nu > 1e-9 else _perpendicular(normal)
        v = np.cross(normal, u)
        off = r * area_scale * (cos * u + sin * v)
        if bend_dir is not None:
            off += (stretch - 1.0) * (off @ bend_dir)[:, None] * bend_dir
        return centre, normal, centre + off

    runs = [[ring(points[0], d[0], radii[0])]]
    spheres: list[tuple[np.ndarray, float]] = []
    for i in range(1, k):
        c = float(np.dot(d[i - 1], d[i]))
        if c < cos_max:  # too sharp to mitre: end the run, fill the joint, start a new one
            runs[-1].append(ring(points[i], d[i - 1], radii[i]))
            spheres.append((points[i], float(radii[i])))
            runs.append([ring(points[i], d[i], radii[i])])
            continue
        m = d[i - 1] + d[i]
        m /= np.linalg.norm(m)
        b = d[i] - d[i - 1]
        b -= np.dot(b, m) * m
        nb = np.linalg.norm(b)
        if nb > 1e-9:
            half = 0.5 * math.acos(max(-1.0, min(1.0, c)))
            runs[-1].append(ring(points[i], m, radii[i], b / nb, 1.0 / math.cos(half)))
        else:
            runs[-1].append(ring(points[i], m, radii[i]))
    runs[-1].append(ring(points[k], d[k - 1], radii[k]))  # the branch's end: a flat cap
    return runs, spheres


def _loft(rings: list[np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed tube through ``rings`` (each (n, 3), same orientation), flat caps at both ends."""
    k = len(rings)
    verts = np.concatenate(rings)
    j = np.arange(n)
    a = j[None, :] + n * np.arange(k - 1)[:, None]  # ring i, vertex j
    a1 = (j[None, :] + 1) % n + n * np.arange(k - 1)[:, None]
    side = np.concatenate([np.stack([a, a1, a + n], -1).reshape(-1, 3),
                           np.stack([a1, a1 + n, a + n], -1).reshape(-1, 3)])
    fan = np.arange(1, n - 1)
    first = np.stack([np.zeros_like(fan), fan + 1, fan], -1)
    last = n * (k - 1) + np.stack([np.zeros_like(fan), fan, fan + 1], -1)
    return verts, np.concatenate([side, first, last])


def _chunks(run: list[tuple[np.ndarray, np.ndarray, np.ndarray]], eps: float = 1e-6,
            max_rings: int = MAX_LOFT_RINGS) -> list[tuple[str, list[np.ndarray]]]:
    """Cut a run of rings into pieces that are each a valid solid on their own.

    A ``"loft"`` is a stretch of rings where every ring lies strictly ahead of every earlier
    ring's plane: its slices between consecutive rings are then disjoint, so the lofted tube
    cannot cross itself. Where two consecutive rings cross (the inner side of a bend tighter
    than the radius) the pair becomes a ``"hull"``, convex and valid however the rings lie.
    A loft holds at most ``max_rings`` rings, which bounds the all-pairs check's cost.
    """
    pieces: list[tuple[str, list[np.ndarray]]] = []
    chunk = [0]
    for j in range(1, len(run)):
        cj, mj, qj = run[j]
        centres = np.array([run[i][0] for i in chunk])
        normals = np.array([run[i][1] for i in chunk])
        ahead = np.einsum("knd,kd->kn", qj[None] - centres[:, None], normals)
        behind = np.concatenate([run[i][2] for i in chunk]) - cj
        if (len(chunk) < max_rings and ahead.min() > eps
                and (behind @ mj).max() < -eps):
            chunk.append(j)
            continue
        if len(chunk) > 1:
            pieces.append(("loft", [run[i][2] for i in chunk]))
            chunk = [chunk[-1]]
            cj0 = run[chunk[0]]
            if (np.min((qj - cj0[0]) @ cj0[1]) > eps
                    and np.max((cj0[2] - cj) @ mj) < -eps):
                chunk.append(j)
                continue
        pieces.append(("hull", [run[chunk[0]][2], qj]))
        chunk = [j]
    if len(chunk) > 1:
        pieces.append(("loft", [run[i][2] for i in chunk]))
    return pieces


def lumen_manifold(tree: VesselTree, segments_per_circle: int = 24, max_edge_mm: float = 4.0):
    """The lumen as a ``manifold3d.Manifold`` (see :func:`lumen_mesh`)."""
    import manifold3d

    n = int(segments_per_circle)
    if n < 3:
        raise ValueError(f"segments_per_circle must be >= 3, got {segments_per_circle}")
    if not max_edge_mm > 0:
        raise ValueError(f"max_edge_mm must be > 0, got {max_edge_mm}")
    area_scale = math.sqrt(2 * math.pi / (n * math.sin(2 * math.pi / n)))

    solids = []
    joints: list[tuple[np.ndarray, float]] = []
    for b in tree.branches:
        pts, rad = _resample(b.points, b.radii, max_edge_mm)
        if len(pts) < 2:
            raise TreeError(f"tree {tree.name!r}, branch {b.name!r}: all points coincide, "
                            "nothing to mesh")
        runs, spheres = _branch_rings(pts, rad, n, area_scale)
        joints.extend(spheres)
        for run in runs:
            for kind, rings in _chunks(run):
                if kind == "loft":
                    verts, faces = _loft(rings, n)
                    solid = manifold3d.Manifold(manifold3d.Mesh64(
                        np.ascontiguousarray(verts), faces.astype(np.uint64)))
                    if solid.status() == manifold3d.Error.NoError and not solid.is_empty():
                        solids.append(solid)
                        continue
                    # not accepted as a manifold: fall back to one hull per slice
                    solids.extend(manifold3d.Manifold.hull_points(np.vstack(pair))
                                  for pair in zip(rings[:-1], rings[1:], strict=True))
                else:
                    solids.append(manifold3d.Manifold.hull_points(np.vstack(rings)))

    # Spheres fill the nodes where branches meet (the root and the leaves stay flat caps).
    degree = np.zeros(len(tree.nodes), dtype=int)
    node_radius = np.zeros(len(tree.nodes))
    for b in tree.branches:
        for idx, r in ((b.start_node, b.radii[0]), (b.end_node, b.radii[-1])):
            degree[idx] += 1
            node_radius[idx] = max(node_radius[idx], r)
    for idx in np.flatnonzero(degree >= 2):
        joints.append((tree.nodes[idx], float(node_radius[idx])))
    # manifold3d rounds the sphere's segment count up to a multiple of 4.
    for centre, r in joints:
        solids.append(manifold3d.Manifold.sphere(r * area_scale, n).translate(tuple(centre)))

    lumen = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    if lumen.status() != manifold3d.Error.NoError:
        raise TreeError(f"tree {tree.name!r}: manifold3d union failed ({lumen.status()})")
    # Exactly coincident faces (the ring two pieces share) can leave zero-volume slivers as
    # separate components of the union; they are no lumen, drop them.
    parts = lumen.decompose()
    if len(parts) > 1:
        total = sum(abs(p.volume()) for p in parts)
        parts = [p for p in parts if abs(p.volume()) > 1e-9 * total]
        lumen = manifold3d.Manifold.compose(parts)
    return lumen


def lumen_mesh(tree: VesselTree, segments_per_circle: int = 24, max_edge_mm: float = 4.0,
               inward: bool = False):
    """The lumen surface of ``tree`` as a watertight ``trimesh.Trimesh`` (mm).

    ``segments_per_circle`` vertices go round each ring; segments longer than ``max_edge_mm``
    are split so the rings are at most that far apart along the centerline. Normals point out
    of the lumen, or into it with ``inward=True`` (the wall as seen from inside, as a device
    simulator wants it; the signed volume is then negative). Raises :class:`TreeError` if the
    result is not watertight.
    """
    import trimesh

    lumen = lumen_manifold(tree, segments_per_circle, max_edge_mm)
    m = lumen.to_mesh64() if hasattr(lumen, "to_mesh64") else lumen.to_mesh()
    verts = np.asarray(m.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(m.tri_verts, dtype=np.int64)
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    if not mesh.is_watertight or len(faces) == 0:
        raise TreeError(f"tree {tree.name!r}: the lumen mesh is not watertight "
                        f"({len(faces)} faces)")
    if inward:
        mesh.invert()
    return mesh
