"""The fast paths compute what the reference code does: the batched Q ensemble equals five
separate Q-functions, the CUDA-graph update and plan code (run eagerly on the CPU) equals the
normal update and plan, and checkpoints load across the speed switches."""

import json

import pytest
import torch
import torch.nn.functional as F

from endonav.agents.layers import QEnsemble
from endonav.agents.planner import sample_categorical
from endonav.agents.tdmpc2 import LOSS_KEYS, TDMPC2
from endonav.agents.train import Trainer

from .conftest import act_side_by_side, tiny_tdmpc2
from .test_agents import random_buffer


def per_head_q(ens: QEnsemble, x: torch.Tensor, i: int) -> torch.Tensor:
    """Q-function i of the ensemble as its own modules: Linear, LayerNorm, Mish, twice, then
    the linear head (the reference's per-head nn.Sequential, with member i's weights)."""
    hidden = ens.l1.weight.shape[-1]
    l1, l2 = torch.nn.Linear(x.shape[-1], hidden), torch.nn.Linear(hidden, hidden)
    head = torch.nn.Linear(hidden, ens.head.weight.shape[-1])
    ln1, ln2 = torch.nn.LayerNorm(hidden), torch.nn.LayerNorm(hidden)
    with torch.no_grad():
        for lin, src in ((l1, ens.l1), (l2, ens.l2), (head, ens.head)):
            lin.weight.copy_(src.weight[i].T)
            lin.bias.copy_(src.bias[i, 0])
        for ln, w, b in ((ln1, ens.ln1_w, ens.ln1_b), (ln2, ens.ln2_w, ens.ln2_b)):
            ln.weight.copy_(w[i, 0])
            ln.bias.copy_(b[i, 0])
    return head(F.mish(ln2(l2(F.mish(ln1(l1(x)))))))


def test_batched_q_ensemble_equals_the_separate_q_functions():
    ens = QEnsemble(num_q=5, in_dim=6, hidden=16, out_dim=11, dropout=0.0).eval()
    with torch.no_grad():  # every member different (the head starts at zero)
        for p in ens.parameters():
            p.normal_(0.0, 0.5)
    x = torch.randn(3, 7, 6)
    out = ens(x)
    assert out.shape == (5, 3, 7, 11)
    for i in range(5):
        torch.testing.assert_close(out[i], per_head_q(ens, x, i), rtol=1e-5, atol=1e-5)
    members = torch.tensor([4, 1])
    torch.testing.assert_close(ens(x, members=members), out[members])
    torch.testing.assert_close(ens(x, detach=True), out)
    # detach=True: gradients reach the input but not the ensemble's weights
    xg = x.clone().requires_grad_(True)
    ens(xg, detach=True).sum().backward()
    assert xg.grad is not None and all(p.grad is None for p in ens.parameters())


def test_sample_categorical_is_torch_multinomial_draw_for_draw():
    w = torch.rand(40, 64)
    w = w / w.sum(1, keepdim=True)
    torch.manual_seed(5)
    ref = torch.multinomial(w, 1)
    torch.manual_seed(5)
    assert torch.equal(sample_categorical(w), ref)


def _agent_pair(**cfg):
    torch.manual_seed(0)
    normal = TDMPC2(tiny_tdmpc2(**cfg), obs_dim=3, action_dim=2, episode_length=25)
    torch.manual_seed(0)
    fast = TDMPC2(tiny_tdmpc2(**cfg), obs_dim=3, action_dim=2, episode_length=25)
    assert not fast.use_graph  # on the CPU the switch is off ...
    fast.use_graph = True  # ... and forced on here, the graphed code runs eagerly
    return normal, fast


@pytest.mark.parametrize("lstm", [0, 8])
def test_graphed_update_code_matches_the_normal_update(lstm):
    normal, fast = _agent_pair(lstm_dim=lstm, lstm_window=4)
    buf_a, buf_b = random_buffer(), random_buffer()  # same seed: the same batches
    before = {k: v.clone() for k, v in normal.model.state_dict().items()}
    for i in range(4):
        torch.manual_seed(100 + i)
        a = normal.update(buf_a)
        torch.manual_seed(100 + i)
        b = fast.update(buf_b)
        assert set(a) == set(b) == set(LOSS_KEYS)
        for k in LOSS_KEYS:
            assert torch.equal(a[k].float(), b[k]), (i, k)
    assert fast._static is not None and fast.num_updates == normal.num_updates == 4
    sa, sb = normal.state_dict(), fast.state_dict()
    for k, v in sa["model"].items():
        assert torch.equal(v, sb["model"][k]), k
    for opt in ("optim", "pi_optim"):
        for pid, st in sa[opt]["state"].items():
            for k, v in st.items():
                assert torch.equal(v, sb[opt]["state"][pid][k]), (opt, pid, k)
    assert torch.equal(normal.scale.value, fast.scale.value)
    assert not torch.equal(before["_pi.0.weight"], sa["model"]["_pi.0.weight"])  # it learned
    assert not torch.equal(before["_Qs.l1.weight"], sa["model"]["_Qs.l1.weight"])


def test_graphed_plan_code_matches_the_normal_plan():
    normal, fast = _agent_pair(adaptive_horizon=True, horizon_max=5, lstm_dim=8, lstm_window=3)
    sa, _ = act_side_by_side(normal, fast, ("prev_mean", "sigma_bar", "horizon", "last_horizon"))
    assert (sa.horizon > 3).any()  # the adaptive horizon was exercised


def test_checkpoint_without_the_speed_switches_still_loads(tmp_path):
    """Checkpoints written before `cuda_graph` existed (or with other speed settings) resume."""
    kw = dict(eval_episodes=1, log=lambda *a: None, env_kwargs={"max_episode_steps": 20})
    t = Trainer("tdmpc2", "Pendulum-v1", 0, tmp_path, cfg=tiny_tdmpc2(), **kw)
    t.run(40)
    t.save_checkpoint()
    meta = tmp_path / "checkpoint" / "state" / "state.json"
    doc = json.loads(meta.read_text())
    config = dict((k, v) for _, k, v in (row for row in doc["tree"]["__dict__"]))["config"]
    config["__dict__"] = [row for row in config["__dict__"] if row[1] != "cuda_graph"]
    meta.write_text(json.dumps(doc))
    other = Trainer("tdmpc2", "Pendulum-v1", 0, tmp_path, cfg=tiny_tdmpc2(cuda_graph=False), **kw)
    other.load_checkpoint(tmp_path / "checkpoint")
    assert other.agent.num_updates == t.agent.num_updates > 0
    for k, v in t.agent.model.state_dict().items():
        assert torch.equal(v, other.agent.model.state_dict()[k]), k
