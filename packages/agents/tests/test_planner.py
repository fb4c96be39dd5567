"""MPPI and the adaptive horizon against hand-computed cases (paper eqs. mppi_return,
mppi_weights, mppi_update, sigma, H)."""

import math

import torch

from endonav.agents.config import TDMPC2Config
from endonav.agents.planner import adaptive_horizon, mppi_return, mppi_update, plan, sigma_bar_of


class LinearToyModel:
    """r(z, a) = z + a, z' = z + a, Q(z, .) = 10 z, pi(z) = 0: returns are computable by hand."""

    action_dim = 1

    def reward_value(self, z, a, task=None):
        return z[..., 0] + a[..., 0]

    def next(self, z, a, task=None):
        return z + a

    def pi(self, z, task=None):
        a = torch.zeros(*z.shape[:-1], 1)
        return a, a, torch.zeros(z.shape[:-1])

    def Q(self, z, a, task=None, return_type="avg"):
        return 10.0 * z[..., 0]


def test_mppi_return_uses_each_environments_own_horizon():
    # two envs, one candidate each, both starting at z = 1 with actions (0.5, -1.0)
    z = torch.ones(2, 1, 1)
    actions = torch.tensor([0.5, -1.0]).view(1, 1, 2, 1).expand(2, 1, 2, 1)
    G = mppi_return(LinearToyModel(), z, actions, torch.tensor([2, 1]), discount=0.9)
    # H = 2: r0 = 1.5, z1 = 1.5, r1 = 0.5, z2 = 0.5 -> 1.5 + 0.9 * 0.5 + 0.81 * 10 * 0.5 = 6.0
    # H = 1: r0 = 1.5, z1 = 1.5 -> 1.5 + 0.9 * 10 * 1.5 = 15.0
    assert torch.allclose(G[:, 0], torch.tensor([6.0, 15.0]))


def test_one_mppi_iteration_matches_the_hand_computation():
    actions = torch.tensor([0.1, 0.5, -0.3, 0.9]).view(1, 4, 1, 1)
    G = torch.tensor([[1.0, 3.0, 2.0, 0.0]])
    mean, std, elite, w = mppi_update(
        G, actions, num_elites=2, temperature=1.0, min_std=0.05, max_std=2.0
    )
    # elites are candidates 1 (G=3) and 2 (G=2); s = (e^0, e^-1); w = s / sum(s)
    w1, w2 = 1 / (1 + math.exp(-1)), math.exp(-1) / (1 + math.exp(-1))
    mu = w1 * 0.5 + w2 * -0.3
    sigma = math.sqrt(w1 * (0.5 - mu) ** 2 + w2 * (-0.3 - mu) ** 2)
    assert sorted(elite[0].tolist()) == [1, 2]
    assert torch.allclose(w.sort(descending=True).values, torch.tensor([[w1, w2]]))
    assert abs(float(mean) - mu) < 1e-6 and abs(mu - 0.28485) < 1e-5
    assert abs(float(std) - sigma) < 1e-6 and abs(sigma - 0.35473) < 1e-5
    # the std is clamped to [sigma_min, sigma_max]
    _, std_hi, _, _ = mppi_update(G, actions, 2, 1.0, min_std=0.5, max_std=2.0)
    _, std_lo, _, _ = mppi_update(G, actions, 2, 1.0, min_std=0.05, max_std=0.3)
    assert float(std_hi) == 0.5 and abs(float(std_lo) - 0.3) < 1e-7


def test_adaptive_horizon_rule_on_chosen_dispersions():
    sigma_bar = torch.tensor([0.1, 0.2, 0.25, 0.5, 2.0], dtype=torch.float64)
    H = adaptive_horizon(sigma_bar, h_base=3, h_max=8, tau=0.2, alpha=1.0)
    # <= tau: H_base; 0.25 -> ceil(0.25) = 1; 0.5 -> ceil(1.5) = 2; 2.0 -> ceil(9) capped at 8
    assert H.tolist() == [3, 3, 4, 5, 8]
    H_half = adaptive_horizon(sigma_bar, h_base=3, h_max=8, tau=0.2, alpha=0.5)
    assert H_half.tolist() == [3, 3, 4, 4, 8]  # 0.5: ceil(0.75) = 1; 2.0: ceil(4.5) = 5


def test_sigma_bar_averages_only_over_the_current_horizon():
    std = torch.tensor([[0.1, 0.3, 9.0], [0.2, 0.4, 0.6]]).unsqueeze(-1)
    assert torch.allclose(sigma_bar_of(std, torch.tensor([2, 3])), torch.tensor([0.2, 0.4]))


class QuadraticRewardModel(LinearToyModel):
    """Reward -(a - 0.5)^2, no value: the best first action is 0.5."""

    def reward_value(self, z, a, task=None):
        return -((a[..., 0] - 0.5) ** 2)

    def next(self, z, a, task=None):
        return z

    def Q(self, z, a, task=None, return_type="avg"):
        return torch.zeros(z.shape[:-1])


def test_mppi_converges_to_the_best_action_for_every_environment():
    cfg = TDMPC2Config(
        num_samples=256,
        num_elites=32,
        num_pi_trajs=4,
        iterations=6,
        horizon=2,
        adaptive_horizon=True,
        horizon_max=4,
        latent_dim=8,
    )
    E = 3
    horizon = torch.tensor([2, 3, 4])
    res = plan(
        QuadraticRewardModel(),
        torch.zeros(E, 1),
        horizon,
        torch.zeros(E, 4, 1),
        torch.ones(E, dtype=torch.bool),
        cfg,
        discount=0.9,
        eval_mode=True,
    )
    assert res.action.shape == (E, 1)
    assert torch.allclose(res.action, torch.full((E, 1), 0.5), atol=0.05)
    # mean and std are zero past each environment's own horizon
    for e, h in enumerate(horizon.tolist()):
        assert (res.std[e, :h] > 0).all() and (res.std[e, h:] == 0).all()
    assert (res.sigma_bar < 0.2).all()  # a concentrated proposal


def test_episodic_planning_adds_nothing_after_a_predicted_termination():
    """With the termination head saying 'terminal' for every state, the return of a sequence is
    its first reward alone (no later rewards, no terminal value); saying 'never' gives the
    ordinary return."""
    import torch

    from endonav.agents.config import TDMPC2Config
    from endonav.agents.planner import mppi_return
    from endonav.agents.world_model import WorldModel

    torch.manual_seed(0)
    cfg = TDMPC2Config(enc_dim=16, mlp_dim=16, latent_dim=16, num_q=2, num_bins=11,
                       lstm_dim=0, episodic=True)
    m = WorldModel(cfg, 5, 2).eval()
    torch.nn.init.normal_(m._reward[-1].weight, std=0.5)  # a non-zero reward head
    z = torch.softmax(torch.randn(3, 4, 16), -1)
    a = torch.rand(3, 4, 3, 2) * 2 - 1
    h = torch.tensor([3, 3, 2])
    m.termination = lambda z, task=None, logits=False: torch.ones(z.shape[:-1])
    G = mppi_return(m, z, a, h, 0.9)
    assert torch.allclose(G, m.reward_value(z, a[:, :, 0]), atol=1e-6)
    m.termination = lambda z, task=None, logits=False: torch.zeros(z.shape[:-1])
    G_open = mppi_return(m, z, a, h, 0.9)
    m._termination = None  # the non-episodic path: the same numbers
    assert torch.allclose(G_open, mppi_return(m, z, a, h, 0.9), atol=1e-6)
