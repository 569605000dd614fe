"""``livemap demo``'s score: the map is judged against what the vehicles that ran could see, not against
every connected vehicle of the trace (a one-vehicle demo on the four-vehicle trace scored 0.104)."""

from __future__ import annotations

from collections import defaultdict

from livemap.classes import class_index
from livemap.map import ObjectState
from livemap.trace import observable, open_trace
from tools.demo import score_map
from tools.evaluate import EvalConfig, visible_truth


def seen_by(trace, vehicle: str, config: EvalConfig) -> dict[float, dict]:
    """Per step time, the objects ``vehicle``'s camera could detect: the evaluation's rule, frame by frame."""
    seen: dict[float, dict] = defaultdict(dict)
    for frame in trace.frames(vehicle, load_images=False):
        for obj in frame.objects:
            if observable(obj, frame.cam_to_world[:3, 3], config.min_visible_fraction, config.min_box_px,
                          config.range_m):
                seen[frame.t_s][obj.id] = obj
    return seen


def test_visible_truth_of_some_vehicles_is_what_those_saw(small_trace):
    trace = open_trace(small_trace)
    config = EvalConfig()
    ids = lambda truth, t: {o.id for o in truth[t]}
    everyone = visible_truth(trace, config)
    alone = {v: visible_truth(trace, config, vehicles=[v]) for v in trace.vehicles}
    assert trace.vehicles == ["cav_0", "cav_1"] and list(alone["cav_0"]) == list(everyone)
    for v in trace.vehicles:
        seen = seen_by(trace, v, config)
        assert all(ids(alone[v], t) == set(seen.get(t, {})) for t in everyone), v
    assert all(ids(everyone, t) == ids(alone["cav_0"], t) | ids(alone["cav_1"], t) for t in everyone)
    assert any(ids(alone["cav_0"], t) != ids(everyone, t) for t in everyone), "cav_1 sees what cav_0 does not"


def test_a_one_vehicle_run_is_scored_on_what_that_vehicle_saw(small_trace):
    """A map that holds, at every step, exactly the objects cav_0 could see, confirmed and at their centres:
    with cav_0 alone it found everything; scored against both vehicles it would miss cav_1's objects."""
    trace = open_trace(small_trace)
    config = EvalConfig()
    seen = seen_by(trace, "cav_0", config)
    states_by_t = {
        step["t_s"]: [ObjectState(o.id, class_index(o.cls), tuple(o.center_m), (0.0, 0.0, 0.0), 1.0, step["t_s"],
                                  step["t_s"], ("cav_0",), observations=10)
                      for o in seen.get(step["t_s"], {}).values()]
        for step in trace.steps()}
    held = sum(len(states) for states in states_by_t.values())
    everyone = sum(len(objs) for objs in visible_truth(trace, config).values())
    assert 0 < held < everyone

    alone = score_map(trace, ["cav_0"], states_by_t, config)
    assert (alone["ground_truth"], alone["detected"], alone["detected_ratio"]) == (held, held, 1.0)
    both = score_map(trace, trace.vehicles, states_by_t, config)
    assert (both["ground_truth"], both["detected"]) == (everyone, held)
    assert both["detected_ratio"] == round(held / everyone, 4)
