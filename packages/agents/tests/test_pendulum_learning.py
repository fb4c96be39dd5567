"""Slow learning check (issue 5): each algorithm reaches a mean return above -200 over 10
evaluation episodes of Pendulum-v1 within 20,000 environment steps. Excluded from CI's default
run (`-m "not slow"`); tools/agents_pendulum_check.py runs it for several seeds."""

import pytest

from endonav.agents.train import main

SMALL_TDMPC2 = ["enc_dim=64", "mlp_dim=128", "latent_dim=64", "batch_size=256", "lstm_dim=0"]


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["sac", "tdmpc2"])
def test_pendulum_is_solved_within_20k_steps(tmp_path, algo):
    sets = SMALL_TDMPC2 if algo == "tdmpc2" else []
    argv = [
        "--algo",
        algo,
        "--env",
        "Pendulum-v1",
        "--steps",
        "20000",
        "--seed",
        "0",
        "--out",
        str(tmp_path),
        "--eval-every",
        "2000",
        "--eval-episodes",
        "10",
        "--stop-at-return",
        "-200",
    ]
    for kv in [*sets, "buffer_size=100000"]:
        argv += ["--set", kv]
    summary = main(argv)
    assert summary["best_eval_return"] > -200, summary
