"""``livemap-emu``: the testbed's command line (namespaces, link shaping, the relay, transmit power)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from livemap.config import ConfigError
from tools.emu.netns import EmuError

PROG = "livemap-emu"


def cmd_testbed_up(args) -> int:
    from tools.emu.testbed import Testbed

    testbed = Testbed(args.prefix, args.vehicles, args.subnet)
    made = testbed.up()
    print(f"testbed {testbed.prefix} {'up' if made else 'already up'}: "
          + ", ".join(f"{h} {testbed.address(h)} ({testbed.ns(h)})" for h in testbed.hosts))
    return 0


def cmd_testbed_down(args) -> int:
    from tools.emu.testbed import down

    removed = down(args.prefix)
    print(f"testbed {args.prefix} down: removed {', '.join(removed)}" if removed else f"no testbed {args.prefix}")
    return 0


def cmd_testbed_addr(args) -> int:
    from tools.emu.testbed import require_testbed

    print(require_testbed(args.prefix).address(args.host))
    return 0


def cmd_testbed_exec(args) -> int:
    from tools.emu.netns import require_root
    from tools.emu.testbed import require_testbed

    ns = require_testbed(args.prefix).ns(args.host)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        raise EmuError("testbed exec: give the command after --")
    require_root("testbed exec")
    os.execvp("ip", ["ip", "netns", "exec", ns, *command])
    return 127  # not reached


def cmd_testbed_status(args) -> int:
    from tools.emu.testbed import status

    entries = status(args.prefix)
    if args.json:
        print(json.dumps(entries, indent=2))
        return 0
    if not entries:
        print("no testbeds")
    for e in entries:
        print(f"{e['prefix']}: {e['vehicles']} vehicles, {'complete' if e['complete'] else 'INCOMPLETE'}"
              f" (state {e['state_file']})")
        for ns, info in e["namespaces"].items():
            if info is None:
                print(f"  {ns}: missing")
                continue
            addrs = " ".join(f"{i}={','.join(a)}" for i, a in info["interfaces"].items() if a and i != "lo")
            print(f"  {ns}: {addrs or '-'}; qdiscs: {', '.join(info['qdiscs']) or '-'}; "
                  f"processes: {' '.join(map(str, info['pids'])) or '-'}")
    return 0


def _links(args):
    from tools.emu.shaping import resolve_links

    return resolve_links(args.dev, args.testbed, args.vehicle, args.direction)


def cmd_link_set(args) -> int:
    from tools.emu.shaping import set_links

    for command in set_links(_links(args), args.rate_mbit, args.delay_ms, args.loss_pct):
        print(command)
    return 0


def cmd_link_clear(args) -> int:
    from tools.emu.shaping import clear_links

    cleared = clear_links(_links(args))
    print("cleared: " + (", ".join(cleared) if cleared else "nothing was shaped"))
    return 0


def cmd_link_show(args) -> int:
    from tools.emu.shaping import show_link

    for link in _links(args):
        info = show_link(link)
        if not info["ours"]:
            print(f"{info['link']}: not shaped by livemap-emu (root qdisc {info['root']})")
            continue
        parts = [f"rate {info['rate_mbit']:g} Mbit/s" if info["rate_mbit"] is not None else "no rate limit"]
        if info["delay_ms"] is not None:
            parts.append(f"delay {info['delay_ms']:g} ms, loss {info['loss_pct']:g}%")
        print(f"{info['link']}: " + ", ".join(parts))
    return 0


def cmd_netem(args) -> int:
    from tools.emu.netns import require_root
    from tools.emu.shaping import netem_available

    require_root("netem check")
    present, why = netem_available()
    print("netem: present" if present else f"netem: absent ({why}); delay and loss go through `livemap-emu relay`")
    return 0 if present else 1


def cmd_relay(args) -> int:
    from tools.emu.relay import Impairment, parse_hostport, run_relay

    try:
        maps = [(parse_hostport(l), parse_hostport(t)) for l, t in (_split_map(m) for m in args.map)]
        imp = Impairment(args.delay_ms, args.loss_pct, args.rto_ms, args.mss_bytes)
    except ValueError as exc:
        raise EmuError(str(exc)) from None
    if args.testbed:
        from tools.emu.netns import enter_netns, require_root
        from tools.emu.testbed import require_testbed

        testbed = require_testbed(args.testbed)
        if args.vehicle is None:
            raise EmuError("--testbed P needs --vehicle K: the relay runs in that vehicle's namespace")
        edge = testbed.address("edge")
        maps += [(("127.0.0.1", p), (edge, p)) for p in args.ports]
        require_root("relay --testbed")
        ns = testbed.ns(testbed.vehicle_host(args.vehicle))
        enter_netns(ns)  # for good: the relay's sockets live in the vehicle's namespace
    elif args.ports:
        raise EmuError("--ports needs --testbed P --vehicle K (or give --map LISTEN=TARGET)")
    if not maps:
        raise EmuError("relay: give --map LISTEN=TARGET or --testbed P --vehicle K --ports ...")
    up = imp if args.direction in ("up", "both") else Impairment()
    down = imp if args.direction in ("down", "both") else Impairment()
    try:
        return run_relay(maps, up, down, udp=args.udp, seed=args.seed, stats_path=args.stats)
    except OSError as exc:  # a port in use, an address not of this namespace
        raise EmuError(f"relay: cannot listen ({exc})") from None


def _split_map(text: str) -> tuple[str, str]:
    listen, sep, target = text.partition("=")
    if not sep:
        raise ValueError(f"--map {text!r}: expected LISTEN_HOST:PORT=TARGET_HOST:PORT")
    return listen, target


def _vehicles(text: str, count: int) -> list[int]:
    if text == "all":
        return list(range(1, count + 1))
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise EmuError(f"--vehicle {text!r}: expected K, K1,K2,... or all") from None


def cmd_txpower(args) -> int:
    from tools.emu import txpower

    if (args.dbm is None) == (args.schedule is None):
        raise EmuError("txpower: give exactly one of --dbm P and --schedule FILE")
    schedule = (txpower.fixed_schedule(args.dbm) if args.dbm is not None
                else txpower.load_schedule(args.schedule, args.set_schedule))
    if args.emulate:
        if args.testbed is None:
            raise EmuError("--emulate needs --testbed P (the links whose rate follows the schedule)")
        if args.dev is not None:
            raise EmuError("--emulate shapes testbed links: --dev is for a real radio")
        from tools.emu.netns import require_root
        from tools.emu.testbed import require_testbed

        require_root("txpower --emulate")
        config = txpower.load_emulation(args.emulation_config, args.set)
        vehicles = _vehicles(args.vehicle or "all", require_testbed(args.testbed).vehicles)
        if args.dry_run:
            for offset_s, step in schedule.timeline(1 if schedule.repeat == 0 else None):
                up, down = txpower.emulated_rates_mbit(config, step.dbm)
                print(f"+{offset_s:g}s {step.dbm:g} dBm -> up {up:.3f} Mbit/s, down {down:.3f} Mbit/s")
            return 0
        txpower.emulate(args.testbed, vehicles, schedule, config, args.log)
        return 0
    if args.dev is None:
        raise EmuError("txpower: give --dev DEV (a Wi-Fi interface) or --emulate --testbed P")
    return txpower.step_radio(args.dev, schedule, dry_run=args.dry_run)


def cmd_experiment(args) -> int:
    from tools.emu import txpower
    from tools.emu.experiment import format_table, run_experiment

    try:
        powers = [float(p) for p in args.powers.split(",")]
        partitions = [int(y) for y in args.partitions.split(",")]
    except ValueError:
        raise EmuError("--powers and --partitions take comma-separated numbers") from None
    if not all(0 <= y <= 4 for y in partitions):
        raise EmuError(f"--partitions {args.partitions}: y is 0..4")
    result = run_experiment(powers, partitions, vehicles=args.vehicles, frames=args.frames, out_dir=args.out,
                            emulation=txpower.load_emulation(args.emulation_config, args.set),
                            detector=args.detector)
    print((args.out / "table.md").read_text().rstrip())
    print(f"wrote {args.out / 'experiment.json'}, {args.out / 'table.md'}, {args.out / 'latency_vs_power.png'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="LiveMap's testbed: network namespaces, tc shaping, a "
                                     "delay/loss relay, transmit-power schedules (README, 'Testbed')")
    top = parser.add_subparsers(dest="command", required=True)

    tb = top.add_parser("testbed", help="an edge and N vehicles in network namespaces on one bridge").add_subparsers(
        dest="action", required=True)
    up = tb.add_parser("up", help="make the namespaces, veth pairs and the bridge (idempotent)")
    up.add_argument("--vehicles", type=int, required=True)
    up.add_argument("--prefix", default="lm")
    up.add_argument("--subnet", default="10.254.0.0/24")
    up.set_defaults(func=cmd_testbed_up)
    dn = tb.add_parser("down", help="remove everything `up` made (also a half-made testbed)")
    dn.add_argument("--prefix", default="lm")
    dn.set_defaults(func=cmd_testbed_down)
    ad = tb.add_parser("addr", help="a host's address")
    ad.add_argument("--prefix", default="lm")
    ad.add_argument("host", help="edge or vK")
    ad.set_defaults(func=cmd_testbed_addr)
    ex = tb.add_parser("exec", help="run a command in a host's namespace: exec --prefix P HOST -- CMD")
    ex.add_argument("--prefix", default="lm")
    ex.add_argument("host", help="edge or vK")
    ex.add_argument("command", nargs=argparse.REMAINDER)
    ex.set_defaults(func=cmd_testbed_exec)
    st = tb.add_parser("status", help="what exists")
    st.add_argument("--prefix", default=None)
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=cmd_testbed_status)

    link = top.add_parser("link", help="shape a link with tc").add_subparsers(dest="action", required=True)
    for name, func, text in (("set", cmd_link_set, "set a rate (htb), delay and loss (netem)"),
                             ("clear", cmd_link_clear, "remove livemap-emu's shaping"),
                             ("show", cmd_link_show, "what is set")):
        p = link.add_parser(name, help=text)
        p.add_argument("--dev", help="a device of this namespace (its egress)")
        p.add_argument("--testbed", metavar="P", help="a testbed's prefix (with --vehicle K)")
        p.add_argument("--vehicle", type=int, metavar="K")
        p.add_argument("--direction", choices=("up", "down", "both"), default=None,
                       help="default: both on a testbed link, up (egress) on --dev")
        if name == "set":
            p.add_argument("--rate-mbit", type=float)
            p.add_argument("--delay-ms", type=float)
            p.add_argument("--loss-pct", type=float)
        p.set_defaults(func=func, _link_cmd=name)

    netem = top.add_parser("netem", help="whether this kernel has netem (exit status 1 when not)")
    netem.set_defaults(func=cmd_netem)

    relay = top.add_parser("relay", help="a user-space delay/loss relay (TCP or UDP) for kernels without netem")
    relay.add_argument("--map", action="append", default=[], metavar="LISTEN=TARGET",
                       help="relay LISTEN_HOST:PORT to TARGET_HOST:PORT (repeatable)")
    relay.add_argument("--testbed", metavar="P", help="run in vehicle K's namespace, relaying its 127.0.0.1:PORT "
                       "to the edge's PORT for each of --ports")
    relay.add_argument("--vehicle", type=int, metavar="K")
    relay.add_argument("--ports", type=lambda s: [int(p) for p in s.split(",")], default=[],
                       help="comma-separated ports (with --testbed)")
    relay.add_argument("--delay-ms", type=float, default=0.0, help="one way, per direction impaired")
    relay.add_argument("--loss-pct", type=float, default=0.0, help="per segment (TCP: retransmitted after the RTO) "
                       "or per datagram (UDP: dropped)")
    relay.add_argument("--rto-ms", type=float, default=200.0, help="TCP: the retransmission timeout (doubles)")
    relay.add_argument("--mss-bytes", type=int, default=1448)
    relay.add_argument("--direction", choices=("up", "down", "both"), default="both")
    relay.add_argument("--udp", action="store_true")
    relay.add_argument("--seed", type=int, default=None)
    relay.add_argument("--stats", type=Path, help="write the counters here (JSON) when stopped")
    relay.set_defaults(func=cmd_relay)

    tx = top.add_parser("txpower", help="step a Wi-Fi transmit power with iw, or emulate it as a tc rate")
    tx.add_argument("--dev", help="the nl80211 wireless interface")
    tx.add_argument("--dbm", type=float)
    tx.add_argument("--schedule", type=Path, help="YAML: steps [{dbm, hold_s}] or sweep, repeat")
    tx.add_argument("--set-schedule", action="append", default=[], metavar="KEY=VALUE")
    tx.add_argument("--dry-run", action="store_true", help="print the commands (or, emulated, the rates)")
    tx.add_argument("--emulate", action="store_true", help="turn each power into a rate (livemap.channel) on a testbed")
    tx.add_argument("--testbed", metavar="P")
    tx.add_argument("--vehicle", default=None, help="K, K1,K2 or all (default)")
    tx.add_argument("--emulation-config", type=Path, help="YAML: distance_m, channel.*, min_rate_mbit")
    tx.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="emulation key, e.g. distance_m=80")
    tx.add_argument("--log", type=Path, help="append the applied rates as JSON lines")
    tx.set_defaults(func=cmd_txpower)

    exp = top.add_parser("experiment", help="the paper's testbed experiment: latency per y at emulated powers")
    exp.add_argument("--powers", default="1,7,13,22", help="dBm, comma-separated")
    exp.add_argument("--partitions", default="0,1,2,3,4")
    exp.add_argument("--vehicles", type=int, default=4)
    exp.add_argument("--frames", type=int, default=20, help="per vehicle and run")
    exp.add_argument("--out", type=Path, default=Path("out/testbed-experiment"))
    exp.add_argument("--detector", help="oracle (ground-truth boxes, no detector CPU) or an ONNX file; default the "
                     "shipped detector")
    exp.add_argument("--emulation-config", type=Path)
    exp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    exp.set_defaults(func=cmd_experiment)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "_link_cmd", None) and args.direction is None:
        args.direction = "both" if args.testbed else "up"
    try:
        return args.func(args)
    except (EmuError, ConfigError, FileNotFoundError) as exc:
        print(f"{PROG}: error: " + "; ".join(str(exc).splitlines()), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
