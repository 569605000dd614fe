"""Build the shipped models' training and held-out data from freshly generated traces.

``python -m tools.training_data --out .cache/model-data``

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
  still reproduces. ``--mix-seeds N1,N2,...`` (with one ``--mix`` per group, or none for the default) adds
  further groups, ``<scenario>-mix<g>-s<seed>``, each with the seeds after the previous group's, and
  ``data-mix<g>.yaml`` holding the training traces and groups 1 to ``g``: a model fine-tuned on one file
  continues on the next, and every earlier file stays as it was.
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
from typing import Sequence

import yaml

from livemap.classes import CLASS_NAMES
from livemap.config import ConfigError, GeneratorConfig, validate_config
from livemap.trace import write_json_atomic
from tools.citygen.generate import generate_trace
from tools.export import export_crops, export_yolo

log = logging.getLogger("tools.training_data")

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
    mix_group: int = 0  # a "mix" trace's group (1, 2, ...: the order of --mix-seeds)

    @property
    def name(self) -> str:
        if self.role != "mix":
            return f"{self.scenario}-s{self.seed}"
        return f"{self.scenario}-mix{'' if self.mix_group == 1 else self.mix_group}-s{self.seed}"


def mix_yaml_name(group: int) -> str:
    """The dataset file of the training traces and mixed-traffic groups 1 to ``group``."""
    return MIX_YAML if group == 1 else f"data-mix{group}.yaml"


DEFAULT_MIX = (("bus", 0.2), ("motorcycle", 0.2), ("bicycle", 0.2))


MixGroup = tuple[int, tuple[tuple[str, float], ...]]  # (seeds per training scenario, traffic mix)


def plan(train_scenarios, heldout_scenarios, train_seeds: int, heldout_seeds: int, first_seed: int,
         vehicles: int, seconds: float, fps: float, mix_groups: Sequence[MixGroup] = ()) -> list[TraceSpec]:
    """Seeds are consecutive from ``first_seed``; held-out traces take the seeds after the training ones,
    and the mixed-traffic training traces (group after group, each ``seeds`` per training scenario) the
    seeds after those, so no seed (city, lighting, traffic) is shared between training and held-out traces."""
    specs = [TraceSpec(s, first_seed + k, vehicles, seconds, fps, "train")
             for s in train_scenarios for k in range(train_seeds)]
    specs += [TraceSpec(s, first_seed + train_seeds + k, vehicles, seconds, fps, "heldout")
              for s in heldout_scenarios for k in range(heldout_seeds)]
    next_seed = first_seed + train_seeds + heldout_seeds
    for group, (seeds, mix) in enumerate(mix_groups, start=1):
        specs += [TraceSpec(s, next_seed + k, vehicles, seconds, fps, "mix", tuple(mix), group)
                  for s in train_scenarios for k in range(seeds)]
        next_seed += seeds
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
    for group in sorted({s.mix_group for s in mix}):
        files.append((mix_yaml_name(group), train + [s for s in mix if s.mix_group <= group], selection))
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


def _seed_counts_arg(text: str) -> tuple[int, ...]:
    """``4`` or ``4,4``: the mixed-traffic traces per training scenario of each group."""
    try:
        counts = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of counts") from None
    if any(n < 1 for n in counts):
        raise argparse.ArgumentTypeError(f"{text!r}: every group needs at least one seed")
    return counts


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
    parser = argparse.ArgumentParser(prog="python -m tools.training_data", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--train-scenarios", default=",".join(DEFAULT_TRAIN_SCENARIOS))
    parser.add_argument("--heldout-scenarios", default=",".join(DEFAULT_HELDOUT_SCENARIOS))
    parser.add_argument("--train-seeds", type=int, default=12, help="seeds per training scenario")
    parser.add_argument("--heldout-seeds", type=int, default=2, help="seeds per held-out scenario")
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--vehicles", type=int, default=6)
    parser.add_argument("--seconds", type=float, default=12.0)
    parser.add_argument("--fps", type=float, default=2.0)
    parser.add_argument("--mix-seeds", type=_seed_counts_arg, default=(), metavar="N[,N2,...]",
                        help="extra training traces per training scenario with the --mix traffic (data-mix.yaml); "
                             "more counts add further groups (data-mix2.yaml, ...)")
    parser.add_argument("--mix", type=_mix_arg, action="append", default=None, metavar="CLASS=SHARE,...",
                        help="background traffic of the --mix-seeds traces, once per group "
                        "(livemap.config.GeneratorConfig.traffic_mix; default "
                        f"{','.join(f'{c}={v:g}' for c, v in DEFAULT_MIX)} for every group)")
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
    mixes = args.mix or [DEFAULT_MIX] * len(args.mix_seeds)
    if len(mixes) != len(args.mix_seeds):
        parser.error(f"--mix: given {len(mixes)} times for {len(args.mix_seeds)} --mix-seeds groups; give one per "
                     "group, or none for the default")
    specs = plan(train, heldout, args.train_seeds, args.heldout_seeds, args.first_seed, args.vehicles,
                 args.seconds, args.fps, list(zip(args.mix_seeds, mixes)))
    manifest = build(args.out, specs, progress=not args.no_progress)
    written = {"traces": len(manifest["traces"]), "data_yaml": str(args.out / DATA_YAML),
               "test_yaml": str(args.out / TEST_YAML)}
    if args.mix_seeds:
        written["mix_yaml"] = [str(args.out / mix_yaml_name(g)) for g in range(1, len(args.mix_seeds) + 1)]
    print(json.dumps(written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
