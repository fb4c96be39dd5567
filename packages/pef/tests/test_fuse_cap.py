"""A node whose parents' fused replay exceeds its agent's replay capacity (`buffer_size`, with
`keep_whole_fusion = false`) starts from a subsample of whole episodes of at most that capacity,
trains, and records in its metadata how much of the union it kept."""

import json

from endonav.agents.buffer import ReplayBuffer, read_manifest
from endonav.pef.experiment import experiment_from_dict
from endonav.pef.hashing import seed_from
from endonav.pef.node import NodeStore
from endonav.pef.runner import run_nodes

CAPACITY = 200  # base nodes keep their 160 transitions; two fused parents hold 320


def test_a_node_over_its_capacity_trains_on_a_capped_fusion_and_records_the_kept_fraction(
    tmp_path, tiny_config
):
    tiny_config["training"]["keep_whole_fusion"] = False
    tiny_config["agents"]["tdmpc2"]["buffer_size"] = CAPACITY
    exp = experiment_from_dict(tiny_config, path="tiny")
    run_nodes(exp, tmp_path, log=lambda s: None)
    store = NodeStore(tmp_path)
    plan = exp.plan()
    base = [n for n in plan if n.layer == 0]
    for n in base:
        meta = json.loads((store.path(n.hash) / "metadata.json").read_text())
        assert meta["fusion"] is None and meta["initial_transitions"] == 0
    layer1 = [n for n in plan if n.layer == 1]
    assert layer1
    for n in layer1:
        parents = n.spec["parents"]
        union = sum(read_manifest(store.path(p) / "buffer")["num_transitions"] for p in parents)
        assert union > CAPACITY
        meta = json.loads((store.path(n.hash) / "metadata.json").read_text())
        f = meta["fusion"]
        assert f["capped"] and f["capacity"] == CAPACITY and f["union_transitions"] == union
        assert f["seed"] == seed_from(n.hash, "fusion")
        # whole episodes of at most episode_length transitions, so the ring is nearly full
        ep_len = exp.training["episode_length"]
        assert CAPACITY - ep_len < f["kept_transitions"] <= CAPACITY
        assert f["kept_fraction"] == f["kept_transitions"] / union
        assert meta["initial_transitions"] == f["kept_transitions"]
        assert meta["env_steps"] >= exp.training["steps"]
        # the node's own buffer is the capped ring after training: full, never larger
        buf = ReplayBuffer.load(store.path(n.hash) / "buffer")
        assert buf.capacity == CAPACITY and buf.size == CAPACITY
    # layer 2 fuses the two layer-1 buffers (400 transitions): capped again
    top = [n for n in plan if n.layer == 2]
    meta = json.loads((store.path(top[0].hash) / "metadata.json").read_text())
    assert meta["fusion"]["union_transitions"] == 2 * CAPACITY
    assert meta["fusion"]["kept_fraction"] <= 0.5
