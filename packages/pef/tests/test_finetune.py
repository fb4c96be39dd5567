"""Fine-tuning a copy of the generalist on one vasculature (paper section "Fine-tuning")."""

import json
import shutil

import pytest

from endonav.agents.checkpoint import load_state
from endonav.pef import agent as agents
from endonav.pef.envs import make_env
from endonav.pef.experiment import experiment_from_dict
from endonav.pef.finetune import finetune, finetune_configurations
from endonav.pef.hashing import sha256_file
from endonav.pef.runner import final_node
from endonav.pef.training import evaluate_now

QUIET = {"log": lambda s: None}


@pytest.fixture
def run(trained, tmp_path, tiny_config):
    _, src, _ = trained
    root = tmp_path / "run"
    shutil.copytree(src, root)
    return experiment_from_dict(tiny_config, path="tiny"), root


def test_sides_pick_the_papers_subtasks(tiny_config):
    tiny_config["pyramid"]["dimensions"][1]["values"] = ["A1", "A2L", "A2R", "A3L", "A3R"]
    exp = experiment_from_dict(tiny_config, path="tiny")
    left = finetune_configurations(exp, "patient_x", "left")
    assert [c["task"] for c in left] == ["A1", "A2L", "A3L"]
    assert [c["task_id"] for c in left] == [0, 1, 3]  # the generalist's task ids
    right = finetune_configurations(exp, "patient_x", "right")
    assert [c["task"] for c in right] == ["A1", "A2R", "A3R"]
    assert {c["vasculature"] for c in right} == {"patient_x"}
    assert len(finetune_configurations(exp, "patient_x")) == 5


def test_fine_tuning_starts_from_the_generalist_and_logs_sr_against_steps(run):
    exp, root = run
    gen = root / "nodes" / final_node(exp, "pef").hash / "checkpoint"
    before = {f.name: sha256_file(f) for f in gen.iterdir()}
    out = finetune(exp, root, "v7", side="left", steps=40, eval_interval=20, eval_episodes=4,
                   **QUIET)
    log = json.loads((out / "eval_log.json").read_text())
    assert [r["env_steps"] for r in log] == [0, 20, 40]
    assert set(log[0]["per_task"]) == {"A1", "A2L"}
    for f in ("sr_vs_steps.png", "sr_heatmap.png", "checkpoint/state.json",
              "final_checkpoint/state.json", "metadata.json", "DONE.json"):
        assert (out / f).is_file(), f
    # step 0 is the generalist itself on the new vasculature: same SR as evaluating it directly
    spec = json.loads((out / "spec.json").read_text())
    agent, _ = agents.load_checkpoint(gen)
    env = make_env(spec["env"]["factory"], spec["configurations"], "test", spec["seed"] + 1,
                   spec["eval_num_envs"], spec["env"]["kwargs"])
    assert evaluate_now(agent, env, 4, spec["seed"] + 7919)["sr"] == log[0]["sr"]
    # the generalist is untouched (a copy was trained), the fine-tuned weights moved
    assert {f.name: sha256_file(f) for f in gen.iterdir()} == before
    w0 = load_state(gen)["agent"]["model"]
    w1 = load_state(out / "final_checkpoint")["agent"]["model"]
    assert any(not (w0[k] == w1[k]).all() for k in w0)
    done = (out / "DONE.json").read_bytes()
    again = finetune(exp, root, "v7", side="left", steps=40, eval_interval=20, eval_episodes=4,
                     **QUIET)
    assert again == out and (out / "DONE.json").read_bytes() == done  # cached, not retrained


def test_a_minutes_budget_stops_training_early(run):
    exp, root = run
    out = finetune(exp, root, "v8", steps=10_000, minutes=0.02, eval_interval=5_000,
                   eval_episodes=2, **QUIET)
    meta = json.loads((out / "metadata.json").read_text())
    log = json.loads((out / "eval_log.json").read_text())
    assert 0 < meta["env_steps"] < 10_000
    assert log[-1]["env_steps"] == meta["env_steps"]  # evaluated where the clock stopped it
