"""Per-episode safety metrics of NavVecEnv (wall forces, tip force, penetration, faults and
safe success), reported in info and final_info."""

import numpy as np
import pytest
import torch
from test_env_nav import tube_patient

from endonav.devicesim.env import CONTROL_DT, NavConfig, NavVecEnv

KEYS = ("wall_force_peak_N", "wall_force_mean_N", "wall_load_mean_N", "tip_force_peak_N",
        "wall_force_step_N", "time_above_force_s", "penetration_max_mm", "fault_count",
        "success_safe", "wall_force_peak_guidewire_N")


def test_a_still_wire_on_the_axis_of_a_wide_tube_reports_no_load():
    env = NavVecEnv([tube_patient(radius=6.0)], num_envs=2, split="eval",
                    config=NavConfig(max_steps=50))
    _, info = env.reset(seed=0)
    for k in KEYS:
        assert k in info and info[k].shape == (2,)
    for _ in range(3):
        _, _, _, _, info = env.step(torch.zeros(2, 4))
    for k in ("wall_force_peak_N", "wall_force_mean_N", "wall_load_mean_N",
              "tip_force_peak_N", "time_above_force_s", "penetration_max_mm"):
        assert torch.all(info[k] == 0.0), (k, info[k])
    assert torch.all(info["fault_count"] == 0)


def test_episode_metrics_are_consistent_where_episodes_end():
    """Pushing and turning in a narrow tube loads the wall; every ended episode has peak >=
    mean >= 0, time above the threshold within the episode's time, and safe success exactly
    when it succeeded with the tip force within the limit and no fault."""
    cfg = NavConfig(max_steps=6, wall_force_threshold_N=1e-5, tip_force_limit_N=1e-3)
    env = NavVecEnv([tube_patient(radius=1.0, target=(60.0, 60.2))], num_envs=3,
                    split="eval", config=cfg)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    ended = []
    for _ in range(13):
        act = torch.as_tensor(rng.uniform([0.5, -1, 0, 0], [1, 1, 0, 0], (3, 4)),
                              dtype=torch.float32)
        _, _, _, _, info = env.step(act)
        if "final_info" in info:
            rows = info["_final_info"]
            ended.append({k: v[rows] for k, v in info["final_info"].items()})
    assert ended
    fin = {k: torch.cat([e[k] for e in ended]) for k in ended[0]}
    peak, mean = fin["wall_force_peak_N"], fin["wall_force_mean_N"]
    assert torch.all(mean >= 0) and torch.all(fin["tip_force_peak_N"] >= 0)
    assert torch.all(fin["wall_force_peak_guidewire_N"] <= peak)
    assert torch.all(peak > 0), "the wire pushed in a 2 mm tube never loaded the wall"
    assert torch.all(peak >= mean - 1e-9)
    assert torch.all(fin["wall_load_mean_N"] >= mean - 1e-9)  # all pieces >= the largest
    assert torch.all(peak >= fin["tip_force_peak_N"])
    assert torch.all(fin["time_above_force_s"] <= fin["procedure_time_s"] + 1e-6)
    assert torch.all(fin["time_above_force_s"] > 0)  # the threshold is tiny
    assert torch.all(torch.isclose(fin["time_above_force_s"] / CONTROL_DT,
                                   torch.round(fin["time_above_force_s"] / CONTROL_DT)))
    assert torch.all(fin["penetration_max_mm"] >= 0)
    assert torch.all((fin["fault_count"] == 0) | (fin["fault_count"] == 1))
    expect = fin["success"] & (fin["tip_force_peak_N"] <= 1e-3) & (fin["fault_count"] == 0)
    assert torch.equal(fin["success_safe"], expect)
    # the next episode starts from zero
    assert torch.all(info["steps"] <= 6)


def test_bad_safety_config_gets_a_clear_error():
    with pytest.raises(ValueError, match="tip_force_limit_N"):
        NavConfig(tip_force_limit_N=-1.0)
    with pytest.raises(ValueError, match="tip_length_mm"):
        NavConfig(tip_length_mm=float("nan"))


def test_the_optional_safety_reward_subtracts_the_step_wall_force():
    """Same seed, same actions: with wall_force_reward_weight w the reward is the paper's less
    w times the step's largest wall force (N); w = 0 leaves it unchanged."""
    act = torch.tensor([[1.0, 0.5, 0, 0], [0.8, -1.0, 0, 0]])
    runs = {}
    for w in (0.0, 50.0):
        env = NavVecEnv([tube_patient(radius=1.0, target=(60.0, 60.2))], num_envs=2,
                        split="eval", config=NavConfig(max_steps=20,
                                                       wall_force_reward_weight=w))
        env.reset(seed=3)
        rows = []
        for _ in range(4):
            _, r, _, _, info = env.step(act)
            rows.append((r.clone(), info["wall_force_step_N"].clone()))
        runs[w] = rows
    assert any(bool((f > 0).any()) for _, f in runs[0.0])
    for (r0, f0), (r1, f1) in zip(runs[0.0], runs[50.0], strict=True):
        assert torch.equal(f0, f1)  # the physics does not see the reward
        assert torch.allclose(r1, r0 - 50.0 * f0, atol=1e-6)
    with pytest.raises(ValueError, match="wall_force_reward_weight"):
        NavConfig(wall_force_reward_weight=-1.0)


def test_a_force_trace_peaks_at_the_episode_peak_and_plots(tmp_path):
    """The per-step trace of one episode: forces >= 0, the tip force's maximum over the trace
    is the episode's tip_force_peak_N, and the figure is written."""
    from endonav.devicesim.safety import force_trace, plot_force_trace

    env = NavVecEnv([tube_patient(radius=1.0, target=(60.0, 60.2))], num_envs=1,
                    split="eval", config=NavConfig(max_steps=6))

    def push(obs, env):
        return torch.tensor([[1.0, 0.7, 0.0, 0.0]])

    tr = force_trace(env, push)
    n = len(tr["time_s"])
    assert 1 <= n <= 6 and tr["final"] is not None
    assert np.all(tr["wall_force_N"] >= 0) and np.all(tr["tip_force_N"] >= 0)
    assert np.all(tr["tip_force_N"] <= tr["wall_force_N"] + 1e-9)
    assert np.isclose(tr["tip_force_N"].max(), tr["final"]["tip_force_peak_N"], rtol=1e-6)
    assert np.isclose(tr["wall_force_N"].max(), tr["final"]["wall_force_peak_N"], rtol=1e-6)
    assert np.all(np.diff(tr["time_s"]) > 0)
    png = plot_force_trace(tr, tmp_path / "forces.png", env.config.tip_force_limit_N)
    assert png.stat().st_size > 1000
    with pytest.raises(ValueError, match="env_index"):
        force_trace(env, push, env_index=3)
