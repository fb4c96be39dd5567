import torch

from endonav.agents.config import MODEL_SIZES, TDMPC2Config
from endonav.agents.layers import LSTMEmbedder, SimNorm
from endonav.agents.world_model import WorldModel

from .conftest import tiny_tdmpc2


def test_default_config_is_the_papers_5M_model():
    cfg = TDMPC2Config()
    assert (cfg.enc_dim, cfg.mlp_dim, cfg.latent_dim, cfg.num_enc_layers) == (256, 512, 512, 2)
    assert (cfg.num_q, cfg.simnorm_dim, cfg.num_bins) == (5, 8, 101)
    assert (cfg.buffer_size, cfg.batch_size, cfg.horizon, cfg.horizon_tau) == (10**7, 1024, 3, 0.2)
    # endonav's observation (18 numbers) and action (4 speeds): about 5M parameters
    n = WorldModel(cfg, obs_dim=18, action_dim=4).total_params
    assert 4.5e6 < n < 5.5e6, n
    assert MODEL_SIZES[5]["latent_dim"] == 512


def test_simnorm_latents_are_points_on_simplices():
    z = SimNorm(8)(torch.randn(5, 64))
    groups = z.view(5, 8, 8)
    assert (groups >= 0).all() and torch.allclose(groups.sum(-1), torch.ones(5, 8))


def test_lstm_feature_at_t_ignores_later_observations():
    emb = LSTMEmbedder(3, 8)
    seq = torch.randn(2, 6, 3)
    changed = seq.clone()
    changed[:, 4:] += 10.0
    a, b = emb(seq), emb(changed)
    assert torch.allclose(a[:, :4], b[:, :4]) and not torch.allclose(a[:, 4:], b[:, 4:])


def test_task_embedding_makes_latents_task_specific():
    m = WorldModel(tiny_tdmpc2(num_tasks=3), obs_dim=4, action_dim=2)
    torch.nn.init.normal_(m._task_emb.weight)
    obs = torch.randn(1, 4).expand(3, 4)
    z = m.encode(obs, torch.tensor([0, 1, 2]))
    assert not torch.allclose(z[0], z[1]) and not torch.allclose(z[1], z[2])


def test_target_q_follows_the_online_q_by_ema():
    m = WorldModel(tiny_tdmpc2(tau=0.25), obs_dim=4, action_dim=2)
    w, wt = m._Qs.l1.weight, m._target_Qs.l1.weight
    before = wt.detach().clone()
    with torch.no_grad():
        w.add_(1.0)
    m.soft_update_target_Q()
    assert torch.allclose(wt, before + 0.25 * (w.detach() - before))
