"""The navigation vector environment: reward equation, success threshold, truncation,
autoreset semantics, determinism, Gymnasium's env checker, and the device-side episode starts
(same episodes as the host sampler, same rods as the NumPy layout, one host sync per step)."""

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
    rods_along_paths,
)
from endonav.devicesim.model import frame_for_direction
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


def make(n=2, radius=3.0, split="eval", max_steps=None, seed=0, settle_steps=6):
    return NavVecEnv([tube_patient(radius)], num_envs=n, split=split, seed=seed,
                     config=NavConfig(max_steps=max_steps, settle_steps=settle_steps))


def test_reward_is_the_paper_equation_of_the_pathlength_change():
    env = make(n=2, radius=3.0)  # diameter 6 mm: not reached in the steps below
    obs, info = env.reset(seed=0)
    d_prev = info["distance"].clone()
    # laid with the tip 10 mm before the target; settled, the angled tip's bend puts the tip
    # point a fraction of a millimetre back
    assert torch.all((d_prev > 10.0) & (d_prev < 10.6))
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
    env = make(n=1, radius=3.0, settle_steps=0)  # laid straight: the tracked points 2 mm apart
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


# ---------------------------------------------------------------------------------------------
# episode starts on the device


@pytest.fixture(scope="module")
def branching_env():
    """Synthetic patient 0 with two augmentation copies, both devices, training episodes."""
    from endonav.vessel_builder.synth import synth_patient

    pat = NavPatient.make("p0", synth_patient(0)[0], None, variants=2, seed=7)
    return NavVecEnv([pat], num_envs=12, split="train", seed=3,
                     config=NavConfig(devices="wire+catheter", settle_steps=0))


def _reference_start(env, ep):
    """The former host-side start: path_points + rods_along_paths in NumPy."""
    pat = env.patients[ep.patient]
    g = env._vasc_offset[ep.patient] + ep.variant
    tree, graph = env.trees[g], env.graphs[g]
    start = ep.start.on(pat.tree, tree)
    path = graph.path_points(graph.branch_index(start.branch), start.s)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    frame = frame_for_direction(tree.insertion_direction)
    rods = []
    for d, spec in enumerate(env.specs):
        ell = float(np.clip(length - (env.config.catheter_behind_mm if d else 0.0),
                            spec.min_inserted_length, spec.length))
        x, u, q = rods_along_paths([path], spec, [ell], frame[None])
        rods.append((x[0], u[0], q[0], ell))
    return g, rods, ep.target.on(pat.tree, tree).point(tree)


def test_device_starts_match_the_host_sampler_and_the_numpy_rod_layout(branching_env):
    env = branching_env
    env.reset(seed=3)
    seen = set()
    for round_ in range(2):
        for e, ep in enumerate(env.episodes):
            # the device drew the episode the host sampler gives for (seed, env, counter)
            assert ep == env.sampler.episode(e, round_ if e % 2 else 0, 3)
            g, rods, target = _reference_start(env, ep)
            seen.add((ep.task, ep.variant))
            assert int(env._env_vasc[e]) == g
            assert int(env._config_index[e]) == ep.config_index
            assert int(env._target_index[e]) == ep.target_index
            assert np.allclose(env._target_point[e].numpy(), target, atol=1e-4)
            for d, spec in enumerate(env.specs):
                o, so, n = env.model.vertex_offsets[d], env.model.segment_offsets[d], \
                    spec.n_vertices
                x, u, q, ell = rods[d]
                assert abs(float(env._ins[e, d]) - ell) < 1e-3
                assert np.allclose(env._pos[e, o:o + n].numpy(), x, atol=1e-3)
                assert np.allclose(env._mat[e, o:o + n].numpy(), u, atol=1e-3)
                assert np.allclose(env._quat[e, so:so + n - 1].numpy(), q, atol=1e-5)
        env.reset(options={"reset_mask": np.arange(env.num_envs) % 2 == 1})
    assert len({t for t, _ in seen}) >= 3 and {v for _, v in seen} == {1, 2}


def test_an_envs_episodes_do_not_depend_on_the_other_envs(branching_env):
    env = branching_env

    def firsts(masks):
        env.reset(seed=[9, 9, 4] + [9] * (env.num_envs - 3))
        out = [(int(env._config_index[0]), int(env._target_index[0]),
                env._pos[0, 0].clone())]
        for m in masks:
            env.reset(options={"reset_mask": m})
            out.append((int(env._config_index[0]), int(env._target_index[0]),
                        env._pos[0, 0].clone()))
        return out

    only0 = np.arange(env.num_envs) == 0
    a = firsts([only0, only0])
    b = firsts([np.ones(env.num_envs, bool), only0 | (np.arange(env.num_envs) == 2)])
    assert [x[:2] for x in a] == [x[:2] for x in b]
    assert all(torch.equal(x[2], y[2]) for x, y in zip(a, b, strict=True))
    # and env 2 (seed 4) draws its own stream
    assert env.episodes[2] == env.sampler.episode(2, 2, 4)  # its third episode


def test_a_step_with_resets_makes_one_host_sync():
    """Every sub-environment ends every step (max_steps=1): the autoreset runs each step, and
    the step still reads the device once (whether anything ended) and copies nothing."""
    env = make(n=3, radius=3.0, max_steps=1)
    act = torch.zeros(3, 4)
    env.reset(seed=0)
    env.step(act)
    calls = {}
    saved = []

    def wrap(owner, name, host_only=False):
        orig = getattr(owner, name)

        def w(*a, **k):
            if not host_only or isinstance(a[0], (np.ndarray, list, tuple, int, float)):
                calls[name] = calls.get(name, 0) + 1
            return orig(*a, **k)

        saved.append((owner, name, orig))
        setattr(owner, name, w)

    for name in ("item", "cpu", "numpy", "tolist", "__bool__", "__int__", "__float__"):
        wrap(torch.Tensor, name)
    wrap(torch, "as_tensor", True)
    wrap(torch, "tensor", True)
    try:
        out = [env.step(act) for _ in range(3)]
    finally:
        for owner, name, orig in reversed(saved):
            setattr(owner, name, orig)
    assert calls == {"__bool__": 3}
    assert all(tr.all() and "final_obs" in info for _, _, _, tr, info in out)
    assert out[-1][4]["steps"].tolist() == [0, 0, 0]


def test_settled_starts_are_at_rest_and_laid_ones_spring():
    """Devices laid on the centreline of a bent vessel relax towards their own shape; the
    settled bank starts an episode from where they came to rest: a zero action then leaves
    the wire tip in place, where the laid start's tip moves millimetres in the first step."""
    from endonav.vessel_builder.synth import synth_patient

    pat = NavPatient.make("p0", synth_patient(0)[0], None)
    cfgs = [{"vasculature": "p0", "task": t} for t in ("A3L", "A2R", "A1")]
    moved = {}
    for settle in (0, 6):
        env = NavVecEnv([pat], num_envs=3, split="eval", seed=1, configurations=cfgs,
                        config=NavConfig(devices="wire+catheter", settle_steps=settle,
                                         start_positions=2))
        env.reset(seed=1)
        tip = env._tip.clone()
        env.step(torch.zeros(3, 4))
        moved[settle] = (env._tip - tip).norm(dim=1)
        if settle:
            assert env.start_faults == 0
            # every start is one of the two centres of its start region (sampler and device)
            for e, ep in enumerate(env.episodes):
                assert ep == env.sampler.episode(e, 0, 1)
    assert moved[0].max() > 2.0
    assert moved[6].max() < 0.3


def test_start_bins_quantise_the_start_draw():
    from endonav.devicesim.tasks import EpisodeSampler

    pat = tube_patient(3.0)
    s = EpisodeSampler([pat], make(n=1, settle_steps=0).targets, "eval", 0, 1, start_bins=4)
    assert [s.start_bin(b) for b in (0, 2**30 - 1, 2**30, 2**32 - 1)] == [0, 0, 1, 3]
    assert s.start_fraction(2**31) == 0.625
    with pytest.raises(ValueError, match="start_bins"):
        EpisodeSampler([pat], s.targets, "eval", 0, 1, start_bins=-1)
    with pytest.raises(ValueError, match="settle_steps"):
        NavConfig(settle_steps=1.5)


def test_the_start_bank_does_not_depend_on_how_it_was_settled():
    """One environment settles its starts on a second model of six; six environments settle
    them on their own: every environment's rods are independent, so the banks are equal."""
    from endonav.vessel_builder.synth import synth_patient

    pat = NavPatient.make("p0", synth_patient(0)[0], None)
    cfgs = [{"vasculature": "p0", "task": t} for t in ("A3L", "A2R", "A1")]
    banks = []
    for n in (1, 6):
        env = NavVecEnv([pat], num_envs=n, split="eval", seed=1, configurations=cfgs,
                        config=NavConfig(devices="wire+catheter", start_positions=2))
        banks.append(env._bank)
    assert len(banks[0]) == len(banks[1]) == 10  # every per-environment array of State
    for a, b in zip(*banks, strict=True):
        assert a.shape[0] == 6 and torch.equal(a, b)


def test_a_patient_without_task_regions_is_refused_by_name():
    """A vessel segment without the aortic arch (vessel-builder imports it with no task
    regions) cannot be a navigation patient: the error names it and the missing tasks."""
    from endonav.vessel_builder.tree import TreeError

    pts = np.stack([np.zeros(61), np.zeros(61), np.arange(61.0)], axis=1)
    with pytest.raises(TreeError, match=r"patient 'segment' has none of the task regions.*A1"):
        NavPatient.make("segment", VesselTree.tube(pts, 2.0, name="iliac"))
