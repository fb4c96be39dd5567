"""tools/bench/pef_scaling.py relies on a subset of the vasculatures giving the same base nodes
(same hashes, so the same seeds) as the full experiment, and on its result digests telling
different node results apart."""

import importlib.util
from pathlib import Path

from endonav.pef.experiment import experiment_from_dict

BENCH = Path(__file__).resolve().parents[3] / "tools" / "bench" / "pef_scaling.py"


def _bench():
    spec = importlib.util.spec_from_file_location("pef_scaling", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_subset_keeps_the_base_nodes(tiny_config):
    bench = _bench()
    full = experiment_from_dict(tiny_config)
    part = experiment_from_dict(bench.subset(tiny_config, 1, None))
    base_full = {n.hash for n in full.plan() if n.layer == 0}
    base_part = {n.hash for n in part.plan() if n.layer == 0}
    assert len(base_part) == 2 and base_part < base_full
    # fewer tasks change the agent's task count, hence every hash
    fewer = experiment_from_dict(bench.subset(tiny_config, None, 1))
    assert not {n.hash for n in fewer.plan()} & {n.hash for n in full.plan()}


def test_result_digests_tell_nodes_apart(trained):
    bench = _bench()
    exp, root, _ = trained
    base = [n for n in exp.plan() if n.layer == 0]
    a = bench.result_digest(root / "nodes" / base[0].hash)
    b = bench.result_digest(root / "nodes" / base[1].hash)
    assert a == bench.result_digest(root / "nodes" / base[0].hash)  # deterministic
    assert a["checkpoint"] != b["checkpoint"] and a["buffer"] != b["buffer"]
    ref = {"digests": {base[0].hash: a, base[1].hash: b}}
    other = {"digests": {base[0].hash: a, base[1].hash: dict(b, buffer="0" * 16)}}
    c = bench.compare(ref, other)
    assert c["equal_nodes"] == 1 and c["nodes"] == 2
    assert list(c["differences"][base[1].hash]) == ["buffer"]
