"""The Ray executor (a local Ray on the CPU) gives the same node results as the local one."""

import json

import numpy as np
import pytest

from endonav.agents.buffer import ReplayBuffer
from endonav.agents.checkpoint import load_state
from endonav.pef.executors import RayExecutor
from endonav.pef.experiment import experiment_from_dict
from endonav.pef.runner import run_nodes


def _tensors(tree, prefix=""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _tensors(v, f"{prefix}/{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _tensors(v, f"{prefix}/{i}")
    else:
        yield prefix, tree


def _strip(log):
    return [{k: v for k, v in r.items() if k != "train_s"} for r in log]


@pytest.fixture
def ray_executor():
    ex = RayExecutor(num_cpus=2, gpus_per_node=0, cpus_per_node=1,
                     init_kwargs={"object_store_memory": 80 * 1024 * 1024})
    try:
        yield ex
    finally:
        ex.close()


def test_ray_nodes_equal_local_nodes(trained, tmp_path, tiny_config, ray_executor):
    _, local_root, _ = trained
    exp = experiment_from_dict(tiny_config, path="tiny")
    root = tmp_path / "ray"
    res = run_nodes(exp, root, executor=ray_executor, log=lambda s: None)
    assert len(res.trained) == 7
    for node in exp.plan():
        a, b = local_root / "nodes" / node.hash, root / "nodes" / node.hash
        assert _strip(json.loads((a / "eval_log.json").read_text())) == _strip(
            json.loads((b / "eval_log.json").read_text())), node.label
        ta, tb = dict(_tensors(load_state(a / "checkpoint"))), dict(_tensors(load_state(
            b / "checkpoint")))
        assert ta.keys() == tb.keys()
        for k in ta:
            if hasattr(ta[k], "shape"):
                assert np.array_equal(ta[k].numpy(), tb[k].numpy()), (node.label, k)
            else:
                assert ta[k] == tb[k], (node.label, k)
        ba, bb = ReplayBuffer.load(a / "buffer"), ReplayBuffer.load(b / "buffer")
        for field in ("obs", "action", "reward", "next_obs", "terminated", "task_id", "serial"):
            assert np.array_equal(ba.column(field), bb.column(field)), (node.label, field)


def test_on_ray_a_failed_node_blocks_only_its_descendants(tmp_path, tiny_config, monkeypatch):
    from endonav.pef.node import NodeStore
    from endonav.pef.runner import RunError
    from endonav.pef.stand_in import FAIL_ON

    monkeypatch.setenv(FAIL_ON, "v1/A1")  # set before Ray starts: its workers inherit it
    ex = RayExecutor(num_cpus=2, gpus_per_node=0, cpus_per_node=1,
                     init_kwargs={"object_store_memory": 80 * 1024 * 1024})
    exp = experiment_from_dict(tiny_config, path="tiny")
    try:
        with pytest.raises(RunError, match=r"1 node\(s\) failed \(2 blocked"):
            run_nodes(exp, tmp_path / "ray", executor=ex, log=lambda s: None)
    finally:
        ex.close()
    done = {p.parent.name for p in NodeStore(tmp_path / "ray").nodes.glob("*/DONE.json")}
    a2l = [n for n in exp.plan() if n.layer == 1 and n.label.endswith("A2L")][0]
    assert len(done) == 4 and a2l.hash in done  # the A2L branch finished regardless
