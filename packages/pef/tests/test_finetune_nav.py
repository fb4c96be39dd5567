"""Fine-tuning in the navigation simulator (devicesim, guidewire, CPU): on an unseen
Train30-Test10 patient of a dataset and on a patient file, from the PEF + adaptive-horizon
generalist of a tiny pyramid; training targets apart from the test targets it is scored on."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("endonav.devicesim.env")

from endonav.agents.checkpoint import load_state  # noqa: E402
from endonav.pef.experiment import experiment_from_dict  # noqa: E402
from endonav.pef.finetune import default_method, finetune  # noqa: E402
from endonav.pef.patient_cache import (  # noqa: E402
    FINETUNE_FACTORY,
    PatientCacheError,
    make_finetune_env,
)
from endonav.pef.runner import run_nodes  # noqa: E402

QUIET = {"log": lambda s: None}
BUDGET = {"steps": 24, "eval_interval": 24, "eval_episodes": 4, "device": "cpu"}


def _config(ds: str) -> dict:
    return {
        "experiment": {"name": "nav_tiny", "seed": 0},
        "env": {"factory": "endonav.devicesim.env:make_env",
                "kwargs": {"dataset": ds, "train_steps": 12, "eval_steps": 15, "device": "cpu",
                           "devices": "wire", "variants": 1}},
        "pyramid": {"task_dimension": "task", "dimensions": [
            {"name": "vasculature",
             "from_dataset": {"root": ds, "split": "Train30-Test10", "part": "train"},
             "count": 1},
            {"name": "task", "values": ["A1", "A2L"]}]},
        "training": {"steps": 16, "eval_interval": 16, "eval_episodes": 2, "num_envs": 2,
                     "eval_num_envs": 2, "episode_length": 12},
        "agents": {"tdmpc2": {"enc_dim": 16, "mlp_dim": 16, "latent_dim": 16, "num_q": 2,
                              "num_bins": 11, "task_dim": 4, "lstm_dim": 4, "lstm_window": 3,
                              "batch_size": 8, "num_samples": 16, "num_elites": 4,
                              "num_pi_trajs": 2, "iterations": 1, "seed_steps": 8,
                              "utd": 0.1}},
        "methods": {"pef_ah": {"kind": "pyramid", "agent": "tdmpc2",
                               "label": "PEF + adaptive horizon",
                               "agent_overrides": {"adaptive_horizon": True}}},
        "evaluation": {"episodes": 2, "split": "test", "num_envs": 2},
    }


@pytest.fixture(scope="module")
def nav(tmp_path_factory):
    from endonav.vessel_builder.dataset import Dataset, build_dataset

    base = tmp_path_factory.mktemp("ftnav")
    build_dataset(base / "ds", patients=2, seed=3, workers=1, segments_per_circle=8)
    ds = Dataset.open(base / "ds")
    unseen = ds.split("Train30-Test10", "test")[0]
    exp = experiment_from_dict(_config(str(base / "ds")), path="nav_tiny")
    run_nodes(exp, base / "run", device="cpu", **QUIET)
    return exp, base, ds, unseen


def _check_outputs(out, tasks):
    for f in ("checkpoint/state.json", "final_checkpoint/state.json", "eval_log.json",
              "metrics.json", "sr_vs_steps.png", "sr_heatmap.png", "DONE.json"):
        assert (out / f).is_file(), f
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "pef_ah" and m["env_factory"] == FINETUNE_FACTORY
    assert m["before"]["env_steps"] == 0 and m["after"]["env_steps"] == BUDGET["steps"]
    for when in ("before", "after"):
        assert set(m[when]["per_task"]) == set(tasks)
        for t in tasks:
            row = m[when]["per_task"][t]
            assert row["episodes"] == BUDGET["eval_episodes"] // len(tasks)
            assert 0.0 <= row["sr"] <= 100.0
            assert {"pt", "pr", "sr_std"} <= set(row)
    # the same test episodes as the periodic evaluation's first (generalist) and last rows
    log = json.loads((out / "eval_log.json").read_text())
    assert m["before"]["all"]["sr"] == log[0]["sr"] and m["after"]["all"]["sr"] == log[-1]["sr"]
    assert m["after"]["per_task"]["A1"]["pr"] == log[-1]["per_task"]["A1"]["pr"]
    assert len(m["episodes"]["before"]) == len(m["episodes"]["after"]) == BUDGET["eval_episodes"]
    assert set(m["t_tests"]["per_task"]) == set(tasks)
    assert m["t_tests"]["all"]["pr"]["n"] == [  # pooled over tasks: the failed episodes
        sum(not e["success"] for e in m["episodes"][w]) for w in ("after", "before")]
    st = load_state(out / "final_checkpoint")
    assert st["extra"]["finetuned_from"] and st["extra"]["env_steps"] == BUDGET["steps"]
    assert st["config"]["adaptive_horizon"] is True  # the PEF + adaptive-horizon model
    return m


def test_fine_tuning_runs_on_an_unseen_patient_of_the_dataset(nav):
    exp, base, ds, unseen = nav
    assert default_method(exp) == "pef_ah"
    out = finetune(exp, base / "run", unseen, **BUDGET, **QUIET)
    m = _check_outputs(out, ["A1", "A2L"])
    assert m["vasculature"] == [unseen]
    spec = json.loads((out / "spec.json").read_text())
    assert spec["env"]["factory"] == FINETUNE_FACTORY
    assert spec["source_env"]["factory"] == "endonav.devicesim.env:make_env"


def test_fine_tuning_trains_on_other_targets_than_it_is_scored_on(nav):
    from endonav.devicesim.tasks import build_target_set

    exp, base, ds, unseen = nav
    kw = exp.env_kwargs
    conf = [{"vasculature": unseen, "task": "A1", "task_id": 0}]
    env = make_finetune_env(conf, "train", 0, 1, **kw)
    targets = env.env.targets  # the NavVecEnv inside the NumPy wrapper
    train = targets.get(unseen, "A1", "train")
    test = targets.get(unseen, "A1", "test")
    env.close()
    pat = ds.load(unseen)
    full = build_target_set({unseen: (pat.tree, pat.regions)}, ds.manifest["seed"], [unseen])
    assert test == full.get(unseen, "A1", "test")  # the Train30-Test10 evaluation's targets
    assert len(train) == len(test) == 10
    assert not {(t.branch, t.s) for t in train} & {(t.branch, t.s) for t in test}


def test_fine_tuning_reads_a_patient_file(nav, tmp_path):
    exp, base, ds, unseen = nav
    f = tmp_path / "patient_cta.usdc"
    f.write_bytes(ds.path(unseen).read_bytes())
    out = finetune(exp, base / "run", str(f), side="left", **BUDGET, **QUIET)
    m = _check_outputs(out, ["A1", "A2L"])
    spec = json.loads((out / "spec.json").read_text())
    assert spec["vasculature_file"]["path"] == str(f.resolve())
    assert len(spec["vasculature_file"]["sha256"]) == 64
    assert m["vasculature"] == [str(f.resolve())]
    # the same file elsewhere: the same seed (it follows the content)
    g = tmp_path / "copy" / "p.usdc"
    g.parent.mkdir()
    g.write_bytes(f.read_bytes())
    conf = [{"vasculature": str(g), "task": "A1", "task_id": 0}]
    a = make_finetune_env(conf, "test", 0, 1, **exp.env_kwargs)
    b = make_finetune_env([{**conf[0], "vasculature": str(f)}], "test", 0, 1, **exp.env_kwargs)
    assert np.array_equal(a.reset(seed=1)[0], b.reset(seed=1)[0])
    a.close()
    b.close()


def test_a_missing_or_bad_patient_file_is_named(nav, tmp_path):
    exp, base, ds, unseen = nav
    with pytest.raises(PatientCacheError, match=r"nothere\.usdc: no such patient file"):
        finetune(exp, base / "run", str(tmp_path / "nothere.usdc"), **BUDGET, **QUIET)
    bad = tmp_path / "bad.usdc"
    bad.write_text("not usd")
    with pytest.raises(PatientCacheError, match=r"bad\.usdc: not a readable USD file"):
        finetune(exp, base / "run", str(bad), **BUDGET, **QUIET)
    txt = tmp_path / "notes.txt"
    txt.write_text("x")
    with pytest.raises(PatientCacheError, match=r"notes\.txt: not a patient file"):
        finetune(exp, base / "run", str(txt), **BUDGET, **QUIET)
    (tmp_path / "empty").mkdir()
    with pytest.raises(PatientCacheError, match=r"empty: a folder, but it holds no"):
        finetune(exp, base / "run", str(tmp_path / "empty"), **BUDGET, **QUIET)
    assert not list((base / "run" / "finetune").glob(".*tmp-*"))  # nothing half-written
    with pytest.raises(PatientCacheError, match="no patient 'patient_999'"):
        make_finetune_env([{"vasculature": "patient_999", "task": "A1", "task_id": 0}],
                          "test", 0, 1, **exp.env_kwargs)


def test_the_default_method_is_pef_with_the_adaptive_horizon(tiny_config):
    cfg = copy.deepcopy(tiny_config)
    cfg["methods"]["pef_ah"] = {"kind": "pyramid", "agent": "tdmpc2",
                                "agent_overrides": {"adaptive_horizon": True}}
    assert default_method(experiment_from_dict(cfg, path="tiny")) == "pef_ah"
    assert default_method(experiment_from_dict(copy.deepcopy(tiny_config), path="tiny")) == "pef"
    cfg["finetune"] = {"method": "pef"}
    assert default_method(experiment_from_dict(cfg, path="tiny")) == "pef"


STEVE = (Path(__file__).resolve().parents[3] / "data" / "stEVE_bench_dualdevicenav"
         / "Centrelines_comb")  # shipped in the repository


def test_a_folder_of_slicer_curves_is_a_patient_with_the_five_subtasks():
    from endonav.pef.patient_cache import read_patient_file

    pat = read_patient_file(STEVE)
    assert list(pat.regions) == ["A1", "A2L", "A2R", "A3L", "A3R"]
    conf = [{"vasculature": str(STEVE), "task": "A2L", "task_id": 1}]
    env = make_finetune_env(conf, "test", 0, 1, dataset=None, eval_steps=5, variants=0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (1, 18) and int(info["task_id"][0]) == 1
    assert len(env.env.targets.get(str(STEVE), "A2L", "test")) == 10  # as an unseen patient
    env.close()
