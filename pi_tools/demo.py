"""``scripts/demo``: the plant flies figure8 over loopback MAVLink, the daemon estimates live, Rerun shows it.

The native viewer is spawned where a display exists ($DISPLAY or $WAYLAND_DISPLAY); otherwise the
web viewer is served on 127.0.0.1 and its URL printed. The recording is always written to
demo.rrd. A progress line every 10 s; at the end: velocity RMSE of the flight and paper observers
against the plant's truth and against the autopilot's EKF velocity (truth interpolated at the
estimate times). The paper's literal observer is expected to fail (docs/paper-reproduction.md).
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import logging
import math
import os
import sys
from collections import deque

import numpy as np

from service.cli_args import OneLineParser, add_config, add_csv, add_paper, add_rrd, positive_float, usage_error
from service.estimates import EstimateColumns, TruthColumns
from service.run_cli import build_daemon, setup_logging
from service.scoring import rmse, truth_at
from service.service_config import SourceConfig
from service.sinks.base import SinkBase

log = logging.getLogger("pi_observer.demo")

KEEP_S = 600.0  # the RMSE table covers at most the last 10 minutes (bounded memory with --forever)
PROGRESS_S = 10.0
PAPER_NOTE = ("the paper observer is the paper's observer exactly as written (eqs. 14-20, printed parameters): "
              "it is expected to fail here. Its model freezes and at telemetry rates its update diverges; the "
              "service restarts it each time and the viewer marks each divergence (docs/paper-reproduction.md). "
              "The flight observer is the one the service runs (docs/observer.md).")


async def _quiet(daemon, still_s: float = 0.5, limit_s: float = 10.0) -> None:
    """Until the daemon has taken nothing for ``still_s`` (its queue empty; at most ``limit_s``)."""
    end = asyncio.get_running_loop().time() + limit_s
    while True:
        before = daemon.handled
        await asyncio.sleep(still_s)
        if (daemon.handled == before and daemon.source.queue.empty()) or asyncio.get_running_loop().time() > end:
            return


async def fly(cfg, sinks: list, scenario: str = "figure8", duration_s: float = 60.0, seed: int = 1,
              speed: float = 1.0, then=None, built=None):
    """The plant flies ``scenario`` over loopback MAVLink into the daemon ``pi-observer run`` builds
    from ``cfg`` (its [source] pointed at the plant), writing to ``sinks``; returns (Summary, Daemon).
    ``built(daemon)`` is called before it runs; ``then(daemon)`` is awaited once the plant has
    finished, while the daemon still serves. The run ends there, or on SIGINT/SIGTERM."""
    from service.runtime import warm_kernels
    from sitl_plant.cli import PlantOptions, PlantRunner

    took = warm_kernels()  # before the plant takes off: on a fresh checkout numba compiles for a minute
    if took > 2.0:
        log.info("observer kernels compiled before take-off", extra={"fields": {"seconds": round(took, 1)}})
    plant = PlantRunner(PlantOptions(scenario=scenario, out="udpin:127.0.0.1:0", speed=speed, duration_s=duration_s,
                                     seed=seed))
    plant.open()
    source = SourceConfig(connect=f"udpout://127.0.0.1:{plant.local_address[1]}", local_port=0)
    from service.daemon import SdNotify

    daemon = build_daemon(dataclasses.replace(cfg, source=source), sinks, notify=SdNotify({}))
    if built is not None:
        built(daemon)
    run = asyncio.create_task(daemon.run(None))
    thread = plant.start()
    landed = asyncio.create_task(asyncio.to_thread(thread.join))
    try:
        await asyncio.wait([run, landed], return_when=asyncio.FIRST_COMPLETED)
        if not run.done():
            await _quiet(daemon)  # the last datagrams in flight (a loaded machine: seconds late)
            if then is not None:
                await then(daemon)
    finally:
        daemon.stop()
        plant.stop()
        await landed
        summary = await run
    return summary, daemon


class _Kept:
    """Columns appended a few rows at a time, kept in blocks of ``BLOCK`` rows (the newest
    ``max_rows`` at most): bounded memory, about the size of the numbers themselves."""

    BLOCK = 1024

    def __init__(self, kind, max_rows: int):
        self.kind = kind  # EstimateColumns or TruthColumns
        self.blocks: deque = deque(maxlen=max(1, max_rows // self.BLOCK))
        self.new: list = []
        self.rows_new = 0

    def add(self, cols) -> None:
        self.new.append(cols)
        self.rows_new += len(cols)
        if self.rows_new >= self.BLOCK:
            self.blocks.append(self.kind.concat(self.new))
            self.new, self.rows_new = [], 0

    def last(self, t_from: float, t_to: float = math.inf):
        """The rows kept with t_from <= t <= t_to, from the newest back (a reboot's older clock ends it)."""
        inside = lambda c: (c.t_s >= t_from) & (c.t_s <= t_to)
        chunks = list(itertools.takewhile(lambda c: inside(c).any(), reversed([*self.blocks, *self.new])))[::-1]
        cols = self.kind.concat(chunks)
        return cols.take(inside(cols))


class Recorder(SinkBase):
    """A sink that keeps the last KEEP_S of estimates and truth for the final table, and prints a
    progress line every ``progress_s`` of wall time."""

    def __init__(self, progress_s: float = PROGRESS_S, out=None) -> None:
        super().__init__()
        self.estimates = _Kept(EstimateColumns, int(KEEP_S * 250))
        self.truths = _Kept(TruthColumns, int(KEEP_S * 250))
        self.progress_s = progress_s
        self.out = out or sys.stdout
        self.estimator = None  # the daemon's, for the paper observer's restart count
        self.count = 0
        self._t0: float | None = None
        self._next = 0.0

    def write(self, cols: EstimateColumns, wall_s: float | None = None) -> None:
        self.estimates.add(cols)
        self.count += len(cols)

    def truth(self, truth: TruthColumns, wall_s: float | None = None) -> None:
        self.truths.add(truth)

    def recent(self, span_s: float | None = None) -> tuple[EstimateColumns, TruthColumns]:
        """The estimates of the last ``span_s`` of autopilot time (all kept: None), and the truth
        from 1 s before them."""
        if span_s is None:
            cols = EstimateColumns.concat([*self.estimates.blocks, *self.estimates.new])
            truth = TruthColumns.concat([*self.truths.blocks, *self.truths.new])
            return cols, truth.take(truth.t_s >= (cols.t_s.min() - 1.0 if len(cols) else math.inf))
        last = self.estimates.new[-1].t_s[-1] if self.estimates.new else (
            self.estimates.blocks[-1].t_s[-1] if self.estimates.blocks else 0.0)
        cols = self.estimates.last(last - span_s, last)
        return cols, self.truths.last(float(cols.t_s[0]) - 1.0 if len(cols) else math.inf, last + 1.0)

    def tick(self, now: float) -> None:
        """Every progress_s: estimates so far and the flight observer's RMSE over the last interval."""
        if self._t0 is None:
            self._t0, self._next = now, now + self.progress_s
        if now < self._next or not self.estimates:
            return
        self._next += self.progress_s
        cols, truth = self.recent(self.progress_s)
        err = rmse(cols.vel_ned, truth_at(cols.t_s, truth.t_s, truth.vel_ned)) if len(cols) else None
        paper = ""
        if self.estimator is not None and self.estimator.paper is not None:
            n = self.estimator.counts["paper observer diverged (restarted)"]
            paper = f"; paper observer diverged and restarted {n} times"
        print(f"  {now - self._t0:5.0f} s: {self.count} estimates, flight observer RMSE vs truth over the last "
              f"{self.progress_s:g} s {'n/a' if err is None else f'{err:.3f} m/s'}{paper}", file=self.out, flush=True)


def score_table(cols: EstimateColumns, truth: TruthColumns,
                warmup_s: float) -> list[tuple[str, float | None, float | None]]:
    """(observer, RMSE vs truth, RMSE vs EKF) after ``warmup_s`` of the last boot, m/s."""
    backs = np.flatnonzero(np.diff(cols.t_s) < -1.0)  # score the last autopilot boot only (times restart on a reboot)
    cols = cols.take(slice(int(backs[-1]) + 1 if len(backs) else 0, None))
    if not len(cols):
        return []
    t0 = cols.t_s[0]
    tr = truth.take(truth.t_s >= t0 - 1.0)
    ref = truth_at(cols.t_s, tr.t_s, tr.vel_ned)
    mask = cols.t_s >= t0 + warmup_s
    rows = [("flight observer", rmse(cols.vel_ned, ref, mask), rmse(cols.vel_ned, cols.ref_vel_ned, mask))]
    if cols.paper_vel_ned is not None:
        pv = cols.paper_vel_ned
        rows.append(("paper observer", rmse(pv, ref, mask), rmse(pv, cols.ref_vel_ned, mask)))
    rows.append(("autopilot EKF (reference)", rmse(cols.ref_vel_ned, ref, mask), 0.0))
    return rows


def format_table(rows, warmup_s: float, n: int) -> str:
    f = lambda v: "n/a" if v is None else ("diverged" if not math.isfinite(v) or v > 1e3 else f"{v:.4f}")
    lines = [f"velocity RMSE (m/s) over {n} estimates, after the first {warmup_s:.1f} s:",
             f"  {'observer':<27} {'vs truth':>10} {'vs EKF':>10}"]
    lines += [f"  {name:<27} {f(a):>10} {f(b):>10}" for name, a, b in rows]
    if any(name == "paper observer" for name, _, _ in rows):
        lines.append("note: " + PAPER_NOTE)
    return "\n".join(lines)


def _default_rerun() -> str:
    return "spawn" if (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) else "serve"


def _parser() -> OneLineParser:
    p = OneLineParser(prog="scripts/demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=positive_float, default=60.0, help="seconds of real-time flight (default 60)")
    p.add_argument("--forever", action="store_true", help="keep flying until Ctrl-C")
    p.add_argument("--scenario", default="figure8", help="plant scenario (default figure8)")
    p.add_argument("--seed", type=int, default=1, help="plant seed (default 1)")
    add_config(p, "; the demo uses [estimator], [flight] and [loop]")
    p.add_argument("--rerun", default=None, metavar="MODE",
                   help="live viewer: off | spawn | connect[:URL] | serve[:HOST[:PORT]] (default: spawn with a "
                        "display, else serve)")
    add_rrd(p, "the Rerun recording, always written (default demo.rrd)", default="demo.rrd")
    add_csv(p)
    add_paper(p, True, " (default on)")
    p.add_argument("--log-format", choices=("text", "kv", "json"), default="text")
    p.add_argument("--progress", type=positive_float, default=PROGRESS_S, metavar="S",
                   help=f"a progress line every S seconds (default {PROGRESS_S:g})")
    return p


def _config(args, mode: str):
    """The configuration file's [estimator], [flight], [loop]; the demo's own sinks."""
    from service.preflight import check_output_file, check_rerun_live
    from service.service_config import load_service_config

    cfg = load_service_config(args.config)
    if mode != "off":
        check_rerun_live(mode)
    check_output_file(args.rrd, "--rrd")
    if args.csv:
        check_output_file(args.csv, "--csv")
    cfg = cfg.replace("estimator", paper=args.paper)
    return cfg.replace("sinks", rerun=mode, rrd=args.rrd, csv=args.csv or "", jsonl="", mavlink_out="")


def _announce(args, mode: str, rerun) -> None:
    for url in rerun.web_urls:
        print(f"\nRerun web viewer: {url}", flush=True)
    if rerun.web_urls:
        print(flush=True)
    elif mode.startswith("serve"):
        print(f"\nRerun gRPC server: {rerun.url} (no web viewer could be started)\n", flush=True)
    what = "until Ctrl-C" if args.forever else f"for {args.duration:g} s"
    print(f"flying {args.scenario} {what}: plant -> MAVLink over loopback -> pi-observer -> Rerun ({mode}) "
          f"+ {args.rrd}", flush=True)
    if args.paper:
        print("the paper's literal observer runs beside the flight observer: it is expected to diverge "
              "(docs/paper-reproduction.md); the viewer marks where it does", flush=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m pi_tools.demo``."""
    args = _parser().parse_args(argv)
    from service.config import ConfigError
    from service.daemon import SinkSetupError, build_sinks
    from service.preflight import PreflightError
    from service.sinks.base import SinkSet
    from service.sinks.rerun_sink import RerunSink

    mode = args.rerun or _default_rerun()
    try:
        cfg = _config(args, mode)
        sinks = build_sinks(cfg)
    except (ConfigError, PreflightError, SinkSetupError) as exc:
        return usage_error("scripts/demo", exc)
    setup_logging(args.log_format, "info")
    logging.getLogger("sitl_plant").setLevel(logging.WARNING)
    _announce(args, mode, next(s for s in sinks if isinstance(s, RerunSink)))
    recorder = Recorder(args.progress)

    def built(daemon) -> None:
        recorder.estimator = daemon.estimator

    try:
        summary, _ = asyncio.run(fly(cfg, [*sinks, recorder], args.scenario,
                                     math.inf if args.forever else args.duration, args.seed, built=built))
    except KeyboardInterrupt:
        summary = None
    finally:
        SinkSet(sinks).close()  # the daemon closed them; again after a second Ctrl-C (safe twice)
    if summary is not None:
        for line in summary.lines():
            print(line)
    cols, truth = recorder.recent()
    span = float(cols.t_s[-1] - cols.t_s[0]) if len(cols) > 1 else 0.0
    warmup = 20.0 if span >= 30.0 else span / 3.0
    rows = score_table(cols, truth, warmup)
    print()
    print(format_table(rows, warmup, len(cols)) if rows else "no estimates: nothing to score")
    print(f"\nrecording: {args.rrd} (open with: rerun {args.rrd})")
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
