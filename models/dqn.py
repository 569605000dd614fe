"""The offloading decision's learner (the paper's "Offloading Decision" and "System Implementation"): a DQN
with proportional prioritised experience replay (Schaul et al., 2016), trained centrally, executed anywhere
as a small self-describing ONNX file (``export_policy``; read by ``livemap.control`` without torch).

Paper settings (``DqnConfig`` defaults): a [256, 256] fully connected network with LeakyReLU, learning rate
5e-4, batch 512, gamma 0.9, epsilon-greedy exploration decayed during training. PER: a sum tree over the
priorities, sampling probability p_i^alpha / sum p^alpha, importance weights (N P(i))^-beta / max with beta
annealed to 1, new transitions at the maximum priority seen; a target network copied every
``target_every`` updates. Seeded; ``state_dict``/``load_state_dict`` checkpoint the agent and the buffer.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

POLICY_KIND = "offloading-policy"


@dataclass(frozen=True)
class DqnConfig:
    hidden: tuple[int, ...] = (256, 256)
    learning_rate: float = 5e-4
    batch_size: int = 512
    gamma: float = 0.9
    epsilon_start: float = 0.5
    epsilon_end: float = 0.05
    epsilon_decay_steps: int = 20_000  # linear decay over this many decisions
    buffer_size: int = 100_000
    per_alpha: float = 0.6
    per_beta_start: float = 0.4  # annealed to 1 over epsilon_decay_steps
    per_epsilon: float = 1e-3  # added to |TD error| so no transition gets probability 0
    target_every: int = 500  # updates between target-network copies
    learn_start: int = 1_000  # transitions before the first update
    seed: int = 0


# ------------------------------------------------------------------------------------------ replay


class SumTree:
    """A complete binary tree whose leaves hold priorities and whose inner nodes hold their sums: sampling
    proportional to priority and updating one priority both cost O(log N). (No well-kept package offers this
    for numpy: the RL libraries that have one bring their own framework.)"""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.size = 1
        while self.size < capacity:
            self.size *= 2
        self.tree = np.zeros(2 * self.size, np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def update(self, index: np.ndarray, priority: np.ndarray) -> None:
        for i, p in zip(np.atleast_1d(index), np.atleast_1d(priority)):
            node = int(i) + self.size
            self.tree[node] = float(p)
            node //= 2
            while node >= 1:
                self.tree[node] = self.tree[2 * node] + self.tree[2 * node + 1]
                node //= 2

    def get(self, index: np.ndarray) -> np.ndarray:
        return self.tree[np.asarray(index) + self.size]

    def find(self, mass: np.ndarray) -> np.ndarray:
        """For each value in [0, total): the leaf whose cumulative range contains it."""
        mass = np.array(mass, np.float64, copy=True)
        node = np.ones(len(mass), np.int64)
        while node[0] < self.size:
            left = 2 * node
            go_right = mass >= self.tree[left]
            mass = np.where(go_right, mass - self.tree[left], mass)
            node = np.where(go_right, left + 1, left)
        return np.minimum(node - self.size, self.capacity - 1)


class PrioritizedReplay:
    """Proportional PER over fixed-size arrays of (state, action, reward, next state, done)."""

    def __init__(self, capacity: int, state_dim: int, alpha: float, epsilon: float, rng: np.random.Generator):
        self.capacity, self.alpha, self.epsilon, self.rng = capacity, alpha, epsilon, rng
        self.tree = SumTree(capacity)
        self.states = np.zeros((capacity, state_dim), np.float32)
        self.next_states = np.zeros((capacity, state_dim), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.count = 0
        self.cursor = 0
        self.max_priority = 1.0

    def __len__(self) -> int:
        return self.count

    def add(self, state, action: int, reward: float, next_state, done: bool) -> None:
        i = self.cursor
        self.states[i], self.actions[i], self.rewards[i] = state, action, reward
        self.next_states[i], self.dones[i] = next_state, float(done)
        self.tree.update(np.array([i]), np.array([self.max_priority ** self.alpha]))
        self.cursor = (i + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def sample(self, batch: int, beta: float) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
        """Indices, importance weights (max 1) and the transitions: stratified over the priority mass."""
        if self.count == 0:
            raise ValueError("the replay buffer is empty")
        total = self.tree.total
        bounds = np.linspace(0.0, total, batch + 1)
        mass = self.rng.uniform(bounds[:-1], bounds[1:])
        index = self.tree.find(np.minimum(mass, np.nextafter(total, 0)))
        probability = self.tree.get(index) / total
        weights = (self.count * probability) ** (-beta)
        weights /= weights.max()
        return index, weights.astype(np.float32), (self.states[index], self.actions[index], self.rewards[index],
                                                    self.next_states[index], self.dones[index])

    def update_priorities(self, index: np.ndarray, td_error: np.ndarray) -> None:
        priority = np.abs(td_error) + self.epsilon
        self.max_priority = max(self.max_priority, float(priority.max()))
        self.tree.update(index, priority ** self.alpha)


# ------------------------------------------------------------------------------------------ the agent


class QNetwork(nn.Module):
    """State normalised by (x - mean) / std inside the network, so the exported file takes raw states."""

    def __init__(self, state_dim: int, actions: int, hidden: tuple[int, ...]):
        super().__init__()
        layers, width = [], state_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.LeakyReLU()]
            width = h
        layers.append(nn.Linear(width, actions))
        self.body = nn.Sequential(*layers)
        self.register_buffer("mean", torch.zeros(state_dim))
        self.register_buffer("std", torch.ones(state_dim))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.body((state - self.mean) / self.std)


class DqnAgent:
    def __init__(self, state_dim: int, actions: int, config: DqnConfig = DqnConfig(),
                 state_mean=None, state_std=None):
        self.config, self.state_dim, self.actions = config, state_dim, actions
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.online = QNetwork(state_dim, actions, config.hidden)
        if state_mean is not None:
            self.online.mean.copy_(torch.as_tensor(state_mean, dtype=torch.float32))
        if state_std is not None:
            self.online.std.copy_(torch.as_tensor(np.maximum(state_std, 1e-6), dtype=torch.float32))
        self.target = QNetwork(state_dim, actions, config.hidden)
        self.target.load_state_dict(self.online.state_dict())
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=config.learning_rate)
        self.replay = PrioritizedReplay(config.buffer_size, state_dim, config.per_alpha, config.per_epsilon, self.rng)
        self.decisions = 0
        self.updates = 0

    @property
    def progress(self) -> float:
        return min(self.decisions / max(self.config.epsilon_decay_steps, 1), 1.0)

    @property
    def epsilon(self) -> float:
        c = self.config
        return c.epsilon_start + (c.epsilon_end - c.epsilon_start) * self.progress

    @property
    def per_beta(self) -> float:
        c = self.config
        return c.per_beta_start + (1.0 - c.per_beta_start) * self.progress

    def greedy(self, state) -> int:
        with torch.no_grad():
            q = self.online(torch.as_tensor(np.asarray(state, np.float32)).unsqueeze(0))
        return int(torch.argmax(q, dim=1).item())

    def act(self, state) -> int:
        """Epsilon-greedy (training)."""
        self.decisions += 1
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.actions))
        return self.greedy(state)

    def remember(self, state, action: int, reward: float, next_state, done: bool) -> None:
        self.replay.add(state, action, reward, next_state, done)

    def learn(self) -> float | None:
        """One update from a prioritised batch; the loss, or None before ``learn_start`` transitions."""
        c = self.config
        if len(self.replay) < max(c.learn_start, 1):
            return None
        index, weights, (s, a, r, s2, done) = self.replay.sample(min(c.batch_size, len(self.replay)), self.per_beta)
        s, s2 = torch.as_tensor(s), torch.as_tensor(s2)
        q = self.online(s).gather(1, torch.as_tensor(a).unsqueeze(1)).squeeze(1)
        with torch.no_grad():
            target = torch.as_tensor(r) + c.gamma * (1.0 - torch.as_tensor(done)) * self.target(s2).max(dim=1).values
        td = target - q
        loss = (torch.as_tensor(weights) * nn.functional.smooth_l1_loss(q, target, reduction="none")).mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.replay.update_priorities(index, td.detach().numpy())
        self.updates += 1
        if self.updates % c.target_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        return float(loss.item())

    # -- checkpoints ------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        rb = self.replay
        return {"config": asdict(self.config), "online": self.online.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.optimizer.state_dict(), "decisions": self.decisions, "updates": self.updates,
                "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "replay": {"states": rb.states[:rb.count], "next_states": rb.next_states[:rb.count],
                           "actions": rb.actions[:rb.count], "rewards": rb.rewards[:rb.count],
                           "dones": rb.dones[:rb.count], "cursor": rb.cursor, "max_priority": rb.max_priority,
                           "priorities": rb.tree.get(np.arange(rb.count))}}

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.decisions, self.updates = int(state["decisions"]), int(state["updates"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        rb, saved = self.replay, state["replay"]
        n = len(saved["actions"])
        rb.states[:n], rb.next_states[:n], rb.actions[:n] = saved["states"], saved["next_states"], saved["actions"]
        rb.rewards[:n], rb.dones[:n] = saved["rewards"], saved["dones"]
        rb.count, rb.cursor, rb.max_priority = n, int(saved["cursor"]), float(saved["max_priority"])
        rb.tree.update(np.arange(n), saved["priorities"])


# ------------------------------------------------------------------------------------------ export


def export_policy(agent: DqnAgent, path: Path | str, *, state_names: list[str], action_partitions: list[int],
                  version: str, reward: str = "-latency_s") -> Path:
    """The greedy policy as ONNX: input ``state`` (N, D) float32 raw (normalised inside), output ``q`` (N, A);
    its metadata names the state layout, the normalisation, the action set and the version."""
    import onnx

    if len(state_names) != agent.state_dim or len(action_partitions) != agent.actions:
        raise ValueError("state_names and action_partitions must match the network's input and output")
    path = Path(path)
    model = agent.online.eval()
    program = torch.onnx.export(model, (torch.zeros(2, agent.state_dim),), None, dynamo=True, opset_version=18,
                                input_names=["state"], output_names=["q"],
                                dynamic_shapes=({0: torch.export.Dim("N")},), verbose=False)
    proto = program.model_proto
    proto.ir_version = min(proto.ir_version, 9)  # as the VAE export: what older onnxruntime releases accept
    meta = {"livemap.kind": POLICY_KIND, "livemap.version": version, "state_names": json.dumps(state_names),
            "state_mean": json.dumps([float(x) for x in model.mean]),
            "state_std": json.dumps([float(x) for x in model.std]),
            "actions": json.dumps([int(y) for y in action_partitions]), "reward": reward,
            "config": json.dumps(asdict(agent.config))}
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(path))
    return path
