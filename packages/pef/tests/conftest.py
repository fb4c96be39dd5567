"""Shared fixtures: a tiny experiment on the stand-in environment (2 vasculatures x 2 tasks:
layers (4, 2, 1)), whose nodes train in about a second each on one CPU thread."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest

from endonav.pef.experiment import experiment_from_dict

TINY_TOML = Path(__file__).with_name("tiny.toml")
TINY = tomllib.loads(TINY_TOML.read_text())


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

