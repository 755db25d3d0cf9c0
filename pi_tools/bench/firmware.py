"""Firmware benchmark: real PX4 SIH and ArduCopter SITL flights (``pi_tools.firmware``), the daemon
live on the companion port, every estimator scored against the simulator's truth and the autopilot's
EKF (``scripts/bench firmware [--quick] [--firmware px4|ardupilot] [--json]``).

Per flight (a ``grid.Variation``: firmware, airframe, thrust scale, wind, GPS, link rate):

- **live**: the daemon's own estimates (its CSV), scored over the flight's airborne window;
- **replay**: the link the daemon read (its ``--tlog`` capture) through ``scripts/bench real``'s
  evaluation (``real.evaluate_log``): the flight observer exactly as ``pi-observer replay`` runs it,
  beside ``fd``, ``kf_cv`` (q tuned per flight on its own score), ``savgol`` and ``paper`` fed the
  same positions, per phase, max error near lift-off and touchdown, natively and thinned to a 2 Hz
  link. The live and replayed observer are compared estimate by estimate (``live_vs_replay_mps``:
  they run the same code on the same frames, so anything but ~0 is a fault of the live path, e.g.
  queue drops);
- **hover thrust**: learned (from the default prior and from priors 0.5x and 2x the firmware's own,
  with the time it takes to come within 10 % of it) against the firmware's own: PX4's
  ``hover_thrust_estimate`` (its ULog) and ArduCopter's ``MOT_THST_HOVER`` after landing (which it
  learns slowly; on short flights it still reads its default 0.39), and against the thrust that held
  the vehicle up in steady flight (``real.log_hover_thrust``: thrust, tilt and vertical acceleration).

Nothing of the observer is tuned here: the shipped defaults, honestly measured. The flights (tlog,
ULog / DataFlash log, CSV, recording) stay in the output folder, for ``scripts/bench real``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pi_tools.bench.jsonsafe import json_safe
from pi_tools.firmware import sandbox
from pi_tools.firmware.grid import Variation, select
from pi_tools.firmware.session import SessionResult, SessionSpec, fly

DEFAULT_OUT = sandbox.REPO / "build" / "firmware-flights"
WITHIN = 0.10  # a learned hover thrust counts as converged within 10 % of the firmware's
PRIOR_FACTORS = (0.5, 2.0)
FLIGHT_TIMEOUT_S = 420.0


@dataclass
class FlightRecord:
    """One flight: what was flown, how it went, and every figure."""

    variation: str
    firmware: str
    params: dict
    link_hz: float | None
    plan: str
    ok: bool
    error: str | None = None
    wall_s: float = 0.0
    folder: str = ""
    live: dict = field(default_factory=dict)
    rows: list[dict] = field(default_factory=list)  # real.evaluate_log's rows (every estimator, both links)
    hover: dict = field(default_factory=dict)
    windows: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def spec_of(v: Variation, timeout_s: float = FLIGHT_TIMEOUT_S) -> SessionSpec:
    return SessionSpec(v.firmware, v.plan, v.speed, v.frame, v.boot_params(), v.rates(),
                       daemon_args=["--truth", "--tlog", "link.tlog"], timeout_s=timeout_s)


def fly_and_score(v: Variation, out: Path, progress=None) -> FlightRecord:
    """Fly one variation into ``out/NAME`` and score it."""
    say = progress or (lambda msg: None)
    folder = out / v.name
    rec = FlightRecord(v.name, v.firmware, v.boot_params(), v.link_hz, v.plan, ok=False, folder=str(folder))
    c0 = time.monotonic()
    say(f"{v.name}: flying ({v.firmware}, {v.plan} plan, x{v.speed:g})")
    res = fly(spec_of(v), folder)
    rec.wall_s = time.monotonic() - c0
    if not res.ok:
        rec.error = res.error
        say(f"{v.name}: FAILED after {rec.wall_s:.0f} s: {res.error}")
        return rec
    say(f"{v.name}: flown in {rec.wall_s:.0f} s; scoring")
    try:
        score(rec, res, folder)
        rec.ok = True
    except Exception as exc:  # a flight that cannot be scored is reported, the grid goes on
        rec.error = f"scoring: {type(exc).__name__}: {exc}"
    return rec


def score(rec: FlightRecord, res: SessionResult, folder: Path) -> None:
    """Fill the record's figures from the flight's files."""
    from service.config import load_flight_config

    from . import real

    tlog = folder / "link.tlog"
    if not tlog.is_file():
        raise FileNotFoundError(f"{tlog}: the daemon's capture of the link is missing")
    cfg = load_flight_config(None)
    result = real.evaluate_log(tlog, cfg)
    if not result.rows:
        raise ValueError(f"the flight was not scored: {result.reason}")
    rec.rows = result.rows
    rec.notes += result.notes
    rec.windows = real._flights_json(result.windows) if result.windows else []
    data = real.read_log(tlog)
    replayed, _ = real.run_flight(data.samples, cfg)
    rec.live = score_live(folder / "estimates.csv", result.windows, replayed)
    rec.live["queue_drops"] = _daemon_summary(folder / "daemon.log").get("queue_drops")
    rec.hover = hover_figures(rec, res, cfg, result, data)


def score_live(csv: Path, windows, replayed) -> dict:
    """The daemon's own estimates over the same airborne window: RMSE against truth and against the
    EKF, and how far they are from the replayed observer's (``live_vs_replay_mps``, the largest
    velocity difference at the same times; ``unmatched``: estimates only one of them has)."""
    from . import real

    d = np.genfromtxt(csv, delimiter=",", names=True)
    if d.size == 0:
        return {"estimates": 0}
    d = np.atleast_1d(d)
    t = d["time_s"]
    vel = np.column_stack([d["vn_mps"], d["ve_mps"], d["vd_mps"]])
    ref = np.column_stack([d["ref_vn_mps"], d["ref_ve_mps"], d["ref_vd_mps"]])
    true = np.column_stack([d["true_vn_mps"], d["true_ve_mps"], d["true_vd_mps"]])
    from service.epochs import epochs

    boot = epochs(t, 1.0)  # the clock epoch of every estimate: a reboot starts a new one, as in the tlog
    air = np.zeros(len(t), dtype=bool)
    for b in np.unique(boot):
        sel = boot == b
        air[sel] = real.airborne_mask(t[sel], windows.flights, int(b)) if windows is not None else True
    err_ref = vel - ref
    err_true = vel - true
    ok_ref = air & np.isfinite(err_ref).all(axis=1)
    ok_true = air & np.isfinite(err_true).all(axis=1)
    out = {"estimates": int(len(t)), "scored_samples": int(ok_ref.sum()), "truth_samples": int(ok_true.sum()),
           "rmse_mps": _rms(err_ref[ok_ref]), "rmse_truth_mps": _rms(err_true[ok_true])}
    t_rep = np.round(replayed.t_s, 6)  # the CSV's time_s has 6 decimals, its velocities 9 digits
    if len(t_rep) == len(t) and np.array_equal(t_rep, t):
        i = j = np.arange(len(t))
    else:  # by time: a live run that lost samples the capture has, or the other way round
        _, i, j = np.intersect1d(t, t_rep, return_indices=True)
    out["live_vs_replay_mps"] = float(np.abs(replayed.vel_ned[j] - vel[i]).max()) if len(i) else None
    out["unmatched"] = int(len(t) + len(t_rep) - 2 * len(i))
    return out


def _daemon_summary(log: Path) -> dict:
    """The daemon's own summary record (its JSON log's last "summary" line); {} without one."""
    out: dict = {}
    for line in log.read_text(errors="replace").splitlines() if log.is_file() else []:
        if line.startswith("{") and '"msg": "summary"' in line:
            try:
                out = json.loads(line)
            except json.JSONDecodeError:
                pass
    return out


def _rms(err: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) if len(err) else None


def hover_figures(rec: FlightRecord, res: SessionResult, cfg, result, data) -> dict:
    """The firmware's hover thrust, the steady-flight thrust, and the observer's learned one from
    the default prior and from priors 0.5x / 2x the reference, with the time to come within 10 %."""
    from . import real

    flight = next(r for r in result.rows if r["estimator"] == "flight" and r["link"] == "native")
    out: dict = {"steady_flight_thrust": flight.get("hover_thrust_from_log"),
                 "learned_default_prior": flight.get("hover_thrust_learned")}
    if rec.firmware == "px4":
        logs = json.loads(res.files.get("firmware_logs", "[]"))
        if logs:
            from service.replay.ulog_reader import ulog_vehicle_info

            info = ulog_vehicle_info(logs[-1])
            t_end = result.windows.flights[-1].t_end if result.windows and result.windows.flights else math.inf
            out["firmware"] = info.hover_thrust_at(t_end)
            out["firmware_source"] = "hover_thrust_estimate (ULog)"
    else:
        out["firmware"] = res.firmware_params.get("MOT_THST_HOVER")
        out["firmware_source"] = "MOT_THST_HOVER after landing"
    reference = out.get("firmware") if rec.firmware == "px4" else out["steady_flight_thrust"]
    out["reference"] = reference
    out["reference_source"] = out.get("firmware_source") if rec.firmware == "px4" else "steady-flight thrust"
    if not reference:
        return out
    # the priors 0.5x and 2x the reference, held to the observer's range of hover thrust (0.05..1)
    priors = {"default": cfg.hover_thrust} | {f"{f:g}x": min(max(f * reference, 0.05), 1.0) for f in PRIOR_FACTORS}
    for name, prior in priors.items():
        cols, _ = real.run_flight(data.samples, dataclasses.replace(cfg, hover_thrust=float(prior)))
        hover = cfg.gravity / cols.weights[:, 0]
        out[f"prior_{name}"] = {"prior": float(prior), "learned": float(hover[-1]) if len(hover) else None,
                                "within_10pct_after_s": _converged_after(cols.t_s, hover, reference, result.windows)}
    return out


def _converged_after(t: np.ndarray, hover: np.ndarray, reference: float, windows) -> float | None:
    """Seconds of flight (from the first lift-off) after which the learned hover thrust stays within
    ``WITHIN`` of the reference; None if it never does."""
    if not len(t) or windows is None or not windows.flights:
        return None
    t_lift = windows.flights[0].t_start
    t_land = windows.flights[-1].t_end
    sel = (t >= t_lift) & (t <= t_land)
    if not sel.any():
        return None
    bad = np.abs(hover[sel] / reference - 1.0) > WITHIN
    ts = t[sel]
    if not bad.any():
        return 0.0
    k = int(np.flatnonzero(bad)[-1])
    return None if k == len(ts) - 1 else float(ts[k + 1] - t_lift)


# --- output --------------------------------------------------------------------------------------------
def _f(x, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _row(rec: FlightRecord, link: str, name: str) -> dict:
    return next((r for r in rec.rows if r["link"] == link and r["estimator"] == name), {})


def format_table(records: list[FlightRecord]) -> str:
    """Two tables: per flight and link, every estimator's RMSE against truth, the observer's ratio
    to the best simple filter (truth and EKF), near lift-off / touchdown and live against replay;
    per flight, the hover thrust learned from each prior against the firmware's."""
    head = (f"{'flight':<26}{'link':>7}{'Hz':>6}{'live':>7}{'flight':>7}{'fd':>7}{'kf_cv':>7}{'savgol':>7}"
            f"{'paper':>7}{'/best':>7}{'vs EKF':>8}{'/best':>7}{'max@lo':>7}{'max@td':>7}{'live-replay':>12}"
            f"{'drops':>6}")
    lines = ["RMSE (m/s) against the simulator's truth over the airborne window (vs EKF: the observer against "
             "the autopilot's own velocity; live-replay: the largest velocity difference between the daemon's "
             "estimates and the capture's replay; drops: samples the daemon's queue dropped)", head]
    for rec in records:
        if not rec.ok:
            lines.append(f"{rec.variation:<26}  FAILED: {rec.error}")
            continue
        for link in ("native", "2hz"):
            fl, fd, kf, sg, pa = (_row(rec, link, n) for n in ("flight", "fd", "kf_cv", "savgol", "paper"))
            if not fl:
                continue
            native = link == "native"
            lines.append(f"{rec.variation:<26}{link:>7}{_f(fl.get('rate_hz'), '.1f'):>6}"
                         f"{_f(rec.live.get('rmse_truth_mps') if native else None):>7}"
                         + "".join(f"{_f(r.get('rmse_truth_mps')):>7}" for r in (fl, fd, kf, sg, pa))
                         + f"{_f(fl.get('ratio_to_best_simple_truth'), '.2f'):>7}{_f(fl.get('rmse_mps')):>8}"
                         f"{_f(fl.get('ratio_to_best_simple'), '.2f'):>7}{_f(fl.get('max_err_liftoff_mps'), '.2f'):>7}"
                         f"{_f(fl.get('max_err_touchdown_mps'), '.2f'):>7}"
                         f"{_f(rec.live.get('live_vs_replay_mps') if native else None, '.1e'):>12}"
                         f"{(rec.live.get('queue_drops') if native else None) or '-':>6}")
    lines += ["", "hover thrust: the firmware's own, the thrust that held the vehicle up in steady flight, and the "
              "observer's learned value from each prior (s: flight time to stay within 10 % of the reference)",
              f"{'flight':<26}{'firmware':>10}{'steady':>8}  {'default prior':<20}{'0.5x':<20}{'2x':<20}"]
    for rec in records:
        if not rec.ok:
            continue
        h = rec.hover
        cells = []
        for name in ("default", "0.5x", "2x"):
            p = h.get(f"prior_{name}")
            cells.append("-" if not p else f"{_f(p['prior'], '.2f')}->{_f(p['learned'])} "
                                            f"{_f(p['within_10pct_after_s'], '.0f')} s")
        lines.append(f"{rec.variation:<26}{_f(h.get('firmware')):>10}{_f(h.get('steady_flight_thrust')):>8}  "
                     + "".join(f"{c:<20}" for c in cells))
    return "\n".join(lines)


def cmd_firmware(args) -> int:
    """``scripts/bench firmware``."""
    why = sandbox.unavailable()
    if why:
        print(f"scripts/bench firmware: {why}", file=sys.stderr)
        return 2
    try:
        variations = select(args.quick, args.firmware, args.variations)
    except KeyError as exc:
        print(f"scripts/bench firmware: {exc.args[0]}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else DEFAULT_OUT / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        print(f"  {time.perf_counter() - t0:6.1f} s  {msg}", file=sys.stderr, flush=True)

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:  # each flight in its own namespace: no shared port
        records = list(pool.map(lambda v: fly_and_score(v, out, progress), variations))
    print(format_table(records))
    ok = sum(r.ok for r in records)
    print(f"\n{ok} of {len(records)} flights flown and scored in {time.perf_counter() - t0:.0f} s; flights in {out} "
          f"(scripts/bench real {out}/*/link.tlog)")
    if args.json:
        print(json.dumps([json_safe(dataclasses.asdict(r)) for r in records]))
    return 0 if ok == len(records) else 1
