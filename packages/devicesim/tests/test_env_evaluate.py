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
    assert "A1" in format_table(res)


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
