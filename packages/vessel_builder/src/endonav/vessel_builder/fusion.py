"""Fusion of a neck tree with a body tree, as in the paper (Dataset section).

The paper had, per patient, a *neck* CTA (aortic arch to the cerebral vessels, kept unscaled)
and one shared *body* CTA (femorals to the descending aorta). "The centerlines and radii of the
abdominal and thoracic regions were scaled so that the radius at the most superior aspect of the
descending aorta would match the neck CTA aorta centerline. These two sets of centerlines were
joined." :func:`fuse` does exactly that:

1. **Frame.** The body is first expressed in the neck's file coordinates by mapping patient axes
   onto patient axes (``R = M_neck^T M_body`` with ``M`` the frames' (superior, left, anterior)
   rows), so an LPS body fits an RAS neck or a rotated Slicer neck alike.
2. **Scale.** ``s = r_neck / r_body``: ``r_body`` is the radius at the body's top of the
   descending aorta (the last point of its ``aorta_thoracic`` leaf), ``r_neck`` the radius of the
   neck's aorta where they meet (the first point of its root branch ``aorta_descending``). Body
   positions and radii are scaled by ``s`` about that top point, so the body keeps its shape and
   its top does not move while scaling.
3. **Translation.** The body's top is moved onto the neck's lower descending-aorta end.
4. **No rotation by default.** The body stays upright in patient axes (feet down): rotating it to
   make the two aortic tangents meet would swing the femorals sideways by the mismatch angle times
   half a metre, which is worse than a small bend at the join. The angle between the tangents is
   reported (``tangent_angle_deg``); ``align_tangents=True`` rotates the body about the join by
   the smallest rotation that makes them equal, for necks whose descending aorta is far from
   vertical.
5. **Join.** The neck's ``aorta_descending`` becomes the child of the body's ``aorta_thoracic``
   at the joined node; both keep their names and labels (the two branches are not merged, so the
   neck's own branch names still point at the neck's centerlines, and task regions measured along
   chains of ``aorta`` branches see one continuous aorta). The fused tree is rooted at the body's
   root (the right femoral insertion) and is in the neck's coordinate frame.

Conventions the inputs must follow (a :class:`TreeError` says which one is broken):

- neck: its root branch is ``aorta_descending`` (label ``aorta``), running *up* the descending
  aorta from the neck scan's lower end; the rest of the neck hangs off its upper end.
- body: has an ``aorta_thoracic`` leaf whose last point is the top of its descending aorta.
- no branch name appears in both trees.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .tree import Label, TreeError, VesselTree

NECK_ROOT_BRANCH = "aorta_descending"
BODY_TOP_BRANCH = "aorta_thoracic"


@dataclass(frozen=True)
class FusionReport:
    """What :func:`fuse` did to the body tree (mm, in the neck's file coordinates).

    A body point ``p`` went to ``scale * rotation @ p + translation``; body radii were multiplied
    by ``scale``.
    """

    scale: float  # r_neck / r_body: applied to body positions (about the body top) and radii
    rotation: tuple[tuple[float, float, float], ...]  # 3x3: body file axes -> neck file axes
    translation: tuple[float, float, float]  # after scale and rotation
    joined_node: int  # node of the fused tree where aorta_thoracic meets aorta_descending
    joined_point: tuple[float, float, float]  # its position (the neck's root)
    neck_radius: float  # neck aorta radius at the join
    body_radius_before: float  # body aorta radius at its top, as drawn/imported
    body_radius_after: float  # the same after scaling (equals neck_radius)
    tangent_angle_deg: float  # angle between the two aortic tangents at the join, fused tree
    tangents_aligned: bool  # whether the body was rotated to make that angle zero

    def to_dict(self) -> dict[str, object]:
        """Plain JSON-serialisable values."""
        return {"scale": self.scale, "rotation": [list(r) for r in self.rotation],
                "translation": list(self.translation), "joined_node": self.joined_node,
                "joined_point": list(self.joined_point), "neck_radius": self.neck_radius,
                "body_radius_before": self.body_radius_before,
                "body_radius_after": self.body_radius_after,
                "tangent_angle_deg": self.tangent_angle_deg,
                "tangents_aligned": self.tangents_aligned}


def _records(tree: VesselTree) -> list[tuple[str, str, np.ndarray, np.ndarray, str | None]]:
    """The tree as ``from_rooted_polylines`` records, parents named."""
    ending_at = {b.end_node: b.name for b in tree.branches}
    return [(b.name, b.label, b.points, b.radii, ending_at.get(b.start_node))
            for b in tree.branches]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _end_tangent(points: np.ndarray, at_start: bool, reach_mm: float = 10.0) -> np.ndarray:
    """Direction of travel (away from the root) over the first/last ``reach_mm`` of a branch."""
    pts = points if at_start else points[::-1]
    d = np.linalg.norm(pts - pts[0], axis=1)
    far = pts[min(int(np.searchsorted(d, reach_mm)), len(pts) - 1)]
    t = _unit(far - pts[0])
    return t if at_start else -t


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b`` (Rodrigues)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        # opposite: half turn about any axis perpendicular to a
        axis = _unit(np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0]))
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _join_angle(fused: VesselTree) -> float:
    """Degrees between the aortic tangents either side of the join in a fused tree."""
    a = _end_tangent(fused.branch(BODY_TOP_BRANCH).points, at_start=False)
    b = _end_tangent(fused.branch(NECK_ROOT_BRANCH).points, at_start=True)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def _check_neck(neck: VesselTree) -> None:
    where = f"neck tree {neck.name!r}"
    names = [b.name for b in neck.branches]
    if NECK_ROOT_BRANCH not in names:
        raise TreeError(f"{where} has no branch {NECK_ROOT_BRANCH!r} (its root branch, running up "
                        f"the descending aorta from the scan's lower end); it has {names}")
    root_branches = [b.name for b in neck.branches if b.start_node == neck.root_node]
    if root_branches != [NECK_ROOT_BRANCH]:
        raise TreeError(f"{where}: the root must be the lower end of {NECK_ROOT_BRANCH!r} with "
                        f"only that branch leaving it; the root starts {root_branches}")
    desc = neck.branch(NECK_ROOT_BRANCH)
    if desc.label != Label.AORTA:
        raise TreeError(f"{where}, branch {NECK_ROOT_BRANCH!r}: label must be "
                        f"{Label.AORTA.value!r}, got {desc.label!r}")
    sup = np.asarray(neck.frame.superior)
    rise = float((desc.points[-1] - desc.points[0]) @ sup)
    if rise <= 0:
        raise TreeError(f"{where}, branch {NECK_ROOT_BRANCH!r}: must run up the descending aorta "
                        f"(its first point the lower end), but its end is {-rise:.3g} mm lower "
                        "than its start")


def _check_body(body: VesselTree) -> None:
    where = f"body tree {body.name!r}"
    names = [b.name for b in body.branches]
    if BODY_TOP_BRANCH not in names:
        raise TreeError(f"{where} has no branch {BODY_TOP_BRANCH!r} (the leaf whose last point is "
                        f"the top of the descending aorta); it has {names}")
    if body.children(BODY_TOP_BRANCH):
        kids = [b.name for b in body.children(BODY_TOP_BRANCH)]
        raise TreeError(f"{where}, branch {BODY_TOP_BRANCH!r}: must be a leaf (its end is the "
                        f"top of the descending aorta), but {kids} leave its end")


def fuse(neck: VesselTree, body: VesselTree, *, align_tangents: bool = False,
         name: str | None = None) -> tuple[VesselTree, FusionReport]:
    """Scale, place and join ``body`` under ``neck`` (see the module docstring).

    Returns the fused tree (rooted at the body's insertion, in the neck's frame, metadata
    ``kind="patient"`` with both inputs' metadata and the report) and the :class:`FusionReport`.
    """
    _check_neck(neck)
    _check_body(body)
    clash = sorted({b.name for b in neck.branches} & {b.name for b in body.branches})
    if clash:
        raise TreeError(f"neck tree {neck.name!r} and body tree {body.name!r} share branch names "
                        f"{clash}; rename them before fusing")

    desc = neck.branch(NECK_ROOT_BRANCH)
    top = body.branch(BODY_TOP_BRANCH)
    joint = desc.points[0].copy()
    r_neck, r_body = float(desc.radii[0]), float(top.radii[-1])
    scale = r_neck / r_body

    # body file axes -> patient axes -> neck file axes
    rot = neck.frame.matrix().T @ body.frame.matrix()
    if align_tangents:
        t_body = rot @ _end_tangent(top.points, at_start=False)
        t_neck = _end_tangent(desc.points, at_start=True)
        rot = _rotation_between(t_body, t_neck) @ rot
    top_point = top.points[-1]
    linear = scale * rot
    translation = joint - linear @ top_point

    recs = []
    for nm, lab, pts, rad, parent in _records(body):
        moved = pts @ linear.T + translation
        if nm == BODY_TOP_BRANCH:
            moved[-1] = joint  # exactly on the joined node (it is, up to rounding)
        recs.append((nm, lab, moved, rad * scale, parent))
    for nm, lab, pts, rad, parent in _records(neck):
        recs.append((nm, lab, pts, rad, BODY_TOP_BRANCH if nm == NECK_ROOT_BRANCH else parent))

    tree_name = name or f"{neck.name}+{body.name}"
    fused = VesselTree.from_rooted_polylines(
        recs, insertion_direction=rot @ body.insertion_direction, frame=neck.frame,
        name=tree_name)
    joined = fused.branch(BODY_TOP_BRANCH).end_node
    report = FusionReport(
        scale=scale, rotation=tuple(tuple(float(v) for v in row) for row in rot),
        translation=tuple(float(v) for v in translation), joined_node=int(joined),
        joined_point=tuple(float(v) for v in joint), neck_radius=r_neck,
        body_radius_before=r_body,
        body_radius_after=float(fused.branch(BODY_TOP_BRANCH).radii[-1]),
        tangent_angle_deg=_join_angle(fused), tangents_aligned=align_tangents)
    meta = {"kind": "patient", "seed": neck.metadata.get("seed"),
            "neck": dict(neck.metadata), "body": dict(body.metadata), "fusion": report.to_dict()}
    return replace(fused, metadata=meta), report
