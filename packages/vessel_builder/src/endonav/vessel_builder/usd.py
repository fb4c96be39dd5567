"""A patient on disk: one USD stage holding the vessel tree, its lumen mesh and the task regions.

The layout (prims, attributes, units) is documented in the package README, "USD format".
Viewers see a ``UsdGeom.Mesh`` and one linear ``UsdGeom.BasisCurves`` per branch with widths
``2 r``; endonav reads its own double-precision copies (``endonav:*`` attributes), so a round
trip is exact: ``read_patient(p).tree.same_as(tree)``. ``.usda`` (text) and ``.usdc`` (binary)
both work; the extension picks the format.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from .regions import Interval, TaskRegion
from .tree import Branch, CoordinateFrame, TreeError, VesselTree

FORMAT = "endonav.patient"
VERSION = 1
ROOT = "/Patient"
USD_SUFFIXES = (".usda", ".usdc", ".usd")
MESH_SUFFIXES = (".obj", ".stl")


@dataclass
class Patient:
    """What a patient file holds: the tree, optionally its lumen mesh, and the task regions."""

    tree: VesselTree
    mesh: object | None = None  # trimesh.Trimesh
    regions: dict[str, TaskRegion] = field(default_factory=dict)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _up_axis(frame: CoordinateFrame) -> str:
    """USD knows only Y-up and Z-up: the one nearer the patient's superior axis."""
    sup = np.abs(np.asarray(frame.superior, dtype=float))
    return "Y" if sup[1] > sup[2] else "Z"


def _prim_name(i: int, name: str) -> str:
    from pxr import Tf

    return f"b{i:03d}_{Tf.MakeValidIdentifier(name)}"


def write_patient(path: str | Path, tree: VesselTree, mesh=None,
                  regions: dict[str, TaskRegion] | None = None) -> Path:
    """Write ``tree`` (and ``mesh``, a ``trimesh.Trimesh``, and ``regions``) to ``path``."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    path = Path(path)
    if path.suffix.lower() not in USD_SUFFIXES:
        raise TreeError(f"{path}: a patient file must end in {'/'.join(USD_SUFFIXES)}")
    try:
        metadata = json.dumps(dict(tree.metadata), default=_json_default)
    except (TypeError, ValueError) as err:
        raise TreeError(f"{path}: tree {tree.name!r} metadata is not JSON-serialisable "
                        f"({err})") from None
    T = Sdf.ValueTypeNames

    def attr(prim, name, type_name, value):
        a = prim.CreateAttribute(f"endonav:{name}", type_name, custom=True)
        a.Set(value)
        return a

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)  # millimetres
    UsdGeom.SetStageUpAxis(stage, _up_axis(tree.frame))
    root = UsdGeom.Xform.Define(stage, ROOT).GetPrim()
    stage.SetDefaultPrim(root)
    attr(root, "format", T.String, FORMAT)
    attr(root, "version", T.Int, VERSION)
    attr(root, "name", T.String, tree.name)
    attr(root, "metadata", T.String, metadata)
    attr(root, "frame:system", T.String, tree.frame.system)
    for axis in ("superior", "left", "anterior"):
        attr(root, f"frame:{axis}", T.Double3, Gf.Vec3d(*map(float, getattr(tree.frame, axis))))
    attr(root, "insertion:point", T.Double3, Gf.Vec3d(*tree.insertion_point.tolist()))
    attr(root, "insertion:direction", T.Double3, Gf.Vec3d(*tree.insertion_direction.tolist()))
    attr(root, "nodes", T.Double3Array, Vt.Vec3dArray.FromNumpy(tree.nodes))

    UsdGeom.Scope.Define(stage, f"{ROOT}/Centerlines")
    for i, b in enumerate(tree.branches):
        curve = UsdGeom.BasisCurves.Define(stage, f"{ROOT}/Centerlines/{_prim_name(i, b.name)}")
        curve.CreateTypeAttr(UsdGeom.Tokens.linear)
        curve.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
        curve.CreateCurveVertexCountsAttr(Vt.IntArray([len(b.points)]))
        curve.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(b.points.astype(np.float32)))
        curve.CreateWidthsAttr(Vt.FloatArray.FromNumpy((2 * b.radii).astype(np.float32)))
        curve.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        lo, hi = b.points.min(0) - b.radii.max(), b.points.max(0) + b.radii.max()
        curve.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]))
        prim = curve.GetPrim()
        attr(prim, "index", T.Int, i)
        attr(prim, "name", T.String, b.name)
        attr(prim, "label", T.String, str(b.label))
        attr(prim, "startNode", T.Int, int(b.start_node))
        attr(prim, "endNode", T.Int, int(b.end_node))
        attr(prim, "points", T.Double3Array, Vt.Vec3dArray.FromNumpy(b.points))
        attr(prim, "radii", T.DoubleArray, Vt.DoubleArray.FromNumpy(b.radii))

    if mesh is not None:
        verts = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        faces = np.ascontiguousarray(mesh.faces, dtype=np.int32)
        lumen = UsdGeom.Mesh.Define(stage, f"{ROOT}/Lumen")
        lumen.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(verts.astype(np.float32)))
        lumen.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        lumen.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
        lumen.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)  # counter-clockwise = front
        lumen.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        lumen.CreateDoubleSidedAttr(True)
        lumen.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*verts.min(0).tolist()),
                                              Gf.Vec3f(*verts.max(0).tolist())]))
        attr(lumen.GetPrim(), "points", T.Double3Array, Vt.Vec3dArray.FromNumpy(verts))

    UsdGeom.Scope.Define(stage, f"{ROOT}/TaskRegions")
    for i, (task, region) in enumerate((regions or {}).items()):
        prim = UsdGeom.Scope.Define(stage, f"{ROOT}/TaskRegions/{_prim_name(i, task)}").GetPrim()
        attr(prim, "task", T.String, region.task)
        attr(prim, "key", T.String, task)
        for f in fields(region):
            if f.name == "task":
                continue
            ivs = getattr(region, f.name)
            attr(prim, f"{f.name}:branch", T.StringArray, Vt.StringArray([iv.branch for iv in ivs]))
            attr(prim, f"{f.name}:s0", T.DoubleArray, Vt.DoubleArray([float(iv.s0) for iv in ivs]))
            attr(prim, f"{f.name}:s1", T.DoubleArray, Vt.DoubleArray([float(iv.s1) for iv in ivs]))

    path.parent.mkdir(parents=True, exist_ok=True)
    if not stage.GetRootLayer().Export(str(path)):
        raise TreeError(f"{path}: could not be written")
    return path


def _usd_message(err: Exception) -> str:
    """The useful part of a USD (Tf) error, on one line."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    text = lines[-1] if lines else type(err).__name__
    text = re.sub(r"^Error in '.*?' at line \d+ in file \S+ : ", "", text)
    return text.strip("'")


def read_patient(path: str | Path) -> Patient:
    """Read a file written by :func:`write_patient`; any problem is a one-line TreeError."""
    from pxr import Sdf, Usd

    path = Path(path)
    if not path.is_file():
        raise TreeError(f"{path}: no such file")
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))  # always from disk, never a cached layer
        stage = Usd.Stage.Open(layer) if layer is not None else None
    except Exception as err:  # pxr raises Tf.ErrorException for anything it cannot parse
        raise TreeError(f"{path}: not a readable USD file ({_usd_message(err)})") from None
    if stage is None:
        raise TreeError(f"{path}: not a readable USD file")

    root = stage.GetPrimAtPath(ROOT)

    def get(prim, name, required=True):
        a = prim.GetAttribute(f"endonav:{name}")
        value = a.Get() if a else None
        if value is None and required:
            raise TreeError(f"{path}: prim {prim.GetPath()} lacks attribute endonav:{name}")
        return value

    if not root or root.GetAttribute("endonav:format").Get() != FORMAT:
        raise TreeError(f"{path}: not an endonav patient (no {ROOT} prim with "
                        f"endonav:format = {FORMAT!r})")
    version = get(root, "version")
    if version > VERSION:
        raise TreeError(f"{path}: patient format version {version} is newer than this reader "
                        f"({VERSION})")
    try:
        metadata = json.loads(get(root, "metadata"))
    except json.JSONDecodeError as err:
        raise TreeError(f"{path}: endonav:metadata is not valid JSON ({err})") from None

    try:
        frame = CoordinateFrame(get(root, "frame:system"),
                                *(tuple(float(x) for x in get(root, f"frame:{axis}"))
                                  for axis in ("superior", "left", "anterior")))
        curves = stage.GetPrimAtPath(f"{ROOT}/Centerlines")
        if not curves:
            raise TreeError(f"{path}: has no {ROOT}/Centerlines")
        records = []
        for prim in curves.GetChildren():
            pts = np.array(get(prim, "points"), dtype=np.float64).reshape(-1, 3)
            rad = np.array(get(prim, "radii"), dtype=np.float64).reshape(-1)
            records.append((get(prim, "index"), Branch(
                get(prim, "name"), get(prim, "label"), pts, rad,
                int(get(prim, "startNode")), int(get(prim, "endNode")))))
        records.sort(key=lambda r: r[0])
        tree = VesselTree(
            branches=tuple(b for _, b in records),
            nodes=np.array(get(root, "nodes"), dtype=np.float64).reshape(-1, 3),
            insertion_point=np.array(get(root, "insertion:point"), dtype=np.float64),
            insertion_direction=np.array(get(root, "insertion:direction"), dtype=np.float64),
            frame=frame, name=get(root, "name"), metadata=metadata)
    except TreeError as err:
        msg = str(err)
        raise TreeError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None

    mesh = None
    lumen = stage.GetPrimAtPath(f"{ROOT}/Lumen")
    if lumen:
        import trimesh

        verts = np.array(get(lumen, "points"), dtype=np.float64).reshape(-1, 3)
        counts = np.array(lumen.GetAttribute("faceVertexCounts").Get(), dtype=np.int64)
        index = np.array(lumen.GetAttribute("faceVertexIndices").Get(), dtype=np.int64)
        if np.any(counts != 3) or index.size != 3 * counts.size or (
                index.size and (index.min() < 0 or index.max() >= len(verts))):
            raise TreeError(f"{path}: {ROOT}/Lumen is not a valid triangle mesh")
        mesh = trimesh.Trimesh(vertices=verts, faces=index.reshape(-1, 3), process=False)

    regions: dict[str, TaskRegion] = {}
    holder = stage.GetPrimAtPath(f"{ROOT}/TaskRegions")
    names = [f.name for f in fields(TaskRegion) if f.name != "task"]
    for prim in holder.GetChildren() if holder else []:
        parts = {}
        for name in names:
            branch = get(prim, f"{name}:branch", required=False)
            if branch is None:
                continue
            s0, s1 = get(prim, f"{name}:s0"), get(prim, f"{name}:s1")
            if not len(branch) == len(s0) == len(s1):
                raise TreeError(f"{path}: {prim.GetPath()} has {name} arrays of unequal length")
            parts[name] = tuple(Interval(str(b), float(a), float(c))
                                for b, a, c in zip(branch, s0, s1, strict=True))
        try:
            regions[get(prim, "key")] = TaskRegion(task=get(prim, "task"), **parts)
        except TypeError as err:
            raise TreeError(f"{path}: {prim.GetPath()} is not a task region ({err})") from None
    return Patient(tree=tree, mesh=mesh, regions=regions)


def export_mesh(mesh, path: str | Path) -> Path:
    """Write a lumen mesh as OBJ or STL (by extension) for other tools."""
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"{path}: mesh export supports {'/'.join(MESH_SUFFIXES)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path))
    return path
