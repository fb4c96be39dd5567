"""A patient survives a trip through USD exactly, and a bad file says which file and why."""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh
from pxr import Sdf, Usd, UsdGeom

from endonav.vessel_builder.mesh import lumen_mesh
from endonav.vessel_builder.regions import Interval, TaskRegion
from endonav.vessel_builder.tree import CoordinateFrame, Label, TreeError, VesselTree
from endonav.vessel_builder.usd import export_mesh, read_patient, write_patient


@pytest.fixture(scope="module")
def tree():
    rng = np.random.default_rng(3)
    trunk = np.cumsum(rng.normal(size=(40, 3)) * 0.3 + [0, 0, 1.3], axis=0)  # not float32-exact
    left = trunk[-1] + np.cumsum(rng.normal(size=(20, 3)) * 0.2 + [1.0, 0, 1.0], axis=0)
    right = trunk[-1] + np.cumsum(rng.normal(size=(20, 3)) * 0.2 + [-1.0, 0, 1.0], axis=0)
    left = np.vstack([trunk[-1], left])
    right = np.vstack([trunk[-1], right])
    c, s = np.cos(0.3), np.sin(0.3)
    frame = CoordinateFrame("RAS", superior=(0.0, s, c), left=(-1.0, 0.0, 0.0),
                            anterior=(0.0, c, -s))
    return VesselTree.from_rooted_polylines(
        [("aorta 1", Label.AORTA, trunk, np.linspace(9.0, 7.0, 40) + rng.random(40) * 0.01, None),
         ("LCCA", "LCCA", left, np.linspace(4.0, 3.1, 21), "aorta 1"),
         ("right/cca", "RCCA", right, np.linspace(4.0, 3.3, 21), "aorta 1")],
        frame=frame, name="test patient",
        metadata={"seed": 7, "scale": 0.8765432101234567, "source": "unit test",
                  "nested": {"arch": "II", "angles": [12.5, 1e-17]}})


@pytest.fixture(scope="module")
def regions():
    return {"A2L": TaskRegion("A2L", start=(Interval("aorta 1", 10.0, 20.123456789012345),),
                              finish=(Interval("LCCA", 3.0, 9.0),),
                              entry=(Interval("LCCA", 1.0, 3.0),)),
            "A2R": TaskRegion("A2R", start=(Interval("aorta 1", 10.0, 20.0),
                                            Interval("aorta 1", 30.0, 31.0)),
                              finish=(Interval("right/cca", 3.0, 9.0),))}


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_a_patient_round_trips_exactly(tmp_path, tree, regions, suffix):
    mesh = lumen_mesh(tree, segments_per_circle=12)
    path = write_patient(tmp_path / f"p{suffix}", tree, mesh=mesh, regions=regions)
    back = read_patient(path)
    assert back.tree.same_as(tree)
    assert back.tree.metadata == tree.metadata
    assert [b.label for b in back.tree.branches] == [str(b.label) for b in tree.branches]
    assert back.regions == regions
    assert list(back.regions) == list(regions)
    assert np.array_equal(back.mesh.vertices, mesh.vertices)
    assert np.array_equal(back.mesh.faces, mesh.faces)


def test_a_patient_without_mesh_or_regions_reads_back_without_them(tmp_path, tree):
    back = read_patient(write_patient(tmp_path / "bare.usdc", tree))
    assert back.tree.same_as(tree) and back.mesh is None and back.regions == {}


def test_the_real_patient_round_trips_with_its_regions(tmp_path, steve_tree):
    from endonav.vessel_builder.regions import task_regions

    real, _ = steve_tree
    regions = task_regions(real)
    back = read_patient(write_patient(tmp_path / "real.usdc", real, regions=regions))
    assert back.tree.same_as(real)
    assert back.tree.metadata == real.metadata
    assert back.regions == regions


def test_viewers_see_linear_curves_with_widths_2r_in_millimetres(tmp_path, tree):
    path = write_patient(tmp_path / "p.usda", tree, mesh=lumen_mesh(tree, 8))
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.001
    assert UsdGeom.GetStageUpAxis(stage) == "Z"  # superior is (0, sin .3, cos .3)
    curves = [UsdGeom.BasisCurves(p) for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)]
    assert len(curves) == len(tree.branches)
    for curve, b in zip(curves, tree.branches, strict=True):
        assert curve.GetTypeAttr().Get() == UsdGeom.Tokens.linear
        assert curve.GetWidthsInterpolation() == UsdGeom.Tokens.vertex
        np.testing.assert_allclose(np.array(curve.GetWidthsAttr().Get()), 2 * b.radii, rtol=1e-6)
        np.testing.assert_allclose(np.array(curve.GetPointsAttr().Get()), b.points, atol=1e-4)
    lumen = UsdGeom.Mesh(stage.GetPrimAtPath("/Patient/Lumen"))
    assert set(lumen.GetFaceVertexCountsAttr().Get()) == {3}


def test_a_corrupt_file_is_a_tree_error_naming_it(tmp_path):
    for name, content in (("garbage.usda", b"#usda 1.0\n( this is { not usd"),
                          ("garbage.usdc", b"PXR-USDC" + bytes(40))):
        bad = tmp_path / name
        bad.write_bytes(content)
        where = re.escape(str(bad))
        with pytest.raises(TreeError, match=rf"^{where}: not a readable USD file") as info:
            read_patient(bad)
        assert "\n" not in str(info.value)


def test_a_usd_file_that_is_not_a_patient_is_refused(tmp_path):
    other = tmp_path / "cube.usda"
    stage = Usd.Stage.CreateNew(str(other))
    UsdGeom.Cube.Define(stage, "/Cube")
    stage.GetRootLayer().Save()
    with pytest.raises(TreeError, match=rf"^{re.escape(str(other))}: not an endonav patient"):
        read_patient(other)
    with pytest.raises(TreeError, match="no such file"):
        read_patient(tmp_path / "missing.usda")


def test_a_damaged_patient_names_the_file_and_what_is_missing(tmp_path, tree):
    path = write_patient(tmp_path / "p.usda", tree)
    layer = Sdf.Layer.FindOrOpen(str(path))
    prim = layer.GetPrimAtPath("/Patient/Centerlines").nameChildren[1]
    prim.RemoveProperty(prim.properties["endonav:radii"])
    layer.Save()
    where = re.escape(str(path))
    with pytest.raises(TreeError, match=rf"^{where}: prim .*LCCA lacks attribute endonav:radii"):
        read_patient(path)


def test_a_patient_with_an_invalid_tree_is_a_tree_error(tmp_path, tree):
    path = write_patient(tmp_path / "p.usda", tree)
    layer = Sdf.Layer.FindOrOpen(str(path))
    prim = layer.GetPrimAtPath("/Patient/Centerlines").nameChildren[2]
    radii = list(prim.properties["endonav:radii"].default)
    radii[4] = -1.0
    prim.properties["endonav:radii"].default = radii
    layer.Save()
    with pytest.raises(TreeError, match=rf"^{re.escape(str(path))}: .*right/cca.*point 4: radius"):
        read_patient(path)


def test_metadata_that_is_not_json_is_refused(tmp_path):
    tube = VesselTree.tube([[0, 0, 0], [0, 0, 10]], 2.0)
    bad = VesselTree(tube.branches, tube.nodes, tube.insertion_point, tube.insertion_direction,
                     metadata={"thing": object()})
    with pytest.raises(TreeError, match="metadata is not JSON-serialisable"):
        write_patient(tmp_path / "p.usda", bad)


@pytest.mark.parametrize("suffix", [".obj", ".stl"])
def test_the_mesh_exports_for_other_tools(tmp_path, tree, suffix):
    mesh = lumen_mesh(tree, 12)
    path = export_mesh(mesh, tmp_path / f"lumen{suffix}")
    back = trimesh.load(path, force="mesh")
    assert len(back.faces) == len(mesh.faces)
    assert back.is_watertight
    assert back.volume == pytest.approx(mesh.volume, rel=1e-5)
    with pytest.raises(ValueError, match="obj/.stl"):
        export_mesh(mesh, tmp_path / "lumen.ply")
