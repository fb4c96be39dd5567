"""Running a pyramid: what trains, what is kept, what is retrained."""

import json
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest

from endonav.agents.buffer import ReplayBuffer
from endonav.pef.experiment import experiment_from_dict
from endonav.pef.node import NodeStore
from endonav.pef.runner import RunError, run_nodes, status
from endonav.pef.stand_in import FAIL_ON, KILL_ON

QUIET = {"log": lambda s: None}


def done_markers(root):
    return {p.parent.name: p.read_bytes() for p in (root / "nodes").glob("*/DONE.json")}


def test_a_pyramid_trains_each_node_once_and_a_rerun_trains_none(trained):
    exp, root, res = trained
    assert len(res.trained) == 7 and not res.skipped  # layers (4, 2, 1)
    before = done_markers(root)
    again = run_nodes(exp, root, **QUIET)
    assert again.trained == [] and len(again.skipped) == 7
    assert done_markers(root) == before
    assert {r["status"] for r in status(exp, root, verify=True)} == {"done"}


def test_status_shows_a_node_in_training_with_its_progress(trained, tmp_path):
    exp, src, _ = trained
    root = tmp_path / "run"
    shutil.copytree(src, root)
    top = [n for n in exp.plan() if n.final][0]
    shutil.rmtree(root / "nodes" / top.hash)
    partial = root / "nodes" / f".{top.hash}.tmp-test"
    partial.mkdir()
    (partial / "progress.json").write_text(json.dumps(
        {"env_steps": 40, "pid": os.getpid(), "host": socket.gethostname(), "updated": 0}))
    rows = {r["hash"]: r for r in status(exp, root)}
    assert rows[top.hash]["status"] == "running"
    assert rows[top.hash]["progress"] == 40 / 160
    (partial / "progress.json").write_text(json.dumps(  # a dead process: pending again
        {"env_steps": 40, "pid": 2**22 + 12345, "host": socket.gethostname(), "updated": 0}))
    assert {r["hash"]: r for r in status(exp, root)}[top.hash]["status"] == "pending"


def test_a_node_folder_holds_checkpoint_buffer_eval_log_and_metadata(trained):
    exp, root, _ = trained
    top = [n for n in exp.plan() if n.final][0]
    base = root / "nodes" / top.hash
    for name in ("checkpoint/state.json", "checkpoint/tensors.safetensors",
                 "buffer/manifest.json", "eval_log.json", "metadata.json", "spec.json",
                 "DONE.json"):
        assert (base / name).is_file(), name
    log = json.loads((base / "eval_log.json").read_text())
    assert [r["env_steps"] for r in log] == [80, 160]  # every eval_interval, and at the end
    meta = json.loads((base / "metadata.json").read_text())
    assert meta["best_sr"] == max(r["sr"] for r in log)
    assert json.loads((base / "spec.json").read_text()) == top.spec


def test_a_fused_node_starts_from_every_transition_of_its_parents(trained):
    # eq. pef_layer_inputs: B~_k = multiset union of the parents' post-training buffers, and
    # the node's own post-training buffer adds its new transitions to that
    exp, root, _ = trained
    store = NodeStore(root)
    for node in exp.plan():
        if not node.parents:
            continue
        meta = json.loads((store.path(node.hash) / "metadata.json").read_text())
        parent_sizes = [json.loads((store.path(p) / "metadata.json").read_text())[
            "final_transitions"] for p in node.parents]
        assert meta["initial_transitions"] == sum(parent_sizes)
        buf = ReplayBuffer.load(store.path(node.hash) / "buffer")
        assert len(buf) == meta["initial_transitions"] + meta["env_steps"]
        serials = set(zip(buf.column("source").tolist(), buf.column("serial").tolist(),
                          strict=True))
        assert len(serials) == len(buf)  # each transition exactly once


def test_a_corrupted_checkpoint_is_retrained_and_its_descendants_follow(trained, tmp_path):
    exp, src, _ = trained
    root = tmp_path / "run"
    shutil.copytree(src, root)
    base = [n for n in exp.plan() if n.layer == 0][1]
    f = root / "nodes" / base.hash / "checkpoint" / "tensors.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    rows = {r["hash"]: r for r in status(exp, root, verify=True)}
    assert rows[base.hash]["status"] == "corrupt"
    res = run_nodes(exp, root, **QUIET)
    layer1 = [n for n in exp.plan() if base.hash in n.parents]
    top = [n for n in exp.plan() if n.final]
    # the corrupt node, then its layer-1 child and the generalist (stale: a parent changed)
    assert set(res.trained) == {base.hash, layer1[0].hash, top[0].hash}
    assert NodeStore(root).verify(base.hash) is None


def test_a_corrupted_buffer_is_never_fused(trained, tmp_path):
    exp, src, _ = trained
    root = tmp_path / "run"
    shutil.copytree(src, root)
    base = [n for n in exp.plan() if n.layer == 0][0]
    chunk = sorted((root / "nodes" / base.hash / "buffer").glob("obs-*.npy"))[0]
    arr = np.load(chunk)
    arr[0, 0] += 1.0
    np.save(chunk, arr)
    res = run_nodes(exp, root, **QUIET)
    assert base.hash in res.trained
    assert res.trained.index(base.hash) == 0  # retrained before anything fused it


def test_a_failing_node_keeps_its_finished_siblings_and_a_rerun_trains_only_the_rest(
        tmp_path, monkeypatch, tiny_config):
    exp = experiment_from_dict(tiny_config, path="tiny")
    root = tmp_path / "run"
    monkeypatch.setenv(FAIL_ON, "v1/A1")
    with pytest.raises(RunError, match="1 node"):
        run_nodes(exp, root, **QUIET)
    finished = done_markers(root)
    # the other three base nodes, and the A2L specialist, whose parents were both fine
    a2l = [n for n in exp.plan() if n.layer == 1 and n.label.endswith("A2L")][0]
    assert len(finished) == 4 and a2l.hash in finished
    monkeypatch.delenv(FAIL_ON)
    res = run_nodes(exp, root, **QUIET)
    assert not set(res.trained) & set(finished)
    assert len(res.trained) == 3  # the failed base node, the A1 specialist, the generalist
    assert {k: v for k, v in done_markers(root).items() if k in finished} == finished


def test_kill_9_mid_layer_then_rerun_retrains_no_finished_node(tmp_path, tiny_config):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(tiny_config))
    root = tmp_path / "run"
    script = ("import json, sys; from endonav.pef.experiment import experiment_from_dict; "
              "from endonav.pef.runner import run_nodes; "
              "exp = experiment_from_dict(json.load(open(sys.argv[1])), path='tiny'); "
              "run_nodes(exp, sys.argv[2])")
    env = {**os.environ, KILL_ON: "v1/A2L"}  # the fourth base node kills its own process
    proc = subprocess.run([sys.executable, "-c", script, str(cfg), str(root)], env=env,
                          capture_output=True, timeout=300)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    finished = done_markers(root)
    assert len(finished) == 3
    assert list((root / "nodes").glob(".*.tmp-*"))  # the killed node left a partial folder
    exp = experiment_from_dict(tiny_config, path="tiny")
    st = {r["hash"]: r["status"] for r in status(exp, root)}
    assert sorted(st.values()).count("done") == 3 and "running" not in st.values()
    res = run_nodes(exp, root, **QUIET)
    assert not set(res.trained) & set(finished) and len(res.trained) == 4
    assert {k: v for k, v in done_markers(root).items() if k in finished} == finished
    assert not list((root / "nodes").glob(".*.tmp-*"))
