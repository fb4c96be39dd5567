"""The opt-in bf16 mixed precision of TD-MPC2 (`TDMPC2Config.amp`): the forward passes of the
update and of the planner run under CPU autocast here (CUDA autocast on a GPU); parameters,
optimiser state, losses and the EMA stay float32; "off" computes exactly what it did before
(checked against the pre-switch code once, bit for bit; here: "off" = the field left unset)."""

import json

import numpy as np
import pytest
import torch

from endonav.agents.checkpoint import CheckpointError
from endonav.agents.config import TDMPC2Config
from endonav.agents.tdmpc2 import LOSS_KEYS, TDMPC2
from endonav.agents.train import Trainer, _parse_overrides

from .conftest import act_side_by_side, tiny_tdmpc2
from .test_agents import random_buffer


def _agent(graph_code: bool = False, **cfg) -> TDMPC2:
    torch.manual_seed(0)
    agent = TDMPC2(tiny_tdmpc2(**cfg), obs_dim=3, action_dim=2, episode_length=25)
    agent.use_graph = graph_code  # True: the CUDA-graph path's code, run eagerly on the CPU
    return agent


def _updates(agent: TDMPC2, n: int, task: bool = False) -> list[dict]:
    buf = random_buffer(task=task)
    out = []
    for i in range(n):
        torch.manual_seed(100 + i)
        out.append(agent.update(buf))
    return out


def test_a_bad_amp_value_is_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"TDMPC2Config\.amp='fp16'.*'off', 'bf16'"):
        TDMPC2Config(amp="fp16")
    with pytest.raises(ValueError, match="amp"):
        _parse_overrides(["amp=half"], TDMPC2Config())
    assert _parse_overrides(["amp=bf16"], TDMPC2Config()).amp == "bf16"
    assert TDMPC2Config().amp == "off"


@pytest.mark.parametrize(
    "cfg, graph_code",
    [({}, False), ({"lstm_dim": 8, "lstm_window": 4}, True), ({"num_tasks": 2}, False)],
)
def test_bf16_update_learns_in_float32_with_bf16_matmuls(cfg, graph_code):
    agent = _agent(graph_code, amp="bf16", **cfg)
    seen = {}

    def record(name):  # a forward hook noting the dtype of the module's output
        def hook(module, inputs, output):
            seen.setdefault(name, output.dtype)

        return hook

    hooks = [  # the dtypes the forward passes produce
        agent.model._reward[-1].register_forward_hook(  # a plain Linear: the reward logits
            record("linear")
        ),
        agent.model._encoder[-1].register_forward_hook(record("simnorm")),
    ]
    if agent.model._embedder is not None:
        hooks.append(agent.model._embedder.register_forward_hook(record("lstm")))
    before = {k: v.clone() for k, v in agent.model.state_dict().items()}
    outs = _updates(agent, 3, task=cfg.get("num_tasks", 1) > 1)
    for h in hooks:
        h.remove()
    assert seen["linear"] == torch.bfloat16  # the matmuls ran in bf16 ...
    assert seen["simnorm"] == torch.float32  # latents leave SimNorm in float32
    if agent.model._embedder is not None:  # ... but not the LSTM (float16 on CUDA: layers.py)
        assert seen["lstm"] == torch.float32
    for out in outs:
        assert set(out) == set(LOSS_KEYS)
        for k, v in out.items():
            assert v.dtype == torch.float32 and torch.isfinite(v), k
    after = agent.model.state_dict()
    for k, v in after.items():
        assert v.dtype == torch.float32, k
        assert not torch.equal(v, before[k]), f"{k} did not change"  # incl. the EMA target Qs
    for opt in (agent.optim, agent.pi_optim):
        for st in opt.state.values():
            assert all(t.dtype == torch.float32 for t in st.values() if torch.is_tensor(t))
    assert agent.scale.value.dtype == torch.float32


def test_amp_off_is_bit_identical_to_the_config_without_the_field():
    plain, off, bf16 = _agent(), _agent(amp="off"), _agent(amp="bf16")
    assert plain.cfg == off.cfg
    a, b, c = _updates(plain, 3), _updates(off, 3), _updates(bf16, 3)
    for i in range(3):
        for k in LOSS_KEYS:
            assert torch.equal(a[i][k], b[i][k]), (i, k)
    for k, v in plain.model.state_dict().items():
        assert torch.equal(v, off.model.state_dict()[k]), k
    # and the switch does something
    assert not torch.equal(a[-1]["total_loss"], c[-1]["total_loss"])
    wa, wc = plain.model._Qs.l1.weight, bf16.model._Qs.l1.weight
    assert not torch.equal(wa, wc) and torch.allclose(wa, wc, atol=1e-2)


def test_bf16_plan_and_graphed_code_agree_and_stay_float32():
    cfg = dict(amp="bf16", adaptive_horizon=True, horizon_max=5, lstm_dim=8, lstm_window=3)
    normal, fast = _agent(**cfg), _agent(graph_code=True, **cfg)

    def float32_actions_and_state(step, a, state):
        assert a.dtype == np.float32 and np.isfinite(a).all() and np.abs(a).max() <= 1.0
        for k in ("prev_mean", "sigma_bar"):
            assert getattr(state, k).dtype == torch.float32, (step, k)

    act_side_by_side(normal, fast, ("prev_mean", "sigma_bar"), check=float32_actions_and_state)
    # the graphed update code computes the eager bf16 update exactly
    ua, ub = _updates(normal, 2), _updates(fast, 2)
    for i in range(2):
        for k in LOSS_KEYS:
            assert torch.equal(ua[i][k].float(), ub[i][k]), (i, k)
    # the policy prior alone (mpc=False) under autocast too
    prior = _agent(amp="bf16", mpc=False)
    obs = np.random.default_rng(1).normal(size=(2, 3))
    act = prior.act(obs, np.ones(2, bool), prior.new_acting_state(2))
    assert act.dtype == np.float32 and np.isfinite(act).all()


def test_checkpoints_record_amp_and_old_ones_load_as_off(tmp_path):
    kw = dict(eval_episodes=1, log=lambda *a: None, env_kwargs={"max_episode_steps": 20})
    t = Trainer("tdmpc2", "Pendulum-v1", 0, tmp_path, cfg=tiny_tdmpc2(amp="bf16"), **kw)
    t.run(40)
    t.save_checkpoint()
    meta = tmp_path / "checkpoint" / "state" / "state.json"
    doc = json.loads(meta.read_text())
    config = dict((k, v) for _, k, v in doc["tree"]["__dict__"])["config"]
    assert ["str", "amp", "bf16"] in config["__dict__"]
    again = Trainer("tdmpc2", "Pendulum-v1", 0, tmp_path, cfg=tiny_tdmpc2(amp="bf16"), **kw)
    again.load_checkpoint(tmp_path / "checkpoint")
    assert again.agent.num_updates == t.agent.num_updates > 0
    off = Trainer("tdmpc2", "Pendulum-v1", 0, tmp_path, cfg=tiny_tdmpc2(), **kw)
    with pytest.raises(CheckpointError, match=r"config differs.*\(amp\)"):
        off.load_checkpoint(tmp_path / "checkpoint")
    # a checkpoint written before the field existed ran in float32: it loads as "off"
    config["__dict__"] = [row for row in config["__dict__"] if row[1] != "amp"]
    meta.write_text(json.dumps(doc))
    off.load_checkpoint(tmp_path / "checkpoint")
    for k, v in t.agent.model.state_dict().items():
        assert torch.equal(v, off.agent.model.state_dict()[k]), k
    with pytest.raises(CheckpointError, match=r"\(amp\)"):
        again.load_checkpoint(tmp_path / "checkpoint")
