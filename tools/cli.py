"""The ``livemap`` command line. Each subcommand parses its arguments and calls one function elsewhere."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from livemap.config import ConfigError, GeneratorConfig, dump_config, load_config
from livemap.trace import TraceError, write_json_atomic

# Errors a user can cause and fix: reported as one line, exit status 2; anything else is a bug and
# keeps its traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, TraceError, FileExistsError, FileNotFoundError,
                                                NotADirectoryError)


def _write_json(path: str | None, data: dict) -> None:
    if path:
        write_json_atomic(Path(path), data)


# --------------------------------------------------------------------------------------------- trace


def cmd_trace_generate(args: argparse.Namespace) -> int:
    from tools.citygen.generate import generate_trace
    from tools.citygen.mobility import MobilityError
    from tools.citygen.network import NetworkError

    flags = {"scenario": args.scenario, "vehicles": args.vehicles, "background_vehicles": args.background_vehicles,
             "pedestrians": args.pedestrians, "seconds": args.seconds, "fps": args.fps, "seed": args.seed,
             "sumo_net": args.sumo_net, "sumo_routes": args.sumo_routes}
    values = {k: v for k, v in flags.items() if v is not None}
    if args.depth_noise:
        values["depth_noise.enabled"] = True
    config = load_config(args.config, GeneratorConfig, args.set, values=values)
    if args.print_config:
        print(dump_config(config), end="")
        return 0
    if args.out is None:
        raise ConfigError("--out DIR is required")
    try:
        stats = generate_trace(config, Path(args.out), overwrite=args.force, progress=not args.no_progress)
    except (NetworkError, MobilityError) as exc:
        raise ConfigError(str(exc)) from None
    result = {"out": str(stats.out_dir), "steps": stats.steps, "frames": stats.frames,
              "rendered_fps": round(stats.rendered_fps, 2), "overall_fps": round(stats.overall_fps, 2),
              "wall_s": round(stats.wall_s, 2)}
    print(f"wrote {stats.frames} frames ({stats.steps} steps) to {stats.out_dir} in {stats.wall_s:.1f} s: "
          f"{stats.rendered_fps:.1f} rendered frames/s, {stats.overall_fps:.1f} frames/s overall")
    _write_json(args.json, result)
    return 0


def cmd_trace_info(args: argparse.Namespace) -> int:
    from tools.trace_info import format_summary, summarize_trace

    summary = summarize_trace(args.trace, check_images=args.check_images)
    print(format_summary(summary))
    _write_json(args.json, summary)
    return 0


def _metres(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f} m"  # None: no object had valid depth


def cmd_trace_check_geometry(args: argparse.Namespace) -> int:
    from tools.geometry_check import check_projection

    result = check_projection(args.trace, min_visible_fraction=args.min_visible, max_range_m=args.range_m,
                              tolerance_m=args.tolerance_m)
    print(f"{result['objects_checked']} mostly visible objects within {args.range_m:g} m: "
          f"{100 * result['within_tolerance_fraction']:.1f}% lifted within {args.tolerance_m:g} m of their box "
          f"(median error {_metres(result['error_m_median'])}, p95 {_metres(result['error_m_p95'])}, "
          f"{result['invalid_depth']} without valid depth)")
    for cls, row in result["per_class"].items():
        print(f"  {cls:<14} {row['objects']:>6} {100 * row['within_tolerance_fraction']:6.1f}%")
    _write_json(args.json, result)
    return 0


def cmd_trace_export_yolo(args: argparse.Namespace) -> int:
    from tools.export import ExportError, export_yolo

    try:
        summary = export_yolo(args.trace, Path(args.out), val_fraction=args.val_fraction,
                              min_visible_fraction=args.min_visible, min_box_px=args.min_box_px,
                              overwrite=args.force, progress=not args.no_progress)
    except ExportError as exc:
        raise ConfigError(str(exc)) from None
    print(json.dumps(summary, indent=2))
    return 0


def cmd_trace_export_crops(args: argparse.Namespace) -> int:
    from tools.export import ExportError, export_crops

    try:
        summary = export_crops(args.trace, Path(args.out), min_visible_fraction=args.min_visible,
                               min_box_px=args.min_box_px, resize_px=args.resize, overwrite=args.force,
                               progress=not args.no_progress)
    except ExportError as exc:
        raise ConfigError(str(exc)) from None
    print(json.dumps(summary, indent=2))
    return 0


# --------------------------------------------------------------------------------------------- eval


def cmd_eval(args: argparse.Namespace) -> int:
    from livemap.onnx_model import ModelError
    from tools.evaluate import EvalConfig, evaluate, format_result

    from livemap.exports import parse_origin

    config = load_config(args.config, EvalConfig, args.set)
    if args.partition not in range(5):
        raise ConfigError(f"--partition must be 0..4, got {args.partition}")
    try:
        origin = parse_origin(args.origin) if args.origin else None
    except ValueError as exc:
        raise ConfigError(f"--origin: {exc}") from None
    try:
        result = evaluate(args.trace, detector=args.detector, features=args.features, partition=args.partition,
                          vae_path=args.vae, config=config, export_tracks=args.export_tracks,
                          progress=not args.no_progress, tracks_format=args.tracks_format, origin=origin)
    except ModelError as exc:
        raise ConfigError(str(exc)) from None
    print(format_result(result))
    _write_json(args.json, result)
    return 0


def cmd_model_info(args: argparse.Namespace) -> int:
    from livemap.onnx_model import ModelError
    from models.info import model_info

    try:
        info = model_info(args.model)
    except ModelError as exc:
        raise ConfigError(str(exc)) from None
    if args.json:
        _write_json(args.json, info)
    print(json.dumps(info, indent=2))
    return 0


def cmd_profile(args: argparse.Namespace) -> int:
    from livemap.onnx_model import ModelError
    from tools.profile import format_profile, profile_trace
    from tools.sim.profile import load_profile, save_profile

    if args.vehicle_scale <= 0 or args.edge_scale <= 0:
        raise ConfigError("--vehicle-scale and --edge-scale must be > 0")
    if args.from_profile:
        if args.trace:
            raise ConfigError("give --trace (measure) or --from PROFILE (derive), not both")
        profile = load_profile(args.from_profile)
    elif args.trace:
        try:
            profile = profile_trace(args.trace, detector=args.detector, features=args.features, vae_path=args.vae,
                                    max_frames=args.max_frames, progress=not args.no_progress)
        except ModelError as exc:
            raise ConfigError(str(exc)) from None
    else:
        raise ConfigError("--trace DIR (measure a profile) or --from PROFILE (derive one) is required")
    profile = profile.scaled(args.vehicle_scale, args.edge_scale)
    if args.from_profile:
        import shlex

        profile = profile.model_copy(update={"command": profile.command + " && " + shlex.join(["livemap", *sys.argv[1:]])})
    save_profile(profile, args.out)
    print(format_profile(profile))
    print(f"wrote {args.out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from tools.demo import format_summary, run_demo

    if args.partition is not None and args.partition not in range(5):
        raise ConfigError(f"--partition must be 0..4, got {args.partition}")
    if args.vehicles < 1 or args.seconds <= 0:
        raise ConfigError("--vehicles must be >= 1 and --seconds > 0")
    result = run_demo(vehicles=args.vehicles, seconds=args.seconds, partition=args.partition, json_path=args.json,
                      out_dir=Path(args.out), progress=not args.no_progress)
    print(format_summary(result))
    print(f"plots: {Path(args.out) / 'latency_cdf.png'}, {Path(args.out) / 'top_view.png'}")
    return 0


# --------------------------------------------------------------------------------------------- sim

# `livemap sim` flags -> the SimConfig keys they set
_SIM_FLAGS = {"vehicles": ("vehicles",), "servers": ("servers",), "radius_m": ("radius_m",), "beta": ("beta",),
              "seconds": ("seconds",), "seed": ("seed",), "step_ms": ("step_ms",), "profile": ("profile",),
              "bandwidth_mhz": ("uplink_bandwidth_mhz", "downlink_bandwidth_mhz"),
              "scenario": ("mobility.scenario",), "fcd": ("mobility.fcd",)}


def _sim_config(args: argparse.Namespace):
    from tools.sim.config import SimConfig

    values: dict = {}
    for flag, keys in _SIM_FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            values.update({key: str(value) if isinstance(value, Path) else value for key in keys})
    if getattr(args, "algo", None):
        values["policy"] = {"type": args.algo}  # the whole section: another policy's keys do not carry over
    config = load_config(args.config, SimConfig, args.set, values=values)
    if getattr(args, "algo", None) in LEARNED_ALGOS:  # the policy file, and the simulation's edge as its state
        from tools.train_policy import sim_policy_config

        config = config.model_copy(update={"policy": sim_policy_config(args.algo, config, args.policy)})
    elif getattr(args, "policy", None) is not None:
        raise ConfigError(f"--policy: only for --algo {', '.join(LEARNED_ALGOS)}")
    return config


LEARNED_ALGOS = ("head", "lite", "dhead")  # `livemap sim --algo A --policy FILE`


def cmd_sim(args: argparse.Namespace) -> int:
    from tools.sim.run import format_summary, run_config

    config = _sim_config(args)
    if args.sim_command == "sweep":
        return _cmd_sim_sweep(args, config)
    from livemap.onnx_model import ModelError

    try:
        summary = run_config(config, progress=not args.no_progress)
    except ModelError as exc:
        raise ConfigError(f"--policy: {exc}") from None
    print(format_summary(summary))
    _write_json(args.json, summary)
    return 0


def _cmd_sim_sweep(args: argparse.Namespace, config) -> int:
    from livemap.control.policy import POLICIES
    from tools.sim.run import sweep, sweep_title, write_sweep

    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    unknown = [a for a in algos if a not in POLICIES]
    if not algos or unknown:
        raise ConfigError(f"--algos: expected a comma-separated list of {', '.join(POLICIES)}, got {args.algos!r}")
    rows = sweep(config, args.param, args.values, algos, progress=not args.no_progress)
    stem = Path(args.out) / f"sweep-{args.param}"
    csv_path, png_path = stem.with_suffix(".csv"), stem.with_suffix(".png")
    write_sweep(rows, csv_path, png_path, title=sweep_title(config, args.param))
    for r in rows:
        mean = "n/a" if r["latency_mean_ms"] is None else f"{r['latency_mean_ms']:.1f}"
        print(f"{args.param}={r['value']:g} {r['algo']}: mean latency {mean} ms over {r['tasks']} tasks"
              f" ({r['unfinished']} unfinished), coverage {r['coverage_mean']:.3f}")
    print(f"wrote {csv_path} and {png_path}")
    return 0


# --------------------------------------------------------------------------------------------- parser


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="livemap", description="LiveMap: a real-time dynamic map from "
                                     "connected vehicles' RGB-D cameras.")
    top = parser.add_subparsers(dest="command", required=True)

    trace = top.add_parser("trace", help="generate, inspect and export traces").add_subparsers(dest="trace_command",
                                                                                               required=True)
    gen = trace.add_parser("generate", help="render a synthetic city trace (SUMO mobility + moderngl)")
    gen.add_argument("--config", help="YAML file with generator settings (livemap.config.GeneratorConfig)")
    gen.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a configuration key, e.g. camera.height_m=1.6 (repeatable)")
    gen.add_argument("--scenario", choices=("intersection", "highway", "grid"))
    gen.add_argument("--vehicles", type=_positive_int, help="connected vehicles with cameras")
    gen.add_argument("--background-vehicles", type=_positive_int)
    gen.add_argument("--pedestrians", type=_positive_int)
    gen.add_argument("--seconds", type=float)
    gen.add_argument("--fps", type=float)
    gen.add_argument("--seed", type=_positive_int)
    gen.add_argument("--sumo-net", type=Path, help="your own SUMO .net.xml instead of a built-in scenario")
    gen.add_argument("--sumo-routes", type=Path, help="your own SUMO .rou.xml (with --sumo-net)")
    gen.add_argument("--depth-noise", action="store_true", help="add RealSense-like depth noise")
    gen.add_argument("--out", help="trace folder to write")
    gen.add_argument("--force", action="store_true", help="replace an existing trace folder")
    gen.add_argument("--no-progress", action="store_true")
    gen.add_argument("--print-config", action="store_true", help="print the effective configuration and exit")
    gen.add_argument("--json", metavar="PATH", help="write the run's numbers as JSON")
    gen.set_defaults(func=cmd_trace_generate)

    info = trace.add_parser("info", help="summarise a trace")
    info.add_argument("trace")
    info.add_argument("--check-images", action="store_true", help="open every image (finds corrupt files)")
    info.add_argument("--json", metavar="PATH")
    info.set_defaults(func=cmd_trace_info)

    check = trace.add_parser("check-geometry", help="lift box centres with the robust depth, compare to truth")
    check.add_argument("trace")
    check.add_argument("--min-visible", type=float, default=0.7)
    check.add_argument("--range-m", type=float, default=50.0)
    check.add_argument("--tolerance-m", type=float, default=0.5)
    check.add_argument("--json", metavar="PATH")
    check.set_defaults(func=cmd_trace_check_geometry)

    yolo = trace.add_parser("export-yolo", help="write a YOLO-format detection dataset with data.yaml")
    yolo.add_argument("trace")
    yolo.add_argument("out")
    yolo.add_argument("--val-fraction", type=float, default=0.2)
    yolo.add_argument("--min-visible", type=float, default=0.3)
    yolo.add_argument("--min-box-px", type=int, default=4)
    yolo.add_argument("--force", action="store_true")
    yolo.add_argument("--no-progress", action="store_true")
    yolo.set_defaults(func=cmd_trace_export_yolo)

    crops = trace.add_parser("export-crops", help="write object crops labelled with their identity")
    crops.add_argument("trace")
    crops.add_argument("out")
    crops.add_argument("--min-visible", type=float, default=0.5)
    crops.add_argument("--min-box-px", type=int, default=8)
    crops.add_argument("--resize", type=int, default=None, metavar="PX", help="resize crops to PX x PX")
    crops.add_argument("--force", action="store_true")
    crops.add_argument("--no-progress", action="store_true")
    crops.set_defaults(func=cmd_trace_export_crops)
    ev = top.add_parser("eval", help="replay a trace through the data plane and score the map")
    ev.add_argument("--trace", required=True, help="trace folder")
    ev.add_argument("--detector", help="'oracle' or a detector .onnx (default: the shipped one, else oracle)")
    ev.add_argument("--features", choices=("vae", "orb", "none"),
                    help="matching features (default: vae when the encoder is shipped, else none)")
    ev.add_argument("--vae", help="VAE encoder .onnx (default: the shipped one)")
    ev.add_argument("--partition", type=int, default=3, help="partition point y, 0..4 (default 3)")
    ev.add_argument("--config", help="YAML evaluation settings (tools.evaluate.EvalConfig, with map: ...)")
    ev.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a setting, e.g. map.ttl_s=2 (repeatable)")
    ev.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ev.add_argument("--export-tracks", metavar="PATH", help="every map object at every time step (livemap.exports)")
    ev.add_argument("--tracks-format", choices=("csv", "mot", "geojson"),
                    help="csv (t_s, id, cls, x_m, ...), mot (MOTChallenge-style) or geojson; default by the "
                         "path's suffix: .geojson/.json geojson, .txt mot, else csv")
    ev.add_argument("--origin", metavar="LAT,LON[,ALT]",
                    help="WGS84 origin of the map's local east-north-up metres: GeoJSON in longitude/latitude")
    ev.add_argument("--no-progress", action="store_true")
    ev.set_defaults(func=cmd_eval)

    prof = top.add_parser("profile", help="measure what an offloading costs at each y (the simulator's tasks)")
    prof.add_argument("--trace", help="trace folder to run the data plane over")
    prof.add_argument("--from", dest="from_profile", metavar="PROFILE",
                      help="derive from a measured profile instead (with --vehicle-scale / --edge-scale)")
    prof.add_argument("--out", required=True, help="the profile (YAML)")
    prof.add_argument("--detector", help="'oracle' or a detector .onnx (default: the shipped one, else oracle)")
    prof.add_argument("--features", choices=("vae", "orb", "none"), help="default: vae when shipped, else none")
    prof.add_argument("--vae", help="VAE encoder .onnx (default: the shipped one)")
    prof.add_argument("--max-frames", type=_positive_int, default=None, help="frames per y (default: all)")
    prof.add_argument("--vehicle-scale", "--hardware-scale", type=float, default=1.0, metavar="X",
                      help="the vehicle's compute times x X (e.g. 3: a vehicle three times slower)")
    prof.add_argument("--edge-scale", type=float, default=1.0, metavar="X", help="the edge's compute times x X")
    prof.add_argument("--no-progress", action="store_true")
    prof.set_defaults(func=cmd_profile)

    model = top.add_parser("model", help="inspect models").add_subparsers(dest="model_command", required=True)
    minfo = model.add_parser("info", help="a model's LiveMap metadata and parameter count")
    minfo.add_argument("model", help="an .onnx file")
    minfo.add_argument("--json", metavar="PATH", help="also write it as JSON")
    minfo.set_defaults(func=cmd_model_info)

    from livemap.control.policy import POLICIES

    sim_common = argparse.ArgumentParser(add_help=False)  # the flags of `sim` and of `sim sweep` (after `sweep`)
    sim_common.add_argument("--config", help="YAML simulator settings (tools.sim.config.SimConfig)")
    sim_common.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                            help="override a setting, e.g. decision_interval_s=1 (repeatable)")
    sim_common.add_argument("--vehicles", type=int, help="connected vehicles (default 50)")
    sim_common.add_argument("--servers", type=int, help="edge servers (default 5)")
    sim_common.add_argument("--bandwidth-mhz", type=float, help="uplink and downlink bandwidth each (default 0.1)")
    sim_common.add_argument("--radius-m", type=float, help="coverage radius of every vehicle (default 50)")
    sim_common.add_argument("--beta", type=float, help="coverage constraint (default 0.8)")
    sim_common.add_argument("--seconds", type=float, help="simulated seconds (default 60)")
    sim_common.add_argument("--seed", type=_positive_int)
    sim_common.add_argument("--step-ms", type=float, help="simulation step (default 1)")
    sim_common.add_argument("--profile", type=Path, help="task profile (default: tools/sim/profiles/default.yaml)")
    sim_common.add_argument("--scenario", choices=("intersection", "highway", "grid"), help="SUMO scenario")
    sim_common.add_argument("--fcd", type=Path, help="replay a SUMO FCD file instead of running SUMO")
    sim_common.add_argument("--no-progress", action="store_true")
    sim = top.add_parser("sim", parents=[sim_common],
                         help="the paper's network simulator: latency and coverage of a control policy")
    sim.add_argument("--algo", choices=sorted(POLICIES), help="the control policy (default: the configuration's)")
    sim.add_argument("--policy", type=Path, help="the learned policy of --algo head|lite|dhead "
                                                 "(default models/policy.onnx; livemap train-policy)")
    sim.add_argument("--json", metavar="PATH", help="write the results as JSON")
    sim.set_defaults(func=cmd_sim, sim_command=None)
    sim_sub = sim.add_subparsers(dest="sim_command")
    sw = sim_sub.add_parser("sweep", parents=[sim_common],
                            help="one parameter over values, per algorithm: CSV and plot")
    sw.add_argument("--param", required=True, choices=("vehicles", "bandwidth-mhz", "servers"))
    sw.add_argument("--values", required=True, nargs="+", type=float, help="the values to run")
    sw.add_argument("--algos", default="eo,lp,ro", help="comma-separated policies (default eo,lp,ro)")
    sw.add_argument("--out", default="out/sim", help="folder for sweep-PARAM.csv and .png (default out/sim)")

    from tools.train_policy import add_arguments as train_policy_arguments, cmd as cmd_train_policy

    train = top.add_parser("train-policy", help="train the offloading policy (DQN with PER) in the simulator")
    train_policy_arguments(train)
    train.set_defaults(func=cmd_train_policy)

    demo = top.add_parser("demo", help="an edge server and vehicle agents on loopback, replaying the default trace")
    demo.add_argument("--vehicles", type=int, default=4)
    demo.add_argument("--seconds", type=float, default=10.0)
    demo.add_argument("--partition", type=int, default=None, help="fix y for every vehicle (default: the edge's control answer)")
    demo.add_argument("--json", metavar="PATH", help="write the summary as JSON")
    demo.add_argument("--out", default="out/demo", help="folder for plots and the run's logs")
    demo.add_argument("--no-progress", action="store_true")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as exc:
        print("livemap: error: " + "; ".join(str(exc).splitlines()), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("livemap: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`livemap model info F | head`): it has what it wanted. Python's documented way
        # out: point stdout at devnull so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # what a shell reports for a process ended by SIGPIPE


if __name__ == "__main__":
    sys.exit(main())
