"""Real-log accuracy benchmark: every estimator on flight logs, velocity RMSE against the log's own
velocity (and the simulator's truth where the log has it) over the confirmed airborne window.

The flight observer runs through the same path as ``pi-observer replay``: the reader's samples, in
order, every boot of the log, into ``Estimator`` (deferred stepping, ``push`` then ``flush``) with
the shipped defaults (config/observer.toml), never tuned per log. The baselines see the positions
the Estimator used (its estimates' ``meas_pos_ned``), and restart only where the data breaks.

Definitions (also in docs/BENCHMARKS.md, "Real logs"):

- **Boots**: the autopilot clock going back (service/epochs.py: 3 samples in a row more than 1 s
  behind) starts another boot (a reboot). Every estimator gets every sample of every boot, as
  ``replay`` does; windows and phases are found per boot, on its own clock (``Flight.boot``).
- **Data breaks** (``service.scoring.data_breaks``), the only places a baseline restarts: the first
  estimate, the clock not moving forward (a reboot), the position source or its reset counter
  changing, a gap over ``BREAK_GAP_S`` (10 s). Never the observer's own restarts (its ``gap_s``,
  1 s: at a 1 Hz link 40 % of the intervals, where a fresh baseline says exactly 0). JSON
  ``restarts`` (baselines: the breaks, the first included; ``flight``: the observer's resets).
- **Detector interval**: where the log's land detector says airborne (LandedState.landed False:
  ULog vehicle_land_detected.landed = 0, MAVLink EXTENDED_SYS_STATE 2/3/4), from the sample that
  switches it to airborne to the one that switches it back. A log whose first detector value is
  airborne starts airborne. Without a detector: the armed interval (HEARTBEAT / vehicle_status),
  else the whole log.
- **At rest**: a position whose autopilot velocity (where it has one; else the central difference
  of its neighbours in the interval) is under ``STILL_SPEED_MPS``: the same at 1 Hz as at 50 Hz.
- **Ground level before**: for a detector interval, the median down position over the
  ``GROUND_BEFORE_S`` before it starts if 3 positions lie there (never reaching back past the
  arming or the previous interval); otherwise, and for an armed interval or a whole log, the
  positions at rest from ``REST_WINDOW_S`` before the detector (from the arming: ArduPilot resets
  its height when it arms; from the first position) until the vehicle first moves, the median of
  their last ``REST_WINDOW_S`` (at least ``REST_MIN_N`` positions over ``REST_MIN_S``); else none
  (the log starts airborne). **After**: the positions at rest after the vehicle's last motion in
  the interval (for a detector up to ``REST_WINDOW_S`` after it says landed, before a disarm: a
  disarmed vehicle may reset its position), the median of their first ``REST_WINDOW_S`` (EKF heights
  creep for seconds after a touchdown); else the median over the ``GROUND_AFTER_S`` after the
  detector says landed (3 positions); else none (the log ends airborne).
- **Lift-off** (confirmed): the first position inside the interval at least ``LIFT_M`` above the
  ground level, or ``LIFT_M`` above the lowest point of the last ``CLIMB_WINDOW_S`` since the ground
  level's window (a sustained climb, whatever the ground level drifted to). The detector leads it by
  0.5-4.6 s on real logs. **Touchdown**: the last position inside the interval at least ``LIFT_M``
  above the ground level after it. **No flight** in an interval that never rises ``LIFT_M`` above
  its ground level, or, without one, whose vehicle is at rest at every position or never
  ``LIFT_M`` above the ground level after it (said why, in the notes).
- **Airborne window**: lift-off (or the first position, starting airborne) to touchdown (or the
  last position, ending airborne). A log is scored when its windows add up to ``MIN_AIRBORNE_S``.
- **Phases** of every estimate: *takeoff* ``TRANSITION_S`` either side of lift-off, *landing*
  ``TRANSITION_S`` either side of touchdown (split at the window's middle if they would overlap),
  *flight* the rest of the airborne window, *ground* everything else (on the ground, including the
  seconds the detector already says airborne, or the vehicle sits armed, before lift-off).
- **Position jumps** the log's own velocity does not explain (more than ``JUMP_M`` between two
  positions beyond what the mean reference velocity moved; e.g. a corrupt 513 m spike) are
  excluded from every score from ``JUMP_EXCLUDE_BEFORE_S`` before to ``JUMP_EXCLUDE_S`` after them,
  for every estimator alike (counted).
- **Reference's delay** (``reference_lag_s``, per axis, the same on every row of a log): the delay
  of the log's velocity behind the central difference of its own positions over the airborne
  window of the boot flown longest, natively (``reference_lag_s()``; negative: it leads).
- **Hover thrust from the log** (``hover_thrust_from_log``): the median of thrust x cos(tilt) /
  (1 + a_up / g) over steady airborne flight only: the flight phase of the confirmed windows, with
  |a_up| under ``HOVER_ACC_MAX_MPS2`` and the thrust at least ``THRUST_ABOVE_IDLE`` above the idle
  (the highest median thrust of an armed ground phase), so a window that ran past a touchdown adds
  nothing.
- **Low-rate link** ``2hz``: positions thinned to ``LINK_POS_HZ`` (the first of each 0.5 s),
  attitude and thrust to ``LINK_ATT_HZ``, landed state and truth kept; the windows and phases are
  the native ones, scored at the thinned position times against the same reference.

Estimators: ``flight`` (and ``flight_prior_0.3`` / ``flight_prior_0.7``: the same defaults with
``hover_thrust`` 40 % off PX4's typical 0.5), ``fd`` (backward difference), ``kf_cv``
(constant-velocity Kalman filter, q picked per log and link from ``Q_GRID`` against the reference
over the airborne window, r from the positions' second differences: optimistic on purpose),
``savgol`` (non-causal Savitzky-Golay on the samples' own times, ``savgol_on_times``: cubic, 1 s
window, at least 5 samples, per segment between data breaks), ``paper`` (the
paper's literal observer, restarted at data breaks and whenever it goes non-finite, as the
Estimator does). ``ratio_to_best_simple`` = rmse / min(rmse_fd, rmse_kf_cv) of the same log and link.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pi_common.quaternion import body_z
from pi_tools.bench.jsonsafe import json_safe
from service.epochs import REBOOT_BACK_S, REBOOT_CONFIRM
from service.estimator import EstimateColumns, Estimator
from service.observer.baselines import FiniteDifference, PaperQuadcopter
from service.observer.cv_kf_offline import cv_kf_velocities
from service.observer.flight import WEIGHT_NAMES, FlightConfig
from service.samples import AttitudeSample, GroundTruth, LandedState, PositionSample, ThrustSample
from service.scoring import PositionTrack, clock_epochs, data_breaks

from .accuracy import Q_GRID as _ACCURACY_Q_GRID

LIFT_M = 0.3
CLIMB_WINDOW_S = 2.0
GROUND_BEFORE_S = 2.0
GROUND_AFTER_S = 1.0  # short: EKF heights creep for seconds after touchdown
STILL_SPEED_MPS = 0.3  # at rest: the autopilot's velocity (else the positions') under this
REST_WINDOW_S = 5.0  # ground levels from rest: the median over up to this long (1 position a second is enough)
REST_MIN_N = 2
REST_MIN_S = 0.5
MIN_AIRBORNE_S = 5.0
TRANSITION_S = 2.0
NEAR_S = 5.0  # max error within this long of lift-off / touchdown
JUMP_M = 2.0
JUMP_EXCLUDE_S = 2.0
JUMP_EXCLUDE_BEFORE_S = 2.0  # the non-causal Savitzky-Golay window reaches back 1 s at 2 Hz
THRUST_ABOVE_IDLE = 0.05  # hover thrust from the log: thrust at least this above the idle thrust on the ground
HOVER_ACC_MAX_MPS2 = 1.5  # ... and a vertical acceleration under this (steady flight)
LINK_POS_HZ = 2.0
LINK_ATT_HZ = 10.0
PRIORS = (0.3, 0.7)
Q_GRID = tuple(_ACCURACY_Q_GRID) + (100.0, 300.0, 1000.0, 3000.0, 10000.0)  # m^2/s^3; EKF positions want large q
R_FLOOR_M = 1e-4
SIMPLE = ("fd", "kf_cv")
PHASES = ("ground", "takeoff", "flight", "landing")
SAVGOL_WINDOW_S, SAVGOL_ORDER = 1.0, 3
REF_LAG_MAX_S = 0.15  # search range of the reference's delay behind its positions' derivative
REF_LAG_STEP_S = 0.005
REF_LAG_MIN_SPEED_MPS = 0.5  # an axis whose reference moves less than this (RMS) carries no timing
GROUND, TAKEOFF, FLIGHT, LANDING = range(4)
DEFAULT_LOGS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "logs"


# --- airborne windows and phases (pure) -----------------------------------------------------------
@dataclass
class Flight:
    """One confirmed airborne window; times in seconds of the log's clock (None: not in the log)."""

    t_start: float
    t_end: float
    t_liftoff: float | None  # None: the log starts airborne
    t_touchdown: float | None  # None: the log ends airborne
    t_detector_airborne: float | None  # the detector's (or arming's) transition, where there is one
    t_detector_landed: float | None
    ground_before_m: float | None  # down position of the ground level
    ground_after_m: float | None
    liftoff_evidence: str  # "height", "climb", "starts airborne"
    source: str  # "land detector", "armed", "positions only"
    boot: int = 0  # the autopilot boot (clock epoch, 0 first) whose clock the times are on

    @property
    def duration_s(self) -> float:
        return self.t_end - self.t_start

    @property
    def detector_lead_s(self) -> float | None:
        """Seconds the detector said airborne before the confirmed lift-off."""
        if self.t_liftoff is None or self.t_detector_airborne is None:
            return None
        return self.t_liftoff - self.t_detector_airborne

    @property
    def detector_lag_s(self) -> float | None:
        """Seconds the detector said landed after the touchdown."""
        if self.t_touchdown is None or self.t_detector_landed is None:
            return None
        return self.t_detector_landed - self.t_touchdown


@dataclass
class Windows:
    """The confirmed flights of a log and why intervals were not (notes)."""

    flights: list[Flight] = field(default_factory=list)
    source: str = "positions only"
    notes: list[str] = field(default_factory=list)

    @property
    def airborne_s(self) -> float:
        return float(sum(f.duration_s for f in self.flights))


def _intervals(times: list[float], values: list, airborne_value: bool) -> list[tuple[float, float]]:
    """Where a held state equals ``airborne_value``: (start, end), -inf/+inf at the log's ends
    (a first known value that is airborne starts there; None values keep the previous state)."""
    out: list[tuple[float, float]] = []
    start, state = -math.inf, None
    for t, v in zip(times, values):
        if v is None or v == state:
            continue
        if v == airborne_value:
            start = -math.inf if state is None else t
        elif state == airborne_value:
            out.append((start, t))
        state = v
    if state == airborne_value:
        out.append((start, math.inf))
    return out


def at_rest(t: np.ndarray, pos: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
    """Per position, whether the vehicle is at rest (speed under ``STILL_SPEED_MPS``): by the
    autopilot's own velocity where the position carries it, else by the central difference of the
    neighbouring positions (one-sided at the ends): the same at 1 Hz as at 50 Hz."""
    t = np.asarray(t, dtype=float)
    n = len(t)
    speed = np.full(n, np.inf)
    if n >= 2:
        lo = np.concatenate([[0], np.arange(n - 1)])
        hi = np.concatenate([np.arange(1, n), [n - 1]])
        dt = t[hi] - t[lo]
        speed = np.where(dt > 0, np.linalg.norm(pos[hi] - pos[lo], axis=1) / np.where(dt > 0, dt, 1.0), np.inf)
    if ref is not None:
        ok = np.isfinite(ref).all(axis=1)
        speed[ok] = np.linalg.norm(ref[ok], axis=1)
    return speed < STILL_SPEED_MPS


def _rest_level(t: np.ndarray, z: np.ndarray, idx: np.ndarray) -> float | None:
    """Median down position of the rest positions ``idx``: at least REST_MIN_N over REST_MIN_S."""
    if len(idx) < REST_MIN_N or t[idx[-1]] - t[idx[0]] < REST_MIN_S:
        return None
    return float(np.median(z[idx]))


def _level_before(t, pos, ref, span: np.ndarray) -> float | None:
    """The ground level before a lift-off: the last REST_WINDOW_S of the rest positions of ``span``
    before its first position in motion (none at rest first: None, the vehicle is moving)."""
    idx = np.flatnonzero(span)
    rest = at_rest(t[idx], pos[idx], None if ref is None else ref[idx])
    moving = np.flatnonzero(~rest)
    run = idx[:moving[0]] if len(moving) else idx
    if not len(run):
        return None
    return _rest_level(t, pos[:, 2], run[t[run] >= t[run[-1]] - REST_WINDOW_S])


def _level_after(t, pos, ref, span: np.ndarray, b: float) -> float | None:
    """The ground level after a touchdown: the first REST_WINDOW_S of the run of rest positions of
    ``span`` after its last position in motion up to ``b`` (the vehicle settled where it landed;
    EKF heights creep for seconds after that)."""
    idx = np.flatnonzero(span)
    rest = at_rest(t[idx], pos[idx], None if ref is None else ref[idx])
    moving = np.flatnonzero(~rest & (t[idx] <= b))
    start = int(moving[-1]) + 1 if len(moving) else 0
    stop = np.flatnonzero(~rest[start:])
    run = idx[start:start + (int(stop[0]) if len(stop) else len(idx) - start)]
    if not len(run):
        return None
    return _rest_level(t, pos[:, 2], run[t[run] <= t[run[0]] + REST_WINDOW_S])


def _after_reset(t: np.ndarray, z: np.ndarray, lo: float, a: float, arm: float) -> float:
    """Where a ground window [lo, a] before a detector's interval starts: at the arming instead of
    ``lo`` when the arming lies inside and the height stepped there by ``LIFT_M`` or more (ArduPilot
    resets its height when it arms; PX4 does not, and keeps the whole window)."""
    if not lo < arm <= a:
        return lo
    pre, post = (t >= lo) & (t < arm), (t >= arm) & (t <= a + REST_WINDOW_S)
    if pre.any() and post.any() and abs(float(np.median(z[pre])) - float(z[post][0])) >= LIFT_M:
        return arm
    return lo


def _armed_around(armed: list[tuple[float, float]], a: float, b: float) -> tuple[float, float]:
    """(the arming at or before ``a``, the disarming at or after ``b``): -inf / +inf where unknown."""
    arm = max((s for s, _ in armed if s <= a), default=-math.inf)
    disarm = min((e for s, e in armed if s <= b <= e), default=math.inf if not armed else b)
    return arm, disarm


def airborne_windows(t: np.ndarray, pos: np.ndarray, landed: list[LandedState],
                     ref: np.ndarray | None = None) -> Windows:
    """The confirmed airborne windows of one boot of a log (module docstring): positions (t (K,),
    pos (K, 3) NED, time-ordered, ``ref`` (K, 3) the autopilot's velocity, NaN or None where
    unknown) and the boot's LandedState samples."""
    t = np.asarray(t, dtype=float)
    pos = np.asarray(pos, dtype=float).reshape(len(t), 3)
    if ref is not None:
        ref = np.asarray(ref, dtype=float).reshape(len(t), 3)
    w = Windows()
    if len(t) < 3:
        w.notes.append("fewer than 3 positions")
        return w
    lt = [s.t_s for s in landed]
    armed = _intervals(lt, [s.armed for s in landed], True) if any(s.armed is not None for s in landed) else []
    if any(s.landed is not None for s in landed):
        w.source = "land detector"
        cands = _intervals(lt, [s.landed for s in landed], False)
    elif armed:
        w.source = "armed"
        cands = list(armed)
    else:
        cands = [(-math.inf, math.inf)]
    if not cands:
        w.notes.append(f"{w.source}: never airborne")
    for i, (a, b) in enumerate(cands):
        prev_end = cands[i - 1][1] if i else -math.inf
        next_start = cands[i + 1][0] if i + 1 < len(cands) else math.inf
        f = _confirm(t, pos, ref, a, b, w.source, armed, prev_end, next_start)
        if isinstance(f, str):
            w.notes.append(f)
        else:
            w.flights.append(f)
    return w


def _confirm(t, pos, ref, a: float, b: float, source: str, armed: list[tuple[float, float]], prev_end: float,
             next_start: float) -> Flight | str:
    """One candidate interval [a, b] -> a confirmed Flight, or the reason there is none."""
    z = pos[:, 2]
    inside = (t >= a) & (t <= b)
    if inside.sum() < 3:
        return f"{source} airborne {_span(a, b, t)}: fewer than 3 positions inside"
    first, last = np.flatnonzero(inside)[[0, -1]]
    detector = source == "land detector"
    arm_a, disarm_b = _armed_around(armed, a, b)
    # ground level before. A detector that says airborne from the log's start is believed. Before a
    # detector's interval: the GROUND_BEFORE_S before it (not before an arming where the height
    # reset: ArduPilot's) if 3 positions lie there, else the vehicle at rest from REST_WINDOW_S
    # before it; for arming (or nothing): at rest after the arming, before the vehicle moves.
    ground_before, lo = None, float(t[first])
    if detector and math.isfinite(a):
        lo = _after_reset(t, z, max(a - GROUND_BEFORE_S, prev_end), a, arm_a)
        before = (t >= lo) & (t <= a)
        if before.sum() >= 3:
            ground_before = float(np.median(z[before]))
        else:
            lo = _after_reset(t, z, max(a - REST_WINDOW_S, prev_end), a, arm_a)
    if ground_before is None and (not detector or math.isfinite(a)):
        ground_before = _level_before(t, pos, ref, (t >= lo) & (t <= b))
    # lift-off
    t_lift, evidence = None, "starts airborne"
    idx = np.flatnonzero(inside)
    if ground_before is not None:
        cl = np.flatnonzero(t >= lo)  # the climb rule looks back no further than the ground level does
        lowest = np.full(len(t), -np.inf)
        lowest[cl] = _running_max(t[cl], z[cl], CLIMB_WINDOW_S)  # the lowest point (largest down) of the last window
        hit_h = idx[ground_before - z[idx] >= LIFT_M]
        hit_c = idx[lowest[idx] - z[idx] >= LIFT_M]
        k_h = hit_h[0] if len(hit_h) else None
        k_c = hit_c[0] if len(hit_c) else None
        if k_h is None and k_c is None:
            return f"{source} airborne {_span(a, b, t)} but never {LIFT_M} m up (no lift-off)"
        if k_c is None or (k_h is not None and k_h <= k_c):
            t_lift, evidence = float(t[k_h]), "height"
        else:
            t_lift, evidence = float(t[k_c]), "climb"
    elif at_rest(t[idx], pos[idx], None if ref is None else ref[idx]).all():
        return f"{source} airborne {_span(a, b, t)} but at rest throughout (no flight)"
    t_start = t_lift if t_lift is not None else float(t[first])
    # ground level after: where the vehicle settled after its last motion in the interval (a
    # detector's: up to REST_WINDOW_S after it says landed, before a disarm); else the detector's
    # GROUND_AFTER_S after it says landed; else none (the log ends airborne)
    hi = min(b + REST_WINDOW_S, disarm_b, next_start) if detector else b
    ground_after = _level_after(t, pos, ref, (t >= t_start) & (t <= hi), b)
    if ground_after is None and detector and math.isfinite(b):
        after = (t >= b) & (t <= b + GROUND_AFTER_S)
        if after.sum() >= 3:
            ground_after = float(np.median(z[after]))
    # touchdown
    t_touch = None
    if ground_after is not None:
        idx = np.flatnonzero(inside & (t >= t_start))
        up = idx[ground_after - z[idx] >= LIFT_M]
        if len(up):
            t_touch = float(t[up[-1]])
        elif t_lift is None:
            return f"{source} airborne {_span(a, b, t)} but never {LIFT_M} m above the ground after it (no flight)"
        else:
            t_touch = float(t[idx[-1]])
    t_end = t_touch if t_touch is not None else float(t[last])
    return Flight(t_start=t_start, t_end=t_end, t_liftoff=t_lift, t_touchdown=t_touch,
                  t_detector_airborne=a if math.isfinite(a) else None,
                  t_detector_landed=b if math.isfinite(b) else None,
                  ground_before_m=ground_before, ground_after_m=ground_after, liftoff_evidence=evidence,
                  source=source)


def _span(a: float, b: float, t: np.ndarray) -> str:
    lo = t[0] if not math.isfinite(a) else a
    hi = t[-1] if not math.isfinite(b) else b
    return f"{max(hi - lo, 0.0):.1f} s (t {lo:.1f}-{hi:.1f})"


def _running_max(t: np.ndarray, z: np.ndarray, window_s: float) -> np.ndarray:
    """max(z over [t_k - window_s, t_k]) per sample."""
    from collections import deque

    out = np.empty_like(z)
    q: deque[int] = deque()
    for k in range(len(t)):
        while q and z[q[-1]] <= z[k]:
            q.pop()
        q.append(k)
        while t[q[0]] < t[k] - window_s:
            q.popleft()
        out[k] = z[q[0]]
    return out


def _of_boot(flights: list[Flight], boot: int | None) -> list[Flight]:
    return flights if boot is None else [f for f in flights if f.boot == boot]


def phase_labels(t: np.ndarray, flights: list[Flight], boot: int | None = None) -> np.ndarray:
    """Phase code (GROUND, TAKEOFF, FLIGHT, LANDING) of every time (module docstring); ``boot``:
    the times are on that boot's clock (its flights only)."""
    t = np.asarray(t, dtype=float)
    flights = _of_boot(flights, boot)
    lab = np.full(len(t), GROUND, dtype=np.int8)
    for f in flights:
        lab[(t >= f.t_start) & (t <= f.t_end)] = FLIGHT
    for f in flights:
        lo = f.t_liftoff if f.t_liftoff is not None else f.t_start
        hi = f.t_touchdown if f.t_touchdown is not None else f.t_end
        mid = 0.5 * (lo + hi)
        if f.t_liftoff is not None:
            lab[(t >= f.t_liftoff - TRANSITION_S) & (t < min(f.t_liftoff + TRANSITION_S, mid))] = TAKEOFF
        if f.t_touchdown is not None:
            lab[(t >= max(f.t_touchdown - TRANSITION_S, mid)) & (t < f.t_touchdown + TRANSITION_S)] = LANDING
    return lab


def airborne_mask(t: np.ndarray, flights: list[Flight], boot: int | None = None) -> np.ndarray:
    """True inside any airborne window (of ``boot``'s flights, when given)."""
    t = np.asarray(t, dtype=float)
    m = np.zeros(len(t), dtype=bool)
    for f in _of_boot(flights, boot):
        m |= (t >= f.t_start) & (t <= f.t_end)
    return m


def ground_runs(lab: np.ndarray, boot: np.ndarray | None = None) -> list[tuple[int, int]]:
    """(first, last) index of every maximal run of GROUND labels (a new boot starts a new run)."""
    out, start = [], None
    for k, v in enumerate(lab):
        if start is not None and (v != GROUND or (boot is not None and boot[k] != boot[k - 1])):
            out.append((start, k - 1))
            start = None
        if v == GROUND and start is None:
            start = k
    if start is not None:
        out.append((start, len(lab) - 1))
    return out


def jump_exclusion(t: np.ndarray, pos: np.ndarray, ref: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, int]:
    """Which of the times ``at`` lie from JUMP_EXCLUDE_BEFORE_S before to JUMP_EXCLUDE_S after a
    position jump the reference velocity does not explain (module docstring); the number of jumps."""
    t = np.asarray(t, dtype=float)
    if len(t) < 2:
        return np.zeros(len(at), dtype=bool), 0
    dt = np.diff(t)
    v = np.where(np.isfinite(ref), ref, 0.0)
    moved = np.diff(pos, axis=0) - 0.5 * (v[1:] + v[:-1]) * dt[:, None]
    jumps = t[1:][(np.linalg.norm(moved, axis=1) > JUMP_M) & (dt > 0)]
    ex = np.zeros(len(at), dtype=bool)
    for tj in jumps:
        ex |= (at >= tj - JUMP_EXCLUDE_BEFORE_S) & (at <= tj + JUMP_EXCLUDE_S)
    return ex, len(jumps)


# --- reading and thinning ---------------------------------------------------------------------------
@dataclass
class LogData:
    """One log read once: its samples in order, and what it says besides."""

    path: Path
    format: str
    samples: list
    truth: tuple[np.ndarray, np.ndarray] | None  # (t, vel (K, 3), NaN axes where unknown)
    truth_source: str | None
    truth_gap_s: float
    info: object | None  # ulog_reader.VehicleInfo for ULogs
    read_s: float
    error: str | None = None  # damage the reader reported (the log is still scored)
    skipped: dict = field(default_factory=dict)  # the reader's skipped samples by reason
    notes: list[str] = field(default_factory=list)
    frames: int = 0  # frames (tlog) or topic rows (ULog) the reader read


def read_log(path: str | Path) -> LogData:
    """All samples of a log (raises replay.LogError for a log that cannot be read at all)."""
    from service.replay.run import SIMSTATE_TRUTH_GAP_S, detect_format

    path = Path(path)
    c0 = time.perf_counter()
    fmt = detect_format(path)
    info = None
    if fmt == "ulog":
        from service.replay.ulog_reader import UlogSource, ulog_vehicle_info

        src = UlogSource(path)
    else:
        from service.replay.tlog_reader import TlogSource

        src = TlogSource(path)
    samples = list(src)
    extra = src.finish()
    if fmt == "ulog":
        info = ulog_vehicle_info(path)
    gts = [s for s in samples if isinstance(s, GroundTruth)]
    truth, source, gap = None, None, 0.25
    if gts:
        truth = (np.array([g.t_s for g in gts]), np.array([g.vel_ned for g in gts], dtype=float).reshape(-1, 3))
        source = src.stats.truth_source or "HIL_STATE_QUATERNION"
    elif extra.get("truth") is not None:
        truth, source, gap = extra["truth"], src.stats.truth_source, SIMSTATE_TRUTH_GAP_S
    damage = src.stats.damage[0] if src.stats.damage else None
    skipped = dict(src.stats.skipped) | {k: v for k, v in getattr(getattr(src, "decoder", None), "ignored", {}).items()}
    return LogData(path, fmt, samples, truth, source, gap, info, time.perf_counter() - c0, damage, skipped, [],
                   src.stats.frames)


def sample_boots(samples: list, back_s: float = REBOOT_BACK_S, confirm: int = REBOOT_CONFIRM) -> np.ndarray:
    """The autopilot boot (clock epoch, 0 first) of every sample, by the Estimator's reboot rule over
    the positions (``scoring.clock_epochs``: a stale burst is no reboot); the other samples take
    the boot of the positions around them in the stream. -1: truth (scored by its own epochs), a
    stale position, or a sample more than ``back_s`` behind its boot's latest position."""
    out = np.full(len(samples), -1, dtype=np.int64)
    pos_i = np.array([i for i, s in enumerate(samples) if isinstance(s, PositionSample)], dtype=np.int64)
    if not len(pos_i):
        return out
    ep = clock_epochs(np.array([samples[i].t_s for i in pos_i], dtype=float), back_s, confirm)
    out[pos_i] = ep
    starts = {int(e): int(pos_i[np.argmax(ep == e)]) for e in np.unique(ep[ep >= 0])}  # a boot's first position
    boot, latest = 0, -math.inf
    for i, s in enumerate(samples):
        if boot + 1 in starts and i >= starts[boot + 1]:
            boot, latest = boot + 1, -math.inf
        if isinstance(s, PositionSample):
            if out[i] == boot:
                latest = max(latest, s.t_s)
        elif not isinstance(s, GroundTruth) and s.t_s >= latest - back_s:
            out[i] = boot
    return out


@dataclass
class Boot:
    """One boot of a log: its samples in order, its positions sorted by time, its windows."""

    index: int
    samples: list
    t: np.ndarray  # positions (K,)
    pos: np.ndarray  # (K, 3)
    ref: np.ndarray  # (K, 3), NaN where the position had no velocity
    windows: Windows


def split_boots(samples: list, boots: np.ndarray) -> list[Boot]:
    """The boots of a log, each with its airborne windows (found on its own clock)."""
    out = []
    for e in range(int(boots.max()) + 1 if len(boots) else 0):
        mine = [s for s, b in zip(samples, boots) if b == e]
        pos = [s for s in mine if isinstance(s, PositionSample)]
        order = np.argsort([p.t_s for p in pos], kind="stable")  # the odd out-of-order position
        pos = [pos[i] for i in order]
        t = np.array([p.t_s for p in pos], dtype=float)
        p = np.array([p.pos_ned for p in pos], dtype=float).reshape(-1, 3)
        r = np.array([q.ref_vel_ned if q.ref_vel_ned is not None else np.full(3, np.nan) for q in pos],
                     dtype=float).reshape(-1, 3)
        landed = sorted((s for s in mine if isinstance(s, LandedState)), key=lambda s: s.t_s)  # late ones too
        w = airborne_windows(t, p, landed, r)
        for f in w.flights:
            f.boot = e
        out.append(Boot(e, mine, t, p, r, w))
    return out


def merge_windows(boots: list[Boot]) -> Windows:
    """The windows of every boot as one (notes named by boot when there are several)."""
    if len(boots) == 1:
        return boots[0].windows
    w = Windows(source=" / ".join(dict.fromkeys(b.windows.source for b in boots if len(b.t))) or "positions only")
    for b in boots:
        w.flights += b.windows.flights
        w.notes += [f"boot {b.index}: {n}" for n in b.windows.notes]
    return w


def thin(samples: list, pos_hz: float = LINK_POS_HZ, att_hz: float = LINK_ATT_HZ) -> list:
    """The low-rate link: the first position of every 1/pos_hz bucket of the autopilot clock, the
    first attitude and thrust of every 1/att_hz bucket; landed state and truth kept."""
    out, last = [], {}
    for s in samples:
        if isinstance(s, PositionSample):
            key, hz = "pos", pos_hz
        elif isinstance(s, AttitudeSample):
            key, hz = "att", att_hz
        elif isinstance(s, ThrustSample):
            key, hz = "thr", att_hz
        else:
            out.append(s)
            continue
        b = math.floor(s.t_s * hz)
        if last.get(key) != b:
            last[key] = b
            out.append(s)
    return out


# --- estimators ---------------------------------------------------------------------------------------
@dataclass
class Run:
    """One estimator's velocities at the estimate times (and, for the flight observer, more)."""

    vel: np.ndarray  # (K, 3)
    weights: np.ndarray | None = None  # (K, 6)
    extra: dict = field(default_factory=dict)


def run_flight(samples: list, config: FlightConfig) -> tuple[EstimateColumns, dict]:
    """The flight observer exactly as ``pi-observer replay`` runs it: every sample pushed into a
    deferred Estimator, then flushed."""
    est = Estimator(config, deferred=True)
    for s in samples:
        est.push(s)
    cols = est.flush()
    if cols is None:
        cols = EstimateColumns.empty()
    counts = dict(est.counts)
    counts["gated"] = int(est.observer.counters.gated)
    return cols, counts


def _segments(breaks: np.ndarray) -> list[tuple[int, int]]:
    starts = np.flatnonzero(breaks)
    if len(breaks) and (len(starts) == 0 or starts[0] != 0):
        starts = np.concatenate([[0], starts])
    ends = np.concatenate([starts[1:], [len(breaks)]])
    return list(zip(starts.tolist(), ends.tolist()))


def run_fd(t: np.ndarray, p: np.ndarray, breaks: np.ndarray) -> np.ndarray:
    """baselines.FiniteDifference stepped over the positions, a fresh one at every data break."""
    out = np.zeros((len(t), 3))
    for a, b in _segments(breaks):
        fd = FiniteDifference()
        for k in range(a, b):
            dt = t[k] - t[k - 1] if k > a else 1.0
            out[k] = fd.step(dt, p[k]).vel_ned[0]
    return out


def position_noise_m(t: np.ndarray, p: np.ndarray) -> float:
    """White-noise-equivalent position sigma from the robust spread (MAD) of the second
    differences (sigma * sqrt(6) for white noise), the median over the axes, floored at 0.1 mm."""
    if len(t) < 5:
        return 0.05
    d2 = p[2:] - 2 * p[1:-1] + p[:-2]
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return max(float(np.median(1.4826 * mad / math.sqrt(6.0))), R_FLOOR_M)


def run_kf_cv(t, p, breaks, ref, score_mask) -> Run:
    """The constant-velocity KF restarted at every data break, r from the data, q the grid point
    with the lowest RMSE against the reference over ``score_mask`` (tuned per log and link:
    optimistic on purpose)."""
    from service.scoring import rmse

    r = position_noise_m(t, p)
    grid = {q: rmse(cv_kf_velocities(t, p, breaks, q, r), ref, score_mask) for q in Q_GRID}
    found = [e for e in grid.values() if e is not None]
    if not found:
        return Run(cv_kf_velocities(t, p, breaks, 1.0, r), extra={"q": 1.0, "r_m": r, "q_at_grid_edge": False})
    # the smallest q within 0.01 % of the best (the RMSE flattens once the filter follows every fix)
    q = next(q for q, e in grid.items() if e is not None and e <= min(found) * (1 + 1e-4))
    i = Q_GRID.index(q)
    edge = (i == 0 and grid[Q_GRID[1]] is not None and grid[Q_GRID[1]] > grid[q] * (1 + 1e-3)) or \
        (i == len(Q_GRID) - 1 and grid[Q_GRID[-2]] is not None and grid[Q_GRID[-2]] > grid[q] * (1 + 1e-3))
    return Run(cv_kf_velocities(t, p, breaks, q, r), extra={
        "q": q, "r_m": r, "q_at_grid_edge": bool(edge),
        "grid_rmse": {f"{k:g}": (None if e is None else round(e, 5)) for k, e in grid.items()}})


def savgol_on_times(t: np.ndarray, p: np.ndarray, window_s: float = SAVGOL_WINDOW_S,
                    polyorder: int = SAVGOL_ORDER) -> np.ndarray:
    """Non-causal Savitzky-Golay derivative on the samples' own times (K, 3): per sample, the
    least-squares polynomial of degree ``polyorder`` through the samples within ``window_s`` / 2
    either side (at least ``polyorder`` + 2 of them, the nearest, shifted at the ends),
    differentiated at the sample's time. On evenly spaced samples it is the filter of
    ``baselines.savgol_velocity`` (scipy's savgol_filter); that one takes the median interval for
    every interval, and a log's gaps and jitter then make its derivative wrong."""
    t = np.asarray(t, dtype=float)
    n_fit = polyorder + 2
    m = len(t)
    out = np.zeros((m, 3))
    if m < n_fit:
        return np.gradient(p, t, axis=0) if m > 1 else out
    lo = np.searchsorted(t, t - 0.5 * window_s - 1e-9, side="left")
    hi = np.searchsorted(t, t + 0.5 * window_s + 1e-9, side="right")
    for k in range(m):
        a, b = int(lo[k]), int(hi[k])
        while b - a < n_fit:  # widen towards the nearer neighbour
            if a == 0 or (b < m and t[b] - t[k] <= t[k] - t[a - 1]):
                b += 1
            else:
                a -= 1
        x = t[a:b] - t[k]
        coef = np.linalg.lstsq(np.vander(x, polyorder + 1, increasing=True), p[a:b], rcond=None)[0]
        out[k] = coef[1]
    return out


def run_savgol(t, p, breaks) -> np.ndarray:
    """``savgol_on_times`` per segment between data breaks."""
    out = np.zeros((len(t), 3))
    for a, b in _segments(breaks):
        if b - a >= 3:
            out[a:b] = savgol_on_times(t[a:b], p[a:b])
    return out


def run_paper(t, p, breaks) -> Run:
    """The paper's literal observer, restarted at every data break and whenever it goes non-finite
    (as Estimator._paper_step); when it first diverged and how often."""
    out = np.zeros((len(t), 3))
    first_div, n_div = None, 0
    for a, b in _segments(breaks):
        obs = PaperQuadcopter()
        for k in range(a, b):
            dt = t[k] - t[k - 1] if k > a else 0.5
            v = obs.step(dt, p[k]).vel_ned[0]
            if not (np.isfinite(v).all() and np.isfinite(obs.weights).all()):
                n_div += 1
                if first_div is None:
                    first_div = float(t[k] - t[0])
                obs = PaperQuadcopter()
                v = obs.step(dt, p[k]).vel_ned[0]
            out[k] = v
    return Run(out, extra={"diverged_after_s": first_div, "divergences": n_div})


# --- scoring -------------------------------------------------------------------------------------------
def _rmse_axes(err: np.ndarray) -> tuple[float | None, list[float | None]]:
    if len(err) == 0:
        return None, [None, None, None]
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))), [float(x) for x in np.sqrt(np.mean(err ** 2, axis=0))]


def _max_near(t, errn, ok, times: list[tuple[int, float]], boot: np.ndarray | None) -> float | None:
    vals = []
    for e, tc in times:
        sel = ok & (np.abs(t - tc) <= NEAR_S)
        if boot is not None:
            sel &= boot == e
        if sel.any():
            vals.append(float(errn[sel].max()))
    return max(vals) if vals else None


def score(t, vel, ref, lab, air, excluded, flights: list[Flight], truth_vel: np.ndarray | None,
          boot: np.ndarray | None = None) -> dict:
    """The figures of one estimator: airborne RMSE (norm, per axis), by phase, max error, max
    error within NEAR_S of lift-off and touchdown (on the same boot's clock, ``boot`` per row),
    and against truth where there is truth."""
    ok = np.isfinite(ref).all(axis=1) & np.isfinite(vel).all(axis=1) & ~excluded
    err = vel - ref
    errn = np.linalg.norm(np.where(np.isfinite(err), err, 0.0), axis=1)
    m = ok & air
    total, axes = _rmse_axes(err[m])
    out = {"rmse_mps": total, "rmse_n_mps": axes[0], "rmse_e_mps": axes[1], "rmse_d_mps": axes[2],
           "scored_samples": int(m.sum()),
           "rmse_by_phase": {name: _rmse_axes(err[ok & (lab == code)])[0] for code, name in enumerate(PHASES)},
           "samples_by_phase": {name: int((ok & (lab == code)).sum()) for code, name in enumerate(PHASES)},
           "max_err_mps": float(errn[m].max()) if m.any() else None,
           "max_err_liftoff_mps": _max_near(t, errn, ok, [(f.boot, f.t_liftoff) for f in flights
                                                          if f.t_liftoff is not None], boot),
           "max_err_touchdown_mps": _max_near(t, errn, ok, [(f.boot, f.t_touchdown) for f in flights
                                                            if f.t_touchdown is not None], boot),
           "rmse_truth_mps": None, "truth_axes": None}
    if truth_vel is not None:
        axes_ok = np.isfinite(truth_vel).any(axis=0)
        if axes_ok.any():
            tv = truth_vel[:, axes_ok]
            mt = air & ~excluded & np.isfinite(tv).all(axis=1) & np.isfinite(vel).all(axis=1)
            out["rmse_truth_mps"] = _rmse_axes(vel[mt][:, axes_ok] - tv[mt])[0]
            out["truth_axes"] = "".join(a for a, k in zip("ned", axes_ok) if k)
    return out


def _held_at(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    idx = np.searchsorted(t_src, t, side="right") - 1
    out = values[np.clip(idx, 0, len(values) - 1)].astype(float)
    out[idx < 0] = np.nan
    return out


def _series(samples: list, kind: type, value) -> tuple[np.ndarray, np.ndarray]:
    """(times, values) of one kind of sample, sorted by time."""
    got = [(s.t_s, value(s)) for s in samples if isinstance(s, kind)]
    if not got:
        return np.zeros(0), np.zeros(0)
    tt = np.array([g[0] for g in got], dtype=float)
    order = np.argsort(tt, kind="stable")
    return tt[order], np.array([g[1] for g in got], dtype=float)[order]


def idle_thrust(samples: list, t: np.ndarray, u: np.ndarray, ground: np.ndarray | None) -> float:
    """The thrust the vehicle sits at on the ground: the highest median thrust of a run of ground
    times (``ground``) while armed (or not known to be disarmed); 0 without one."""
    if ground is None or not ground.any():
        return 0.0
    ta, armed = _series(samples, LandedState, lambda s: np.nan if s.armed is None else float(s.armed))
    arm = _held_at(ta, armed, t) if len(ta) else np.full(len(t), np.nan)
    use = ground & (arm != 0.0) & np.isfinite(u)  # NaN (not known) counts as armed
    levels, k = [], 0
    while k < len(t):
        if not ground[k]:
            k += 1
            continue
        j = k
        while j < len(t) and ground[j]:
            j += 1
        vals = u[k:j][use[k:j]]
        if len(vals) >= 3:
            levels.append(float(np.median(vals)))
        k = j
    return max(levels, default=0.0)


def hover_thrust_values(samples: list, t: np.ndarray, ref: np.ndarray, sel: np.ndarray, gravity: float,
                        ground: np.ndarray | None = None) -> np.ndarray:
    """thrust * cos(tilt) / (1 + a_up / g) (a_up from the reference velocity: a linear thrust model
    with no vertical drag) at the times ``t`` (one boot, sorted) of steady airborne flight: inside
    ``sel`` (the flight phase of the confirmed windows, TRANSITION_S away from lift-off and
    touchdown), with |a_up| under HOVER_ACC_MAX_MPS2 and the thrust at least THRUST_ABOVE_IDLE above
    ``idle_thrust`` (``ground``: the ground phase): a window that ran past a touchdown adds no idle."""
    tt, uu = _series(samples, ThrustSample, lambda s: s.thrust)
    ta, qa = _series(samples, AttitudeSample, lambda s: s.quat_wxyz)
    if len(tt) < 2 or len(ta) < 2 or sel.sum() < 10:
        return np.zeros(0)
    u = _held_at(tt, uu, t)
    q = np.stack([_held_at(ta, qa[:, i], t) for i in range(4)], axis=1)
    cos_tilt = body_z(q)[:, 2]  # the down component of body z
    idle = idle_thrust(samples, t, u, ground)
    with np.errstate(invalid="ignore", divide="ignore"):  # a repeated time: NaN there, left out
        a_up = -np.gradient(ref[:, 2], t) if len(t) > 2 else np.zeros(len(t))
        h = u * cos_tilt / (1.0 + a_up / gravity)
        keep = sel & np.isfinite(h) & (u > idle + THRUST_ABOVE_IDLE) & (np.abs(a_up) <= HOVER_ACC_MAX_MPS2)
    return h[keep]


def log_hover_thrust(samples: list, t: np.ndarray, ref: np.ndarray, sel: np.ndarray, gravity: float,
                     ground: np.ndarray | None = None) -> float | None:
    """The thrust that held the vehicle up, from the log alone: the median of
    ``hover_thrust_values`` (at least 10 of them). A check on PX4's figures, not an input."""
    h = hover_thrust_values(samples, t, ref, sel, gravity, ground)
    return float(np.median(h)) if len(h) >= 10 else None


def flight_extras(cols: EstimateColumns, counts: dict, lab: np.ndarray, windows: Windows, config: FlightConfig,
                  info, hover_from_log: float | None, boot: np.ndarray | None = None) -> dict:
    """Learned weights and hover thrust against PX4's, biases against PX4's wind, weight changes
    over every ground phase (``boot``: each estimate's boot; None: one boot)."""
    out: dict = {"gated": counts.get("gated"), "restarts": int(sum(v for k, v in counts.items()
                                                                    if k.startswith(("reset", "restart"))))}
    W, t = cols.weights, cols.t_s
    if len(t) == 0 or not windows.flights:
        return out
    last = max(windows.flights, key=lambda f: (f.boot, f.t_end))
    t_end = last.t_end
    t_start = min(windows.flights, key=lambda f: (f.boot, f.t_start)).t_start
    mine = np.flatnonzero((t <= t_end) & (boot == last.boot if boot is not None else True))
    if not len(mine):
        return out
    k = int(mine[-1])
    w = W[k]
    out["weights_end"] = {n: float(x) for n, x in zip(WEIGHT_NAMES, w)}
    out["weights_prior"] = {n: float(x) for n, x in zip(WEIGHT_NAMES, config.initial_weights())}
    gain = float(w[WEIGHT_NAMES.index("gain")])
    out["hover_thrust_learned"] = config.gravity / gain if gain > 0 else None
    out["hover_thrust_prior"] = config.hover_thrust
    px4, src = None, None
    if info is not None:
        px4 = info.hover_thrust_at(t_end)
        src = "hover_thrust_estimate" if px4 is not None else None
        if px4 is None and info.mpc_thr_hover is not None:
            px4, src = info.mpc_thr_hover, "MPC_THR_HOVER"
    out["hover_thrust_px4"], out["hover_thrust_px4_source"] = px4, src
    out["hover_thrust_from_log"] = hover_from_log
    learned = out["hover_thrust_learned"]
    out["hover_thrust_rel_err"] = (learned / px4 - 1.0) if (learned is not None and px4) else None
    # Biases against the wind: a steady wind w pushes with the drag on the airspeed, drag * (v - w),
    # so the model's bias is bias = -drag_weight * w (the drag weight is negative).
    wind = info.wind_mean(t_start, t_end) if info is not None else None
    drag = w[[WEIGHT_NAMES.index("drag_n"), WEIGHT_NAMES.index("drag_e")]]
    bias = w[[WEIGHT_NAMES.index("bias_n"), WEIGHT_NAMES.index("bias_e")]]
    out["bias_ne"] = bias.tolist()
    out["wind_ne_px4"] = None if wind is None else wind.tolist()
    out["bias_expected_from_wind_ne"] = None if wind is None else (-drag * wind).tolist()
    with np.errstate(divide="ignore", invalid="ignore"):
        implied = np.where(np.abs(drag) > 0.01, -bias / drag, np.nan)
    out["wind_implied_ne"] = [None if not np.isfinite(x) else float(x) for x in implied]
    changes = []
    for a, b in ground_runs(lab, boot):
        if b > a:
            dw = W[b] - W[a]
            changes.append({"t0": float(t[a]), "t1": float(t[b]), "dw": dw.tolist(),
                            "dw_norm": float(np.linalg.norm(dw)),
                            "dw_rel": float(np.linalg.norm(dw) / max(np.linalg.norm(W[a]), 1e-12))})
    out["ground_weight_change"] = changes
    return out


# --- one log ---------------------------------------------------------------------------------------------
@dataclass
class LogResult:
    """Rows of one log (empty when not scored), its windows, and why it was not scored."""

    path: Path
    rows: list[dict]
    windows: Windows | None
    reason: str | None
    seconds: float
    notes: list[str] = field(default_factory=list)


def _flights_json(w: Windows) -> list[dict]:
    return [dict(dataclasses.asdict(f), duration_s=f.duration_s, detector_lead_s=f.detector_lead_s,
                 detector_lag_s=f.detector_lag_s) for f in w.flights]


def evaluate_log(path: str | Path, config: FlightConfig | None = None, links=("native", "2hz"),
                 progress=None) -> LogResult:
    """Every estimator on one log and each link (see the module docstring)."""
    from service.config import load_flight_config
    from service.replay import LogError
    from service.replay.run import truth_matrix

    c0 = time.perf_counter()
    path = Path(path)
    say = progress or (lambda msg: None)
    try:
        data = read_log(path)
    except (LogError, OSError) as exc:
        return LogResult(path, [], None, f"unreadable: {exc}", time.perf_counter() - c0)
    cfg = config or load_flight_config(None)
    pos = [s for s in data.samples if isinstance(s, PositionSample)]
    if len(pos) < 3:
        why = "no usable positions"
        top = sorted(data.skipped.items(), key=lambda kv: -kv[1])[:1]
        if top:
            why += f" ({top[0][1]} skipped: {top[0][0]})"
        else:
            why += f" ({data.frames} {'topic rows' if data.format == 'ulog' else 'MAVLink frames'} read)"
        if data.error:
            why += f"; {data.error}"
        return LogResult(path, [], None, why, time.perf_counter() - c0, list(data.notes))
    notes = list(data.notes)
    boots_of = sample_boots(data.samples)
    boots = split_boots(data.samples, boots_of)
    if len(boots) > 1:
        notes.append(f"the autopilot clock went back {len(boots) - 1}x (a reboot): every boot scored, each with "
                     f"its own windows ({', '.join(str(len(b.t)) for b in boots)} positions)")
    boot_id = {id(s): int(e) for s, e in zip(data.samples, boots_of)}
    windows = merge_windows(boots)
    notes += windows.notes
    if windows.airborne_s < MIN_AIRBORNE_S:
        why = (f"airborne {windows.airborne_s:.1f} s < {MIN_AIRBORNE_S:g} s" if windows.flights else
               "no confirmed airborne window") + (f" ({'; '.join(windows.notes)})" if windows.notes else "")
        return LogResult(path, [], windows, why, time.perf_counter() - c0, notes)
    if not any(np.isfinite(b.ref).all(axis=1).any() for b in boots):
        return LogResult(path, [], windows, "no reference velocity in the log", time.perf_counter() - c0, notes)
    main = max(boots, key=lambda b: b.windows.airborne_s)  # the reference's delay: the boot flown longest
    air_p = airborne_mask(main.t, main.windows.flights) & ~jump_exclusion(main.t, main.pos, main.ref, main.t)[0]
    ref_lag = reference_lag_s(main.t, main.pos, main.ref, air_p)
    hover_h = [hover_thrust_values(b.samples, b.t, b.ref, phase_labels(b.t, b.windows.flights) == FLIGHT,
                                   cfg.gravity, phase_labels(b.t, b.windows.flights) == GROUND) for b in boots]
    hover_all = np.concatenate(hover_h) if hover_h else np.zeros(0)
    hover_from_log = float(np.median(hover_all)) if len(hover_all) >= 10 else None
    rows = []
    for link in links:
        samples = data.samples if link == "native" else thin(data.samples)
        say(f"{path.name} [{link}]: flight observer")
        runs: dict[str, Run] = {}
        cols, counts = run_flight(samples, cfg)
        if len(cols.t_s) < 3:
            notes.append(f"{link}: the flight observer gave {len(cols.t_s)} estimates")
            continue
        # every estimate's position (its boot, its source): the baselines restart at data breaks only
        fed = [s for s in samples if isinstance(s, PositionSample)]
        track = PositionTrack()
        for s in fed:
            track.add(s.t_s, s.source, s.reset_counter)
        at = track.index_of(cols.t_s)
        fed_boot = np.array([boot_id[id(s)] for s in fed] or [-1], dtype=np.int64)
        boot = np.where(at >= 0, fed_boot[np.maximum(at, 0)], -1)
        t, p, ref = cols.t_s, cols.meas_pos_ned, cols.ref_vel_ned
        breaks = data_breaks(t, track.labels_at(t))
        lab = np.full(len(t), GROUND, dtype=np.int8)
        air = np.zeros(len(t), dtype=bool)
        excluded = np.zeros(len(t), dtype=bool)
        n_jumps = 0
        for b in boots:
            sel = boot == b.index
            lab[sel] = phase_labels(t[sel], b.windows.flights)
            air[sel] = airborne_mask(t[sel], b.windows.flights)
            ex, nj = jump_exclusion(b.t, b.pos, b.ref, t[sel])
            excluded[sel] = ex
            n_jumps += nj
        runs["flight"] = Run(cols.vel_ned, cols.weights)
        extras = {"flight": flight_extras(cols, counts, lab, windows, cfg, data.info, hover_from_log, boot)}
        for prior in PRIORS:
            name = f"flight_prior_{prior:g}"
            pc = dataclasses.replace(cfg, hover_thrust=prior)
            pcols, pcounts = run_flight(samples, pc)
            if len(pcols.t_s) != len(cols.t_s) or not np.array_equal(pcols.t_s, cols.t_s):
                notes.append(f"{link}: {name} estimated at other times than flight (not scored)")
                continue
            runs[name] = Run(pcols.vel_ned, pcols.weights)
            extras[name] = flight_extras(pcols, pcounts, lab, windows, pc, data.info, hover_from_log, boot)
        ok_air = air & np.isfinite(ref).all(axis=1) & ~excluded
        say(f"{path.name} [{link}]: baselines")
        runs["fd"] = Run(run_fd(t, p, breaks))
        kf = run_kf_cv(t, p, breaks, ref, ok_air)
        runs["kf_cv"] = kf
        extras["kf_cv"] = kf.extra
        runs["savgol"] = Run(run_savgol(t, p, breaks))
        paper = run_paper(t, p, breaks)
        runs["paper"] = paper
        extras["paper"] = paper.extra
        for name in ("fd", "kf_cv", "savgol", "paper"):  # the data breaks they restarted at (the first included)
            extras.setdefault(name, {})["restarts"] = int(breaks.sum())
        truth_vel = None
        if data.truth is not None:
            truth_vel = truth_matrix(t, data.truth[0], data.truth[1], 1.0, data.truth_gap_s)
        scores = {name: score(t, r.vel, ref, lab, air, excluded, windows.flights, truth_vel, boot)
                  for name, r in runs.items()}
        best = min((scores[n]["rmse_mps"] for n in SIMPLE if scores[n]["rmse_mps"] is not None), default=None)
        best_truth = min((scores[n]["rmse_truth_mps"] for n in SIMPLE if scores[n]["rmse_truth_mps"] is not None),
                         default=None)
        dts = np.diff(t)
        rate = float(1.0 / np.median(dts[dts > 0])) if (dts > 0).any() else None
        for name, sc in scores.items():
            row = {"log": path.name, "path": str(path), "format": data.format, "link": link, "rate_hz": rate,
                   "estimator": name, "airborne_s": windows.airborne_s, "window_source": windows.source,
                   "boots": len(boots),
                   **sc,
                   "ratio_to_best_simple": (sc["rmse_mps"] / best) if (best and sc["rmse_mps"] is not None) else None,
                   "ratio_to_best_simple_truth": ((sc["rmse_truth_mps"] / best_truth)
                                                  if (best_truth and sc["rmse_truth_mps"] is not None) else None),
                   "best_simple": min(SIMPLE, key=lambda n: scores[n]["rmse_mps"] if scores[n]["rmse_mps"] is not None
                                      else math.inf),
                   "excluded_samples": int(excluded.sum()), "position_jumps": n_jumps,
                   "truth_source": data.truth_source, "flights": _flights_json(windows),
                   "reference_lag_s": ref_lag,
                   **extras.get(name, {})}
            rows.append(row)
    return LogResult(path, rows, windows, None if rows else "nothing estimated", time.perf_counter() - c0, notes)


def reference_lag_s(t: np.ndarray, p: np.ndarray, ref: np.ndarray, sel: np.ndarray) -> list[float | None]:
    """Per axis, how long the log's velocity lags the derivative of its own positions: the delay L
    minimising the RMS of ref(t) - p'(t - L) over the selected samples, p' the central difference
    placed at each interval's middle. An EKF's velocity is not its positions' derivative: against
    a reference that lags them, an estimator without the lag scores worse than one that has it.
    None on an axis that moves less than REF_LAG_MIN_SPEED_MPS (RMS) or whose best L is at the
    edge of the search (+-REF_LAG_MAX_S)."""
    out: list[float | None] = [None, None, None]
    if len(t) < 4:
        return out
    dt = np.diff(t)
    med = float(np.median(dt))
    good = sel[1:] & sel[:-1] & (dt > 0.0) & (dt <= 2.0 * med)
    ok = sel & np.isfinite(ref).all(axis=1)
    if good.sum() < 10 or ok.sum() < 10:
        return out
    tc = 0.5 * (t[1:] + t[:-1])[good]
    cd = (np.diff(p, axis=0) / np.where(dt > 0.0, dt, 1.0)[:, None])[good]
    lags = np.arange(-REF_LAG_MAX_S, REF_LAG_MAX_S + 0.5 * REF_LAG_STEP_S, REF_LAG_STEP_S)
    tq = t[ok]
    inside = (tq - lags.max() >= tc[0]) & (tq - lags.min() <= tc[-1])  # every delay sees the same samples
    if inside.sum() < 10:
        return out
    tq = tq[inside]
    for a in range(3):
        r = ref[ok, a][inside]
        if np.sqrt(np.mean(r ** 2)) < REF_LAG_MIN_SPEED_MPS:
            continue
        cost = [float(np.mean((np.interp(tq - L, tc, cd[:, a]) - r) ** 2)) for L in lags]
        k = int(np.argmin(cost))
        if 0 < k < len(lags) - 1:
            out[a] = round(float(lags[k]), 3)
    return out


# --- many logs, output ------------------------------------------------------------------------------------
def default_logs(root: Path = DEFAULT_LOGS) -> list[Path]:
    """Every .ulg and .tlog in the public logs folder, sorted."""
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no public logs folder (give log paths)")
    return sorted(p for p in root.iterdir() if p.suffix.lower() in (".ulg", ".tlog") and p.is_file())


def run_all(paths: list[Path], links=("native", "2hz"), progress=None) -> list[LogResult]:
    """evaluate_log on every path, in order."""
    from service.config import load_flight_config

    cfg = load_flight_config(None)
    out = []
    for i, p in enumerate(paths):
        if progress:
            progress(f"[{i + 1}/{len(paths)}] {Path(p).name}")
        out.append(evaluate_log(p, cfg, links, progress))
    return out


def _f(x, fmt: str = "6.3f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-".rjust(len(format(0.0, fmt)))
    return format(x, fmt)


def format_table(results: list[LogResult]) -> str:
    """One block per (log, link): every estimator's figures; then the logs not scored."""
    head = (f"  {'estimator':<17}{'rmse':>7}{'n':>7}{'e':>7}{'d':>7}{'/best':>7}{'ground':>7}{'takeoff':>8}"
            f"{'flight':>7}{'landing':>8}{'max':>7}{'max@lo':>7}{'max@td':>7}{'truth':>7}  notes")
    lines = []
    for res in results:
        if not res.rows:
            continue
        by_link: dict[str, list[dict]] = {}
        for r in res.rows:
            by_link.setdefault(r["link"], []).append(r)
        for link, rows in by_link.items():
            r0 = rows[0]
            fl = "; ".join(_flight_text(f) for f in r0["flights"])
            jumps = (f"; {r0['excluded_samples']} samples excluded after {r0['position_jumps']} position jumps"
                     if r0["position_jumps"] else "")
            lag = r0.get("reference_lag_s") or [None] * 3
            lag_text = ("; reference's delay behind its positions' derivative "
                        + "/".join("-" if x is None else f"{1000 * x:+.0f}" for x in lag) + " ms (n/e/d)"
                        if any(x is not None for x in lag) else "")
            lines.append(f"{res.path.name} [{link}, {r0['rate_hz']:.1f} Hz positions] "
                         f"airborne {r0['airborne_s']:.1f} s ({r0['window_source']}: {fl}){jumps}{lag_text}")
            lines.append(head)
            for r in rows:
                ph = r["rmse_by_phase"]
                lines.append(f"  {r['estimator']:<17}{_f(r['rmse_mps'], '7.3f')}{_f(r['rmse_n_mps'], '7.3f')}"
                             f"{_f(r['rmse_e_mps'], '7.3f')}{_f(r['rmse_d_mps'], '7.3f')}"
                             f"{_f(r['ratio_to_best_simple'], '7.2f')}{_f(ph['ground'], '7.2f')}"
                             f"{_f(ph['takeoff'], '8.2f')}{_f(ph['flight'], '7.2f')}{_f(ph['landing'], '8.2f')}"
                             f"{_f(r['max_err_mps'], '7.2f')}{_f(r['max_err_liftoff_mps'], '7.2f')}"
                             f"{_f(r['max_err_touchdown_mps'], '7.2f')}{_f(r['rmse_truth_mps'], '7.3f')}  {_notes(r)}")
            lines.append("")
    skipped = [r for r in results if not r.rows]
    if skipped:
        lines.append("not scored:")
        lines.extend(f"  {r.path.name}: {r.reason}" for r in skipped)
    return "\n".join(lines).rstrip()


def _flight_text(f: dict) -> str:
    parts = [f"{f['t_start']:.1f}-{f['t_end']:.1f} s"]
    if f["detector_lead_s"] is not None:
        parts.append(f"detector lead {f['detector_lead_s']:.1f} s")
    elif f["t_liftoff"] is None:
        parts.append("starts airborne")
    if f["detector_lag_s"] is not None:
        parts.append(f"lag {f['detector_lag_s']:.1f} s")
    elif f["t_touchdown"] is None:
        parts.append("ends airborne")
    return ", ".join(parts)


def _notes(r: dict) -> str:
    n = []
    if r["estimator"] == "kf_cv":
        n.append(f"q={r['q']:g}{' (grid edge)' if r.get('q_at_grid_edge') else ''} r={1000 * r['r_m']:.1f} mm")
    if r["estimator"] == "paper" and r.get("divergences"):
        n.append(f"diverged {r['divergences']}x, first after {r['diverged_after_s']:.1f} s")
    if r["estimator"].startswith("flight") and r.get("hover_thrust_learned") is not None:
        px4 = r.get("hover_thrust_px4")
        n.append(f"hover {r['hover_thrust_learned']:.3f}" + (
            f" vs PX4 {px4:.3f} ({r['hover_thrust_px4_source']}, {100 * r['hover_thrust_rel_err']:+.0f} %)"
            if px4 else "") + (f", log {r['hover_thrust_from_log']:.3f}" if r.get("hover_thrust_from_log") else ""))
        gw = r.get("ground_weight_change") or []
        if gw:
            n.append("ground dW " + "/".join(f"{g['dw_norm']:.2g}" for g in gw))
        if r["estimator"] == "flight" and r.get("wind_ne_px4") is not None:
            n.append(f"bias {r['bias_ne'][0]:+.2f},{r['bias_ne'][1]:+.2f} vs -drag*wind "
                     f"{r['bias_expected_from_wind_ne'][0]:+.2f},{r['bias_expected_from_wind_ne'][1]:+.2f}")
    return "; ".join(n)


def json_rows(results: list[LogResult]) -> list[dict]:
    """Every row, NaN/inf as null."""
    return [json_safe(r) for res in results for r in res.rows]


def cmd_real(args) -> int:
    """``scripts/bench real [--json] [LOG ...]``."""
    import json

    t0 = time.perf_counter()
    from service.replay.run import expand

    try:
        paths = expand(args.logs) if args.logs else default_logs()  # files, folders (the firmware flights'), globs
    except FileNotFoundError as exc:
        print(f"scripts/bench real: {exc}", file=sys.stderr)
        return 2
    if args.logs and not paths:
        print(f"scripts/bench real: no .tlog or .ulg in {' '.join(args.logs)}", file=sys.stderr)
        return 2
    missing = [p for p in paths if not p.is_file()]
    if missing:
        print(f"scripts/bench real: no such file: {missing[0]}", file=sys.stderr)
        return 2
    links = ("native",) if args.native_only else ("native", "2hz")

    def progress(msg: str) -> None:
        print(f"  {time.perf_counter() - t0:6.1f} s  {msg}", file=sys.stderr, flush=True)

    results = run_all(paths, links, progress)
    print(format_table(results))
    scored = [r for r in results if r.rows]
    print(f"\n{len(scored)} of {len(results)} logs scored; RMSE (m/s) against the log's own velocity over the "
          f"airborne window, by phase; /best = rmse / min(fd, kf_cv); max@lo / max@td = max error within "
          f"{NEAR_S:g} s of lift-off / touchdown; truth = airborne RMSE against simulator truth; "
          f"ran in {time.perf_counter() - t0:.1f} s")
    if args.json:
        print(json.dumps(json_rows(results)))
    return 0
