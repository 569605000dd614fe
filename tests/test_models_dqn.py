"""The DQN with prioritised replay: the sum tree, sampling frequencies that follow the priorities, learning a
known small problem, checkpoint and resume, and an exported policy that chooses what torch chooses."""

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from models.dqn import DqnAgent, DqnConfig, PrioritizedReplay, SumTree, export_policy


def test_the_sum_tree_keeps_sums_and_finds_by_mass():
    tree = SumTree(5)
    tree.update(np.arange(5), np.array([1.0, 2.0, 3.0, 4.0, 0.0]))
    assert tree.total == 10.0
    # cumulative ranges: [0,1) -> 0, [1,3) -> 1, [3,6) -> 2, [6,10) -> 3; leaf 4 (priority 0) is never found
    assert tree.find(np.array([0.0, 0.99, 1.0, 2.5, 3.0, 5.99, 6.0, 9.99])).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    tree.update(np.array([1]), np.array([0.5]))
    assert tree.total == 8.5 and tree.find(np.array([1.4, 1.5])).tolist() == [1, 2]


def test_sampling_frequencies_follow_the_priorities():
    rng = np.random.default_rng(0)
    replay = PrioritizedReplay(4, 1, alpha=1.0, epsilon=0.0, rng=rng)
    for k in range(4):
        replay.add([k], 0, 0.0, [k], False)
    replay.update_priorities(np.arange(4), np.array([1.0, 2.0, 3.0, 4.0]))
    counts = np.zeros(4)
    for _ in range(2000):
        index, weights, _ = replay.sample(10, beta=1.0)
        counts += np.bincount(index, minlength=4)
    share = counts / counts.sum()
    np.testing.assert_allclose(share, [0.1, 0.2, 0.3, 0.4], atol=0.01)  # 20,000 draws: sigma ~ 0.004
    # importance weights (N P(i))^-beta, divided by the batch's largest: with one draw per quarter of the mass
    # (stratified), a batch of 4 from priorities 1:2:3:4 holds leaves 0, 1, 2, 3 once each... except where a
    # stratum straddles two leaves; whatever it drew, the weights are 1 / (4 P(i)) over their maximum.
    index, weights, _ = replay.sample(4, beta=1.0)
    expected = 1.0 / (4 * np.array([0.1, 0.2, 0.3, 0.4])[index])
    np.testing.assert_allclose(weights, expected / expected.max(), rtol=1e-5)


def test_new_transitions_enter_at_the_maximum_priority():
    replay = PrioritizedReplay(8, 1, alpha=0.5, epsilon=0.0, rng=np.random.default_rng(1))
    replay.add([0], 0, 0.0, [0], False)
    replay.update_priorities(np.array([0]), np.array([9.0]))
    replay.add([1], 0, 0.0, [1], False)
    assert replay.tree.get(np.array([1]))[0] == pytest.approx(9.0 ** 0.5)


def bandit_step(state: np.ndarray, action: int) -> float:
    """Reward -latency of a known two-state problem: in state 0 action 2 is best, in state 1 action 0."""
    best = 2 if state[0] < 0.5 else 0
    return -abs(action - best) * 0.1


def _run(agent: DqnAgent, states: np.ndarray) -> None:
    for state in states:
        action = agent.act(state)
        agent.remember(state, action, bandit_step(state, action), state, True)
        agent.learn()


BANDIT = DqnConfig(hidden=(32, 32), batch_size=64, learn_start=64, epsilon_decay_steps=1500, target_every=50,
                   learning_rate=5e-3, gamma=0.0, buffer_size=4096, seed=3)


def _bandit_states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.integers(0, 2, n), np.ones(n)], axis=1).astype(np.float32)


@pytest.mark.slow
def test_the_agent_learns_a_known_contextual_bandit():
    agent = DqnAgent(2, 3, BANDIT)
    _run(agent, _bandit_states(2000, 4))
    assert agent.greedy(np.array([0.0, 1.0])) == 2 and agent.greedy(np.array([1.0, 1.0])) == 0
    assert agent.epsilon == pytest.approx(BANDIT.epsilon_end) and agent.per_beta == pytest.approx(1.0)


def test_a_resumed_agent_continues_exactly_as_the_uninterrupted_one(tmp_path):
    config = DqnConfig(hidden=(16,), batch_size=16, learn_start=16, epsilon_decay_steps=200, target_every=10,
                       buffer_size=256, seed=5)
    first, rest = _bandit_states(120, 6), _bandit_states(60, 7)
    straight = DqnAgent(2, 3, config)
    _run(straight, first)
    torch.save(straight.state_dict(), tmp_path / "ckpt.pt")
    resumed = DqnAgent(2, 3, config)
    resumed.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    _run(straight, rest)
    _run(resumed, rest)
    assert (resumed.decisions, resumed.updates) == (straight.decisions, straight.updates) == (180, 165)
    for a, b in zip(straight.online.state_dict().values(), resumed.online.state_dict().values()):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(straight.replay.tree.tree, resumed.replay.tree.tree)


def test_the_exported_policy_chooses_what_torch_chooses(tmp_path):
    agent = DqnAgent(4, 5, DqnConfig(seed=1), state_mean=[1, 2, 3, 4], state_std=[2, 2, 2, 2])
    path = export_policy(agent, tmp_path / "policy.onnx", state_names=["a", "b", "c", "d"],
                         action_partitions=[0, 1, 2, 3, 4], version="test")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    states = np.random.default_rng(2).normal(2.0, 3.0, (200, 4)).astype(np.float32)
    q_onnx = session.run(None, {"state": states})[0]
    with torch.no_grad():
        q_torch = agent.online(torch.as_tensor(states)).numpy()
    np.testing.assert_allclose(q_onnx, q_torch, rtol=1e-4, atol=1e-5)
    assert (q_onnx.argmax(1) == q_torch.argmax(1)).all()
    meta = session.get_modelmeta().custom_metadata_map
    assert meta["livemap.kind"] == "offloading-policy" and json.loads(meta["actions"]) == [0, 1, 2, 3, 4]
    assert json.loads(meta["state_mean"]) == [1.0, 2.0, 3.0, 4.0] and json.loads(meta["state_names"])[0] == "a"
