"""Resuming inside a node: a node cut between segment checkpoints continues from the last one and
ends exactly as the uninterrupted training does; a checkpoint that does not match is refused."""

import json
import shutil

import numpy as np
import pytest
import torch

from endonav.agents.buffer import ReplayBuffer
from endonav.agents.checkpoint import load_state
from endonav.pef import node as node_mod
from endonav.pef.experiment import ExperimentError, experiment_from_dict
from endonav.pef.node import NodeFileError, NodeStore, train_node
from endonav.pef.runner import RunError, job_for, run_nodes, status

QUIET = {"log": lambda s: None}
SEGMENT = 30  # env steps per segment: 15 control steps of 2 envs, so segments cut episodes
_REAL_SAVE = node_mod._save_partial


class Cut(Exception):
    """Stands for the process being stopped (a kill, the end of a device call)."""


def resumable(cfg, interval=SEGMENT):
    cfg["training"]["checkpoint_interval"] = interval
    return experiment_from_dict(cfg, path="tiny")


def cut_after(monkeypatch, checkpoints: int, only: str | None = None):
    """Make a training stop when it would write checkpoint number `checkpoints + 1`: the work
    since checkpoint `checkpoints` is lost, as in a kill mid-segment."""
    real, calls = node_mod._save_partial, {}

    def save(part, spec, h, *args, **kw):
        if only is None or h == only:
            calls[h] = calls.get(h, 0) + 1
            if calls[h] > checkpoints:
                raise Cut(f"stopped in segment {calls[h]}")
        return real(part, spec, h, *args, **kw)

    monkeypatch.setattr(node_mod, "_save_partial", save)


def capture_loops(monkeypatch) -> list:
    """Record the training loop of each node trained (to read its final agent)."""
    loops, real = [], node_mod.make_loop

    def make(*args, **kw):
        loops.append(real(*args, **kw))
        return loops[-1]

    monkeypatch.setattr(node_mod, "make_loop", make)
    return loops


def flat(tree, prefix=""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from flat(v, f"{prefix}/{k}")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from flat(v, f"{prefix}/{i}")
    else:
        yield prefix, tree


def assert_same_tree(a, b):
    a, b = dict(flat(a)), dict(flat(b))
    assert a.keys() == b.keys()
    for k in a:
        if torch.is_tensor(a[k]):
            assert torch.equal(a[k].cpu(), b[k].cpu()), k
        else:
            assert a[k] == b[k], k


def without_clock(log):
    return [{k: v for k, v in r.items() if k != "train_s"} for r in log]


def test_a_fused_node_cut_mid_segment_resumes_to_the_uninterrupted_result(
        tmp_path, monkeypatch, tiny_config):
    exp = resumable(tiny_config)
    plan = exp.plan()
    child = [n for n in plan if n.layer == 1][0]
    parents = [n for n in plan if n.hash in child.parents]
    straight, cut = tmp_path / "straight", tmp_path / "cut"
    loops = capture_loops(monkeypatch)
    for p in parents:
        train_node(job_for(exp, p, straight))
    shutil.copytree(straight, cut)
    train_node(job_for(exp, child, straight))
    final_straight = loops[-1].agent.state_dict()

    cut_after(monkeypatch, 2)  # checkpoints at 30 and 60 env steps, stopped before the one at 90
    with pytest.raises(Cut):
        train_node(job_for(exp, child, cut))
    store = NodeStore(cut)
    part = store.partial_path(child.hash)
    assert json.loads((part / "PARTIAL.json").read_text())["env_steps"] == 2 * SEGMENT
    assert not store.path(child.hash).exists() and not list(store.nodes.glob(".*.tmp-*"))
    assert store.state(child.hash, child.parents).reason == "resumes at 60 of 160 env steps"
    monkeypatch.setattr(node_mod, "_save_partial", _REAL_SAVE)  # the next run is not cut
    summary = train_node(job_for(exp, child, cut))
    assert summary["trained"] and summary["resumed_at"] == [2 * SEGMENT]
    assert not part.exists()  # removed once the node is done
    assert store.verify(child.hash) is None

    a, b = NodeStore(straight).path(child.hash), store.path(child.hash)
    assert_same_tree(final_straight, loops[-1].agent.state_dict())  # agent and optimisers
    assert_same_tree(load_state(a / "checkpoint"), load_state(b / "checkpoint"))  # best SR
    log_a = json.loads((a / "eval_log.json").read_text())
    assert [r["env_steps"] for r in log_a] == [80, 160]
    assert without_clock(log_a) == without_clock(json.loads((b / "eval_log.json").read_text()))
    buf_a, buf_b = ReplayBuffer.load(a / "buffer"), ReplayBuffer.load(b / "buffer")
    assert len(buf_a) == len(buf_b) > 160  # the parents' transitions and the node's own
    for k in buf_a.data:
        assert np.array_equal(buf_a.column(k), buf_b.column(k)), k
    meta_a, meta_b = (json.loads((d / "metadata.json").read_text()) for d in (a, b))
    assert (meta_a["env_steps"], meta_a["updates"]) == (meta_b["env_steps"], meta_b["updates"])


def test_the_runner_keeps_a_cut_nodes_checkpoint_and_a_rerun_resumes_it(
        tmp_path, monkeypatch, tiny_config):
    tiny_config["pyramid"]["dimensions"][1]["values"] = ["A1"]  # layers (2, 1, 1)
    exp = resumable(tiny_config)
    base = [n for n in exp.plan() if n.layer == 0][1]
    root = tmp_path / "run"
    cut_after(monkeypatch, 4, only=base.hash)
    with pytest.raises(RunError, match="1 node"):
        run_nodes(exp, root, **QUIET)
    store = NodeStore(root)
    assert store.partial_path(base.hash).is_dir()
    row = {r["hash"]: r for r in status(exp, root)}[base.hash]
    assert row["status"] == "pending" and row["progress"] == 4 * SEGMENT / 160
    monkeypatch.setattr(node_mod, "_save_partial", _REAL_SAVE)
    res = run_nodes(exp, root, **QUIET)
    assert res.trained[0] == base.hash and len(res.trained) == 3  # it, its child, the top
    meta = json.loads((store.path(base.hash) / "metadata.json").read_text())
    assert meta["resumed_at"] == [4 * SEGMENT]
    assert not list(store.nodes.glob(".*partial*"))


def cut_base_node(tmp_path, monkeypatch, tiny_config):
    exp = resumable(tiny_config)
    node = [n for n in exp.plan() if n.layer == 0][0]
    root = tmp_path / "run"
    cut_after(monkeypatch, 1)
    with pytest.raises(Cut):
        train_node(job_for(exp, node, root))
    monkeypatch.setattr(node_mod, "_save_partial", _REAL_SAVE)
    return exp, node, root, NodeStore(root).partial_path(node.hash)


def test_a_partial_checkpoint_of_another_spec_is_refused_naming_its_folder(
        tmp_path, monkeypatch, tiny_config):
    exp, node, root, part = cut_base_node(tmp_path, monkeypatch, tiny_config)
    spec = json.loads((part / "spec.json").read_text())
    spec["seed"] += 1
    (part / "spec.json").write_text(json.dumps(spec))
    before = sorted(p.name for p in part.rglob("*"))
    with pytest.raises(NodeFileError, match=rf"{part}: holds a training of another spec "
                                            r"\(differs in seed\); delete"):
        train_node(job_for(exp, node, root))
    assert sorted(p.name for p in part.rglob("*")) == before  # not overwritten
    assert not NodeStore(root).path(node.hash).exists()


def test_a_corrupted_partial_checkpoint_is_refused_naming_its_folder_and_file(
        tmp_path, monkeypatch, tiny_config):
    exp, node, root, part = cut_base_node(tmp_path, monkeypatch, tiny_config)
    f = part / "state" / "tensors.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(NodeFileError, match=rf"{part}: state/tensors.safetensors fails its "
                                            "sha256 checksum"):
        train_node(job_for(exp, node, root))
    assert f.read_bytes() == bytes(data)


def test_a_partial_checkpoint_from_retrained_parents_is_moved_aside(
        tmp_path, monkeypatch, tiny_config, capfd):
    exp, node, root, part = cut_base_node(tmp_path, monkeypatch, tiny_config)
    mark = json.loads((part / "PARTIAL.json").read_text())
    mark["parents"] = {"0123456789abcdef": "an output digest no parent has now"}
    (part / "PARTIAL.json").write_text(json.dumps(mark))
    summary = train_node(job_for(exp, node, root))
    assert summary["trained"] and summary["resumed_at"] == []  # from its start
    aside = list(NodeStore(root).nodes.glob(f".{node.hash}.partial.stale-*"))
    assert len(aside) == 1 and (aside[0] / "buffer" / "manifest.json").is_file()
    assert f"moved it to {aside[0]}" in capfd.readouterr().err


def test_a_kill_while_the_checkpoint_is_replaced_keeps_the_previous_one(
        tmp_path, monkeypatch, tiny_config):
    exp, node, root, part = cut_base_node(tmp_path, monkeypatch, tiny_config)
    old = part.parent / f".{part.name}.old-12345678"  # moved aside, the new one not yet in
    part.rename(old)
    (part.parent / f".{part.name}.tmp-87654321").mkdir()
    NodeStore(root).clean_partials(node.hash)
    assert (part / "PARTIAL.json").is_file() and not old.exists()
    assert not list(part.parent.glob(f".{part.name}.tmp-*"))


# --- the settings ------------------------------------------------------------------------------
@pytest.mark.parametrize("key, value, what", [
    ("checkpoint_interval", -30, "must be >= 0"),
    ("checkpoint_interval", 2.5, "must be an integer"),
    ("checkpoint_interval", True, "must be an integer"),
    ("utd", 0, "must be > 0"),
    ("utd", "fast", "must be a number"),
    ("num_envs", 0, "must be >= 1"),
])
def test_bad_training_settings_are_named(tiny_config, key, value, what):
    tiny_config["training"][key] = value
    with pytest.raises(ExperimentError, match=rf"tiny: training setting of method 'pef', "
                                              rf"layer 0 '{key}' = .*: {what}"):
        experiment_from_dict(tiny_config, path="tiny")


def test_a_layers_bad_setting_names_the_layer(tiny_config):
    tiny_config["methods"]["pef"]["layers"] = {"1": {"checkpoint_interval": -1}}
    with pytest.raises(ExperimentError, match="layer 1 'checkpoint_interval' = -1"):
        experiment_from_dict(tiny_config, path="tiny").plan()


def test_the_resumable_settings_enter_the_hash_only_when_set(tiny_config):
    # the hash of the tiny base node in a config that does not set them
    plain = experiment_from_dict(tiny_config, path="tiny").plan()
    assert plain[0].hash == "ebb19882787dbda7"
    assert "checkpoint_interval" not in plain[0].spec["training"]
    tiny_config["training"].update(checkpoint_interval=0)
    assert [n.hash for n in experiment_from_dict(tiny_config).plan()] == [n.hash for n in plain]
    # segments reset the environments with their own seeds: another result, another hash
    segmented = resumable(tiny_config).plan()
    assert all(a.hash != b.hash for a, b in zip(plain, segmented, strict=True))
    assert segmented[0].spec["training"]["checkpoint_interval"] == SEGMENT


def test_utd_num_envs_and_checkpoint_interval_reach_the_loop(tmp_path, monkeypatch, tiny_config):
    tiny_config["training"].update(utd=0.25, num_envs=4, checkpoint_interval=40)
    exp = experiment_from_dict(tiny_config, path="tiny")
    loops = capture_loops(monkeypatch)
    train_node(job_for(exp, exp.plan()[0], tmp_path / "run"))
    s = loops[0].s
    assert (s.utd, s.checkpoint_interval, loops[0].env.num_envs) == (0.25, 40, 4)
    assert s.pretrain_updates == 4  # pretrain_updates is set in the tiny config
    assert loops[0].state.segment == 3  # 160 steps in segments of 40: 0, 1, 2, 3
