"""Target sets and episodes follow the dataset rules and are reproducible from seeds."""

import numpy as np
import pytest

from endonav.devicesim.tasks import (
    TARGETS_PER_BRANCH,
    EpisodeSampler,
    NavPatient,
    TargetSet,
    build_target_set,
)
from endonav.vessel_builder.regions import TASKS
from endonav.vessel_builder.synth import synth_patient


@pytest.fixture(scope="module")
def patients():
    return [NavPatient.make(f"p{s}", synth_patient(s)[0], None, variants=3, seed=7)
            for s in (0, 1)]


def _pts(p, locs):
    return np.array([loc.point(p.tree) for loc in locs])


def test_train_and_test_targets_are_disjoint_and_spread(patients):
    ts = build_target_set({p.id: (p.tree, p.regions) for p in patients}, seed=3)
    for p in patients:
        for task in p.regions:
            train, test = ts.get(p.id, task, "train"), ts.get(p.id, task, "test")
            assert len(train) == 5 and len(test) == 5
            d = np.linalg.norm(_pts(p, train)[:, None] - _pts(p, test)[None], axis=-1)
            region_len = sum(iv.length for iv in p.regions[task].finish)
            # at least half a tenth of the region apart (minus chord vs arc slack)
            assert d.min() > 0.4 * region_len / TARGETS_PER_BRANCH
            names = {iv.branch for iv in p.regions[task].finish}
            assert {loc.branch for loc in train + test} <= names


def test_unseen_patients_get_ten_test_targets_and_no_training_targets(patients):
    ts = build_target_set({p.id: (p.tree, p.regions) for p in patients}, seed=3, unseen=["p1"])
    assert len(ts.get("p1", "A3L", "test")) == 10
    with pytest.raises(KeyError, match="no 'train' targets"):
        ts.get("p1", "A3L", "train")


def test_targets_depend_only_on_seed_and_round_trip_through_json(patients, tmp_path):
    pats = {p.id: (p.tree, p.regions) for p in patients}
    a, b = build_target_set(pats, seed=3), build_target_set(pats, seed=3)
    c = build_target_set(pats, seed=4)
    assert a.targets == b.targets
    assert a.targets != c.targets
    a.to_json(tmp_path / "t.json")
    assert TargetSet.from_json(tmp_path / "t.json").targets == a.targets
    # a patient's targets do not depend on which other patients are in the set
    only0 = build_target_set({"p0": pats["p0"]}, seed=3)
    assert only0.targets["p0"] == a.targets["p0"]


def test_episodes_are_reproducible_per_env_and_counter(patients):
    ts = build_target_set({p.id: (p.tree, p.regions) for p in patients}, seed=3)
    s1 = EpisodeSampler(patients, ts, "train", seed=11, num_envs=4)
    s2 = EpisodeSampler(patients, ts, "train", seed=11, num_envs=4)
    s3 = EpisodeSampler(patients, ts, "train", seed=12, num_envs=4)
    eps1 = [s1.episode(e, k) for e in range(4) for k in range(5)]
    assert eps1 == [s2.episode(e, k) for e in range(4) for k in range(5)]
    assert eps1 != [s3.episode(e, k) for e in range(4) for k in range(5)]
    # round robin over configurations
    n = len(s1.configurations)
    assert [s1.episode(e, 0).config_index for e in range(4)] == [e % n for e in range(4)]
    # training draws augmentation variants, evaluation never does
    assert {ep.variant for ep in eps1} - {0}
    ev = EpisodeSampler(patients, ts, "test", seed=11, num_envs=4)
    assert all(ev.episode(e, k).variant == 0 for e in range(4) for k in range(5))
    test_targets = {(p.id, t): ts.get(p.id, t, "test") for p in patients for t in p.regions}
    for e in range(4):
        ep = ev.episode(e, 0)
        cfg = ev.configurations[ep.config_index]
        assert ep.target in test_targets[(cfg["vasculature"], cfg["task"])]


def test_augmentation_factors_lie_in_the_paper_range(patients):
    for p in patients:
        assert p.augmentations[0].height == 1.0 and p.augmentations[0].width == 1.0
        for a in p.augmentations[1:]:
            assert 0.7 <= a.height <= 1.3 and 0.7 <= a.width <= 1.3


def test_schedule_covers_every_task_with_test_targets(patients):
    ts = build_target_set({p.id: (p.tree, p.regions) for p in patients}, seed=3)
    ev = EpisodeSampler(patients, ts, "test", seed=5, num_envs=2)
    plan = ev.schedule(4)
    assert [ep.task for ep in plan] == [t for t in TASKS for _ in range(4)]
    assert plan == ev.schedule(4)


def test_episode_bits_are_the_same_in_python_numpy_and_torch():
    """The env draws on the device with torch what EpisodeSampler.episode draws on the host."""
    import torch

    from endonav.devicesim.tasks import episode_bits

    env = np.arange(300, dtype=np.int64)
    counter = (env * 7) % 11
    for seed in (0, 5, -3, 2**40 + 7):
        a = episode_bits(np.int64(seed), env, counter, 1)
        b = episode_bits(torch.full((300,), seed, dtype=torch.int64), torch.as_tensor(env),
                         torch.as_tensor(counter), 1).numpy()
        c = [episode_bits(seed, int(x), int(y), 1) for x, y in zip(env, counter, strict=True)]
        assert np.array_equal(a, b) and a.tolist() == c
        assert a.min() >= 0 and a.max() < 2**32
        # roughly uniform: each fifth of [0, 2**32) gets 60 +- 25 of 300 draws
        assert np.all(np.abs(np.bincount((a * 5) >> 32, minlength=5) - 60) < 25)
    # different draws of one episode differ
    assert episode_bits(0, 1, 2, 0) != episode_bits(0, 1, 2, 1)
