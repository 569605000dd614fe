"""The daemon's thin loop in this process: what arrives is validated (``wire.decode``) before the logic sees it,
and no message, however bad, stops the loop: each is one counted rejection."""

from __future__ import annotations

import time

from livemap import wire
from livemap.config import VehicleConfig
from livemap.map import Delta
from livemap.pipeline import data_plane_from_config
from vehicle_agent import daemon


def pump_until(agent: daemon.VehicleAgent, condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"not within {timeout_s:g} s: {dict(agent.counters)}"
        agent._pump(0.05)


def test_bad_messages_are_counted_rejections_and_the_loop_goes_on(small_trace, tmp_path, monkeypatch):
    from test_vehicle_agent import unused_endpoints

    with unused_endpoints() as endpoints:
        config = VehicleConfig(vehicle_id="cav_0", source={"type": "trace", "path": str(small_trace)},
                               endpoints=endpoints)
        agent = daemon.VehicleAgent(config, daemon.open_source(config, "<test>"),
                                    data_plane_from_config(config.data_plane))
        try:
            seen = []
            on_message = agent.core.on_message

            def core_on_message(msg, *args, **kwargs):  # a valid record the logic fails on
                seen.append(type(msg).__name__)
                if isinstance(msg, wire.DeltaMessage) and msg.delta.version == 2:
                    raise ValueError("boom")
                return on_message(msg, *args, **kwargs)

            monkeypatch.setattr(agent.core, "on_message", core_on_message)
            # What the receiver thread forwards (its end of the inproc pair): [arrival stamp, *message].
            stamp = time.monotonic_ns().to_bytes(8, "little")
            delta = lambda v: wire.encode(wire.DeltaMessage(Delta(v, 0.0, (f"cav_1:{v}",), (), ()), 0, "e1"))  # noqa
            for message in ([b"LMAP/0", *delta(1)[1:]],  # another protocol
                            delta(1)[:2],  # truncated
                            wire.encode(wire.Result("cav_0:0", 1, "applied")),  # not a delta socket's record
                            delta(1), delta(2), delta(3)):
                agent.receiver.own_end.send_multipart([stamp, *message])
            pump_until(agent, lambda: agent.counters["deltas"] == 2)
        finally:
            agent.close()
    c = agent.counters
    assert seen == ["DeltaMessage"] * 3  # nothing unvalidated reached the logic
    assert (c["rejected"], c["rejected_bad_protocol"], c["rejected_truncated"], c["rejected_unexpected_type"],
            c["rejected_unprocessable"]) == (4, 1, 1, 1, 1)
