"""Across packages: a dataset written by vessel_builder drives devicesim's navigation env."""

import numpy as np
import torch

from endonav.devicesim.env import dataset_env
from endonav.vessel_builder.dataset import Dataset, build_dataset


def test_a_built_dataset_runs_in_the_navigation_env(tmp_path):
    build_dataset(tmp_path / "ds", patients=2, seed=3, workers=1, segments_per_circle=8)
    ds = Dataset.open(tmp_path / "ds")
    train = ds.split("Train10-Test0", "train")
    env = dataset_env(str(tmp_path / "ds"), "Train10-Test0", "train", num_envs=2, seed=0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 18)
    assert torch.all(obs.abs() <= 1.0)
    # the env holds exactly the patients of the split it was asked for
    assert [p.id for p in env.patients] == train
    assert set(np.asarray(info["patient"]).tolist()) <= set(range(len(train)))
    start = info["distance"].clone()
    for _ in range(3):
        action = torch.zeros((2, 4))
        action[:, 0] = 1.0  # push the wire at 40 mm/s
        obs, reward, terminated, truncated, info = env.step(action)
    assert torch.all(torch.isfinite(obs)) and torch.all(torch.isfinite(reward))
    # the time penalty and the pathlength term are the only rewards before success
    assert torch.all(reward < 1.0)
    assert info["distance"].shape == start.shape
