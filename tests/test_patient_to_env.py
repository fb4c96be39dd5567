"""Across packages: a dataset written by vessel_builder drives devicesim's navigation env."""

import json

import numpy as np
import pytest
import torch

from endonav.devicesim.env import dataset_env
from endonav.vessel_builder.dataset import Dataset, build_dataset


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "ds"
    build_dataset(root, patients=2, seed=3, workers=1, segments_per_circle=8)
    return root


def test_a_built_dataset_runs_in_the_navigation_env(built):
    ds = Dataset.open(built)
    train = ds.split("Train10-Test0", "train")
    env = dataset_env(str(built), "Train10-Test0", "train", num_envs=2, seed=0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 18)
    assert torch.all(obs.abs() <= 1.0)
    # the env holds exactly the patients of the split it was asked for
    assert [p.id for p in env.patients] == train
    assert set(np.asarray(info["patient"]).tolist()) <= set(range(len(train)))
    start = info["distance"].clone()
    for _ in range(3):
        action = torch.zeros((2, 4))
        action[:, 0] = 1.0  # push the wire at 40 mm/s
        obs, reward, terminated, truncated, info = env.step(action)
    assert torch.all(torch.isfinite(obs)) and torch.all(torch.isfinite(reward))
    # the time penalty and the pathlength term are the only rewards before success
    assert torch.all(reward < 1.0)
    assert info["distance"].shape == start.shape


def test_the_evaluate_command_runs_only_the_asked_subtasks_with_the_asked_solver(built, tmp_path):
    """`python -m endonav.devicesim.evaluate --tasks A1 A3L --solver substeps=4`: the table
    and its JSON hold exactly those subtasks, the JSON records the solver that ran, and a
    SolverConfig field that does not exist is refused by name."""
    from endonav.devicesim.evaluate import main

    out = tmp_path / "eval.json"
    assert main(["--dataset", str(built), "--split", "train", "--policy", "random",
                 "--episodes", "1", "--num-envs", "2", "--max-steps", "3", "--tasks", "A1",
                 "A3L", "--solver", "substeps=4", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["_run"]["tasks"]) == {"A1", "A3L"}
    assert doc["_run"]["solver"]["substeps"] == 4 and doc["_run"]["substeps"] == 4
    assert [r["task"] for r in doc["_run"]["episodes"]] == ["A1", "A3L"]
    with pytest.raises(SystemExit):
        main(["--dataset", str(built), "--solver", "beta=1"])
