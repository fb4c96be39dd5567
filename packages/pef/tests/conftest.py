"""Shared fixtures: a tiny experiment on the stand-in environment (2 vasculatures x 2 tasks:
layers (4, 2, 1)), whose nodes train in about a second each on one CPU thread."""

from __future__ import annotations

import copy

import pytest
from endonav.pef.experiment import experiment_from_dict

TINY = {
    "experiment": {"name": "tiny", "seed": 3},
    "env": {"factory": "endonav.pef.stand_in:make_env",
            "kwargs": {"train_steps": 20, "eval_steps": 25}},
    "pyramid": {"task_dimension": "task", "dimensions": [
        {"name": "vasculature", "values": ["v0", "v1"]},
        {"name": "task", "values": ["A1", "A2L"]}]},
    "training": {"steps": 160, "eval_interval": 80, "eval_episodes": 4, "num_envs": 2,
                 "eval_num_envs": 2, "episode_length": 20, "pretrain_updates": 4},
    "agents": {"tdmpc2": {"enc_dim": 16, "mlp_dim": 16, "latent_dim": 16, "num_q": 2,
                          "num_bins": 11, "task_dim": 4, "lstm_dim": 4, "lstm_window": 3,
                          "batch_size": 16, "num_samples": 16, "num_elites": 4,
                          "num_pi_trajs": 2, "iterations": 1, "seed_steps": 40, "utd": 0.1},
               "sac": {"hidden_dims": [16], "lstm_dim": 4, "lstm_window": 3,
                       "batch_size": 16, "learning_starts": 40, "utd": 0.1}},
    "methods": {"pef": {"kind": "pyramid", "agent": "tdmpc2", "label": "PEF"}},
    "evaluation": {"episodes": 6, "split": "test", "num_envs": 2},
}


@pytest.fixture
def tiny_config():
    """A fresh copy of the tiny experiment's config dict (tests may edit it)."""
    return copy.deepcopy(TINY)


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    """The tiny pyramid trained once with the local executor: (experiment, root, RunResult)."""
    from endonav.pef.runner import run_nodes

    exp = experiment_from_dict(copy.deepcopy(TINY), path="tiny")
    root = tmp_path_factory.mktemp("tiny-local")
    res = run_nodes(exp, root, log=lambda s: None)
    return exp, root, res

