"""Slicer markups import: one file, joining a folder, and the real stEVE patient."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from endonav.vessel_builder.slicer import SlicerError, import_slicer, read_curve
from endonav.vessel_builder.tree import Label, TreeError

FIXTURE = HealthCheck.function_scoped_fixture
NUMBER = st.floats(-1e3, 1e3) | st.just(float("nan")) | st.just(float("inf"))


def line(a, b, n=11):
    return np.linspace(a, b, n)


def test_ras_file_is_converted_to_lps(tmp_path, write_curve):
    f = write_curve(tmp_path / "c.mrk.json", [[1, 2, 3], [4, 5, 6]], [1, 1], system="RAS")
    c = read_curve(f)
    assert np.allclose(c.points, [[-1, -2, 3], [-4, -5, 6]])
    assert c.file_system == "RAS"


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(markups=[]), "no 'markups' list"),
    (lambda d: d["markups"][0].update(coordinateUnits="cm"), "only millimetres"),
    (lambda d: d["markups"][0].update(measurements=[]), "no 'Radius' measurement"),
    (lambda d: d["markups"][0]["measurements"][0].update(controlPointValues=[1.0]),
     "Radius has 1 values for 3 control points"),
    (lambda d: d["markups"][0]["measurements"][0]["controlPointValues"].__setitem__(1, -2.0),
     "control point 1 has radius -2.0"),
    (lambda d: d["markups"][0]["controlPoints"][2].update(position=[0, "x", 1]),
     "control point 2 has no valid 3D 'position'"),
    (lambda d: d["markups"][0].update(coordinateSystem="XYZ"), "neither LPS nor RAS"),
    (lambda d: d["markups"][0].update(type="Fiducial"), "expected an open 'Curve'"),
])
def test_bad_files_name_the_file_and_the_problem(tmp_path, write_curve, mutate, message):
    f = write_curve(tmp_path / "bad.mrk.json", line([0, 0, 0], [0, 0, 20], 3), [2, 2, 2])
    doc = json.loads(f.read_text())
    mutate(doc)
    f.write_text(json.dumps(doc))
    with pytest.raises(SlicerError, match=message) as e:
        read_curve(f)
    assert "bad.mrk.json" in str(e.value)


def test_nan_and_malformed_json(tmp_path, write_curve):
    f = write_curve(tmp_path / "nan.mrk.json", line([0, 0, 0], [0, 0, 20], 3), [2, 2, 2])
    f.write_text(f.read_text().replace("20.0", "NaN", 1))
    with pytest.raises(SlicerError, match="nan.mrk.json: control point 2 has a non-finite"):
        read_curve(f)
    g = tmp_path / "broken.mrk.json"
    g.write_text('{"markups": [')
    with pytest.raises(SlicerError, match="broken.mrk.json: not valid JSON"):
        read_curve(g)


def test_join_y_with_t_junction_and_free_ends(tmp_path, write_curve):
    # trunk up +z; a left branch leaves from the trunk's interior (T-junction) and a right
    # branch from its top end; both named so that sides are known
    write_curve(tmp_path / "trunk.mrk.json", line([0, 0, 0], [0, 0, 100], 21), [6] * 21)
    write_curve(tmp_path / "v - LCCA.mrk.json", line([0, 0, 50], [30, 0, 90], 9), [3] * 9)
    write_curve(tmp_path / "v - RCCA.mrk.json", line([0, 0, 100], [-30, 0, 140], 9), [3] * 9)
    tree, rep = import_slicer(tmp_path, tolerance_mm=0.5, infer=False)
    assert len(tree.branches) == 4  # trunk split in two at the T-junction
    assert rep.splits == [("trunk", 10, "v_LCCA")]
    labels = {b.name: b.label for b in tree.branches}
    assert labels["v_LCCA"] == Label.LCCA and labels["v_RCCA"] == Label.RCCA
    # the insertion is the trunk's bottom, the only wide free end low down
    assert np.allclose(tree.insertion_point, [0, 0, 0])
    assert np.allclose(tree.insertion_direction, [0, 0, 1])
    assert {e[0] for e in rep.free_ends} == {"v_LCCA", "v_RCCA"}


def test_disconnected_curves_are_named(tmp_path, write_curve):
    write_curve(tmp_path / "a.mrk.json", line([0, 0, 0], [0, 0, 100]), [5] * 11)
    write_curve(tmp_path / "b - LCCA.mrk.json", line([0, 0, 100], [10, 0, 150]), [3] * 11)
    write_curve(tmp_path / "far.mrk.json", line([50, 50, 0], [60, 50, 0]), [2] * 11)
    with pytest.raises(SlicerError, match=r"\['far.mrk.json'\] do not connect to the rest"):
        import_slicer(tmp_path)


def test_a_loop_is_cut_at_the_farther_arrival(tmp_path, write_curve):
    write_curve(tmp_path / "stem.mrk.json", line([0, 0, 0], [0, 0, 50]), [5] * 11)
    write_curve(tmp_path / "short.mrk.json", line([0, 0, 50], [0, 0, 100]), [2] * 11)
    arc = np.c_[20 * np.sin(np.linspace(0, np.pi, 21)), np.zeros(21), np.linspace(50, 100, 21)]
    write_curve(tmp_path / "long.mrk.json", arc, [2] * 21)
    tree, rep = import_slicer(tmp_path, infer=False, insertion="stem")
    assert len(rep.cycles_cut) == 1 and rep.cycles_cut[0].startswith("long:")
    assert len(tree.leaves()) == 2  # the long arc now ends free beside the short one's end


@settings(max_examples=60, deadline=None, suppress_health_check=[FIXTURE])
@given(doc=st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=5),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(
        st.sampled_from(["markups", "type", "controlPoints", "position", "measurements", "name",
                         "controlPointValues", "coordinateSystem", "coordinateUnits", "units"]),
        c, max_size=5),
    max_leaves=25))
def test_fuzzed_files_fail_cleanly(tmp_path, doc):
    """Whatever the JSON, the reader returns a valid curve or raises SlicerError, nothing else."""
    f = tmp_path / "fuzz.mrk.json"
    f.write_text(json.dumps(doc))
    try:
        c = read_curve(f)
    except SlicerError as e:
        assert "fuzz.mrk.json" in str(e)
    else:
        assert np.all(np.isfinite(c.points)) and np.all(c.radii > 0)


@settings(max_examples=40, deadline=None, suppress_health_check=[FIXTURE])
@given(pts=st.lists(st.tuples(*[NUMBER] * 3),
                    min_size=0, max_size=6),
       rad=st.lists(st.floats(-5, 5) | st.just(float('nan')), min_size=0, max_size=6))
def test_fuzzed_geometry_fails_cleanly(tmp_path, pts, rad):
    f = tmp_path / "geo.mrk.json"
    doc = {"markups": [{"type": "Curve", "controlPoints": [{"position": list(p)} for p in pts],
                        "measurements": [{"name": "Radius", "controlPointValues": rad}]}]}
    f.write_text(json.dumps(doc))
    try:
        c = read_curve(f)
    except SlicerError:
        return
    assert len(c.points) >= 2 and np.all(c.radii > 0) and np.all(np.isfinite(c.points))


def test_real_patient_is_one_tree_with_anatomical_labels(steve_tree):
    tree, rep = steve_tree
    assert len(rep.files) == 25
    # 25 curves + 3 pieces from two T-junctions + the two CCAs cut into CCA and ICA
    assert len(tree.branches) == 25 + 2 + 2
    labels = {b.label for b in tree.branches}
    for lab in ("aorta", "BCT", "RSA", "LSA", "RCCA", "LCCA", "RICA", "LICA", "RVA", "LVA",
                "BA", "RCIA", "LCIA", "RFA", "LFA", "RIIA", "LIIA"):
        assert lab in labels, lab
    # the vertebrobasilar loop is cut: one vertebral ends free at the basilar
    assert len(rep.cycles_cut) == 1
    # the insertion is the right femoral, at the bottom of the tree
    assert tree.branches[0].label == "RFA"
    sup = np.asarray(tree.frame.superior)
    heights = [float(p @ sup) for b in tree.branches for p in b.points]
    assert float(tree.insertion_point @ sup) <= min(heights) + 15.0
    # anatomy: the left carotid lies to the patient's left of the right carotid
    left = np.asarray(tree.frame.left)
    lc = tree.branch("LCCA").points.mean(axis=0)
    rc = tree.branch("RCCA").points.mean(axis=0)
    assert (lc - rc) @ left > 10.0
    # the patient runs femoral to cerebral: about 600 mm tall, with ~3.4 m of centerline
    assert 550 < max(heights) - min(heights) < 650
    assert tree.total_length == pytest.approx(sum(
        np.linalg.norm(np.diff(read_curve(f).points, axis=0), axis=1).sum() for f in rep.files))


def test_wrong_tolerance_and_missing_folder(tmp_path):
    with pytest.raises(SlicerError, match="tolerance must be a positive distance"):
        import_slicer(tmp_path, tolerance_mm=0)
    with pytest.raises(SlicerError, match="no such file or folder"):
        import_slicer(tmp_path / "nope")
    with pytest.raises(SlicerError, match="contains no"):
        import_slicer(tmp_path)
    assert issubclass(SlicerError, TreeError)


def test_two_curves_between_the_same_ends_make_a_loop_that_is_cut(tmp_path, write_curve):
    write_curve(tmp_path / "stem.mrk.json", line([0, 0, 0], [0, 0, 50]), [5] * 11)
    write_curve(tmp_path / "a.mrk.json", line([0, 0, 50], [0, 0, 100]), [2] * 11)
    bulge = np.c_[5 * np.sin(np.linspace(0, np.pi, 21)), np.zeros(21), np.linspace(50, 100, 21)]
    write_curve(tmp_path / "b.mrk.json", bulge, [2] * 21)
    tree, rep = import_slicer(tmp_path, infer=False, insertion="stem")
    # the straight curve is shorter, so it keeps the junction and the bulging one is cut
    assert [c.split(":")[0] for c in rep.cycles_cut] == ["b"]
    assert tree.branch("a").end_node != tree.branch("b").end_node
