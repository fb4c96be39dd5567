"""The navigation vector environment: reward equation, success threshold, truncation,
autoreset semantics, determinism, and Gymnasium's env checker."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from endonav.devicesim.env import (
    PATHLENGTH_WEIGHT,
    STEP_PENALTY,
    NavConfig,
    NavEnv,
    NavVecEnv,
)
from endonav.devicesim.tasks import NavPatient
from endonav.vessel_builder.regions import Interval, TaskRegion
from endonav.vessel_builder.tree import VesselTree


def tube_patient(radius=3.0, start=20.0, target=(30.0, 30.2), pid="tube"):
    """A straight 120 mm tube along z; A1 starts at ``start`` mm, its target near ``target``."""
    pts = np.stack([np.zeros(121), np.zeros(121), np.arange(121.0)], axis=1)
    tree = VesselTree.tube(pts, radius, name=pid)
    region = TaskRegion("A1", (Interval(pid, start, start + 0.01),),
                        (Interval(pid, *target),))
    return NavPatient.make(pid, tree, {"A1": region})


def make(n=2, radius=3.0, split="eval", max_steps=None, seed=0):
    return NavVecEnv([tube_patient(radius)], num_envs=n, split=split, seed=seed,
                     config=NavConfig(max_steps=max_steps))


def test_reward_is_the_paper_equation_of_the_pathlength_change():
    env = make(n=2, radius=3.0)  # diameter 6 mm: not reached in the steps below
    obs, info = env.reset(seed=0)
    d_prev = info["distance"].clone()
    assert torch.allclose(d_prev, torch.full((2,), 10.0), atol=0.3)
    changes = []
    for a0 in (0.25, -0.25, 0.0):
        act = torch.tensor([[a0, 0.0, 0.0, 0.0], [a0 / 2, 0.5, 0.0, 0.0]])
        obs, r, te, tr, info = env.step(act)
        assert not te.any() and not tr.any()
        expect = -STEP_PENALTY - PATHLENGTH_WEIGHT * (info["distance"] - d_prev)
        assert torch.allclose(r, expect, atol=1e-7)
        changes.append((info["distance"] - d_prev)[0].item())
        d_prev = info["distance"].clone()
    # pushing at a quarter of 40 mm/s for 1/7.5 s moves the tip 1.33 mm closer, pulling back
    # moves it away (the angled tip relaxing adds a fraction of a millimetre)
    assert -2.0 < changes[0] < -0.8 and 0.8 < changes[1] < 2.0


@pytest.mark.parametrize("radius, steps_to_success", [(3.0, 1), (2.0, 2)])
def test_success_is_the_tip_within_one_vessel_diameter(radius, steps_to_success):
    """Target 10 mm ahead; full push moves 40/7.5 = 5.3 mm per step: after one step the tip is
    ~4.7 mm away (inside a 6 mm diameter, outside a 4 mm one), after two ~0 mm."""
    env = make(n=1, radius=radius)
    env.reset(seed=0)
    for k in range(1, 4):  # noqa: B007 (k is the step count after the loop)
        obs, r, te, tr, info = env.step(torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
        if te[0]:
            break
    assert k == steps_to_success
    assert info["final_info"]["success"][0]
    assert r[0].item() > 0.99  # +1 on success


def test_autoreset_same_step_returns_the_next_episodes_first_observation():
    env = make(n=2, radius=3.0)
    obs0, info0 = env.reset(seed=0)
    act = torch.tensor([[1.0, 0.3, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    obs, r, te, tr, info = env.step(act)
    assert te.tolist() == [True, False]
    assert info["_final_obs"].tolist() == [True, False]
    last = info["final_obs"][0]
    assert torch.allclose(last[14:], act[0])  # the ended episode's a_{t-1}
    assert info["final_info"]["steps"][0] == 1 and info["final_info"]["success"][0]
    # the returned row is the new episode's first observation: p_t == p_{t-1}, no action
    assert torch.allclose(obs[0, :6], obs[0, 6:12]) and torch.all(obs[0, 14:] == 0)
    assert torch.allclose(obs[0], obs0[0], atol=5e-3)  # same start, target within 0.2 mm
    assert info["steps"].tolist() == [0, 1] and not info["success"][0]
    # env 1 keeps its episode
    assert info["steps"][1] == 1 and "final_obs" in info
    obs, r, te, tr, info = env.step(torch.zeros(2, 4))
    assert "final_obs" not in info and info["steps"].tolist() == [1, 2]


def test_truncation_at_the_step_limit():
    env = make(n=1, radius=3.0, max_steps=3)
    env.reset(seed=0)
    flags = [env.step(torch.zeros(1, 4))[3][0].item() for _ in range(4)]
    assert flags == [False, False, True, False]
    assert make(n=1, split="train").max_steps == 200 and make(n=1).max_steps == 450


def test_same_seed_same_trajectory_and_reset_mask():
    acts = torch.tensor([[0.2, -0.4, 0.0, 0.0], [-0.2, 1.0, 0.0, 0.0]])
    runs = []
    for _ in range(2):
        env = make(n=2, radius=3.0)
        obs, _ = env.reset(seed=5)
        seq = [obs]
        for _ in range(3):
            seq.append(env.step(acts)[0])
        runs.append(torch.stack(seq))
    assert torch.equal(runs[0], runs[1])
    obs, info = env.reset(options={"reset_mask": np.array([False, True])})
    assert info["steps"].tolist() == [3, 0]


def test_observation_layout_and_range():
    env = make(n=1, radius=3.0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1, 18) and obs.dtype == torch.float32
    assert torch.all(obs.abs() <= 1.0)
    # tube along z (the patient's head), AP view: the tracked points stack vertically, the
    # tip highest, 2 mm apart (normalised by half the longer side of the projected lumen)
    v = obs[0, [1, 3, 5]]
    half = 0.5 * (120.0 + 6.0)
    assert torch.allclose(v[0] - v[1], torch.tensor(2.0 / half), atol=2e-4)
    assert torch.allclose(v[1] - v[2], torch.tensor(2.0 / half), atol=2e-4)
    assert obs[0, 13] > obs[0, 1]  # the target is further up


def test_single_env_passes_gymnasiums_checker():
    env = NavEnv(patients=[tube_patient(3.0)], split="eval", config=NavConfig(max_steps=5))
    check_env(env, skip_render_check=True)


def test_registered_id_makes_the_default_single_env():
    env = gym.make("endonav/Navigation-v0", config=NavConfig(max_steps=3),
                   patients=[tube_patient(3.0)])
    obs, info = env.reset(seed=1)
    assert obs.shape == (18,) and "distance" in info
    _, r, te, tr, info = env.step(np.zeros(4, np.float32))
    assert math.isfinite(r)
