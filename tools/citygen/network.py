"""SUMO road networks for the built-in scenarios, built with SUMO's own ``netconvert``.

Every scenario has sidewalks on all roads (pedestrians walk on them and cross at guessed crossings).
Coordinates are kept as written (no normalisation), so the world origin is the scenario's centre.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

SCENARIOS = ("intersection", "highway", "grid")


class NetworkError(RuntimeError):
    """A SUMO network could not be built or found."""


@dataclass(frozen=True)
class _Road:
    src: str
    dst: str
    lanes: int
    speed_mps: float


def _scenario_layout(scenario: str) -> tuple[dict[str, tuple[float, float, str]], list[_Road]]:
    """Nodes ``{id: (x_m, y_m, type)}`` and two-way roads of a scenario."""
    if scenario == "intersection":
        arm_m = 220.0
        nodes = {"C": (0.0, 0.0, "traffic_light"), "N": (0.0, arm_m, "priority"), "S": (0.0, -arm_m, "priority"),
                 "E": (arm_m, 0.0, "priority"), "W": (-arm_m, 0.0, "priority")}
        roads = [_Road("C", end, 2, 13.9) for end in "NSEW"]
    elif scenario == "highway":
        nodes = {"W": (-900.0, 0.0, "priority"), "E": (900.0, 0.0, "priority")}
        roads = [_Road("W", "E", 3, 27.8)]
    elif scenario == "grid":
        spacing_m, count = 140.0, 3
        nodes = {}
        for i in range(count):
            for j in range(count):
                nodes[f"J{i}{j}"] = ((i - 1) * spacing_m, (j - 1) * spacing_m, "traffic_light")
        # Stubs beyond the outer junctions keep traffic entering and leaving at the edge of the map.
        stub_m = spacing_m * 1.5
        for k in range(count):
            x = (k - 1) * spacing_m
            nodes[f"Ns{k}"], nodes[f"Ss{k}"] = (x, stub_m, "priority"), (x, -stub_m, "priority")
            nodes[f"Es{k}"], nodes[f"Ws{k}"] = (stub_m, x, "priority"), (-stub_m, x, "priority")
        roads = []
        for i in range(count):
            for j in range(count):
                if i + 1 < count:
                    roads.append(_Road(f"J{i}{j}", f"J{i + 1}{j}", 2, 13.9))
                if j + 1 < count:
                    roads.append(_Road(f"J{i}{j}", f"J{i}{j + 1}", 2, 13.9))
        for k in range(count):
            roads += [_Road(f"J{k}{count - 1}", f"Ns{k}", 2, 13.9), _Road(f"J{k}0", f"Ss{k}", 2, 13.9),
                      _Road(f"J{count - 1}{k}", f"Es{k}", 2, 13.9), _Road(f"J0{k}", f"Ws{k}", 2, 13.9)]
        # Some grid junctions are all-way stops instead of signals, so stop signs have a place.
        for name in ("J00", "J22"):
            x, y, _ = nodes[name]
            nodes[name] = (x, y, "allway_stop")
    else:
        raise NetworkError(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    return nodes, roads


def netconvert_binary() -> str:
    try:
        import sumo  # the eclipse-sumo wheel

        candidate = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which("netconvert")
    if not found:
        raise NetworkError("netconvert not found: install the 'sim' extra (eclipse-sumo)")
    return found


def build_network(scenario: str, work_dir: Path) -> Path:
    """Write the scenario's ``.net.xml`` into ``work_dir`` and return its path."""
    nodes, roads = _scenario_layout(scenario)
    work_dir.mkdir(parents=True, exist_ok=True)
    nod = work_dir / f"{scenario}.nod.xml"
    edg = work_dir / f"{scenario}.edg.xml"
    net = work_dir / f"{scenario}.net.xml"
    nod.write_text("<nodes>\n" + "".join(
        f'  <node id="{nid}" x="{x:.2f}" y="{y:.2f}" type="{kind}"/>\n' for nid, (x, y, kind) in nodes.items()
    ) + "</nodes>\n")
    lines = []
    for road in roads:
        for a, b in ((road.src, road.dst), (road.dst, road.src)):
            lines.append(f'  <edge id="{a}_{b}" from="{a}" to="{b}" numLanes="{road.lanes}" '
                         f'speed="{road.speed_mps}" sidewalkWidth="2.5"/>\n')
    edg.write_text("<edges>\n" + "".join(lines) + "</edges>\n")
    cmd = [netconvert_binary(), "--node-files", str(nod), "--edge-files", str(edg), "--output-file", str(net),
           "--offset.disable-normalization", "true", "--crossings.guess", "true", "--walkingareas", "true",
           "--junctions.corner-detail", "5", "--no-warnings", "true"]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0 or not net.exists():
        raise NetworkError(f"netconvert failed for scenario {scenario}: {result.stderr.strip()[-2000:]}")
    return net


def check_user_network(net_path: Path, routes_path: Path | None) -> None:
    """A user's SUMO files must exist and look like SUMO XML before SUMO is started."""
    for path, root in ((net_path, "<net"), (routes_path, None)):
        if path is None:
            continue
        if not path.is_file():
            raise NetworkError(f"{path}: SUMO file does not exist")
        head = path.read_text(errors="replace")[:4096]
        if "<" not in head or (root and root not in head):
            raise NetworkError(f"{path}: not a SUMO {'network' if root else 'routes'} file")
