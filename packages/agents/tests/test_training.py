"""Training runs end to end, checkpoints carry no pickles, and a resumed run is bit-identical."""

import csv
import json

import numpy as np
import pytest
import torch

from endonav.agents.buffer import fuse
from endonav.agents.checkpoint import CheckpointError, load_state, save_state
from endonav.agents.train import Trainer, main

from .conftest import tiny_sac, tiny_tdmpc2

ENV = {"max_episode_steps": 20}


def flat(tree, prefix=""):
    if isinstance(tree, torch.Tensor):
        yield prefix, tree
    elif isinstance(tree, dict):
        for k, v in tree.items():
            yield from flat(v, f"{prefix}/{k}")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from flat(v, f"{prefix}/{i}")
    else:
        yield prefix, tree


def test_state_files_round_trip_nested_optimiser_state(tmp_path):
    p = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(p.parameters())
    p(torch.ones(1, 3)).sum().backward()
    opt.step()
    tree = {
        "optim": opt.state_dict(),
        "rng": torch.get_rng_state(),
        "n": 3,
        "name": "x",
        "nested": [1.5, None, {"deep": torch.arange(4)}],
    }
    save_state(tmp_path / "s", tree)
    back = load_state(tmp_path / "s")
    assert dict(flat(back)).keys() == dict(flat(tree)).keys()
    for (k, a), (_, b) in zip(flat(tree), flat(back), strict=True):
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, k
    opt2 = torch.optim.Adam(torch.nn.Linear(3, 2).parameters())
    opt2.load_state_dict(back["optim"])  # int-keyed optimiser state survives
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [
        "state.json",
        "tensors.safetensors",
    ]
    (tmp_path / "s" / "state.json").write_text("[")
    with pytest.raises(CheckpointError, match=r"state\.json"):
        load_state(tmp_path / "s")


@pytest.mark.parametrize("algo", ["tdmpc2", "sac"])
def test_resumed_training_is_bit_identical(tmp_path, algo):
    cfg = tiny_tdmpc2() if algo == "tdmpc2" else tiny_sac()

    def trainer(out):
        return Trainer(
            algo,
            "Pendulum-v1",
            seed=3,
            out=out,
            num_envs=2,
            cfg=cfg,
            eval_every=40,
            eval_episodes=2,
            log=lambda *a: None,
            env_kwargs=ENV,
            checkpoint_every=30,  # segments end mid-episode (episodes are 20 steps)
        )

    straight = trainer(tmp_path / "a")
    straight.run(120)
    first_half = trainer(tmp_path / "b")
    first_half.run(90)  # the process "stops" after its third checkpoint
    resumed = trainer(tmp_path / "b")
    resumed.load_checkpoint(tmp_path / "b" / "checkpoint")
    resumed.run(120)
    assert resumed.agent.num_updates == straight.agent.num_updates > 50
    a, b = dict(flat(straight.agent.state_dict())), dict(flat(resumed.agent.state_dict()))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else a[k] == b[k], k
    for k in straight.buffer.data:
        assert np.array_equal(straight.buffer.column(k), resumed.buffer.column(k)), k
    assert straight.curve == resumed.curve


def test_checkpoint_of_another_run_is_refused(tmp_path):
    t = Trainer(
        "sac",
        "Pendulum-v1",
        0,
        tmp_path,
        cfg=tiny_sac(),
        eval_episodes=1,
        log=lambda *a: None,
        env_kwargs=ENV,
    )
    t.save_checkpoint()
    other = Trainer(
        "sac",
        "Pendulum-v1",
        0,
        tmp_path,
        cfg=tiny_sac(batch_size=8),
        eval_episodes=1,
        log=lambda *a: None,
        env_kwargs=ENV,
    )
    with pytest.raises(CheckpointError, match="config differs"):
        other.load_checkpoint(tmp_path / "checkpoint")


def test_command_line_writes_curve_checkpoint_and_buffer_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "--algo",
        "sac",
        "--env",
        "Pendulum-v1",
        "--seed",
        "1",
        "--out",
        str(out),
        "--eval-every",
        "200",
        "--eval-episodes",
        "2",
        "--set",
        "learning_starts=100",
        "--set",
        "batch_size=16",
        "--set",
        "hidden_dims=[16,16]",
        "--set",
        "lstm_dim=4",
    ]
    main([*args, "--steps", "200"])
    rows = list(csv.DictReader(open(out / "curve.csv")))
    assert [r["step"] for r in rows if r["eval_return"]] == ["0", "200"]
    assert {p.name for p in out.iterdir()} >= {
        "curve.csv",
        "curve.json",
        "checkpoint",
        "buffer",
        "summary.json",
    }
    summary = main([*args, "--steps", "400", "--resume"])
    assert summary["steps"] == 400
    curve = json.loads((out / "curve.json").read_text())["curve"]
    assert [r["step"] for r in curve if "eval_return" in r] == [0, 200, 400]
    assert [r["step"] for r in curve if "train_return" in r] == [200, 400]


def test_command_line_trains_tdmpc2(tmp_path):
    out = tmp_path / "td"
    summary = main(
        [
            "--algo",
            "tdmpc2",
            "--steps",
            "200",
            "--out",
            str(out),
            "--eval-every",
            "1000",
            "--eval-episodes",
            "1",
            "--set",
            "seed_steps=150",
            "--set",
            "enc_dim=16",
            "--set",
            "mlp_dim=16",
            "--set",
            "latent_dim=16",
            "--set",
            "batch_size=8",
            "--set",
            "num_samples=16",
            "--set",
            "num_elites=4",
            "--set",
            "num_pi_trajs=2",
            "--set",
            "iterations=1",
            "--set",
            "lstm_dim=4",
            "--set",
            "adaptive_horizon=true",
        ]
    )
    assert summary["steps"] == 200
    curve = json.loads((out / "curve.json").read_text())
    assert curve["config"]["adaptive_horizon"] is True
    assert curve["curve"][-1]["mean_horizon"] >= 3  # the horizon used is logged


def test_a_fused_buffer_initialises_a_multitask_agents_replay(tmp_path):
    cfg = tiny_tdmpc2(num_tasks=2)
    for task in (0, 1):  # two base agents, each on its own configuration
        t = Trainer(
            "tdmpc2",
            "Pendulum-v1",
            task,
            tmp_path / f"n{task}",
            cfg=cfg,
            eval_every=10**9,
            eval_episodes=1,
            log=lambda *a: None,
            env_kwargs=ENV,
            task_ids=[task],
        )
        t.run(40)
        t.buffer.flush()
        t.buffer.save(tmp_path / f"n{task}" / "buffer")
    fuse([tmp_path / "n0" / "buffer", tmp_path / "n1" / "buffer"], tmp_path / "fused")
    top = Trainer(
        "tdmpc2",
        "Pendulum-v1",
        5,
        tmp_path / "top",
        num_envs=2,
        cfg=cfg,
        eval_every=10**9,
        eval_episodes=2,
        log=lambda *a: None,
        env_kwargs=ENV,
        task_ids=[0, 1],
        init_buffer=tmp_path / "fused",
    )
    assert len(top.buffer) == 80 and set(top.buffer.column("task_id")) == {0, 1}
    top.run(40)
    assert len(top.buffer) == 120 and top.agent.num_updates > 0
    assert top.buffer.column("task_id")[-40:].tolist().count(1) == 20


def test_a_stop_requested_at_a_segment_end_returns_there_without_an_evaluation():
    from endonav.agents.buffer import ReplayBuffer
    from endonav.agents.loop import LoopSettings, TorchVecEnv, TrainingLoop
    from endonav.agents.sac import SAC
    from endonav.agents.train import make_vector_env

    env = TorchVecEnv(make_vector_env("Pendulum-v1", 2))
    agent = SAC(tiny_sac(), env.obs_dim, env.action_dim, episode_length=200)
    buf = ReplayBuffer(env.obs_dim, env.action_dim, 1000)
    evaluated: list[int] = []

    def evaluate(loop):
        evaluated.append(loop.state.env_steps)
        return 0.0

    def segment_end(loop):
        loop.stop_requested = loop.state.env_steps == 20  # stop at the second segment's end

    s = LoopSettings(steps=40, eval_interval=30, seed_steps=40, checkpoint_interval=10)
    loop = TrainingLoop(agent, env, buf, s, 0, evaluate=evaluate, on_segment_end=segment_end)
    assert loop.run() == "requested"
    assert loop.state.env_steps == 20 and evaluated == []
    assert loop.run() == "budget"  # a later run goes on to the budget
    assert loop.state.env_steps == 40 and evaluated == [30, 40]
