"""A node's folder name is a hash of what determines it, and of nothing else."""

import json
import shutil
import subprocess
import sys

from endonav.pef.experiment import experiment_from_dict
from endonav.pef.runner import run_nodes


def hashes(cfg) -> dict[tuple, str]:
    return {(n.method, n.layer, n.label): n.hash for n in experiment_from_dict(cfg).plan()}


def test_hashes_are_the_same_in_another_process(tiny_config):
    script = ("import json, sys; from endonav.pef.experiment import experiment_from_dict; "
              "print(json.dumps([n.hash for n in experiment_from_dict("
              "json.loads(sys.argv[1])).plan()]))")
    out = subprocess.run([sys.executable, "-c", script, json.dumps(tiny_config)],
                         capture_output=True, text=True, check=True, env={"PYTHONHASHSEED": "7"})
    assert json.loads(out.stdout) == list(hashes(tiny_config).values())


def test_changing_the_top_layer_changes_only_the_top_hash(tiny_config):
    before = hashes(tiny_config)
    tiny_config["methods"]["pef"]["layers"] = {"2": {"steps": 240}}
    after = hashes(tiny_config)
    changed = {k for k in before if before[k] != after[k]}
    assert changed == {("pef", 2, "vasculature=*, task=*")}


def test_a_base_hyperparameter_changes_every_hash(tiny_config):
    before = hashes(tiny_config)
    tiny_config["agents"]["tdmpc2"]["lr"] = 1e-3
    after = hashes(tiny_config)
    assert all(before[k] != after[k] for k in before)


def test_the_seed_changes_every_hash(tiny_config):
    before = hashes(tiny_config)
    tiny_config["experiment"]["seed"] = 4
    assert all(before[k] != v for k, v in hashes(tiny_config).items())


def test_adding_a_vasculature_keeps_the_other_base_nodes(tiny_config):
    before = hashes(tiny_config)
    tiny_config["pyramid"]["dimensions"][0]["values"].append("v2")
    after = hashes(tiny_config)
    for k, h in before.items():
        if k[1] == 0:
            assert after[k] == h  # same configuration, same seed, same hash
        else:
            assert after[k] != h  # the fused nodes now have a third parent


def test_a_changed_later_layer_retrains_only_that_layer(trained, tmp_path, tiny_config):
    _, src, _ = trained
    root = tmp_path / "run"
    shutil.copytree(src, root)
    tiny_config["methods"]["pef"]["layers"] = {"2": {"eval_episodes": 6}}
    exp = experiment_from_dict(tiny_config, path="tiny")
    res = run_nodes(exp, root, log=lambda s: None)
    top = [n for n in exp.plan() if n.final][0]
    assert res.trained == [top.hash] and len(res.skipped) == 6
