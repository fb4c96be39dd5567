"""The agents act on batches of environments and learn from a replay buffer."""

import copy

import numpy as np
import torch

from endonav.agents.buffer import ReplayBuffer
from endonav.agents.sac import SAC
from endonav.agents.tdmpc2 import TDMPC2

from .conftest import tiny_sac, tiny_tdmpc2


def random_buffer(obs_dim=3, action_dim=2, episodes=6, length=25, envs=2, task=False):
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(obs_dim, action_dim, capacity=5000, seed=0)
    for t in range(episodes * length // envs):
        obs = rng.normal(size=(envs, obs_dim))
        a = rng.uniform(-1, 1, (envs, action_dim))
        reward = np.tanh(obs[:, 0] + a[:, 0])  # a learnable reward
        end = np.full(envs, (t + 1) % length == 0)
        buf.add(
            obs,
            a,
            reward,
            obs + 0.1 * a.sum(-1, keepdims=True),
            np.zeros(envs, bool),
            end,
            task_id=(np.arange(envs) if task else None),
        )
    return buf


def test_tdmpc2_acts_on_a_batch_of_envs_with_a_horizon_per_env():
    agent = TDMPC2(
        tiny_tdmpc2(adaptive_horizon=True, horizon_max=6, lstm_dim=8, lstm_window=3),
        obs_dim=3,
        action_dim=2,
        episode_length=100,
    )
    state = agent.new_acting_state(4)
    obs = np.random.default_rng(0).normal(size=(4, 3))
    a = agent.act(obs, np.ones(4, bool), state)
    assert a.shape == (4, 2) and (np.abs(a) <= 1).all()
    assert (state.last_horizon == 3).all()  # H_0 = H_base
    # an untrained model leaves the proposal dispersed: every env extends its next horizon
    expected = torch.clamp(3 + torch.ceil(state.sigma_bar / 0.2 - 1).clamp(min=0), max=6)
    assert torch.equal(state.horizon, expected.long()) and (state.horizon > 3).all()
    state.horizon[:] = 5
    agent.act(obs, np.array([True, False, False, True]), state)
    assert state.last_horizon.tolist() == [3, 5, 5, 3]  # a new episode plans from H_base


def test_tdmpc2_world_model_loss_falls_on_a_fixed_dataset():
    torch.manual_seed(0)
    agent = TDMPC2(tiny_tdmpc2(lr=3e-3, batch_size=64), obs_dim=3, action_dim=2, episode_length=25)
    buf = random_buffer()
    first = agent.update(buf)
    for _ in range(60):
        last = agent.update(buf)
    assert float(last["reward_loss"]) < 0.7 * float(first["reward_loss"])
    assert float(last["total_loss"]) < float(first["total_loss"])
    assert agent.num_updates == 61


def test_multitask_tdmpc2_updates_with_task_ids_and_lstm():
    agent = TDMPC2(
        tiny_tdmpc2(num_tasks=2, lstm_dim=8, lstm_window=4),
        obs_dim=3,
        action_dim=2,
        episode_length=25,
    )
    emb = agent.model._task_emb.weight.detach().clone()
    out = agent.update(random_buffer(task=True))
    assert np.isfinite(float(out["total_loss"]))
    assert not torch.equal(emb, agent.model._task_emb.weight)  # the embedding learns
    a = agent.act(np.zeros((2, 3)), np.ones(2, bool), agent.new_acting_state(2), task=[0, 1])
    assert a.shape == (2, 2)


def test_multitask_tdmpc2_state_carries_the_policy_gradient_on_the_task_embedding():
    # the policy loss leaves a gradient on the task embedding that adds to the next update:
    # a copy restored from state_dict() must make the same next update as the original
    cfg = tiny_tdmpc2(num_tasks=2)
    buf = random_buffer(task=True)
    a = TDMPC2(cfg, obs_dim=3, action_dim=2, episode_length=25)
    a.update(buf)
    state = copy.deepcopy(a.state_dict())  # (as saved: no tensor shared with `a`)
    assert set(state["grads"]) == {"_task_emb.weight"}
    assert float(state["grads"]["_task_emb.weight"].abs().sum()) > 0
    b, c = (TDMPC2(cfg, obs_dim=3, action_dim=2, episode_length=25) for _ in range(2))
    b.load_state_dict(copy.deepcopy(state))
    c.load_state_dict({k: v for k, v in copy.deepcopy(state).items() if k != "grads"})
    assert c.model._task_emb.weight.grad is None
    for agent in (a, b, c):
        buf.rng.manual_seed(7)
        torch.manual_seed(7)
        agent.update(buf)
    assert torch.equal(a.model._task_emb.weight, b.model._task_emb.weight)
    assert not torch.equal(a.model._task_emb.weight, c.model._task_emb.weight)


def test_sac_evaluates_with_the_mean_action_and_explores_in_training():
    agent = SAC(tiny_sac(), obs_dim=3, action_dim=2, episode_length=25)
    obs = np.random.default_rng(1).normal(size=(3, 3))
    first = np.ones(3, bool)
    eval_a = [agent.act(obs, first, agent.new_acting_state(3), eval_mode=True) for _ in range(2)]
    train_a = [agent.act(obs, first, agent.new_acting_state(3)) for _ in range(2)]
    assert np.array_equal(*eval_a) and not np.array_equal(*train_a)
    assert eval_a[0].shape == (3, 2) and (np.abs(train_a[0]) <= 1).all()


def test_sac_lstm_window_resets_at_episode_start():
    agent = SAC(tiny_sac(lstm_window=4), obs_dim=3, action_dim=2, episode_length=25)
    state = agent.new_acting_state(2)
    for _ in range(6):
        agent.act(np.ones((2, 3)), np.zeros(2, bool), state)
    assert state.window.length.tolist() == [4, 4]  # a full window
    agent.act(np.ones((2, 3)), np.array([True, False]), state)
    assert state.window.length.tolist() == [1, 4]


def test_sac_critic_fits_the_rewards_of_a_fixed_dataset():
    torch.manual_seed(0)
    agent = SAC(
        tiny_sac(gamma=0.0, batch_size=64, q_lr=3e-3), obs_dim=3, action_dim=2, episode_length=25
    )
    buf = random_buffer()
    first = float(agent.update(buf)["q_loss"])
    for _ in range(80):
        last = float(agent.update(buf)["q_loss"])
    assert last < 0.5 * first  # with gamma = 0 the critics regress the reward
