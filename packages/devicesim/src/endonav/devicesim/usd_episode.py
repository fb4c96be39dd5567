"""An episode on disk for usdview: the devices as time-sampled curves inside the vasculature.

``write_episode(path, frames, devices, vasculature=...)`` writes one USD stage:

* ``/Episode/Devices/<name>``: a linear ``UsdGeom.BasisCurves`` per device (one curve, its
  vertices tip first), ``points`` time-sampled at every step (time code = step index,
  ``timeCodesPerSecond`` = the control rate), constant ``widths`` = the device's outer
  diameter; optionally (``vertices=True``) a ``UsdGeom.Points`` ``<name>_vertices`` with the
  same samples, for looking at the discretisation.
* ``/Episode/Vasculature/Centerlines``: the lumen as linear ``BasisCurves`` with per-vertex
  widths ``2 r`` -- one two-point curve per cone-capsule tube of a ``TubeSet``, or one curve
  per branch of a ``VesselTree`` -- and, if given, ``/Episode/Vasculature/Lumen``, the
  patient's lumen mesh (anything with ``vertices`` and ``faces``, e.g. a trimesh).

Units are millimetres (``metersPerUnit`` = 0.001), up axis Z (the synthetic patients' head
direction). ``read_episode(path)`` returns the device samples as written (float32, as USD
stores points), so a round trip is exact against ``np.float32(frames)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from endonav.devicesim.devices import DeviceSpec

ROOT = "/Episode"
USD_SUFFIXES = (".usda", ".usdc", ".usd")


def _prim_name(name: str) -> str:
    from pxr import Tf

    return Tf.MakeValidIdentifier(name)


def _check_frames(path: Path, frames, devices) -> list[np.ndarray]:
    """frames: per step, per device (n_d, 3) -> per device (T, n_d, 3) float32."""
    if len(frames) == 0:
        raise ValueError(f"write_episode {path}: no frames")
    for k, step in enumerate(frames):
        if len(step) != len(devices):
            raise ValueError(
                f"write_episode {path}: frame {k} has {len(step)} devices, expected {len(devices)}"
            )
    per_device = []
    for d, dv in enumerate(devices):
        try:
            arr = np.stack([np.asarray(step[d], dtype=np.float64) for step in frames])
        except (IndexError, ValueError) as err:
            raise ValueError(
                f"write_episode {path}: device {d} ({dv.name!r}) does not have "
                f"one (n, 3) array of the same n in every frame ({err})"
            ) from None
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[1] < 2:
            raise ValueError(
                f"write_episode {path}: device {d} ({dv.name!r}) frames have "
                f"shape {arr.shape[1:]}, expected (n >= 2, 3)"
            )
        if not np.all(np.isfinite(arr)):
            step = int(np.flatnonzero(~np.isfinite(arr).all(axis=(1, 2)))[0])
            raise ValueError(
                f"write_episode {path}: device {d} ({dv.name!r}) has non-finite "
                f"positions in frame {step}"
            )
        per_device.append(arr.astype(np.float32))
    return per_device


def _vasculature_curves(vasculature):
    """(points (m, 3), counts, widths (m,)) of the lumen's centerlines."""
    if hasattr(vasculature, "p0") and hasattr(vasculature, "r0"):  # TubeSet
        p0, p1 = np.asarray(vasculature.p0), np.asarray(vasculature.p1)
        pts = np.stack([p0, p1], 1).reshape(-1, 3)
        widths = 2.0 * np.stack([vasculature.r0, vasculature.r1], 1).reshape(-1)
        return pts, [2] * len(p0), widths
    if hasattr(vasculature, "branches"):  # VesselTree
        pts, counts, widths = [], [], []
        for b in vasculature.branches:
            p = np.asarray(b.points, dtype=np.float64)
            pts.append(p)
            counts.append(len(p))
            widths.append(2.0 * np.asarray(b.radii, dtype=np.float64))
        return np.concatenate(pts), counts, np.concatenate(widths)
    raise TypeError(
        f"write_episode: vasculature must be a TubeSet or a VesselTree, "
        f"not {type(vasculature).__name__}"
    )


def write_episode(
    path: str | Path,
    frames: Sequence[Sequence[np.ndarray]],
    devices: Sequence[DeviceSpec],
    vasculature=None,
    mesh=None,
    fps: float = 7.5,
    vertices: bool = False,
) -> Path:
    """Write an episode as a USD stage (``.usda`` text, ``.usdc``/``.usd`` binary).

    ``frames[k][d]``: the (n_d, 3) vertex positions (mm) of device ``d`` after step ``k``
    (e.g. ``state.positions.numpy()[model.device_slice(d)]``); every frame holds every
    device with the same vertex count. ``devices``: their specs (names, widths = outer
    diameter). ``vasculature``: a ``TubeSet`` or ``VesselTree`` for the centerline curves;
    ``mesh``: a lumen mesh (``vertices``, ``faces``). Returns the path."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    path = Path(path)
    if path.suffix not in USD_SUFFIXES:
        raise ValueError(f"write_episode {path}: the extension must be one of {USD_SUFFIXES}")
    devices = list(devices)
    if not devices:
        raise ValueError(f"write_episode {path}: no devices")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"write_episode {path}: fps = {fps!r} must be positive")
    names = [_prim_name(dv.name) for dv in devices]
    if len(set(names)) != len(names):
        raise ValueError(f"write_episode {path}: device names {names} are not unique")
    samples = _check_frames(path, frames, devices)
    n_steps = len(frames)

    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(n_steps - 1)
    root = UsdGeom.Xform.Define(stage, ROOT)
    stage.SetDefaultPrim(root.GetPrim())
    UsdGeom.Scope.Define(stage, f"{ROOT}/Devices")
    for dv, name, arr in zip(devices, names, samples, strict=True):
        curve = UsdGeom.BasisCurves.Define(stage, f"{ROOT}/Devices/{name}")
        curve.CreateTypeAttr(UsdGeom.Tokens.linear)
        curve.CreateCurveVertexCountsAttr(Vt.IntArray([arr.shape[1]]))
        curve.CreateWidthsAttr(Vt.FloatArray([float(dv.outer_diameter)]))
        curve.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        pts_attr = curve.CreatePointsAttr()
        prims = [pts_attr]
        if vertices:
            pts = UsdGeom.Points.Define(stage, f"{ROOT}/Devices/{name}_vertices")
            pts.CreateWidthsAttr(Vt.FloatArray([float(dv.outer_diameter)]))
            pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            prims.append(pts.CreatePointsAttr())
        for k in range(n_steps):
            value = Vt.Vec3fArray.FromNumpy(arr[k])
            for attr in prims:
                attr.Set(value, Usd.TimeCode(k))
        lo, hi = arr.min(axis=(0, 1)), arr.max(axis=(0, 1))
        curve.CreateExtentAttr(
            Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])
        )
        prim = curve.GetPrim()
        prim.CreateAttribute("endonav:outer_diameter", Sdf.ValueTypeNames.Double).Set(
            float(dv.outer_diameter)
        )
        prim.CreateAttribute("endonav:device", Sdf.ValueTypeNames.String).Set(dv.name)
        UsdGeom.Gprim(prim).CreateDisplayColorAttr(
            Vt.Vec3fArray(
                [Gf.Vec3f(0.1, 0.1, 0.1) if dv.inner_diameter == 0 else Gf.Vec3f(0.2, 0.35, 0.8)]
            )
        )
    if vasculature is not None or mesh is not None:
        UsdGeom.Scope.Define(stage, f"{ROOT}/Vasculature")
    if vasculature is not None:
        pts, counts, widths = _vasculature_curves(vasculature)
        cl = UsdGeom.BasisCurves.Define(stage, f"{ROOT}/Vasculature/Centerlines")
        cl.CreateTypeAttr(UsdGeom.Tokens.linear)
        cl.CreateCurveVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
        cl.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(pts, np.float32)))
        cl.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.asarray(widths, np.float32)))
        cl.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        cl.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.8, 0.25, 0.25)]))
        cl.CreateDisplayOpacityAttr(Vt.FloatArray([0.3]))
    if mesh is not None:
        v = np.asarray(mesh.vertices, dtype=np.float32)
        f = np.asarray(mesh.faces, dtype=np.int32)
        if f.ndim != 2 or f.shape[1] != 3 or (len(f) and (f.min() < 0 or f.max() >= len(v))):
            raise ValueError(
                f"write_episode {path}: mesh faces must be (m, 3) indices into "
                f"its {len(v)} vertices"
            )
        m = UsdGeom.Mesh.Define(stage, f"{ROOT}/Vasculature/Lumen")
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v))
        m.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(f)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.reshape(-1)))
        m.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.85, 0.3, 0.3)]))
        m.CreateDisplayOpacityAttr(Vt.FloatArray([0.25]))
    stage.GetRootLayer().Save()
    return path


def read_episode(path: str | Path) -> dict:
    """The devices of an episode written by ``write_episode``: ``{"fps", "times",
    "devices": {name: {"positions": (T, n, 3) float32, "outer_diameter": float}}}``."""
    from pxr import Tf, Usd, UsdGeom

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"read_episode: {path} does not exist")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as err:
        raise ValueError(f"read_episode {path}: not a readable USD stage ({err})") from None
    scope = stage.GetPrimAtPath(f"{ROOT}/Devices")
    if not scope:
        raise ValueError(f"read_episode {path}: no {ROOT}/Devices prim (not an endonav episode)")
    out = {"fps": stage.GetTimeCodesPerSecond(), "devices": {}}
    times = None
    for prim in scope.GetChildren():
        if not prim.IsA(UsdGeom.BasisCurves):
            continue
        attr = UsdGeom.BasisCurves(prim).GetPointsAttr()
        t = attr.GetTimeSamples()
        if times is None:
            times = list(t)
        elif list(t) != times:
            raise ValueError(f"read_episode {path}: {prim.GetPath()} has other time samples")
        pos = np.stack([np.asarray(attr.Get(Usd.TimeCode(k)), dtype=np.float32) for k in t])
        od = prim.GetAttribute("endonav:outer_diameter").Get()
        name = prim.GetAttribute("endonav:device").Get() or prim.GetName()
        out["devices"][name] = {"positions": pos, "outer_diameter": od}
    out["times"] = times or []
    return out
