"""The learned policy without torch: the ONNX runner chooses what the torch network chooses, refuses files that
are not a policy of this state layout, and the one state layout is what the Env observes."""

import numpy as np
import onnx
import pytest
import torch

from livemap.control.learned import LearnedPolicy
from livemap.control.policy import ChannelQuality, Hardware, VehicleReport
from livemap.control.state import STATE_NAMES, SystemState, queued_vehicles, state_vector
from livemap.onnx_model import ModelError
from models.dqn import DqnAgent, DqnConfig, export_policy

D = len(STATE_NAMES)


def make_policy_file(path, seed=1, state_names=STATE_NAMES, mean=None):
    mean = np.arange(D, dtype=np.float32) if mean is None else mean
    agent = DqnAgent(len(state_names), 5, DqnConfig(seed=seed), state_mean=mean[:len(state_names)],
                     state_std=np.full(len(state_names), 2.0))
    export_policy(agent, path, state_names=list(state_names), action_partitions=[0, 1, 2, 3, 4], version="test")
    return agent


def test_the_runner_chooses_what_torch_chooses(tmp_path):
    agent = make_policy_file(tmp_path / "p.onnx")
    policy = LearnedPolicy(tmp_path / "p.onnx")
    states = np.random.default_rng(2).normal(3.0, 4.0, (300, D)).astype(np.float32)
    with torch.no_grad():
        q_torch = agent.online(torch.as_tensor(states)).numpy()
    np.testing.assert_allclose(policy.q_values(states), q_torch, rtol=1e-4, atol=1e-5)
    assert policy.choose(states) == q_torch.argmax(1).tolist()
    assert policy.choose(states[7]) == [agent.greedy(states[7])]
    assert policy.version == "test" and policy.actions == [0, 1, 2, 3, 4]


def test_an_unreported_value_reads_as_the_training_mean(tmp_path):
    make_policy_file(tmp_path / "p.onnx")
    policy = LearnedPolicy(tmp_path / "p.onnx")
    state = np.full(D, 5.0, np.float32)
    state[0] = np.nan
    filled = state.copy()
    filled[0] = 0.0  # the mean of entry 0 (arange)
    np.testing.assert_array_equal(policy.q_values(state), policy.q_values(filled))
    with pytest.raises(ValueError, match=f"a state has {D} values"):
        policy.q_values(np.zeros(D + 1))


def test_a_file_that_is_not_a_policy_of_this_layout_is_refused_naming_it(tmp_path):
    make_policy_file(tmp_path / "other.onnx", state_names=[f"s{i}" for i in range(D)])
    with pytest.raises(ModelError, match=r"other\.onnx: the policy's state layout"):
        LearnedPolicy(tmp_path / "other.onnx")
    make_policy_file(tmp_path / "p.onnx")
    model = onnx.load(str(tmp_path / "p.onnx"))
    for entry in model.metadata_props:
        if entry.key == "livemap.kind":
            entry.value = "detector"
    onnx.save(model, str(tmp_path / "kind.onnx"))
    with pytest.raises(ModelError, match=r"kind\.onnx: not an offloading policy .*'detector'"):
        LearnedPolicy(tmp_path / "kind.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not onnx")
    with pytest.raises(ModelError, match=r"junk\.onnx: not a loadable ONNX model"):
        LearnedPolicy(tmp_path / "junk.onnx")
    with pytest.raises(ModelError, match=r"missing\.onnx: model file does not exist"):
        LearnedPolicy(tmp_path / "missing.onnx")


def test_the_state_vector_from_a_report_and_the_system():
    report = VehicleReport("v1", 50.0, hardware=Hardware(cpu_cores=8, cpu_max_mhz=2600.0),
                           channel=ChannelQuality(rssi_dbm=-81.5), frames=3, latency_ms_last=450.0, y_last=2)
    system = SystemState(edge_servers=5, edge_speed=1.0, connected_vehicles=40, queued_vehicles=12,
                         uplink_bandwidth_mhz=0.1, downlink_bandwidth_mhz=0.2)
    s = dict(zip(STATE_NAMES, state_vector(report, system).tolist()))
    assert s == pytest.approx({"uplink_rssi_dbm": -81.5, "cpu_cores": 8, "cpu_max_ghz": 2.6, "edge_servers": 5,
                               "edge_speed": 1.0, "connected_vehicles": 40, "queued_vehicles": 12,
                               "uplink_bandwidth_mhz": 0.1, "downlink_bandwidth_mhz": 0.2, "y_last": 2,
                               "latency_last_s": 0.45})
    fresh = state_vector(VehicleReport("v2", 50.0), system)
    assert np.isnan(fresh[:3]).all() and fresh[-2:].tolist() == [-1.0, 0.0]
    assert queued_vehicles([report, VehicleReport("v2", 50.0, frames_in_flight=2),
                            VehicleReport("v3", 50.0, frames_in_flight=1)]) == 2


def test_the_shipped_policy_is_one_of_this_layout():
    from pathlib import Path

    policy = LearnedPolicy(Path(__file__).parent.parent / "models" / "policy.onnx")
    assert policy.actions == [0, 1, 2, 3, 4] and policy.version.startswith("dqn-per-policy-20261216-b-ep24")
