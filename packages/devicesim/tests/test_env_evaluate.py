"""The evaluation table, the reference policies and the fluoroscopy frames, on a straight tube
(where the physics is stable)."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from test_env_nav import tube_patient  # noqa: E402

from endonav.devicesim.env import NavConfig, NavVecEnv  # noqa: E402
from endonav.devicesim.evaluate import evaluate, format_table  # noqa: E402
from endonav.devicesim.fluoro import (  # noqa: E402
    FluoroRenderer,
    record_episode,
    save_gif,
    save_png,
)
from endonav.devicesim.scripted import RandomPolicy, ScriptedPolicy  # noqa: E402


def env(n=2, max_steps=12):
    return NavVecEnv([tube_patient(3.0, target=(40.0, 45.0))], num_envs=n, split="test",
                     seed=0, config=NavConfig(max_steps=max_steps))


def test_scripted_policy_reaches_a_straight_target_and_the_table_counts_it():
    res = evaluate(ScriptedPolicy(), env(), episodes=3)
    row = res["tasks"]["A1"]
    assert res["finished"] == res["planned"] == 3
    assert row["success_rate"]["mean"] == 100.0 and row["success_rate"]["n"] == 3
    # 15-25 mm at 0.8 x 40 mm/s (4.3 mm a step), less one 6 mm diameter: 2 to 5 steps of 1/7.5 s
    assert 0.25 < row["procedure_time_s"]["mean"] < 0.7
    assert row["path_ratio"]["n"] == 0
    # safe SR beside SR: never above it, and equal to the episodes' own success_safe
    safe = [r["success_safe"] for r in res["episodes"]]
    assert row["safe_success_rate"]["mean"] == 100.0 * np.mean(safe)
    assert row["safe_success_rate"]["mean"] <= row["success_rate"]["mean"]
    assert all(r["tip_force_peak_N"] <= r["wall_force_peak_N"] for r in res["episodes"])
    assert "A1" in format_table(res) and "safe SR" in format_table(res)


def test_random_policy_rarely_succeeds_and_path_ratio_is_over_failures():
    res = evaluate(RandomPolicy(0), env(max_steps=3), episodes=4)
    row = res["tasks"]["A1"]
    fails = [r for r in res["episodes"] if not r["success"]]
    assert row["path_ratio"]["n"] == len(fails)
    if fails:
        expect = np.mean([100 * (r["initial_distance"] - r["distance"]) / r["initial_distance"]
                          for r in fails])
        assert abs(row["path_ratio"]["mean"] - expect) < 1e-3


def test_fluoroscopy_frames_show_dark_devices_and_write_png_and_gif(tmp_path):
    e = env(n=1, max_steps=4)
    frames = record_episode(e, ScriptedPolicy(), steps=2, size_px=120)
    assert len(frames) >= 2 and frames[0].ndim == 3 and frames[0].dtype == np.uint8
    # the same tube without devices is brighter: the wire is dark
    r = FluoroRenderer(e.tree_of(0), size_px=120)
    assert frames[0].astype(int).sum() < r.frame().astype(int).sum()
    assert save_png(frames[0], tmp_path / "f.png").stat().st_size > 0
    assert save_gif(frames, tmp_path / "f.gif").stat().st_size > 0


def test_scripted_aim_turns_the_tip_bend_towards_the_target_and_by_the_retry_offset():
    """ScriptedPolicy._aim_turn by hand: a shaft along +z with its tip bent towards +x and the
    aim point off to +y is a +90 degree turn about the shaft (action +1); an offset of -90
    degrees makes it 0 and one of 180 degrees -90 (action -1, the angle wrapped to [-pi, pi])."""
    import math
    from types import SimpleNamespace

    import torch

    n = 12
    x = torch.zeros((1, n, 3))
    x[0, 1:, 2] = -torch.arange(n - 1, dtype=torch.float32)
    x[0, 0] = x[0, 1] + torch.tensor([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    u = torch.arange(n, dtype=torch.float32)[None]
    fake = SimpleNamespace(_pos=x, _mat=u)
    aim = x[:, 0] + torch.tensor([[0.0, 5.0, 0.0]])
    none = torch.zeros(1, dtype=torch.bool)
    pol = ScriptedPolicy()
    turn = [float(pol._aim_turn(fake, aim, aim, none, slice(0, n),
                                None if o is None else torch.tensor([o]))[0])
            for o in (None, -math.pi / 2, math.pi)]
    assert np.allclose(turn, [1.0, 0.0, -1.0], atol=1e-5)
