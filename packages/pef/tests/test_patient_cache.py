"""The lite patient copy (trees and task regions as JSON, for machines without usd-core) gives
the same navigation environment as devicesim's factory reading the USD files, and the reduced
Train10 config declares the paper's pyramid shape."""

import json

import numpy as np
import pytest

pytest.importorskip("endonav.devicesim.env")

from endonav.pef.experiment import load_experiment  # noqa: E402
from endonav.pef.patient_cache import (  # noqa: E402
    LITE_DIR,
    LiteDataset,
    PatientCacheError,
    export_patients,
    make_env,
)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    from endonav.vessel_builder.dataset import build_dataset

    base = tmp_path_factory.mktemp("lite")
    build_dataset(base / "ds", patients=2, seed=3, workers=1, segments_per_circle=8)
    ids = export_patients(base / "ds", base / "lite")
    return base / "ds", base / "lite", ids


def test_lite_patients_equal_the_usd_patients(datasets):
    from endonav.vessel_builder.dataset import Dataset

    ds, lite, ids = datasets
    assert len(ids) == 2
    assert sorted(p.name for p in (lite / LITE_DIR).iterdir()) == [f"{i}.json" for i in ids]
    assert not list(lite.glob("*.usd*"))  # no USD (or meshes) in the lite copy
    full, cached = Dataset.open(ds), LiteDataset(lite)
    for pid in ids:
        a, b = full.load(pid), cached.load(pid)
        assert a.tree.same_as(b.tree)
        assert a.tree.metadata == b.tree.metadata and a.tree.frame == b.tree.frame
        assert a.regions == b.regions and len(a.regions) > 0


def test_lite_factory_steps_like_devicesims(datasets):
    from endonav.devicesim.env import make_env as devicesim_make_env
    from endonav.vessel_builder.dataset import Dataset

    ds, lite, ids = datasets
    pid = Dataset.open(ds).split("Train30-Test10", "train")[0]  # a patient with train targets
    configs = [{"vasculature": pid, "task": "A1", "task_id": 0},
               {"vasculature": pid, "task": "A2L", "task_id": 1}]
    for split in ("train", "test"):
        ea = devicesim_make_env(configs, split, 5, 2, dataset=str(ds), variants=1)
        eb = make_env(configs, split, 5, 2, dataset=str(lite), variants=1)
        oa, ia = ea.reset(seed=5)
        ob, ib = eb.reset(seed=5)
        assert np.array_equal(oa, ob)
        assert np.array_equal(ia["initial_distance"], ib["initial_distance"])
        rng = np.random.default_rng(0)
        for _ in range(3):
            act = rng.uniform(-1, 1, (2, 4)).astype(np.float32)
            ra, rb = ea.step(act), eb.step(act)
            assert np.array_equal(ra[0], rb[0]) and np.array_equal(ra[1], rb[1])
        ea.close()
        eb.close()


def test_bad_lite_files_are_named(datasets, tmp_path):
    ds, lite, ids = datasets
    broken = tmp_path / "broken"
    (broken / LITE_DIR).mkdir(parents=True)
    (broken / "dataset.json").write_text((lite / "dataset.json").read_text())
    (broken / LITE_DIR / f"{ids[0]}.json").write_text("{not json")
    with pytest.raises(PatientCacheError, match=rf"{ids[0]}\.json: not valid JSON"):
        LiteDataset(broken).load(ids[0])
    doc = json.loads((lite / LITE_DIR / f"{ids[0]}.json").read_text())
    (broken / LITE_DIR / f"{ids[0]}.json").write_text(json.dumps({**doc, "id": "other"}))
    with pytest.raises(PatientCacheError, match="not a lite patient file"):
        LiteDataset(broken).load(ids[0])
    with pytest.raises(PatientCacheError, match="no lite copy of patient"):
        LiteDataset(broken).load(ids[1])  # neither JSON nor USD in this folder
    with pytest.raises(PatientCacheError, match="must not be written into the dataset"):
        export_patients(ds, ds)


def test_reduced_train10_has_the_paper_pyramid_shape():
    exp = load_experiment("train10_reduced")
    nodes = [n for n in exp.plan() if n.method == "pef"]
    sizes = [sum(1 for n in nodes if n.layer == li) for li in range(3)]
    assert sizes == [50, 5, 1] and len(nodes) == 56
    paper = load_experiment("train10_test0")
    assert exp.pyramid.layer_sizes() == paper.pyramid.layer_sizes()
    assert exp.plan()[0].steps < paper.plan()[0].steps  # the reduced budget
