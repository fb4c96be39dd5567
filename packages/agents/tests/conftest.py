import numpy as np
import pytest
import torch

from endonav.agents.config import SACConfig, TDMPC2Config

# The test models are tiny: one thread is as fast, and it does not fight other jobs for cores.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seeded():
    torch.manual_seed(0)


def tiny_tdmpc2(**kw) -> TDMPC2Config:
    """A world model small enough for unit tests (same structure as the 5M one)."""
    base = dict(
        enc_dim=16,
        mlp_dim=32,
        latent_dim=16,
        simnorm_dim=8,
        num_q=5,
        batch_size=16,
        num_samples=32,
        num_elites=4,
        num_pi_trajs=4,
        iterations=2,
        lstm_dim=0,
        buffer_size=5000,
        seed_steps=20,
        task_dim=8,
    )
    return TDMPC2Config(**{**base, **kw})


def tiny_sac(**kw) -> SACConfig:
    base = dict(
        hidden_dims=[32, 32],
        lstm_dim=8,
        lstm_window=4,
        batch_size=16,
        buffer_size=5000,
        learning_starts=20,
    )
    return SACConfig(**{**base, **kw})


def act_side_by_side(normal, fast, keys, steps: int = 3, envs: int = 4, check=None):
    """Plan with two agents on the same observations and seeds for ``steps`` control steps
    (the second env restarting an episode after the first step) and assert that they act
    identically and keep the acting-state fields ``keys`` equal; ``check(step, actions,
    state)`` adds per-step assertions. Returns both acting states."""
    sa, sb = normal.new_acting_state(envs), fast.new_acting_state(envs)
    rng = np.random.default_rng(0)
    first = np.ones(envs, bool)
    for step in range(steps):
        obs = rng.normal(size=(envs, normal.obs_dim))
        torch.manual_seed(step)
        a = normal.act(obs, first, sa)
        torch.manual_seed(step)
        b = fast.act(obs, first, sb)
        assert np.array_equal(a, b), step
        if check is not None:
            check(step, a, sa)
        for k in keys:
            assert torch.equal(getattr(sa, k), getattr(sb, k)), (step, k)
        first = np.zeros(envs, bool)
        first[1] = True
    return sa, sb
