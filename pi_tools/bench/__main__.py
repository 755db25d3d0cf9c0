"""``python -m pi_tools.bench {accuracy,speed,replay,latency,real,firmware,change,start}``: print benchmark figures
(see docs/BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import json
import sys
import time

from service.cli_args import OneLineParser, add_paper, int_in, positive_float, usage_error

_count = int_in(1, None, "a count")


def _progress(done: int, total: int) -> None:
    if sys.stderr.isatty():
        print(f"\r  {done}/{total} scenario x case jobs done", end="" if done < total else "\n", file=sys.stderr)


def cmd_accuracy(args) -> int:
    from sitl_plant.scenario import ScenarioError, load_scenario

    from .accuracy import CASES, format_table, json_rows, randomized_summary, run_all

    for name in args.scenarios or ():  # checked before any worker starts: one line, exit 2
        try:
            load_scenario(name)
        except ScenarioError as exc:
            return usage_error("scripts/bench accuracy", f"--scenarios {name}: {exc}")
    unknown = [c for c in args.cases or () if c not in {k.name for k in CASES}]
    if unknown:
        return usage_error("scripts/bench accuracy", f"--cases {unknown[0]}: unknown case (known: "
                                                     f"{', '.join(k.name for k in CASES)})")
    if args.only_randomized and not args.randomized:
        return usage_error("scripts/bench accuracy", "--only-randomized needs --randomized N")
    t0 = time.perf_counter()
    rows = run_all(args.scenarios, args.cases, seeds=args.seeds, duration_s=args.duration, jobs=args.jobs,
                   progress=_progress, randomized=args.randomized, bundled=not args.only_randomized)
    print(format_table(rows))
    print(f"\n{len(rows)} rows; {args.seeds} seeds (a randomized vehicle: one flight); RMSE after the first 20 s; "
          f"ratios to the tuned constant-velocity KF and to the oracle KF; ran in {time.perf_counter() - t0:.0f} s")
    if args.randomized:
        print(randomized_summary(rows))
    if args.json:
        print(json.dumps(json_rows(rows)))
    return 0


def cmd_speed(args) -> int:
    from .speed import run_speed

    run_speed(steps=args.steps, batch=args.batch)
    return 0


def cmd_latency(args) -> int:
    from .latency import run_latency

    if args.firmware:
        from .latency_firmware import run_latency_firmware

        try:
            rows = run_latency_firmware(args.firmware, out=args.out)
        except RuntimeError as exc:
            return usage_error("scripts/bench latency", f"--firmware {args.firmware}: {exc}")
        if args.json:
            print(json.dumps(rows))
        return 0 if all(r["sinks_done"] for r in rows) else 1
    run_latency(duration_s=args.duration, rate_hz=args.rate, rerun=args.rerun, paper=args.paper)
    return 0


def main(argv=None) -> int:
    p = OneLineParser(prog="scripts/bench",
                      description="Benchmarks of pi-observer; figures go into docs/BENCHMARKS.md.")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="BENCH")
    a = sub.add_parser("accuracy", help="velocity RMSE of every estimator on the plant's scenarios")
    a.add_argument("--seeds", type=_count, default=5, help="seeds per scenario (default 5)")
    a.add_argument("--scenarios", nargs="+", default=None, help="scenario names, or paths of scenario .toml files "
                   "(default: every bundled one)")
    a.add_argument("--cases", nargs="+", default=None,
                   help="sensor cases: noise-0.02 noise-0.05 noise-0.2 gps-10hz dropout-5pct px4-10hz-ekf "
                   "ardupilot-2hz (default: all)")
    a.add_argument("--duration", type=positive_float, default=None, help="cut every scenario to this many seconds")
    a.add_argument("--jobs", type=_count, default=2, help="worker processes (default 2)")
    a.add_argument("--randomized", type=int_in(0, None, "a count"), default=0, metavar="N",
                   help="also N randomized vehicles (seeds 0..N-1: hover thrust, thrust curve, drag, controller, "
                   "yaw, wind, sensors drawn; pi_tools/bench/randomized.py), one flight each")
    a.add_argument("--only-randomized", action="store_true", help="the randomized vehicles alone")
    a.add_argument("--json", action="store_true", help="print a JSON array as the last line")
    a.set_defaults(func=cmd_accuracy)
    s = sub.add_parser("speed", help="observer steps per second, single and batched, and baselines per step")
    s.add_argument("--steps", type=_count, default=3000, help="steps timed per figure (default 3000)")
    s.add_argument("--batch", type=_count, default=1000, help="runs in the batched figure (default 1000)")
    s.set_defaults(func=cmd_speed)
    from .replay import cmd_replay_bench

    r = sub.add_parser("replay", help="replay of a 200k-message plant tlog vs a pymavlink recv_match() loop")
    r.add_argument("--messages", type=int_in(1000, None, "a number of frames"), default=200_000,
                   help="frames in the benchmark tlog (default 200000)")
    r.add_argument("--json", action="store_true", help="print the figures as one JSON line, last")
    r.set_defaults(func=cmd_replay_bench)
    lat = sub.add_parser("latency", help="daemon latency datagram -> sinks at 250 Hz, CPU share, queue depth")
    lat.add_argument("--duration", type=positive_float, default=60.0, help="seconds measured (default 60)")
    lat.add_argument("--rate", type=positive_float, default=250.0, help="plant stream rate in Hz (default 250)")
    lat.add_argument("--no-rrd", dest="rerun", action="store_false",
                     help="no Rerun recording sink (default: record to a temporary .rrd)")
    lat.add_argument("--no-rerun", dest="rerun", action="store_false", help=argparse.SUPPRESS)  # the old name
    add_paper(lat, False, " (default off)")
    lat.add_argument("--firmware", choices=("px4", "ardupilot"),
                     help="instead: real firmware SITL (at the harness's 5x; needs root and ../shared/firmware), "
                          "one flight at the daemon's default rates and one with attitude asked at 250 Hz")
    lat.add_argument("--out", metavar="DIR", help="with --firmware: keep the flights there")
    lat.add_argument("--json", action="store_true", help="with --firmware: a JSON array as the last line")
    lat.set_defaults(func=cmd_latency)
    from .real import cmd_real

    real = sub.add_parser("real", help="every estimator on real flight logs (default: ../shared/data/logs), "
                                       "velocity RMSE against the log's own velocity, natively and as a 2 Hz link")
    real.add_argument("logs", nargs="*", metavar="LOG", help=".ulg / .tlog files or folders of them (default: every "
                                                             "public log; scripts/bench firmware's flights: "
                                                             "build/firmware-flights/TIME/*)")
    real.add_argument("--json", action="store_true", help="print a JSON array, one object per (log, link, "
                                                          "estimator), as the last line")
    real.add_argument("--native-only", action="store_true", help="skip the 2 Hz link")
    real.set_defaults(func=cmd_real)
    from .change import cmd_change
    from .firmware import cmd_firmware

    ch = sub.add_parser("change", help="the airframe-change detector: false alarms on every plant flight, randomized "
                                       "vehicle and log, and the delay to detect a thrust change in flight")
    ch.add_argument("logs", nargs="*", metavar="LOG", help="logs, folders or globs to replay for false alarms "
                                                           "(default: the public logs, ../shared/data/logs)")
    ch.add_argument("--seeds", type=_count, default=5, help="seeds per plant scenario and case (default 5)")
    ch.add_argument("--randomized", type=int_in(0, None, "a count"), default=60, metavar="N",
                    help="randomized vehicles (default 60)")
    ch.add_argument("--jobs", type=_count, default=2, help="worker processes (default 2)")
    ch.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    ch.set_defaults(func=cmd_change)

    from .start import cmd_start

    st = sub.add_parser("start", help="seconds from `pi-observer run` to its first estimate on a fresh "
                                      "non-editable install: the kernels shipped in the wheel, the sandboxed unit, "
                                      "compiled at start")
    st.add_argument("--runs", type=_count, default=1, help="warm starts after the cold one, per case (default 1)")
    st.add_argument("--keep", metavar="DIR", help="build and install there, and keep it (default: a temporary folder)")
    st.add_argument("--json", action="store_true", help="print a JSON array as the last line")
    st.set_defaults(func=cmd_start)

    fw = sub.add_parser("firmware", help="real PX4 SIH and ArduCopter SITL flights with the daemon on the companion "
                                         "port: every estimator against the simulator's truth (needs root and "
                                         "../shared/firmware)")
    fw.add_argument("--quick", action="store_true", help="one flight of each firmware and a 2 Hz ArduCopter link "
                                                         "(under 5 minutes) instead of the full grid")
    fw.add_argument("--firmware", choices=("px4", "ardupilot"), help="fly one firmware only (default: both)")
    fw.add_argument("--variations", nargs="+", metavar="NAME", help="fly these variations only (names as printed)")
    fw.add_argument("--out", metavar="DIR", help="where the flights are kept (default build/firmware-flights/TIME)")
    fw.add_argument("--jobs", type=_count, default=1, help="flights at once, each in its own namespace (default 1: "
                                                          "PX4 SIH slows down when it shares the machine)")
    fw.add_argument("--json", action="store_true", help="print a JSON array, one object per flight, as the last line")
    fw.set_defaults(func=cmd_firmware)
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
