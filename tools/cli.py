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
             "sumo_net": args.sumo_net, "sumo_routes": args.sumo_routes, "render_style": args.render_style,
             "antialiasing": args.antialiasing}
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
    if args.testbed and args.from_profile:
        raise ConfigError("give --testbed (measure there) or --from PROFILE (derive), not both")
    if (args.vehicles is not None or args.rate_mbit is not None) and not args.testbed:
        raise ConfigError("--vehicles and --rate-mbit go with --testbed PREFIX")
    if args.from_profile:
        if args.trace:
            raise ConfigError("give --trace (measure) or --from PROFILE (derive), not both")
        profile = load_profile(args.from_profile)
    elif args.testbed:
        from tools.emu.netns import EmuError
        from tools.emu.profile import DEFAULT_FRAMES, profile_testbed

        try:
            profile, left_out = profile_testbed(args.testbed, args.vehicles, args.rate_mbit,
                                                args.max_frames or DEFAULT_FRAMES, args.trace, args.detector,
                                                args.features, args.vae, progress=not args.no_progress)
        except (EmuError, ModelError) as exc:
            raise ConfigError(str(exc)) from None
        print("frames left out (dropped, or no delta) per y: " + ", ".join(f"{y}: {n}" for y, n in left_out.items()))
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
    if args.partition is not None and args.control != "static":
        raise ConfigError(f"--partition fixes y: it goes with --control static, not {args.control}")
    if args.testbed:
        from tools.emu.demo import cmd_demo_testbed

        return cmd_demo_testbed(args)
    result = run_demo(vehicles=args.vehicles, seconds=args.seconds, partition=args.partition, json_path=args.json,
                      out_dir=Path(args.out), progress=not args.no_progress, control=args.control,
                      curve=args.curve)
    print(format_summary(result))
    print(f"plots: {Path(args.out) / 'latency_cdf.png'}, {Path(args.out) / 'top_view.png'}")
    return 0


# --------------------------------------------------------------------------------------------- keys


def cmd_keys_new(args: argparse.Namespace) -> int:
    from livemap.security import SecurityError, new_key_pair

    try:
        public, secret = new_key_pair(args.role, args.id, args.out)
    except SecurityError as exc:
        print(f"livemap: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {public} (public: give it to the other side) and {secret} (secret, mode 0600: keep it here)")
    if args.role == "vehicle":
        print(f"enrol the vehicle: copy {public.name} into the edge's security.authorized_keys_dir; "
              f"its id there is {args.id}")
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
    if args.sim_command == "fit-rm" and args.seconds is None:
        values["seconds"] = 120.0  # an episode of the data collection
    config = load_config(args.config, SimConfig, args.set, values=values)
    if getattr(args, "algo", None):  # the whole section: another policy's keys do not carry over
        from tools.sim.run import sim_policy_config  # a policy file, and the simulation's edge as its state

        config = config.model_copy(update={"policy": sim_policy_config(args.algo, config, args.policy)})
    elif getattr(args, "policy", None) is not None and args.sim_command is None:
        raise ConfigError("--policy: needs --algo (an algorithm with a policy file)")
    return config


def cmd_sim(args: argparse.Namespace) -> int:
    from tools.sim.run import format_summary, run_config

    config = _sim_config(args)
    if args.sim_command == "sweep":
        return _cmd_sim_sweep(args, config)
    if args.sim_command == "evaluate":
        return _cmd_sim_evaluate(args, config)
    if args.sim_command == "fit-rm":
        return _cmd_sim_fit_rm(args, config)
    from livemap.onnx_model import ModelError

    try:
        summary = run_config(config, progress=not args.no_progress)
    except ModelError as exc:
        raise ConfigError(f"--policy: {exc}") from None
    print(format_summary(summary))
    _write_json(args.json, summary)
    return 0


def _algo_list(text: str) -> list[str]:
    from livemap.control import POLICIES

    algos = [a.strip() for a in text.split(",") if a.strip()]
    unknown = [a for a in algos if a not in POLICIES]
    if not algos or unknown:
        raise ConfigError(f"--algos: expected a comma-separated list of {', '.join(POLICIES)}, got {text!r}")
    return algos


def _cmd_sim_evaluate(args: argparse.Namespace, config) -> int:
    from livemap.onnx_model import ModelError
    from tools.sim.evaluate import evaluate, format_evaluation, write_runs_csv

    files = {k: v for k, v in (("policy", args.policy), ("rm", args.rm)) if v is not None}
    try:
        result = evaluate(config, args.seeds, _algo_list(args.algos), files, progress=not args.no_progress,
                          jobs=args.jobs)
    except ModelError as exc:
        raise ConfigError(f"--policy/--rm: {exc}") from None
    print(format_evaluation(result))
    _write_json(args.json, result)
    if args.csv:
        write_runs_csv(result, Path(args.csv))
    return 0


def _cmd_sim_fit_rm(args: argparse.Namespace, config) -> int:
    from tools.sim.rm_fit import command_line, fit_rm, write_document

    if args.episodes < 2 or args.degree < 1 or args.alpha < 0:
        raise ConfigError("--episodes must be at least 2, --degree at least 1 and --alpha non-negative")
    document = fit_rm(config, seed=config.seed, episodes=args.episodes, degree=args.degree, alpha=args.alpha,
                      target=args.target, progress=not args.no_progress, command=command_line())
    write_document(document, Path(args.out))
    t = document["training"]
    print(f"wrote {args.out}: degree {t['degree']} on {t['samples']} tasks of {t['episodes']} episodes "
          f"({t['collect_s']:.0f} s); held-out episode (seed {t['held_out']['seed']}): median |log error| "
          f"{t['held_out']['median_abs_log_error']}, R^2 of log latency {t['held_out']['r2_log']}")
    return 0


def _cmd_sim_sweep(args: argparse.Namespace, config) -> int:
    from tools.sim.run import has_policy_file, sweep, sweep_title, write_sweep

    algos = _algo_list(args.algos)
    files = {a: args.policy for a in algos if args.policy is not None and has_policy_file(a) and a != "rm"}
    if args.rm is not None:
        files["rm"] = args.rm
    rows = sweep(config, args.param, args.values, algos, progress=not args.no_progress, files=files)
    stem = Path(args.out) / f"sweep-{args.param}"
    csv_path, png_path = stem.with_suffix(".csv"), stem.with_suffix(".png")
    write_sweep(rows, csv_path, png_path, title=sweep_title(config, args.param))
    for r in rows:
        mean = "n/a" if r["latency_mean_ms"] is None else f"{r['latency_mean_ms']:.1f}"
        print(f"{args.param}={r['value']:g} {r['algo']}: mean latency {mean} ms over {r['tasks']} tasks"
              f" ({r['unfinished']} unfinished), coverage {r['coverage_mean']:.3f}")
    print(f"wrote {csv_path} and {png_path}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from tools.experiments.figures import FULL, LABELS, QUICK, Context, run_experiment

    if args.policy is not None and not args.policy.is_file():
        raise ConfigError(f"--policy: {args.policy}: no such file")
    algos = None
    if args.algos is not None:
        algos = [a.strip() for a in args.algos.split(",") if a.strip()]
        if not algos or any(a not in LABELS for a in algos):
            raise ConfigError(f"--algos: expected a comma-separated list of {', '.join(LABELS)}, got {args.algos!r}")
    ctx = Context(scale=QUICK if args.quick else FULL, out=Path(args.out), seed=args.seed, policy=args.policy,
                  log=lambda line: print(line, flush=True), progress=not args.no_progress, algos=algos)
    run_experiment(args.name, ctx)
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
    gen.add_argument("--scenario", choices=("intersection", "highway", "grid", "crossing", "reentry", "disagreement"),
                     help="crossing, reentry, disagreement: staged scenes where appearance must decide "
                          "(tools.citygen.staged; two parked cameras, their own actors)")
    gen.add_argument("--vehicles", type=_positive_int, help="connected vehicles with cameras")
    gen.add_argument("--background-vehicles", type=_positive_int)
    gen.add_argument("--pedestrians", type=_positive_int)
    gen.add_argument("--seconds", type=float)
    gen.add_argument("--fps", type=float)
    gen.add_argument("--seed", type=_positive_int)
    gen.add_argument("--sumo-net", type=Path, help="your own SUMO .net.xml instead of a built-in scenario")
    gen.add_argument("--sumo-routes", type=Path, help="your own SUMO .rou.xml (with --sumo-net)")
    gen.add_argument("--depth-noise", action="store_true", help="add RealSense-like depth noise")
    gen.add_argument("--render-style", choices=("flat", "street"),
                     help="flat (default: what the shipped detector was trained on) or street (a look that "
                     "COCO-trained detectors recognise)")
    gen.add_argument("--antialiasing", choices=("msaa4", "none"),
                     help="the street style's: msaa4 (default) or none (faster on a CPU, jagged edges)")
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
    prof.add_argument("--max-frames", type=_positive_int, default=None,
                      help="frames per y (default: all); with --testbed per vehicle and y (default 12)")
    prof.add_argument("--testbed", metavar="PREFIX", help="measure the running daemons in the livemap-emu testbed "
                      "PREFIX (root; brought up if it is not, with --vehicles), over its links as they are or set "
                      "to --rate-mbit; --trace: default the demo trace")
    prof.add_argument("--vehicles", type=_positive_int, help="with --testbed: vehicles of a testbed brought up (4)")
    prof.add_argument("--rate-mbit", type=float, help="with --testbed: every vehicle's link, both directions")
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
    sim.add_argument("--policy", type=Path, help="the policy file of --algo (head, head-strict, lite, dhead: "
                                                 "models/policy.onnx, livemap train-policy; rm: models/rm.json, "
                                                 "livemap sim fit-rm)")
    sim.add_argument("--json", metavar="PATH", help="write the results as JSON")
    sim.set_defaults(func=cmd_sim, sim_command=None)
    sim_sub = sim.add_subparsers(dest="sim_command")
    learned_files = argparse.ArgumentParser(add_help=False)  # the files of `sim sweep` and `sim evaluate`
    learned_files.add_argument("--policy", type=Path, help="the learned algorithms' policy (default "
                                                           "models/policy.onnx)")
    learned_files.add_argument("--rm", type=Path, help="RM's regression (default models/rm.json)")
    sw = sim_sub.add_parser("sweep", parents=[sim_common, learned_files],
                            help="one parameter over values, per algorithm: CSV and plot")
    sw.add_argument("--param", required=True, choices=("vehicles", "bandwidth-mhz", "servers"))
    sw.add_argument("--values", required=True, nargs="+", type=float, help="the values to run")
    sw.add_argument("--algos", default="eo,lp,ro", help="comma-separated policies (default eo,lp,ro)")
    sw.add_argument("--out", default="out/sim", help="folder for sweep-PARAM.csv and .png (default out/sim)")
    ev = sim_sub.add_parser("evaluate", parents=[sim_common, learned_files],
                            help="every algorithm on unseen mobility seeds: latency, coverage, the target ratios")
    ev.add_argument("--seeds", nargs="+", type=_positive_int, default=[1, 2, 3], help="mobility seeds (1 2 3)")
    ev.add_argument("--algos", default=",".join(sorted(POLICIES.keys() - {"static"})),
                    help="comma-separated algorithms (default: every registered one but static)")
    ev.add_argument("--jobs", type=_positive_int, default=1, help="runs at once, in processes (default 1)")
    ev.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ev.add_argument("--csv", metavar="PATH", help="write one row per run as CSV")
    fit = sim_sub.add_parser("fit-rm", parents=[sim_common],
                             help="fit RM's latency regression on simulated tasks (training seeds from --seed)")
    fit.add_argument("--out", default="models/rm.json", help="the regression's file (default models/rm.json)")
    fit.add_argument("--episodes", type=int, default=10, help="episodes of --seconds (default 10 of 120 s)")
    fit.add_argument("--degree", type=int, default=2, help="the polynomial's degree (default 2)")
    fit.add_argument("--alpha", type=float, default=1.0, help="Ridge regularisation (default 1)")
    fit.add_argument("--target", choices=("log_latency_ms", "latency_ms"), default="log_latency_ms")

    from tools.experiments.figures import EXPERIMENTS

    exp = top.add_parser("experiment", help="regenerate a control-plane figure of the paper's evaluation "
                                            "(docs/experiments.md)")
    exp.add_argument("name", choices=[*EXPERIMENTS, "all"], help="the figure (all: every one)")
    exp.add_argument("--quick", action="store_true", help="short runs, fewer points (the test suite's)")
    exp.add_argument("--out", default="out/experiments", help="folder for NAME.png, .csv, .json "
                                                              "(default out/experiments)")
    exp.add_argument("--seed", type=_positive_int, default=0, help="mobility seed (default 0: one the shipped "
                                                                   "policy's training never used)")
    exp.add_argument("--policy", type=Path, help="the learned policy (default models/policy.onnx)")
    exp.add_argument("--algos", help="only these of each figure's algorithms, comma-separated (default: all)")
    exp.add_argument("--no-progress", action="store_true")
    exp.set_defaults(func=cmd_experiment)

    from tools.train_policy import add_arguments as train_policy_arguments, cmd as cmd_train_policy

    train = top.add_parser("train-policy", help="train the offloading policy (DQN with PER) in the simulator")
    train_policy_arguments(train)
    train.set_defaults(func=cmd_train_policy)

    keys = top.add_parser("keys", help="CURVE key pairs for the edge and its vehicles").add_subparsers(
        dest="keys_command", required=True)
    knew = keys.add_parser("new", help="write ID.key (public) and ID.key_secret (the pair, 0600); never overwrites")
    knew.add_argument("--role", required=True, choices=["edge", "vehicle"])
    knew.add_argument("--id", required=True, help="the key's id: a vehicle's id on the edge (its file name there)")
    knew.add_argument("--out", required=True, metavar="DIR", help="folder to write the two files in")
    knew.set_defaults(func=cmd_keys_new)

    demo = top.add_parser("demo", help="an edge server and vehicle agents on loopback, replaying the default trace")
    demo.add_argument("--vehicles", type=int, default=4)
    demo.add_argument("--seconds", type=float, default=10.0)
    demo.add_argument("--partition", type=int, default=None, help="fix y for every vehicle (default: the edge's control answer)")
    demo.add_argument("--control", choices=["static", "head", "dhead"], default="static",
                      help="who decides x and y: a fixed answer from the edge, HEAD on the edge, or D-HEAD on each "
                           "vehicle (both with models/policy.onnx)")
    demo.add_argument("--json", metavar="PATH", help="write the summary as JSON")
    demo.add_argument("--out", default="out/demo", help="folder for plots and the run's logs")
    demo.add_argument("--no-progress", action="store_true")
    demo.add_argument("--curve", action="store_true",
                      help="CURVE on every socket, with throwaway keys made in a temporary folder")
    from tools.emu.demo import add_arguments as testbed_demo_arguments

    testbed_demo_arguments(demo)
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
