"""Slicer import of any connected curve set, not only aortic-arch-to-carotid trees.

Hand-made curve sets (a Y bifurcation, a single bent tube, a left-main trifurcation), written
here as Slicer markups files, import with every branch's geometry and name, labelled ``other``
with one warning and no task regions; their mesh is watertight and their USD round trip exact.
Labels files (JSON, TOML) and their errors, ``labels="none"``, the command line on such a
patient, and the aortic-arch import (the stEVE patient) pinned to its labels and regions.
"""

import json
import shutil

import numpy as np
import pytest

from endonav.vessel_builder.anatomy import NO_LANDMARKS, has_arch_landmarks, infer_labels
from endonav.vessel_builder.cli import main
from endonav.vessel_builder.mesh import lumen_mesh
from endonav.vessel_builder.regions import TASKS, task_regions
from endonav.vessel_builder.slicer import SlicerError, import_slicer, read_curve, read_labels
from endonav.vessel_builder.tree import Label, TreeError, VesselTree
from endonav.vessel_builder.usd import read_patient, write_patient


def seg(a, b, n):
    return np.linspace(a, b, n)


def polyline_length(points):
    return float(np.linalg.norm(np.diff(np.asarray(points, dtype=float), axis=0), axis=1).sum())


def write_y(folder, write_curve):
    """A Y bifurcation: a trunk up +z and two branches from its top; branch B drawn tip first."""
    folder.mkdir()
    write_curve(folder / "trunk.mrk.json", seg([0, 0, 0], [0, 0, 60], 31), np.linspace(4, 3.5, 31))
    write_curve(folder / "branch A.mrk.json", seg([0, 0, 60], [25, 0, 100], 21), [3.0] * 21)
    write_curve(folder / "branch B.mrk.json", seg([-20, 5, 110], [0, 0, 60], 21), [2.5] * 21)
    length = 60 + np.hypot(25, 40) + np.linalg.norm([20, 5, 50])
    return {"names": {"trunk", "branch_A", "branch_B"}, "length": length, "insertion": [0, 0, 0],
            "children": {"trunk": {"branch_A", "branch_B"}}}


def write_bend(folder, write_curve):
    """One tube, constant radius, in RAS: 40 mm straight, a 90 degree arc of radius 15 mm, 30 mm
    straight (LPS: along +x, then turning to +y)."""
    folder.mkdir()
    t = np.linspace(-np.pi / 2, 0, 31)
    lps = np.vstack([seg([0, 0, 0], [40, 0, 0], 21)[:-1],
                     np.c_[40 + 15 * np.cos(t), 15 + 15 * np.sin(t), np.zeros_like(t)],
                     seg([55, 15, 0], [55, 45, 0], 16)[1:]])
    ras = lps * [-1.0, -1.0, 1.0]
    write_curve(folder / "phantom bend 90.mrk.json", ras, [2.5] * len(ras), system="RAS")
    return {"names": {"phantom_bend_90"}, "length": 40 + 15 * np.pi / 2 + 30,
            "insertion": [0, 0, 0], "children": {}}


def write_trifurcation(folder, write_curve):
    """A left main coronary splitting into three at one node (curve names share a prefix)."""
    folder.mkdir()
    top = [0, 0, 12]
    write_curve(folder / "coronary LM.mrk.json", seg([0, 0, 0], top, 13), np.linspace(2.2, 2, 13))
    write_curve(folder / "coronary LAD.mrk.json", seg(top, [14, 0, 40], 21), [1.6] * 21)
    write_curve(folder / "coronary LCX.mrk.json", seg(top, [-16, 4, 32], 21), [1.5] * 21)
    write_curve(folder / "coronary RI.mrk.json", seg(top, [2, 15, 34], 21), [1.2] * 21)
    length = 12 + np.linalg.norm([14, 0, 28]) + np.linalg.norm([-16, 4, 20]) \
        + np.linalg.norm([2, 15, 22])
    return {"names": {"LM", "LAD", "LCX", "RI"}, "length": length, "insertion": [0, 0, 0],
            "children": {"LM": {"LAD", "LCX", "RI"}}}


SETS = {"Y": write_y, "bend": write_bend, "trifurcation": write_trifurcation}


@pytest.mark.parametrize("shape", sorted(SETS))
def test_a_segment_without_the_arch_imports_whole(tmp_path, write_curve, shape):
    expected = SETS[shape](tmp_path / shape, write_curve)
    tree, rep = import_slicer(tmp_path / shape)
    assert {b.name for b in tree.branches} == expected["names"]
    assert len(tree.branches) == len(expected["names"])
    assert all(b.label == Label.OTHER for b in tree.branches)
    # every point of every curve is kept: the length is the curves' (and the drawn shape's)
    assert tree.total_length == pytest.approx(sum(polyline_length(read_curve(f).points)
                                                  for f in rep.files), rel=1e-12)
    assert tree.total_length == pytest.approx(expected["length"], rel=1e-3)
    for parent, kids in expected["children"].items():
        assert {c.name for c in tree.children(parent)} == kids
    assert np.allclose(tree.insertion_point, expected["insertion"])  # the widest free end
    # label inference found nothing: said once, and per branch in the report
    assert len(rep.warnings) == 1 and "no curve labelled LCCA or RCCA" in rep.warnings[0]
    assert rep.warnings[0].startswith(f"{shape}:")
    assert rep.labels == {b.name: NO_LANDMARKS for b in tree.branches}
    with pytest.raises(TreeError, match="no aorta-labelled branch"):
        task_regions(tree)
    mesh = lumen_mesh(tree, segments_per_circle=12)
    assert mesh.is_watertight and mesh.volume > 0
    out = write_patient(tmp_path / f"{shape}.usda", tree, mesh=mesh, regions={})
    back = read_patient(out)
    assert back.tree.same_as(tree) and back.tree.metadata == tree.metadata
    assert back.regions == {}
    assert np.array_equal(back.mesh.faces, mesh.faces)
    assert np.array_equal(back.mesh.vertices, mesh.vertices)


def test_a_straight_piece_along_the_file_x_axis_gets_valid_axes(tmp_path, write_curve):
    # the convention's left (+x) is the tube itself; the axes fall back to the point spread
    write_curve(tmp_path / "straight.mrk.json", seg([0, 0, 0], [100, 0, 0], 51), [2.0] * 51)
    tree, _ = import_slicer(tmp_path)
    f = tree.frame.matrix()
    assert np.allclose(f @ f.T, np.eye(3), atol=1e-9)
    assert np.allclose(tree.frame.superior, [1, 0, 0])  # away from the insertion at x = 0
    assert np.allclose(tree.insertion_point, [0, 0, 0])


def test_insertion_picks_another_free_end(tmp_path, write_curve):
    write_y(tmp_path / "Y", write_curve)
    tree, rep = import_slicer(tmp_path / "Y", insertion="branch_B")
    assert rep.insertion == "branch_B" and tree.branches[0].name == "branch_B"
    assert np.allclose(tree.insertion_point, [-20, 5, 110])
    assert {c.name for c in tree.children("branch_B")} == {"trunk", "branch_A"}
    assert np.allclose(tree.branch("trunk").points[-1], [0, 0, 0])  # now runs down the trunk


def test_infer_labels_finds_nothing_without_the_landmarks():
    tube = VesselTree.tube(seg([0, 0, 0], [0, 0, 50], 11), 3.0, name="t")
    out, rules = infer_labels(tube)
    assert out.same_as(tube) and rules == {"t": NO_LANDMARKS}
    assert has_arch_landmarks(["other", "LCCA"]) and has_arch_landmarks([Label.RCCA])
    assert not has_arch_landmarks(["aorta", "LICA", None])


def test_a_carotid_bifurcation_gets_what_can_be_inferred(tmp_path, write_curve):
    # the common carotid named: its bifurcation is labelled (ICA reaches highest); no aorta,
    # so still no task regions
    write_curve(tmp_path / "neck - LCCA.mrk.json", seg([0, 0, 0], [0, 0, 70], 36), [3.5] * 36)
    write_curve(tmp_path / "neck - a.mrk.json", seg([0, 0, 70], [3, 2, 130], 31), [2.6] * 31)
    write_curve(tmp_path / "neck - b.mrk.json", seg([0, 0, 70], [12, -6, 110], 21), [2.0] * 21)
    tree, rep = import_slicer(tmp_path)
    assert {b.name: b.label for b in tree.branches} == {"LCCA": "LCCA", "a": "LICA",
                                                        "b": "LECA"}
    assert rep.warnings == [] and rep.labels["a"] == "rule 6: carotid bifurcation"
    assert np.allclose(tree.insertion_point, [0, 0, 0])
    with pytest.raises(TreeError, match="no aorta-labelled branch"):
        task_regions(tree)


def test_labels_none_labels_nothing(tmp_path, write_curve):
    write_curve(tmp_path / "v - aorta.mrk.json", seg([0, 0, 0], [0, 0, 60], 11), [6.0] * 11)
    write_curve(tmp_path / "v - LCCA.mrk.json", seg([0, 0, 60], [20, 0, 90], 11), [3.0] * 11)
    write_curve(tmp_path / "v - RCCA.mrk.json", seg([0, 0, 60], [-20, 0, 90], 11), [3.0] * 11)
    named, _ = import_slicer(tmp_path, infer=False)
    assert {b.label for b in named.branches} == {"aorta", "LCCA", "RCCA"}
    tree, rep = import_slicer(tmp_path, labels="none")
    assert [b.label for b in tree.branches] == ["other"] * 3
    assert rep.label_source == "none" and rep.warnings == []
    assert {b.name for b in tree.branches} == {"aorta", "LCCA", "RCCA"}  # names are kept


def test_the_arch_patient_imports_unlabelled_with_none(steve_dir):
    tree, rep = import_slicer(steve_dir, labels="none")
    assert {b.label for b in tree.branches} == {"other"} and rep.warnings == []
    assert len(tree.branches) == 25 + 2  # the T-junction pieces; no carotid is cut into an ICA
    assert tree.total_length == pytest.approx(sum(
        polyline_length(read_curve(f).points) for f in rep.files))


def write_labels(path, mapping):
    if path.suffix == ".json":
        path.write_text(json.dumps(mapping))
    else:
        path.write_text("".join(f"{json.dumps(k)} = {json.dumps(v)}\n" for k, v in mapping.items()))
    return path


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_a_labels_file_names_the_curves(tmp_path, write_curve, suffix):
    write_y(tmp_path / "Y", write_curve)
    # keys: short branch names, file names, file names without .mrk.json; labels any case
    f = write_labels(tmp_path / f"iliac{suffix}", {"trunk": "Aorta", "branch A.mrk.json": "lcia",
                                                   "branch B": "RCIA"})
    assert read_labels(f) == {"trunk": "aorta", "branch A.mrk.json": "LCIA", "branch B": "RCIA"}
    tree, rep = import_slicer(tmp_path / "Y", labels=f)
    assert {b.name: b.label for b in tree.branches} == {"trunk": "aorta", "branch_A": "LCIA",
                                                        "branch_B": "RCIA"}
    assert rep.label_source == f"labels file {f}"
    assert rep.labels["branch_A"] == f"labels file {f}"
    assert len(rep.warnings) == 1 and f"labels file {f}" in rep.warnings[0]  # nothing to infer
    with pytest.raises(TreeError, match="no branch leaves the aorta"):
        task_regions(tree)
    # a mapping works the same
    tree2, _ = import_slicer(tmp_path / "Y", labels={"trunk": "aorta"})
    assert {b.name: b.label for b in tree2.branches} == {"trunk": "aorta", "branch_A": "other",
                                                         "branch_B": "other"}


@pytest.mark.parametrize("name, content, message", [
    ("l.json", '{"trunk": "aorta", "nope": "LCIA"}',
     r"key 'nope' is not one of the curves \(their names: branch_A, branch_B, trunk"),
    ("l.toml", 'trunk = "LAD"\n', r"key 'trunk': unknown label 'LAD' \(known labels: aorta,"),
    ("l.json", '{"branch_A": 3}', "key 'branch_A': the label must be a string, got 3"),
    ("l.toml", 'trunk = "aorta"\n[extra]\nx = "RFA"\n', "key 'extra': the label must be a string"),
    ("l.json", '{"trunk": "aorta", "trunk.mrk.json": "LCIA"}',
     r"keys 'trunk' and 'trunk.mrk.json' both name curve 'trunk', with different labels"),
    ("l.json", '{"trunk": ', "not valid JSON"),
    ("l.toml", 'trunk = aorta\n', "not valid TOML"),
    ("l.json", '["trunk", "aorta"]', "must map curve names to labels"),
    ("l.json", "{}", "maps no curve to a label"),
    ("l.yaml", "trunk: aorta\n", "must end in .json or .toml"),
])
def test_bad_labels_files_name_the_file_and_the_key(tmp_path, write_curve, name, content,
                                                    message):
    write_y(tmp_path / "Y", write_curve)
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(SlicerError, match=message) as e:
        import_slicer(tmp_path / "Y", labels=f)
    assert str(e.value).startswith(f"{f}: ")


def test_missing_labels_file_and_bad_mapping(tmp_path, write_curve):
    write_y(tmp_path / "Y", write_curve)
    with pytest.raises(SlicerError, match=r"nope.toml: labels file not found"):
        import_slicer(tmp_path / "Y", labels=tmp_path / "nope.toml")
    with pytest.raises(SlicerError, match="labels mapping: key 'trunk': unknown label 'x'"):
        import_slicer(tmp_path / "Y", labels={"trunk": "x"})


def test_a_labels_file_feeds_inference_like_file_names(tmp_path, steve_dir, steve_tree):
    """The stEVE curves with their labelled files renamed to plain numbers, labelled by a TOML
    file instead: the same labels and the same task regions' tasks."""
    renamed = {"LCCA": "91", "RCCA": "92", "LVA": "93", "RVA": "94"}
    (tmp_path / "c").mkdir()
    for f in steve_dir.glob("*.mrk.json"):
        name = f.name
        for lab, num in renamed.items():
            name = name.replace(f"- {lab}.", f"({num}).")
        shutil.copy(f, tmp_path / "c" / name)
    labels = write_labels(tmp_path / "labels.toml", {
        "curve_91": "LCCA", "Centerline curve (92)": "RCCA",
        "Centerline curve (93).mrk.json": "LVA", "curve_94": "RVA"})
    tree, rep = import_slicer(tmp_path / "c", labels=labels)
    ref, _ = steve_tree

    def by_geometry(t):
        return sorted((tuple(np.round(b.points[0], 6)), tuple(np.round(b.points[-1], 6)),
                       str(b.label)) for b in t.branches)

    assert by_geometry(tree) == by_geometry(ref)
    assert rep.warnings == []
    assert list(task_regions(tree)) == list(TASKS)


# the stEVE patient as the aortic-arch import labels it (branch -> label), pinned
STEVE_LABELS = {
    "curve_7": "RFA", "curve_6": "RIIA", "curve_5": "RCIA", "curve_3": "LCIA", "curve_4": "LIIA",
    "curve_14": "LFA", "curve_2": "aorta", "curve_0_2": "aorta", "curve_18": "LSA",
    "curve_0_1": "aorta", "curve_11": "BCT", "RVA_1": "RSA", "curve_19": "LSA", "curve_17": "RSA",
    "LVA": "LVA", "curve_21": "BA", "curve_31": "other", "LCCA": "LCCA", "LICA": "LICA",
    "curve_9": "other", "curve_22": "other", "curve_10": "other", "RVA_2": "RVA", "RCCA": "RCCA",
    "RICA": "RICA", "curve_15": "other", "curve_13": "other", "curve_23": "other",
    "curve_24": "other"}


def test_the_aortic_arch_import_is_unchanged(steve_tree):
    tree, rep = steve_tree
    assert {b.name: str(b.label) for b in tree.branches} == STEVE_LABELS
    assert [b.name for b in tree.branches] == list(STEVE_LABELS)  # same order
    assert rep.warnings == [] and rep.label_source == "file names"
    assert rep.labels["LICA"].startswith("rule 1: LCCA cut at 125 mm")
    assert tree.total_length == pytest.approx(2079.6075381131295, rel=1e-12)
    assert np.allclose(tree.insertion_point, [-16.09568596, 7.25811148, 1.3689152])
    assert np.allclose(tree.frame.superior, [-0.99867628, -0.03975766, -0.03263457])
    regions = task_regions(tree)
    assert list(regions) == list(TASKS)
    a1 = regions["A1"]
    assert [(iv.branch, round(iv.s0, 6), round(iv.s1, 6)) for iv in a1.start] == [
        ("curve_5", 0.0, 48.446426), ("curve_2", 0.0, 100.0)]
    assert [(iv.branch, round(iv.s1, 6)) for iv in regions["A2L"].finish] == [("LCCA", 99.760924)]


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_command_line_on_a_segment(tmp_path, capsys, write_curve):
    write_y(tmp_path / "Y", write_curve)
    usd = tmp_path / "y.usda"
    code, out, err = run(capsys, "import-slicer", str(tmp_path / "Y"), "--out", str(usd),
                         "--segments", "12")
    assert code == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vessel-builder: warning: Y: no curve")
    assert "no task regions (tree 'Y': no aorta-labelled branch" in lines[0]
    rep = json.loads(out)
    assert rep["tasks"] == [] and len(rep["warnings"]) == 2 and rep["insertion"] == "trunk"
    code, out, err = run(capsys, "info", str(usd))
    assert code == 0, err
    info = json.loads(out)
    assert info["branches"] == 3 and info["labels"] == ["other"] and info["tasks"] == {}
    assert set(info["branch_labels"]) == {"trunk", "branch_A", "branch_B"}
    assert info["mesh"]["watertight"] is True and info["mesh"]["stored"] is True
    assert info["missing_tasks"] == list(TASKS)
    assert info["tasks_note"].startswith("no task regions: tree 'Y': no aorta-labelled branch")
    png = tmp_path / "y.png"
    assert run(capsys, "render", str(usd), "--out", str(png))[0] == 0
    assert png.stat().st_size > 5_000
    obj = tmp_path / "y.obj"
    assert run(capsys, "export", str(usd), "--out", str(obj))[0] == 0
    assert obj.read_text().count("\nf ") == info["mesh"]["faces"]


def test_command_line_labels_file_and_its_errors(tmp_path, capsys, write_curve):
    write_y(tmp_path / "Y", write_curve)
    good = write_labels(tmp_path / "l.toml", {"trunk": "aorta", "branch_A": "LCIA"})
    code, out, err = run(capsys, "import-slicer", str(tmp_path / "Y"), "--out",
                         str(tmp_path / "y.usda"), "--no-mesh", "--labels", str(good),
                         "--insertion", "branch_A")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["label_source"] == f"labels file {good}" and rep["insertion"] == "branch_A"
    assert len(err.strip().splitlines()) == 1
    info = json.loads(run(capsys, "info", str(tmp_path / "y.usda"))[1])
    assert info["branch_labels"] == {"branch_A": "LCIA", "trunk": "aorta", "branch_B": "other"}
    assert info["mesh"]["stored"] is False
    bad = write_labels(tmp_path / "bad.json", {"trunk": "aorta", "branch_C": "LCIA"})
    code, out, err = run(capsys, "import-slicer", str(tmp_path / "Y"), "--out",
                         str(tmp_path / "z.usda"), "--labels", str(bad))
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1
    assert f"{bad}: key 'branch_C' is not one of the curves" in lines[0]
    assert not (tmp_path / "z.usda").exists()
