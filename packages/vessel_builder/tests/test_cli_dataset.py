"""The vessel-builder command line and datasets, end to end on real and synthetic patients."""

import json
import shutil

import pytest

from endonav.vessel_builder.cli import main
from endonav.vessel_builder.dataset import Dataset, DatasetError, build_dataset, split_sizes


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_import_info_render_export_the_real_patient(tmp_path, capsys, steve_dir):
    usd = tmp_path / "steve.usda"
    code, out, err = run(capsys, "import-slicer", str(steve_dir), "--out", str(usd),
                         "--segments", "12")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["insertion"] == "curve_7" and rep["tasks"] == ["A1", "A2L", "A2R", "A3L", "A3R"]
    code, out, err = run(capsys, "info", str(usd))
    assert code == 0, err
    info = json.loads(out)
    assert info["branches"] == 29
    assert info["mesh"]["watertight"] is True and info["mesh"]["stored"] is True
    assert 2000 < info["total_centerline_length_mm"] < 2200
    assert {"LCCA", "RCCA", "LICA", "RICA", "BCT", "aorta"} <= set(info["labels"])
    png = tmp_path / "steve.png"
    assert run(capsys, "render", str(usd), "--out", str(png))[0] == 0
    assert png.stat().st_size > 10_000
    stl = tmp_path / "steve.stl"
    assert run(capsys, "export", str(usd), "--out", str(stl))[0] == 0
    assert stl.stat().st_size > 10_000
    # nothing is silently overwritten
    code, _, err = run(capsys, "export", str(usd), "--out", str(stl))
    assert code == 2 and "already exists" in err


@pytest.mark.parametrize("content, message", [
    ('{"markups": [', "not valid JSON"),
    ('{"markups": [{"type": "Curve", "controlPoints": [{"position": [0, 0, 0]}, '
     '{"position": [0, 0, 5]}], "measurements": []}]}', "no 'Radius' measurement"),
    ('{"markups": [{"type": "Curve", "controlPoints": [{"position": [0, 0, 0]}, '
     '{"position": [0, 0, 5]}], "measurements": [{"name": "Radius", '
     '"controlPointValues": [1, 0]}]}]}', "radius 0.0"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, content, message):
    (tmp_path / "c - LCCA.mrk.json").write_text(content)
    code, out, err = run(capsys, "import-slicer", str(tmp_path), "--out", str(tmp_path / "p.usda"))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "c - LCCA.mrk.json" in lines[0] and message in lines[0]
    assert "Traceback" not in err


def test_unreadable_usd_exits_2(tmp_path, capsys):
    bad = tmp_path / "junk.usda"
    bad.write_text("#usda 1.0\n( this is not usd")
    code, _, err = run(capsys, "info", str(bad))
    assert code == 2 and "junk.usda" in err and len(err.strip().splitlines()) == 1


def test_split_sizes_follow_the_paper():
    assert split_sizes(40) == {"train10": 10, "train30": 30, "test10": 10}
    assert split_sizes(4) == {"train10": 1, "train30": 3, "test10": 1}
    with pytest.raises(DatasetError, match="at least 2 patients"):
        split_sizes(1)


def test_dataset_is_reproducible_verified_and_never_overwritten(tmp_path):
    a = build_dataset(tmp_path / "a", patients=2, seed=5, workers=2, segments_per_circle=8)
    b = build_dataset(tmp_path / "b", patients=2, seed=5, workers=1, segments_per_circle=8)
    assert [p["seed"] for p in a["patients"]] == [p["seed"] for p in b["patients"]]
    da, db = Dataset.open(tmp_path / "a"), Dataset.open(tmp_path / "b")
    for pid in da.ids:
        assert da.load(pid).tree.same_as(db.load(pid).tree)
    s = a["splits"]
    assert s["Train10-Test0"]["train"] == s["Train10-Test0"]["test"]
    assert not set(s["Train30-Test10"]["train"]) & set(s["Train30-Test10"]["test"])
    assert set(s["Train10-Test0"]["train"]) <= set(s["Train30-Test10"]["train"])
    with pytest.raises(DatasetError, match="folder is not empty"):
        build_dataset(tmp_path / "a", patients=2, seed=5)
    # a corrupted patient file is refused, naming the file
    f = da.path(da.ids[0])
    f.write_bytes(f.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(DatasetError, match=f"{f.name}: checksum does not match"):
        da.load(da.ids[0])
    shutil.rmtree(tmp_path / "b")
    with pytest.raises(DatasetError, match="no dataset.json"):
        Dataset.open(tmp_path / "b")
