"""``pi-observer replay FILE...``: logs through the live Estimator, a report, optional .rrd/.csv."""

from __future__ import annotations

import sys
from pathlib import Path


def add_replay_command(sub) -> None:
    """Register the ``replay`` subcommand on the ``pi-observer`` subparsers."""
    from ..cli import int_in, positive_float

    _sysid, _jobs = int_in(1, 255, "a system id"), int_in(1, None, "a number of processes")

    p = sub.add_parser(
        "replay",
        help="replay .tlog/.ulg logs through the observer and report its accuracy",
        description=(
            "Replay flight logs through the same Estimator as the live daemon: QGroundControl, "
            "Mission Planner and MAVProxy .tlog files, PX4 .ulg files, and the plant's tlog with "
            "its truth sidecar (NAME.csv/NAME.parquet beside NAME.tlog, or --truth). Timing comes "
            "from the autopilot's clock. Prints per file: duration, samples used/skipped with "
            "reasons, gaps, resets, velocity RMSE of the observer and of a constant-velocity "
            "Kalman filter against the log's own velocity and against truth, and the weights' "
            "convergence time. Exit status 1 when any file failed (the others are still reported)."
        ),
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="log files, directories or globs")
    p.add_argument("--rrd", metavar="OUT.rrd", help="write a Rerun recording (one per file with several files)")
    p.add_argument("--csv", metavar="OUT.csv", help="write one row per estimate (one file per log with several)")
    p.add_argument("--truth", metavar="FILE", help="truth sidecar of the plant (default: NAME.csv/.parquet beside NAME.tlog)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--realtime", action="store_true", help="pace by the autopilot clock (same as --speed 1)")
    pace.add_argument("--speed", type=positive_float, metavar="X", help="pace at X times the autopilot clock")
    p.add_argument("--sysid", type=_sysid, metavar="N", help="vehicle system id (default: first autopilot heartbeat)")
    p.add_argument("--jobs", type=_jobs, default=1, metavar="N", help="files in parallel on a local process pool (default 1)")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", help="run the files on this Dask distributed scheduler")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line, last")
    p.add_argument("--config", type=Path, metavar="TOML", help="observer configuration (default config/observer.toml)")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args) -> int:
    """Run the replay; 0 when every file was replayed cleanly, 1 if any failed, 2 for bad usage."""
    from ..config import ConfigError, load_flight_config
    from .report import format_table, json_report
    from .run import Progress, ReplayOptions, expand, replay_many

    try:
        load_flight_config(args.config)
    except ConfigError as exc:
        print(f"pi-observer replay: error: {exc}", file=sys.stderr)
        return 2
    paths = expand(args.files)
    if not paths:
        print(f"pi-observer replay: error: no log files in {' '.join(args.files)}", file=sys.stderr)
        return 2
    speed = 1.0 if args.realtime else args.speed
    opts = ReplayOptions(config=str(args.config) if args.config else None, sysid=args.sysid, speed=speed,
                         rrd=args.rrd, csv=args.csv, truth=args.truth, progress=len(paths) == 1)
    if args.truth and len(paths) > 1:
        print("pi-observer replay: error: --truth applies to one file; give one FILE", file=sys.stderr)
        return 2
    bar = Progress(f"{len(paths)} files", len(paths) > 1)
    reports = replay_many(paths, opts, jobs=args.jobs, scheduler=args.scheduler,
                          on_done=lambda n, total: bar.update(n / total, f"{n}/{total}", force=True))
    bar.done()
    print(format_table(reports))
    for r in reports:
        if r.error:
            print(f"pi-observer replay: {r.path}: {r.error}", file=sys.stderr)
    if args.json:
        print(json_report(reports))
    return 1 if any(r.error for r in reports) else 0
