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
