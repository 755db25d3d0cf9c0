"""Replay one log through the Estimator into a FileReport; many logs on a process pool or Dask.

``replay_file`` never raises for a bad log: the reason goes into ``FileReport.error`` and every
figure computable from what was read before the damage is still filled in. ``request_stop``
(the CLI's SIGINT/SIGTERM handler) stops every replay at its next sample: what was read is
scored and written (CSV, recording) and the report says ``interrupted``.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import overload

import numpy as np

from ..epochs import epochs
from ..estimates import EstimateColumns, TruthColumns
from ..estimator import Estimator
from ..samples import GroundTruth, PositionSample
from ..scoring import PositionTrack, baseline_breaks
from . import LogError, ReadStats

LOG_SUFFIXES = (".tlog", ".ulg")
KF_CV_Q = 1.0  # m^2/s^3: the constant-velocity baseline's process noise (r = flight.position_noise_m)
SIMSTATE_TRUTH_GAP_S = 0.6  # SIMSTATE comes at ~4 Hz: interpolate across up to this
_CHUNK = 4096
STOPPED = "stopped"  # FileReport.interrupted of a replay stopped by request_stop (the CLI names the signal)
NOT_STARTED = "not started"  # ... of a file that was still waiting when the stop came

# The stop request every replay polls: a threading.Event here, a multiprocessing Event shared with
# the workers of a process pool (set by _worker_init).
_STOP = threading.Event()


REPLAY_PATH_EVERY = 100  # estimates per strip of the recording's 3D path (the live sink: 10)


class Interrupted(Exception):
    """Raised inside the replay loop when a stop was requested."""


def request_stop() -> None:
    """Stop every replay at its next sample (signal-safe: only sets a flag)."""
    _STOP.set()


def stop_requested() -> bool:
    """Whether request_stop was called (in this process or, for a pool worker, in the parent)."""
    return _STOP.is_set()


def reset_stop() -> None:
    """Forget an earlier stop request (the CLI calls it once at start)."""
    _STOP.clear()


def _worker_init(stop) -> None:
    """Pool workers: share the parent's stop flag, leave Ctrl-C to the parent (which sets it)."""
    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass(frozen=True)
class ReplayOptions:
    """How to replay (picklable: it travels to pool and Dask workers)."""

    config: str | None = None  # configuration TOML: [flight], [estimator] (None: the packaged defaults)
    paper: bool | None = None  # the paper observer beside the flight observer (None: [estimator] paper)
    sysid: int | None = None
    speed: float | None = None  # None: as fast as possible; 1.0: real time (autopilot clock)
    rrd: str | None = None
    csv: str | None = None
    truth: str | None = None  # truth sidecar; None: NAME.csv/NAME.parquet beside NAME.tlog
    progress: bool = False


@dataclass
class FileReport:
    """Everything the report shows for one file (JSON figures are None where they do not apply)."""

    path: str
    format: str | None = None
    duration_s: float | None = None
    samples_used: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    noted: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    not_decoded: int = 0
    gaps: int = 0
    longest_gap_s: float | None = None
    resets: dict[str, int] = field(default_factory=dict)
    gated: int = 0
    truth_source: str | None = None
    rmse_vs_log_mps: float | None = None
    rmse_vs_truth_mps: float | None = None
    kf_cv_rmse_vs_log_mps: float | None = None
    kf_cv_rmse_vs_truth_mps: float | None = None
    paper_rmse_vs_log_mps: float | None = None  # the paper's literal observer, when it ran
    paper_rmse_vs_truth_mps: float | None = None
    converge_s: float | None = None
    airframe_changes: list[str] = field(default_factory=list)  # each change the detector decided (its text, with t)
    interrupted: str | None = None  # "SIGINT", "SIGTERM" (or STOPPED / NOT_STARTED): outputs hold what was read
    outputs: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    error: str | None = None

    @property
    def samples_skipped(self) -> int:
        """Total of ``skipped``."""
        return int(sum(self.skipped.values()))


def detect_format(path: Path) -> str:
    """'ulog' (by magic, or a .ulg name) or 'tlog'."""
    from .ulog_reader import ULOG_MAGIC

    with open(path, "rb") as f:
        head = f.read(len(ULOG_MAGIC))
    return "ulog" if head == ULOG_MAGIC or path.suffix.lower() == ".ulg" else "tlog"


def concat_columns(chunks: list[EstimateColumns]) -> EstimateColumns:
    """Join column chunks (built every few thousand estimates to bound memory)."""
    return EstimateColumns.concat(chunks)


class Pacer:
    """Sleeps so samples come out at ``speed`` x the autopilot clock (python-can MessageSync style:
    a step back in time or a gap over ``skip_s`` restarts the pacing instead of waiting)."""

    def __init__(self, speed: float, skip_s: float = 60.0):
        self.speed, self.skip_s = speed, skip_s
        self.t0: float | None = None
        self.last = 0.0
        self.wall0 = 0.0

    def wait(self, t_s: float) -> None:
        """Block until the wall time of autopilot time ``t_s``."""
        now = time.monotonic()
        if self.t0 is None or t_s < self.last - 1.0 or t_s - self.last > self.skip_s:
            self.t0, self.wall0 = t_s, now
        self.last = max(self.last, t_s) if t_s >= self.last - 1.0 else t_s
        end = self.wall0 + (t_s - self.t0) / self.speed
        while (delay := end - time.monotonic()) > 0:
            if _STOP.is_set():
                raise Interrupted
            time.sleep(min(delay, 0.1))


class Progress:
    """A one-line progress bar on stderr when it is a terminal; silent otherwise."""

    def __init__(self, label: str, enabled: bool):
        self.label, self.enabled = label, enabled and sys.stderr.isatty()
        self.last = 0.0

    def update(self, fraction: float, extra: str = "", force: bool = False) -> None:
        """Redraw at most 5 times a second."""
        now = time.monotonic()
        if not self.enabled or (not force and now - self.last < 0.2):
            return
        self.last = now
        n = int(30 * min(max(fraction, 0.0), 1.0))
        print(f"\r{self.label} [{'#' * n}{'.' * (30 - n)}] {100 * fraction:5.1f}% {extra}", end="", file=sys.stderr)

    def done(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def truth_matrix(t: np.ndarray, truth_t: np.ndarray, truth_vel: np.ndarray, back_s: float, max_gap_s: float):
    """Truth velocity at estimate times (K, 3), never interpolating across a clock step back. The
    estimates' reboots are confirmed already; the truth's by the Estimator's rule (scoring.clock_epochs:
    a stale truth sample or two is not a reboot, and is left out)."""
    from ..scoring import clock_epochs, truth_at

    out = np.full((len(t), 3), np.nan)
    if len(truth_t) < 2:
        return out
    e_est, e_tru = epochs(t, back_s), clock_epochs(truth_t, back_s)
    for e in np.unique(e_est):
        sel, tsel = e_est == e, e_tru == e
        if tsel.sum() >= 2:
            out[sel] = truth_at(t[sel], truth_t[tsel], truth_vel[tsel], max_gap_s=max_gap_s)
    return out


class _Run:
    """State of one file's replay: estimator, truth and estimate columns."""

    def __init__(self, flight, options: ReplayOptions, estimator_cfg=None, paper: bool = False):
        # Deferred stepping: the policy runs per batch of samples, the observer once per chunk of
        # positions (the same arithmetic as the live daemon's one step per sample; tests compare
        # them). With the paper observer, one step per sample as live (it has no batched form).
        kw = {} if estimator_cfg is None else {"reboot_back_s": estimator_cfg.reboot_back_s,
                                               "attitude_stale_s": estimator_cfg.attitude_stale_s}
        self.est = Estimator(flight, paper=paper, deferred=not paper, **kw)
        self.paper = paper
        self._estimates: list[EstimateColumns] = []  # paper mode: one K = 1 chunk per estimate
        self.flight = flight
        self.chunks: list[EstimateColumns] = []
        self._truth: list[tuple[np.ndarray, np.ndarray]] = []  # (t (K,), vel (K, 3)) chunks
        self.positions = 0
        self.track = PositionTrack()  # every position fed, for the baseline's data breaks
        self.t_est = 0.0  # the policy and the observer
        self.t_observer = 0.0  # the observer alone
        self.pacer = Pacer(options.speed) if options.speed else None

    def feed(self, src, progress: Callable[[], None]) -> None:
        """Push every sample of ``src``: a batch at a time where the source gives columns (and no
        pacing or paper observer asks for one at a time)."""
        if hasattr(src, "batches") and self.pacer is None and not self.paper:
            self._feed_columns(src.batches(), progress)
        else:
            self._feed_samples(iter(src), progress)

    def _feed_columns(self, batches, progress: Callable[[], None]) -> None:
        clock = time.perf_counter
        for cols in batches:
            self.positions += len(cols.pos_t)
            self.track.add_columns(cols.pos_t, cols.pos_source, cols.pos_reset, cols.sources)
            if len(cols.truth_t):
                self._truth.append((cols.truth_t, cols.truth_vel))
            c0 = clock()
            self.est.push_columns(cols)
            self.t_est += clock() - c0
            if self.est.queued >= _CHUNK:
                self.flush()
            progress()
            if _STOP.is_set():
                raise Interrupted

    def _feed_samples(self, samples: Iterable, progress: Callable[[], None]) -> None:
        """One sample at a time (pacing, the paper observer, sources without columns)."""
        push, pacer, clock = self.est.push, self.pacer, time.perf_counter
        truth_t, truth_v = [], []
        n = 0
        t_est = 0.0
        try:
            for s in samples:
                if pacer is not None:
                    pacer.wait(s.t_s)
                ts = type(s)
                if ts is PositionSample:
                    self.positions += 1
                    self.track.add(s.t_s, s.source, s.reset_counter)
                    c0 = clock()
                    e = push(s)
                    if e is not None:
                        self._estimates.append(e)  # paper mode only: deferred mode queues inside the Estimator
                    t_est += clock() - c0
                    n += 1
                    if n & 255 == 0:
                        progress()
                        if _STOP.is_set():
                            raise Interrupted
                    if pacer is not None or len(self._estimates) >= _CHUNK or self.est.queued >= _CHUNK:
                        self.flush()
                else:
                    if ts is GroundTruth:
                        truth_t.append(s.t_s)
                        truth_v.append(s.vel_ned)
                    push(s)  # attitude, thrust, truth: held by the Estimator
        finally:
            self.t_est += t_est
            if truth_t:
                self._truth.append((np.array(truth_t), np.array(truth_v, dtype=float).reshape(-1, 3)))

    def truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The truth samples the log carried (t, vel), or None."""
        if not self._truth:
            return None
        return np.concatenate([t for t, _ in self._truth]), np.concatenate([v for _, v in self._truth])

    def kf_velocities(self, cols: EstimateColumns) -> np.ndarray:
        """The constant-velocity baseline over the estimates' positions (the ones the observer
        used), restarted only where the data breaks (scoring.data_breaks: never at the observer's
        own restarts), (K, 3)."""
        from ..observer.cv_kf_offline import cv_kf_velocities

        return cv_kf_velocities(cols.t_s, cols.meas_pos_ned, baseline_breaks(cols.t_s, self.track), KF_CV_Q,
                                self.flight.position_noise_m)

    def flush(self) -> None:
        c0 = time.perf_counter()
        if self.paper:
            cols = EstimateColumns.concat(self._estimates) if self._estimates else None
            self._estimates.clear()
        else:
            cols = self.est.flush()
        dt = time.perf_counter() - c0
        self.t_est += dt
        self.t_observer += dt
        if cols is not None:
            self.chunks.append(cols)


@overload
def _outputs_for(path: str, stem: str | None) -> str: ...
@overload
def _outputs_for(path: None, stem: str | None) -> None: ...
def _outputs_for(path: str | None, stem: str | None) -> str | None:
    """``out.csv`` -> ``out-STEM.csv`` when several files are replayed (``stem`` given)."""
    if path is None or stem is None:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}-{stem}{p.suffix}"))


def replay_file(path: str | Path, options: ReplayOptions = ReplayOptions(), suffix: str | None = None) -> FileReport:
    """Replay one log and score it; ``suffix`` names per-file outputs when there are several."""
    t_start = time.perf_counter()
    path = Path(path)
    rep = FileReport(path=str(path))
    if _STOP.is_set():
        rep.interrupted = NOT_STARTED
        return rep
    try:
        _replay(path, options, suffix, rep)
    except LogError as exc:
        rep.error = str(exc)
    except OSError as exc:
        rep.error = f"cannot read: {exc.strerror or exc}"
    rep.timings_s["total"] = time.perf_counter() - t_start
    return rep


def _source(path: Path, options: ReplayOptions, rep: FileReport):
    if not path.is_file():
        raise LogError("no such file" if not path.exists() else "not a file")
    if path.stat().st_size == 0:
        rep.format = "tlog" if path.suffix.lower() != ".ulg" else "ulog"
        raise LogError("empty file (0 bytes)")
    rep.format = detect_format(path)
    if rep.format == "ulog":
        from .ulog_reader import UlogSource

        return UlogSource(path)
    from .tlog_reader import TlogSource

    return TlogSource(path, target_system=options.sysid)


def _replay(path: Path, options: ReplayOptions, suffix: str | None, rep: FileReport) -> None:
    from ..config import ConfigError
    from ..service_config import load_service_config

    try:
        cfg = load_service_config(options.config)
    except ConfigError as exc:
        raise LogError(str(exc)) from None
    flight = cfg.flight
    paper = cfg.estimator.paper if options.paper is None else options.paper
    src = _source(path, options, rep)
    run = _Run(flight, options, cfg.estimator, paper=paper)
    bar = Progress(path.name, options.progress)
    clock = time.perf_counter()
    error: str | None = None
    try:
        run.feed(src, lambda: bar.update(getattr(src, "fraction", 0.0), f"{run.est.counts['estimates']} estimates"))
    except LogError as exc:
        error = str(exc)
    except Interrupted:
        rep.interrupted = STOPPED
    bar.update(1.0, f"{run.est.counts['estimates']} estimates", force=True)
    bar.done()
    run.flush()
    extra = src.finish()
    rep.timings_s["read_and_estimate"] = time.perf_counter() - clock
    rep.timings_s["estimator"] = run.t_est
    rep.timings_s["observer"] = run.t_observer
    _fill(rep, src.stats, run, flight)
    truth, gap = _truth(path, options, run, extra, src.stats, rep)
    cols = concat_columns(run.chunks)
    _score(rep, cols, run.kf_velocities(cols), truth, gap, run.est.reboot_back_s)
    if error is None and not rep.interrupted:
        error = _verdict(src, run, rep)
    elif error is not None and src.stats.damage:
        error = f"{error}; {src.stats.damage[0]}"
    rep.error = error
    c0 = time.perf_counter()
    _write_outputs(rep, cols, truth, options, suffix, flight.gravity, run.est.reboot_back_s,
                   [(e.t_s, e.text()) for e in run.est.changes])
    rep.timings_s["outputs"] = time.perf_counter() - c0


def _fill(rep: FileReport, stats: ReadStats, run: _Run, flight) -> None:
    counts = run.est.counts
    rep.frames, rep.not_decoded = stats.frames, int(sum(stats.not_decoded.values()))
    rep.samples_used = int(counts["estimates"])
    rep.skipped = dict(stats.skipped) | {k: v for k, v in counts.items() if k.startswith("skipped")}
    rep.noted = dict(stats.noted) | {k: v for k, v in counts.items() if k == "attitude stale"}
    rep.resets = {k: v for k, v in counts.items() if k.startswith("reset")}
    rep.gaps = int(counts["restart: gap"])
    rep.gated = int(run.est.observer.counters.gated)
    rep.airframe_changes = [f"t {e.t_s:.1f} s: {e.text()}" for e in run.est.changes]


def _truth(path: Path, options: ReplayOptions, run: _Run, extra: dict, stats: ReadStats, rep: FileReport):
    """(truth_t, truth_vel) by preference: a sidecar, truth samples in the log, SIMSTATE; and the
    largest interpolation gap for it."""
    from .plant_log import find_sidecar, load_truth

    sidecar = Path(options.truth) if options.truth else (find_sidecar(path) if rep.format == "tlog" else None)
    if sidecar is not None:
        try:
            t, v = load_truth(sidecar)
            rep.truth_source = f"sidecar {sidecar.name}"
            return (t, v), 0.25
        except LogError as exc:
            if options.truth:  # asked for: an error; auto-detected: a note
                raise
            rep.noted[str(exc)] = 1
    logged = run.truth()
    if logged is not None:
        rep.truth_source = stats.truth_source or "HIL_STATE_QUATERNION"
        return logged, 0.25
    if extra.get("truth") is not None:
        rep.truth_source = stats.truth_source
        return extra["truth"], SIMSTATE_TRUTH_GAP_S
    return None, 0.25


def _score(rep: FileReport, cols: EstimateColumns, kf_vel: np.ndarray, truth, gap: float, back_s: float) -> None:
    from ..scoring import converge_time, rmse

    if len(cols.t_s) == 0:
        return
    rep.duration_s = float(np.ptp(cols.t_s)) if not (np.diff(cols.t_s) < 0).any() else float(
        sum(np.ptp(cols.t_s[epochs(cols.t_s, back_s) == e]) for e in np.unique(epochs(cols.t_s, back_s))))
    rep.longest_gap_s = float(np.diff(cols.t_s).max()) if len(cols.t_s) > 1 else None
    rep.rmse_vs_log_mps = rmse(cols.vel_ned, cols.ref_vel_ned)
    rep.kf_cv_rmse_vs_log_mps = rmse(kf_vel, cols.ref_vel_ned)
    if truth is not None:
        tv = truth_matrix(cols.t_s, truth[0], truth[1], back_s, gap)
        # SIMSTATE has no vertical truth: score the axes it has.
        axes = np.isfinite(tv).any(axis=0)
        if axes.any():
            rep.rmse_vs_truth_mps = rmse(cols.vel_ned[:, axes], tv[:, axes])
            rep.kf_cv_rmse_vs_truth_mps = rmse(kf_vel[:, axes], tv[:, axes])
            if cols.paper_vel_ned is not None:
                rep.paper_rmse_vs_truth_mps = _rmse_or_inf(cols.paper_vel_ned[:, axes], tv[:, axes])
    if cols.paper_vel_ned is not None:
        rep.paper_rmse_vs_log_mps = _rmse_or_inf(cols.paper_vel_ned, cols.ref_vel_ned)
    rep.converge_s = converge_time(cols)


def _rmse_or_inf(est: np.ndarray, ref: np.ndarray) -> float | None:
    """``rmse``, where a diverged (huge or non-finite) estimate makes it inf instead of dropping the row."""
    from ..scoring import rmse

    with np.errstate(over="ignore", invalid="ignore"):
        bad = np.isfinite(ref).all(axis=1) & ~np.isfinite(est).all(axis=1)
        if bad.any():
            return float("inf")
        return rmse(est, ref)


def _verdict(src, run: _Run, rep: FileReport) -> str | None:
    """The one-line reason a file failed (damage, or nothing estimated), or None."""
    stats: ReadStats = src.stats
    why: str | None = None
    if rep.samples_used == 0:
        dec = getattr(src, "decoder", None)
        if rep.format == "tlog" and stats.frames == 0:
            return f"not a tlog: no MAVLink frame found in {Path(rep.path).stat().st_size} bytes"
        elif dec is not None and dec.target_system is None:
            why = f"no autopilot heartbeat in {stats.frames} frames (give --sysid)"
        elif run.positions == 0:
            who = f" from system {dec.target_system}" if dec is not None else ""
            why = (f"no position messages{who} (LOCAL_POSITION_NED, ODOMETRY or GLOBAL_POSITION_INT)"
                   if dec is not None else "no usable position samples")
            top = Counter(rep.skipped).most_common(1)
            if dec is None and top:
                why += f" ({top[0][1]} skipped: {top[0][0]})"
        else:
            top = Counter(rep.skipped).most_common(1)
            why = f"no position used of {run.positions}" + (f" ({top[0][1]} skipped: {top[0][0]})" if top else "")
    if stats.damage:
        more = f" (+{len(stats.damage) - 1} more kinds)" if len(stats.damage) > 1 else ""
        return stats.damage[0] + more + (f"; {why}" if why else "")
    return why


def _write_outputs(rep: FileReport, cols: EstimateColumns, truth, options: ReplayOptions, suffix: str | None,
                   gravity: float = 9.81, back_s: float = 1.0, events: Sequence[tuple[float, str]] = ()) -> None:
    """The recording and the CSV of what was estimated, written by the live sinks (truth first,
    one clock epoch at a time, as a link delivers it); one that cannot be written is the error,
    naming its flag (never blamed on the input log)."""
    from ..sinks.base import Sink

    if len(cols) == 0:
        return
    failed: list[str] = []
    opened: list[tuple[str, str, Sink]] = []  # (flag, path, sink)
    rrd, csv_path = _outputs_for(options.rrd, suffix), _outputs_for(options.csv, suffix)
    if rrd:
        from ..sinks.rerun_sink import RerunSink

        # the whole log at once: the 3D path in strips of REPLAY_PATH_EVERY estimates (joined, the same
        # path), where a live link draws one every 10 as they come (one strip costs the SDK ~30 us)
        opened.append(("--rrd", rrd, RerunSink(f"save:{rrd}", app_id="pi-observer-replay",
                                               paper=cols.paper_vel_ned is not None, gravity=gravity,
                                               path_every=REPLAY_PATH_EVERY)))
    if csv_path:
        from ..sinks.csv_sink import CsvSink

        try:
            opened.append(("--csv", csv_path, CsvSink(csv_path, fsync=False)))
        except OSError as exc:
            failed.append(f"--csv {csv_path}: cannot write ({exc.strerror or exc})")
    _feed_sinks([s for _, _, s in opened], cols, truth, back_s, events)
    for flag, path, sink in opened:
        if sink.errors:
            failed.append(f"{flag} {path}: not written ({', '.join(sorted(sink.errors))})")
        else:
            rep.outputs.append(path)
    if failed:
        rep.error = "; ".join(failed + ([rep.error] if rep.error else []))


def _feed_sinks(sinks: list, cols: EstimateColumns, truth, back_s: float,
                events: Sequence[tuple[float, str]] = ()) -> None:
    """A whole run through the sink protocol: per clock epoch its truth, then its estimates; then the
    warnings of the run (the airframe changes: (t, text)) as events at their time."""
    from ..sinks.base import SinkSet

    out = SinkSet(sinks)
    tr = TruthColumns.from_arrays(*truth) if truth is not None else TruthColumns.concat([])
    e_est, e_tru = epochs(cols.t_s, back_s), epochs(tr.t_s, back_s)
    try:
        for e in np.unique(np.concatenate([e_est, e_tru])):
            if (sel := e_tru == e).any():
                out.truth(tr.take(sel))
            if (sel := e_est == e).any():
                out.write(cols.take(sel))
        for t_s, text in events:
            out.event(text, "warning", t_s)
    finally:
        out.close()


# --- many files ------------------------------------------------------------------------------
def expand(inputs: Iterable[str]) -> list[Path]:
    """Files named, directories (their .tlog/.ulg files, sorted) and globs, in order, no repeats."""
    import glob

    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in LOG_SUFFIXES and q.is_file())
        elif any(ch in item for ch in "*?[") and not p.exists():
            found = sorted(Path(g) for g in glob.glob(item, recursive=True))
        else:
            found = [p]
        out.extend(q for q in found if q not in out)
    return out


def suffixes(paths: list[Path]) -> list[str | None]:
    """Per-file output suffixes (the file stem, made unique), or [None] for a single file."""
    if len(paths) <= 1:
        return [None] * len(paths)
    seen: Counter[str] = Counter()
    out: list[str | None] = []
    for p in paths:
        seen[p.stem] += 1
        out.append(p.stem if seen[p.stem] == 1 else f"{p.stem}-{seen[p.stem]}")
    return out


class SchedulerError(RuntimeError):
    """The Dask scheduler of --scheduler cannot be used (not reachable, no dask installed)."""


def replay_many(paths: list[Path], options: ReplayOptions, jobs: int = 1, scheduler: str | None = None,
                on_done: Callable[[int, int], None] | None = None) -> list[FileReport]:
    """Replay files in order of ``paths``: inline (jobs 1), a local process pool, or on Dask.
    After request_stop every file still waiting is reported NOT_STARTED."""
    names = suffixes(paths)
    if scheduler is not None:
        return _on_dask(paths, names, options, scheduler, on_done)
    if jobs <= 1 or len(paths) <= 1:
        out = []
        for i, (p, s) in enumerate(zip(paths, names)):
            out.append(replay_file(p, options, s))
            if on_done:
                on_done(i + 1, len(paths))
        return out
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    quiet = ReplayOptions(**{**options.__dict__, "progress": False})
    results: list[FileReport | None] = [None] * len(paths)
    ctx = mp.get_context("spawn")
    stop, done = ctx.Event(), threading.Event()

    def relay() -> None:  # the parent's stop flag (set by a signal handler) -> the workers' shared one
        while not done.wait(0.05):
            if _STOP.is_set():
                stop.set()
                return

    watcher = threading.Thread(target=relay, daemon=True)
    watcher.start()
    try:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init, initargs=(stop,)) as pool:
            futs = {pool.submit(replay_file, p, quiet, s): i for i, (p, s) in enumerate(zip(paths, names))}
            for n, fut in enumerate(as_completed(futs), 1):
                results[futs[fut]] = fut.result()
                if on_done:
                    on_done(n, len(paths))
    finally:
        done.set()
        watcher.join(timeout=1.0)
    return [r for r in results if r is not None]


def connect_scheduler(scheduler: str, timeout_s: float = 10.0):
    """A Dask Client of ``scheduler`` (tcp://HOST:PORT); SchedulerError with the reason otherwise."""
    from pi_common.extras import MissingExtraError, require

    try:
        Client = require("distributed", "dask", "replay on a Dask scheduler").Client
    except MissingExtraError as exc:
        raise SchedulerError(str(exc)) from None
    try:
        return Client(scheduler, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise SchedulerError(f"cannot connect ({why[:200]})") from None


def _on_dask(paths, names, options: ReplayOptions, scheduler, on_done) -> list[FileReport]:
    """The same job on a Dask distributed cluster (paths and outputs are the workers'); ``scheduler``
    is an address or a Client. After request_stop the files not finished are cancelled and
    reported NOT_STARTED (a worker's file in progress cannot be told to stop early)."""
    from distributed import wait

    quiet = ReplayOptions(**{**options.__dict__, "progress": False})
    client = connect_scheduler(scheduler) if isinstance(scheduler, str) else scheduler
    with client:
        futs = [client.submit(replay_file, str(p), quiet, s, pure=False) for p, s in zip(paths, names)]
        results: list[FileReport | None] = [None] * len(paths)
        pending, n = set(range(len(futs))), 0
        while pending:
            try:
                wait([futs[i] for i in pending], timeout=0.2, return_when="FIRST_COMPLETED")
            except TimeoutError:
                pass
            for i in sorted(pending):
                if futs[i].done():
                    results[i] = futs[i].result()
                    pending.discard(i)
                    n += 1
                    if on_done:
                        on_done(n, len(paths))
            if _STOP.is_set() and pending:
                client.cancel([futs[i] for i in pending])
                for i in pending:
                    results[i] = FileReport(path=str(paths[i]), interrupted=NOT_STARTED)
                pending.clear()
    return [r for r in results if r is not None]
