"""Build the shipped models' training and held-out data from freshly generated traces.

``python -m models.training_data --out .cache/model-data``

Writes, under ``OUT`` (each step skipped when its output already exists, so an interrupted build resumes):

* ``traces/<scenario>-s<seed>``: ``livemap trace generate`` output;
* ``yolo/<scenario>-s<seed>``: ``livemap trace export-yolo`` of each trace, every frame in one split;
* ``crops/<scenario>-s<seed>``: ``livemap trace export-crops`` of each trace (the VAE's data);
* ``data.yaml`` and ``test.yaml``: the detector's dataset. ``train`` lists the training traces' images. The
  held-out traces are a *scenario the training never sees* (by default the training uses ``grid`` and
  ``highway`` and the held-out frames come from ``intersection``), on seeds of their own. ``data.yaml``'s
  ``val`` is the first held-out seed of each held-out scenario, which training and slimming use to pick
  epochs and thresholds; ``test.yaml``'s ``val`` holds the other held-out seeds, touched by nothing but
  the final report, so its mAP is the cross-scenario number ``models/MODEL_CARD.md`` reports.
* ``data-mix.yaml`` (with ``--mix-seeds N``): ``data.yaml`` with more training traces, ``<scenario>-mix-s<seed>``,
  whose background traffic has the ``--mix`` shares (by default more buses and two-wheelers, the classes the
  default traffic has fewest of); same ``val``. ``data.yaml`` is left as it was, so a model trained on it
  still reproduces.
* ``manifest.json``: what was generated, with every setting, and the seconds each step took.

Frames are recorded at a low rate (``--fps``, default 2) over more vehicles and seeds: consecutive frames
at 10 fps are near copies, so for the same rendering cost a slow rate gives many more distinct views.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import yaml

from livemap.classes import CLASS_NAMES
from livemap.config import ConfigError, GeneratorConfig, validate_config
from livemap.trace import write_json_atomic
from tools.citygen.generate import generate_trace
from tools.export import export_crops, export_yolo

log = logging.getLogger("models.training_data")

DEFAULT_TRAIN_SCENARIOS = ("grid", "highway")
DEFAULT_HELDOUT_SCENARIOS = ("intersection",)
DATA_YAML, TEST_YAML, MIX_YAML = "data.yaml", "test.yaml", "data-mix.yaml"


@dataclass(frozen=True)
class TraceSpec:
    scenario: str
    seed: int
    vehicles: int
    seconds: float
    fps: float
    role: str  # "train", "heldout" or "mix" (extra training traces with their own traffic mix)
    traffic_mix: tuple[tuple[str, float], ...] | None = None  # GeneratorConfig.traffic_mix as pairs (hashable)

    @property
    def name(self) -> str:
        return f"{self.scenario}-mix-s{self.seed}" if self.role == "mix" else f"{self.scenario}-s{self.seed}"


DEFAULT_MIX = (("bus", 0.2), ("motorcycle", 0.2), ("bicycle", 0.2))


def plan(train_scenarios, heldout_scenarios, train_seeds: int, heldout_seeds: int, first_seed: int,
         vehicles: int, seconds: float, fps: float, mix_seeds: int = 0,
         mix: tuple[tuple[str, float], ...] = DEFAULT_MIX) -> list[TraceSpec]:
    """Seeds are consecutive from ``first_seed``; held-out traces take the seeds after the training ones,
    and the mixed-traffic training traces (``mix_seeds`` per training scenario) the seeds after those, so
    no seed (city, lighting, traffic) is shared between training and held-out traces."""
    specs = [TraceSpec(s, first_seed + k, vehicles, seconds, fps, "train")
             for s in train_scenarios for k in range(train_seeds)]
    specs += [TraceSpec(s, first_seed + train_seeds + k, vehicles, seconds, fps, "heldout")
              for s in heldout_scenarios for k in range(heldout_seeds)]
    specs += [TraceSpec(s, first_seed + train_seeds + heldout_seeds + k, vehicles, seconds, fps, "mix", tuple(mix))
              for s in train_scenarios for k in range(mix_seeds)]
    return specs


def build(out_dir: Path, specs: list[TraceSpec], progress: bool = True) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, dict[str, float]] = {}
    for spec in specs:
        trace_dir, yolo_dir, crops_dir = (out_dir / kind / spec.name for kind in ("traces", "yolo", "crops"))
        steps = timings.setdefault(spec.name, {})
        if not trace_dir.exists():
            started = time.perf_counter()
            config = GeneratorConfig(scenario=spec.scenario, seed=spec.seed, vehicles=spec.vehicles,
                                     seconds=spec.seconds, fps=spec.fps,
                                     traffic_mix=None if spec.traffic_mix is None else dict(spec.traffic_mix))
            generate_trace(config, trace_dir, progress=progress)
            steps["generate_s"] = round(time.perf_counter() - started, 1)
        if not yolo_dir.exists():
            started = time.perf_counter()
            export_yolo(trace_dir, yolo_dir, val_fraction=0.0, progress=progress)
            steps["export_yolo_s"] = round(time.perf_counter() - started, 1)
        if not crops_dir.exists():
            started = time.perf_counter()
            export_crops(trace_dir, crops_dir, progress=progress)
            steps["export_crops_s"] = round(time.perf_counter() - started, 1)
        log.info("%s (%s) ready", spec.name, spec.role)

    heldout = [s for s in specs if s.role == "heldout"]
    selection = [s for s in heldout if s.seed == min(h.seed for h in heldout if h.scenario == s.scenario)]
    train, mix = ([s for s in specs if s.role == role] for role in ("train", "mix"))
    files = [(DATA_YAML, train, selection), (TEST_YAML, train, [s for s in heldout if s not in selection])]
    if mix:
        files.append((MIX_YAML, train + mix, selection))
    for name, train_specs, val in files:
        data = {
            "path": str(out_dir.resolve() / "yolo"),
            "train": [f"{s.name}/images/train" for s in train_specs],
            "val": [f"{s.name}/images/train" for s in val],
            "nc": len(CLASS_NAMES),
            "names": list(CLASS_NAMES),
        }
        (out_dir / name).write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    manifest = {"traces": [asdict(s) | {"name": s.name} for s in specs], "timings_s": timings}
    previous = out_dir / "manifest.json"
    if previous.exists():  # keep the timings of steps an earlier (interrupted) run did
        old = json.loads(previous.read_text(encoding="utf-8")).get("timings_s", {})
        for name, steps in old.items():
            manifest["timings_s"].setdefault(name, {}).update({k: v for k, v in steps.items()
                                                              if k not in manifest["timings_s"][name]})
    write_json_atomic(previous, manifest)
    return manifest


def _mix_arg(text: str) -> tuple[tuple[str, float], ...]:
    """``bus=0.2,bicycle=0.2`` checked by the generator's own configuration (so the rules live in one place)."""
    pairs = []
    for item in (part for part in text.split(",") if part):
        cls, _, share = item.partition("=")
        try:
            pairs.append((cls.strip(), float(share)))
        except ValueError:  # also no "=" (an empty share)
            raise argparse.ArgumentTypeError(f"{item!r} is not CLASS=SHARE") from None
    try:
        validate_config(GeneratorConfig, {"traffic_mix": dict(pairs)}, text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return tuple(pairs)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.training_data", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--train-scenarios", default=",".join(DEFAULT_TRAIN_SCENARIOS))
    parser.add_argument("--heldout-scenarios", default=",".join(DEFAULT_HELDOUT_SCENARIOS))
    parser.add_argument("--train-seeds", type=int, default=12, help="seeds per training scenario")
    parser.add_argument("--heldout-seeds", type=int, default=2, help="seeds per held-out scenario")
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--vehicles", type=int, default=6)
    parser.add_argument("--seconds", type=float, default=12.0)
    parser.add_argument("--fps", type=float, default=2.0)
    parser.add_argument("--mix-seeds", type=int, default=0,
                        help="extra training traces per training scenario with the --mix traffic (data-mix.yaml)")
    parser.add_argument("--mix", type=_mix_arg, default=DEFAULT_MIX, metavar="CLASS=SHARE,...",
                        help="background traffic of the --mix-seeds traces (livemap.config.GeneratorConfig."
                        f"traffic_mix; default {','.join(f'{c}={v:g}' for c, v in DEFAULT_MIX)})")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    def scenarios(text: str, flag: str) -> tuple[str, ...]:
        names = tuple(s for s in text.split(",") if s)
        allowed = ("intersection", "highway", "grid")
        bad = [s for s in names if s not in allowed]
        if bad or not names:
            parser.error(f"{flag}: {','.join(bad) or 'empty'} is not a scenario (choose from {', '.join(allowed)})")
        return names

    train, heldout = scenarios(args.train_scenarios, "--train-scenarios"), scenarios(args.heldout_scenarios,
                                                                                     "--heldout-scenarios")
    if args.train_seeds < 1 or args.heldout_seeds < 2:
        parser.error("need --train-seeds >= 1 and --heldout-seeds >= 2 (one to select with, one to report on)")
    if args.mix_seeds < 0:
        parser.error(f"--mix-seeds: {args.mix_seeds} is negative")
    specs = plan(train, heldout, args.train_seeds, args.heldout_seeds, args.first_seed, args.vehicles,
                 args.seconds, args.fps, args.mix_seeds, args.mix)
    manifest = build(args.out, specs, progress=not args.no_progress)
    written = {"traces": len(manifest["traces"]), "data_yaml": str(args.out / DATA_YAML),
               "test_yaml": str(args.out / TEST_YAML)}
    if args.mix_seeds:
        written["mix_yaml"] = str(args.out / MIX_YAML)
    print(json.dumps(written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
