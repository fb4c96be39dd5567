"""The command line: dry run, run (resuming), status, evaluate and report."""

import shutil
from pathlib import Path

from endonav.pef.cli import main
from endonav.pef.experiment import load_experiment, shipped_configs

TINY_TOML = Path(__file__).with_name("tiny.toml")


def test_the_shipped_configs_load_and_have_the_papers_shapes():
    assert {"demo", "demo_nav", "train10_test0", "train30_test10"} <= set(shipped_configs())
    t10, t30 = load_experiment("train10_test0"), load_experiment("train30_test10")
    assert t10.pyramid.layer_sizes() == (50, 5, 1)
    assert t30.pyramid.layer_sizes() == (150, 5, 1)
    for exp in (t10, t30):
        node = [n for n in exp.plan() if n.method == "pef"][0]
        tr = node.spec["training"]
        assert (tr["steps"], tr["eval_interval"], tr["eval_episodes"]) == (1_000_000, 250_000, 50)
        assert node.spec["agent"]["config"]["buffer_size"] == 10_000_000
        assert node.spec["agent"]["config"]["batch_size"] == 1024
    assert len(load_experiment("demo").test_pyramid().base_configurations()) > 0
    nav = load_experiment("demo_nav")  # placeholders until its dataset is built
    assert nav.env_factory == "endonav.devicesim.env:make_env"
    assert nav.pyramid.layer_sizes() == (9, 3, 1)
    assert len(nav.test_pyramid().dimensions[0].values) == 1


def test_dry_run_prints_the_graph_the_total_steps_and_the_projected_time(capsys):
    assert main(["run", "train10_test0", "--dry-run", "--throughput", "100", "--workers", "8",
                 "--root", "/nonexistent/pef-root"]) == 0
    out = capsys.readouterr().out
    assert "layer sizes (50, 5, 1), 56 nodes" in out
    # 56 PEF nodes and the two baselines (Table I), 1e6 steps each
    assert "58 nodes, 5.8e+07 environment steps" in out
    assert "projected: 161.11 h on one worker" in out  # 5.8e7 / 100 / 3600


def test_run_status_and_report_from_the_command_line(trained, tmp_path, capsys):
    _, src, _ = trained
    root = tmp_path / "run"
    shutil.copytree(src, root)
    cfg = tmp_path / "tiny2.toml"
    cfg.write_text(TINY_TOML.read_text() + '\n[methods.sac]\nkind = "direct"\nagent = "sac"\n'
                   'label = "SAC"\n')
    assert main(["run", str(cfg), "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "nodes: 1 trained, 7 already done" in out  # only the new SAC baseline trains
    assert "| Task | PEF | SAC |" in out  # the report's SR table is printed
    for f in ("report.md", "report.tex", "provenance.json", "figures/sr_per_task.png",
              "figures/training_curves.png"):
        assert (root / "report" / f).is_file(), f
    assert (root / "report" / "figures" / "sr_per_task.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["status", str(cfg), "--root", str(root)]) == 0
    assert "8 done, 0 running, 0 pending" in capsys.readouterr().out
    assert main(["finetune", str(cfg), "--root", str(root), "--vasculature", "v5", "--side",
                 "right", "--steps", "20", "--eval-interval", "10", "--eval-episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "| steps | SR (%) | A1 |" in out  # right side: A1 and A2R; this pyramid has A1 only
    assert "| 0 |" in out and "| 20 |" in out
