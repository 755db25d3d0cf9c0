"""Estimates and the convergence of the observer's weights, streamed to Rerun.

Modes: ``off``; ``spawn`` (a native viewer on ``viewer_port``); ``connect`` / ``connect:URL`` (a
viewer or server elsewhere, ``rerun+http://HOST:PORT/proxy``); ``serve`` / ``serve:HOST[:PORT]``
(a gRPC server in this process bound to HOST, default 127.0.0.1:9876, plus a web viewer bound to
the same HOST on ``web_port``, run by the bundled ``rerun`` binary since the SDK's own web server
binds every interface; its URL is ``web_url``); ``save:FILE`` (.rrd). ``save_path`` also writes
an .rrd beside any live mode (one recording, several sinks).

Entities (paths in service/sinks/blueprint.py), on the timelines ``autopilot_time`` (duration, s)
and ``wall_time`` (timestamp, live only):

- ``velocity/{north,east,down}``: Scalars [estimate, autopilot EKF, paper observer (paper=True)],
  NaN where absent; ``velocity/{axis}/truth``: simulator truth at its own times;
- ``errors/residual``, ``errors/innovation``: Scalars (3) n, e, d;
- ``weights/flight``: the 6 weights as one Scalars batch; ``weights/norm/flight``: ||W||;
  ``weights/paper`` (108) and ``weights/norm/paper`` with the paper observer;
- ``path/measured``, ``path/model``: LineStrips3D, one segment every ``path_every`` estimates
  (the 3D view shows all segments up to the time cursor); ``path`` carries ViewCoordinates FRD;
- ``events``: TextLog of events, and of observer restarts.

A missing or dead viewer never stops estimation: failures are logged once per kind and counted
in ``errors``, and every call keeps being accepted.
"""

from __future__ import annotations

import logging
import shutil
import socket
import subprocess
import time
from collections import Counter
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr

from ..estimator import Estimate, EstimateColumns
from ..observer.flight import WEIGHT_NAMES
from ..samples import GroundTruth
from . import blueprint as bp

log = logging.getLogger(__name__)

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
LEVELS = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "warn": "WARN", "error": "ERROR",
          "critical": "CRITICAL"}
# Series colours: estimate blue, autopilot EKF orange, paper observer purple, truth green.
C_EST, C_REF, C_PAPER, C_TRUTH = (66, 133, 244), (255, 152, 0), (171, 71, 188), (76, 175, 80)
AXIS_COLORS = [(229, 57, 53), (67, 160, 71), (30, 136, 229)]
WEIGHT_COLORS = [(0, 172, 193), (229, 57, 53), (67, 160, 71), (30, 136, 229), (255, 179, 0), (142, 36, 170)]


def parse_mode(mode: str) -> tuple[str, str | None]:
    """'serve:127.0.0.1' -> ('serve', '127.0.0.1'); raises ValueError naming the accepted forms."""
    kind, _, arg = mode.partition(":")
    if kind not in ("off", "spawn", "connect", "serve", "save") or (kind in ("off", "spawn") and arg):
        raise ValueError(f"rerun mode: expected off, spawn, connect[:URL], serve[:HOST[:PORT]] or save:FILE, got {mode!r}")
    if kind == "save" and not arg:
        raise ValueError("rerun mode save needs a file: save:FILE.rrd")
    return kind, arg or None


def _rerun_binary() -> str | None:
    """The viewer binary shipped with rerun-sdk (not its Python wrapper), else one on PATH."""
    try:
        import rerun_cli
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def _check_bindable(host: str, port: int) -> None:
    """Raise OSError if a TCP server could not bind host:port now."""
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))


def _free_port(host: str) -> int:
    """A TCP port free on host now."""
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def path_segments(n: int, every: int) -> list[tuple[int, int]]:
    """(start, end) index pairs, inclusive, of the path segments of n positions: [0, every],
    [every, 2 every], ... and the remainder; what per-step logging plus close() produce."""
    segs = [(e - every, e) for e in range(every, n, every)]
    last = segs[-1][1] if segs else 0
    if n - 1 > last:
        segs.append((last, n - 1))
    return segs


class RerunSink:
    """Logs estimates, truth and events to one Rerun recording (its own RecordingStream)."""

    def __init__(self, mode: str, *, save_path: str | None = None, paper: bool = False, app_id: str = "pi-observer",
                 recording_id: str | None = None, blueprint: bool = True, path_every: int = 10,
                 web_port: int = DEFAULT_WEB_PORT, viewer_port: int = DEFAULT_GRPC_PORT,
                 flush_tick_s: float | None = None):
        self.kind, arg = parse_mode(mode)
        self.paper = paper
        self.path_every = max(1, int(path_every))
        self.errors: Counter[str] = Counter()
        self.url: str | None = None  # gRPC URL of the viewer/server
        self.web_url: str | None = None  # serve mode: open this in a browser
        self.files: list[str] = []
        self.rec: rr.RecordingStream | None = None
        self._web: subprocess.Popen | None = None
        self._path: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._n = 0
        self._last_t: float | None = None
        self._closed = False
        if self.kind == "off" and save_path is None:
            return
        batcher = None if flush_tick_s is None else rr.ChunkBatcherConfig(flush_tick=flush_tick_s)
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id, batcher_config=batcher)
        self.rec.set_log_tick_enabled(False)
        self.rec.set_log_time_enabled(False)
        sinks = self._sinks(arg, save_path, viewer_port)
        if not sinks:
            log.error("rerun: no sink could be opened; Rerun logging is off")
            self.rec = None
            return
        try:
            self.rec.set_sinks(*sinks)
        except Exception as exc:  # noqa: BLE001 - a viewer problem must not stop the service
            self._fail("set_sinks", exc)
            self.rec = None
            return
        if self.kind == "serve" and self.url is not None:
            self._serve_web(web_port)
        self._static(blueprint)

    # --- setup ---

    def _sinks(self, arg: str | None, save_path: str | None, viewer_port: int) -> list:
        """The SDK sinks for the mode plus the optional file; each failure logged, skipped."""
        sinks: list = []
        try:
            if self.kind == "connect":
                self.url = arg or DEFAULT_CONNECT_URL
                sinks.append(rr.GrpcSink(self.url))
            elif self.kind == "spawn":
                self.url = f"rerun+http://127.0.0.1:{viewer_port}/proxy"
                rr.spawn(port=viewer_port, connect=False, hide_welcome_screen=True, recording=self.rec,
                         executable_path=_rerun_binary())
                sinks.append(rr.GrpcSink(self.url))
            elif self.kind == "serve":
                host, _, port = (arg or "127.0.0.1").partition(":")
                self._host, grpc_port = host or "127.0.0.1", int(port or DEFAULT_GRPC_PORT)
                _check_bindable(self._host, grpc_port)  # the SDK only logs a busy port; fail clearly here
                server = rr.GrpcServerSink(bind_ip=self._host, port=grpc_port)
                self.url = server.uri
                sinks.append(server)
            elif self.kind == "save":
                sinks.append(self._file(arg))
        except Exception as exc:  # noqa: BLE001
            self._fail(f"{self.kind} setup", exc)
        if save_path is not None and not (self.kind == "save" and Path(save_path) == Path(arg or "")):
            try:
                sinks.append(self._file(save_path))
            except Exception as exc:  # noqa: BLE001
                self._fail("save_path setup", exc)
        return sinks

    def _file(self, path: str) -> rr.FileSink:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.files.append(str(path))
        return rr.FileSink(path)

    def _serve_web(self, web_port: int) -> None:
        """Host the web viewer on self._host:web_port, pointed at our gRPC server."""
        exe = _rerun_binary()
        if exe is None:
            self._fail("web viewer", RuntimeError("no rerun binary found; gRPC still served at " + str(self.url)))
            return
        web_port = web_port or _free_port(self._host)  # 0: any free port, known to us for web_url
        view_host = "127.0.0.1" if self._host in ("0.0.0.0", "::") else self._host
        grpc = self.url.replace("://0.0.0.0:", "://127.0.0.1:") if self.url else DEFAULT_CONNECT_URL
        try:
            self._web = subprocess.Popen([exe, "--serve-web", "--bind", self._host, "--web-viewer-port", str(web_port),
                                          grpc], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL)
        except OSError as exc:
            self._fail("web viewer", exc)
            return
        self.web_url = f"http://{view_host}:{web_port}/?url={quote(grpc, safe='')}"
        log.info("rerun web viewer: %s", self.web_url)

    def _static(self, blueprint: bool) -> None:
        """Series names and colours, the view coordinates, the blueprint: once, static."""
        rec = self.rec
        try:
            names = ["estimate", "autopilot EKF"] + (["paper observer"] if self.paper else [])
            colors = [C_EST, C_REF] + ([C_PAPER] if self.paper else [])
            for a in bp.AXES:
                rec.log(bp.VELOCITY[a], rr.SeriesLines(names=names, colors=colors, widths=[2.0, 1.5, 1.5][:len(names)]),
                        static=True)
                rec.log(bp.TRUTH[a], rr.SeriesLines(names="truth", colors=C_TRUTH, widths=1.5), static=True)
            rec.log(bp.RESIDUAL, rr.SeriesLines(names=[f"residual {c}" for c in "NED"], colors=AXIS_COLORS), static=True)
            rec.log(bp.INNOVATION, rr.SeriesLines(names=[f"innovation {c}" for c in "NED"],
                                                  colors=[tuple(c // 2 + 100 for c in col) for col in AXIS_COLORS]),
                    static=True)
            rec.log(bp.WEIGHTS, rr.SeriesLines(names=list(WEIGHT_NAMES), colors=WEIGHT_COLORS), static=True)
            rec.log(bp.W_NORM, rr.SeriesLines(names="||W|| flight", colors=C_EST, widths=2.0), static=True)
            if self.paper:
                rec.log(bp.PAPER_WEIGHTS, rr.SeriesLines(widths=[1.0] * 108), static=True)
                rec.log(bp.PAPER_W_NORM, rr.SeriesLines(names="||W|| paper", colors=C_PAPER, widths=2.0), static=True)
            rec.log(bp.PATH, rr.ViewCoordinates.FRD, static=True)
            rec.log(bp.PATH_MEASURED, rr.LineStrips3D.from_fields(colors=C_REF, radii=rr.Radius.ui_points(1.5)), static=True)
            rec.log(bp.PATH_MODEL, rr.LineStrips3D.from_fields(colors=C_EST, radii=rr.Radius.ui_points(1.5)), static=True)
            if blueprint:
                rec.send_blueprint(bp.default_blueprint(self.paper))
            if self.web_url:
                self.event(f"web viewer: {self.web_url}")
        except Exception as exc:  # noqa: BLE001
            self._fail("static", exc)

    # --- the Sink protocol ---

    def estimate(self, est: Estimate, wall_s: float) -> None:
        """Log one estimate: about ten SDK calls, a path segment every ``path_every``."""
        rec = self.rec
        if rec is None:
            return
        try:
            rec.set_time(bp.TIMELINE, duration=est.t_s)
            rec.set_time(bp.WALL_TIMELINE, timestamp=wall_s)
            self._last_t = est.t_s
            v, ref = est.vel_ned, est.ref_vel_ned
            pv = est.paper_vel_ned
            for i, a in enumerate(bp.AXES):
                vals = [v[i], np.nan if ref is None else ref[i]]
                if self.paper:
                    vals.append(np.nan if pv is None else pv[i])
                rec.log(bp.VELOCITY[a], rr.Scalars(vals))
            rec.log(bp.RESIDUAL, rr.Scalars(est.residual))
            rec.log(bp.INNOVATION, rr.Scalars(est.innovation))
            rec.log(bp.WEIGHTS, rr.Scalars(est.weights))
            rec.log(bp.W_NORM, rr.Scalars(est.w_norm))
            if self.paper and est.paper_weights is not None:
                rec.log(bp.PAPER_WEIGHTS, rr.Scalars(est.paper_weights))
                rec.log(bp.PAPER_W_NORM, rr.Scalars(float(np.hypot.reduce(est.paper_weights))))  # hypot: no overflow
            if est.restarted:
                rec.log(bp.EVENTS, rr.TextLog("observer (re)started", level="INFO"))
            self._path.append((est.t_s, est.meas_pos_ned, est.pos_ned))
            if len(self._path) > self.path_every:
                self._flush_path()
            self._n += 1
            if self._web is not None and self._n % 200 == 0 and self._web.poll() is not None:
                self._fail("web viewer", RuntimeError(f"web viewer process exited ({self._web.returncode})"))
                self._web = None
        except Exception as exc:  # noqa: BLE001
            self._fail("estimate", exc)

    def _flush_path(self) -> None:
        """Log the buffered path as one segment (at its last time); keep the end to join the next."""
        if len(self._path) < 2:
            return
        t, meas, model = zip(*self._path)
        self.rec.set_time(bp.TIMELINE, duration=t[-1])
        self.rec.log(bp.PATH_MEASURED, rr.LineStrips3D([np.array(meas)]))
        self.rec.log(bp.PATH_MODEL, rr.LineStrips3D([np.array(model)]))
        self._path = self._path[-1:]

    def truth(self, gt: GroundTruth) -> None:
        """Log simulator truth per axis at its own time."""
        rec = self.rec
        if rec is None:
            return
        try:
            rec.set_time(bp.TIMELINE, duration=gt.t_s)
            rec.set_time(bp.WALL_TIMELINE, timestamp=time.time())
            for i, a in enumerate(bp.AXES):
                rec.log(bp.TRUTH[a], rr.Scalars(gt.vel_ned[i]))
        except Exception as exc:  # noqa: BLE001
            self._fail("truth", exc)

    def event(self, text: str, level: str = "info", t_s: float | None = None) -> None:
        """A TextLog at t_s, else at the latest estimate's time (0 before the first)."""
        rec = self.rec
        if rec is None:
            return
        try:
            t = t_s if t_s is not None else (self._last_t if self._last_t is not None else 0.0)
            rec.set_time(bp.TIMELINE, duration=t)
            rec.set_time(bp.WALL_TIMELINE, timestamp=time.time())
            rec.log(bp.EVENTS, rr.TextLog(text, level=LEVELS.get(level.lower(), level.upper())))
        except Exception as exc:  # noqa: BLE001
            self._fail("event", exc)

    def columns(self, cols: EstimateColumns, truth_t, truth_vel) -> None:
        """A whole run in one ``send_columns`` per entity (replay's fast path); same data as
        per-estimate logging followed by close(), without the wall-time timeline."""
        rec = self.rec
        if rec is None or len(cols.t_s) == 0:
            return
        try:
            self._columns(rec, cols, np.asarray(truth_t, dtype=float), np.asarray(truth_vel, dtype=float))
        except Exception as exc:  # noqa: BLE001
            self._fail("columns", exc)

    def _columns(self, rec: rr.RecordingStream, cols: EstimateColumns, truth_t: np.ndarray, truth_vel: np.ndarray) -> None:
        K = len(cols.t_s)
        idx = [rr.TimeColumn(bp.TIMELINE, duration=cols.t_s)]
        send = lambda path, values, index=idx: rec.send_columns(  # noqa: E731
            path, indexes=index, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))
        for i, a in enumerate(bp.AXES):
            parts = [cols.vel_ned[:, i], cols.ref_vel_ned[:, i]]
            if self.paper:
                parts.append(np.full(K, np.nan) if cols.paper_vel_ned is None else cols.paper_vel_ned[:, i])
            send(bp.VELOCITY[a], np.column_stack(parts))
        send(bp.RESIDUAL, cols.residual)
        if getattr(cols, "innovation", None) is not None:
            send(bp.INNOVATION, cols.innovation)
        send(bp.WEIGHTS, cols.weights)
        send(bp.W_NORM, cols.w_norm[:, None])
        if self.paper and cols.paper_weights is not None:
            send(bp.PAPER_WEIGHTS, cols.paper_weights)
            send(bp.PAPER_W_NORM, np.hypot.reduce(cols.paper_weights, axis=1)[:, None])
        if len(truth_t):
            tidx = [rr.TimeColumn(bp.TIMELINE, duration=truth_t)]
            for i, a in enumerate(bp.AXES):
                send(bp.TRUTH[a], truth_vel[:, i:i + 1], tidx)
        restarts = np.flatnonzero(cols.restarted)
        if len(restarts):
            rec.send_columns(bp.EVENTS, indexes=[rr.TimeColumn(bp.TIMELINE, duration=cols.t_s[restarts])],
                             columns=rr.TextLog.columns(text=["observer (re)started"] * len(restarts),
                                                        level=["INFO"] * len(restarts)))
        segs = path_segments(K, self.path_every)
        if segs:
            sidx = [rr.TimeColumn(bp.TIMELINE, duration=cols.t_s[[e for _, e in segs]])]
            for path, pos in ((bp.PATH_MEASURED, cols.meas_pos_ned), (bp.PATH_MODEL, cols.pos_ned)):
                rec.send_columns(path, indexes=sidx, columns=rr.LineStrips3D.columns(
                    strips=[pos[s:e + 1] for s, e in segs]))
        self._last_t = float(cols.t_s[-1])

    def flush(self, timeout_s: float = 2.0) -> None:
        """Push what is batched to the sinks (bounded wait)."""
        if self.rec is None:
            return
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:  # noqa: BLE001
            self._fail("flush", exc)

    def close(self) -> None:
        """Log the last path segment, flush, finish the files, stop the web viewer; safe twice."""
        if self._closed:
            return
        self._closed = True
        if self.rec is not None:
            try:
                self._flush_path()
            except Exception as exc:  # noqa: BLE001
                self._fail("close", exc)
            self.flush()
            try:
                self.rec.disconnect()
            except Exception as exc:  # noqa: BLE001
                self._fail("disconnect", exc)
            self.rec = None
        if self._web is not None:
            self._web.terminate()
            try:
                self._web.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._web.kill()
                self._web.wait(timeout=5)
            self._web = None

    def _fail(self, kind: str, exc: BaseException) -> None:
        """Count a failure; log it the first time this kind happens."""
        self.errors[kind] += 1
        if self.errors[kind] == 1:
            log.warning("rerun %s failed (logged once, counted): %s", kind, exc)
