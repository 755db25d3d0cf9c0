"""The estimation loop: samples in, estimates out, with the reset policy. Pure, no I/O, no asyncio.

The same ``Estimator`` runs in the live daemon and in replay, so both give the same estimates
for the same samples: ``push`` (one sample) and ``push_columns`` (a batch, service/sample_columns)
run the same compiled policy (service/reset_policy.py) and the clock rule of service/epochs.py.
Positions drive the step (at the telemetry rate); every attitude and thrust sample is integrated
at its own time. Policy (docs/observer.md, "Reset policy"):

- no estimate until an attitude has arrived (the physical input is required);
- a position with the same time as the last one is a duplicate: skipped, counted; so is the same
  position again at a later time (a value held between sensor updates);
- a position older than the last by less than ``reboot_back_s`` is out of order: skipped, counted;
- time going back by more than that for ``reboot_confirm`` (3) positions in a row (the first ones
  skipped: one stale packet is not a reboot), or ODOMETRY's reset_counter changing, or the
  position source changing, is a reboot/reset: the observer restarts (weights kept), counted (a
  reset also forgets the clock, so a run of stale positions before it does not carry over);
- a gap longer than the flight observer's ``gap_s`` restarts its filters (counted there);
- a sample the observer rejects (non-finite) is skipped and counted, the state untouched;
- the link saying "on the ground" (landed, disarmed, idle thrust) while the track moves faster than
  a touchdown is a glitch: ignored by the observer, counted;
- a changed airframe (observer/change.py: the thrust gain fitted over seconds departs from the
  learned one) is kept in ``changes`` and counted, and the observer learns its gain afresh at the
  position it was decided at (in replay too: a batch is run again up to it).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from . import reset_policy as RP
from .epochs import REBOOT_BACK_S, REBOOT_CONFIRM
from .estimates import PAPER_WEIGHTS, EstimateColumns
from .observer import layout as L
from .observer.baselines import PaperQuadcopter
from .observer.change import ChangeDetector, ChangeEvent
from .observer.flight import _ERRORS as OBSERVER_ERRORS
from .observer.flight import FlightConfig, FlightObserver
from .sample_columns import SampleColumns
from .samples import AttitudeSample, GroundTruth, LandedState, PositionSample, Sample, ThrustSample

GROUND_DENIED = "ignored: on the ground by the link, moving by the track"


class Estimator:
    """Feed samples with ``push``; a PositionSample yields its estimate as EstimateColumns with
    K = 1 (or None when skipped).

    Attitude and thrust samples are kept as input rows and handed to the observer with the next
    position at or after their time (so they are integrated at their own times, in time order,
    whatever order they arrived in); the latest LandedState goes with each position row.
    ``deferred`` (replay): positions that pass the policy are queued and stepped in one compiled
    call by ``flush()``, the same arithmetic as one call each; ``push_columns`` takes a batch.
    """

    def __init__(self, flight: FlightConfig | None = None, paper: bool = False,
                 reboot_back_s: float = REBOOT_BACK_S, attitude_stale_s: float = 0.5, deferred: bool = False,
                 reboot_confirm: int = REBOOT_CONFIRM):
        self.flight_config = flight or FlightConfig()
        self.observer = FlightObserver(self.flight_config)
        self.detector = ChangeDetector()
        self.changes: list[ChangeEvent] = []  # every airframe change decided, in order
        self.paper = PaperQuadcopter() if paper else None
        if not reboot_back_s > 0 or reboot_confirm < 1:
            raise ValueError(f"reboot_back_s must be > 0 and reboot_confirm >= 1, got {reboot_back_s}, "
                             f"{reboot_confirm}")
        self.reboot_back_s = reboot_back_s
        self.reboot_confirm = reboot_confirm
        self.attitude_stale_s = attitude_stale_s
        self.counts: Counter[str] = Counter()
        if deferred and paper:
            raise ValueError("deferred stepping runs the flight observer only (paper = False)")
        self.deferred = deferred
        self._st, self._pend = RP.new_state()  # the policy's state and pending input rows
        self._sources: dict[str, int] = {}  # position source name -> code in the policy's state
        self._landed = (-1.0, -1.0)  # the latest LandedState (landed, armed), layout's tri-state
        self._queue: list[tuple[np.ndarray, ...]] = []  # queued (rows, inputs, ptr, ref) per batch
        self._queued = 0
        self._counts = (np.zeros(RP.N_COUNTS, np.int64), np.zeros(RP.N_COUNTS, np.int64))  # the kernel's counts
        self.reboot_back_s, self.attitude_stale_s = float(self.reboot_back_s), float(attitude_stale_s)
        self.reboot_confirm = int(self.reboot_confirm)
        if not _LOADED:  # load (or compile) the policy's kernel now, not at the first sample
            warm_up()

    # --- the input side: samples -> the observer's rows -------------------------------------------
    def push(self, sample: Sample) -> EstimateColumns | None:
        """Take one sample; returns the estimate (K = 1) of a position that was used, else None."""
        if isinstance(sample, PositionSample):
            s = sample
            ref = _NAN3 if s.ref_vel_ned is None else np.asarray(s.ref_vel_ned, dtype=float).reshape(1, 3)
            prev_t = self._st[RP.S_LAST_T]
            restarts = self._restarts() if self.paper is not None else 0
            out = self._admit(np.array([s.t_s], dtype=float), np.array(s.pos_ned, dtype=float).reshape(1, 3), ref,
                              np.array([self._source(s.source)], dtype=float),
                              np.array([-1 if s.reset_counter is None else s.reset_counter], dtype=float),
                              _ZERO, _NO_INPUTS, _EMPTY_SEQ, _ZERO, np.array([self._landed]), queue=self.deferred)
            if out is None:
                return None
            if self.paper is not None and restarts != self._restarts():
                self.paper = PaperQuadcopter()
            return self._step(out, s, None if np.isnan(prev_t) else float(prev_t))
        if isinstance(sample, AttitudeSample):
            row = np.array([[sample.t_s, L.KIND_ATTITUDE, *sample.quat_wxyz]], dtype=float)
        elif isinstance(sample, ThrustSample):
            row = np.array([[sample.t_s, L.KIND_THRUST, sample.thrust, 0.0, 0.0, 0.0]], dtype=float)
        else:
            if isinstance(sample, LandedState):
                self._landed = (_tri(sample.landed), _tri(sample.armed))
            elif isinstance(sample, GroundTruth):
                self.counts["truth"] += 1
            else:
                self.counts["unknown sample type"] += 1
            return None
        self._admit(_NO_T, _NO_POS, _NO_POS, _NO_T, _NO_T, _EMPTY_SEQ, row, _ZERO, _EMPTY_SEQ, _NO_LAND)
        return None

    def _restarts(self) -> int:
        return sum(self.counts[RP.COUNT_NAMES[c]] for c in RP.RESTART_COUNTS)

    def push_columns(self, cols: SampleColumns) -> EstimateColumns | None:
        """Take a batch of samples (arrival order), the same policy as one ``push`` each. Deferred:
        the used positions are queued (None); live: stepped now, their estimates returned."""
        if self.paper is not None:
            raise ValueError("push_columns runs the flight observer only (paper = False): push the samples")
        src = np.array([self._source(n) for n in cols.sources] or [0], dtype=float)
        ins = np.empty((len(cols.in_t), L.IN_COLS))
        ins[:, L.I_T], ins[:, L.I_KIND], ins[:, L.I_VAL:L.I_VAL + 4] = cols.in_t, cols.in_kind, cols.in_val
        f64, i64 = (lambda a: np.ascontiguousarray(a, dtype=float)), (lambda a: np.ascontiguousarray(a, dtype=np.int64))
        self._admit(f64(cols.pos_t), f64(cols.pos_ned), f64(cols.pos_ref), src[cols.pos_source], f64(cols.pos_reset),
                    i64(cols.pos_seq), ins, i64(cols.in_seq), i64(np.searchsorted(cols.in_seq, cols.pos_seq)),
                    self._landed_at(cols))
        if len(cols.truth_t):
            self._tally([(int(cols.truth_seq[0]), "truth", len(cols.truth_t))])
        return None if self.deferred else self.flush()

    def _landed_at(self, cols: SampleColumns) -> np.ndarray:
        """The latest LandedState (landed, armed) before each position (K, 2); remembers the last."""
        lt = np.empty((len(cols.land_t) + 1, 2))
        lt[0] = self._landed
        lt[1:, 0], lt[1:, 1] = cols.land_landed, cols.land_armed
        if len(cols.land_t):
            self._landed = (float(lt[-1, 0]), float(lt[-1, 1]))
        return lt[np.searchsorted(cols.land_seq, cols.pos_seq)]

    def _source(self, name: str) -> int:
        return self._sources.setdefault(name, len(self._sources))

    def _admit(self, pos_t, pos_ned, pos_ref, pos_src, pos_reset, pos_seq, ins, in_seq, in_before, pos_land,
               queue: bool = True):
        """The compiled policy over one batch (arrays of the kernel's types: float64, int64 for the
        seq and in_before); the used rows are queued, or (``queue`` False: one live step) returned
        as (rows, inputs, ptr, ref). Counts are added in order of first occurrence."""
        K, M = len(pos_t), len(ins)
        if K:
            rows, row_of, ptr = np.empty((K, L.POS_COLS)), np.empty(K, np.int64), np.empty(K + 1, np.int64)
            out_in = np.empty((int(self._st[RP.S_PEND]) + M, L.IN_COLS))
        else:  # inputs only: nothing is written but the state
            rows, row_of, ptr, out_in = _NO_ROWS, _EMPTY_SEQ, _PTR0, _NO_INPUTS
        counts, first = self._counts
        n_rows, n_in = RP.admit(self._st, self._pend, pos_t, pos_ned, pos_src, pos_reset, pos_land, pos_seq, ins,
                                in_seq, in_before, self.reboot_back_s, self.reboot_confirm, self.attitude_stale_s,
                                counts, first, rows, out_in, row_of, ptr)
        nz = np.flatnonzero(counts)
        if len(nz):
            self._tally([(int(first[c]), _count_name(int(c)), int(counts[c])) for c in nz])
        if not n_rows:
            return None
        out = (rows[:n_rows], out_in[:n_in], ptr[:n_rows + 1], pos_ref[row_of[:n_rows]])
        if not queue:
            return out
        self._queue.append(out)
        self._queued += n_rows
        return None

    def _tally(self, items: list[tuple[int, str, int]]) -> None:
        for _, name, n in sorted(items, key=lambda it: it[0]):
            self.counts[name] += n

    def _step(self, out, s: PositionSample, prev_t: float | None) -> EstimateColumns:
        """Live: one used position through the observer now."""
        rows, ins, ptr, ref = out
        o, flags, W = self._observe(rows, ins, ptr)
        paper_v = paper_w = None
        if self.paper is not None:
            v, w = self._paper_step(s.t_s - prev_t if prev_t is not None else 0.5 * self.flight_config.gap_s, s)
            paper_v = np.full((1, 3), np.nan) if v is None else np.array(v, dtype=float).reshape(1, 3)
            paper_w = np.full((1, PAPER_WEIGHTS), np.nan) if w is None else np.array(w, dtype=float).reshape(1, -1)
        return self._columns(rows, o, flags, W, ref, paper_v, paper_w)

    def flush(self) -> EstimateColumns | None:
        """Deferred mode: step the queued positions in one call; their estimates as columns."""
        if not self._queue:
            return None
        q, self._queue, self._queued = self._queue, [], 0
        rows = np.concatenate([x[0] for x in q])
        ins = np.concatenate([x[1] for x in q])
        base = np.cumsum([0] + [len(x[1]) for x in q[:-1]])
        ptr = np.concatenate([[0]] + [x[2][1:] + b for x, b in zip(q, base)])
        ref = np.concatenate([x[3] for x in q])
        out, flags, W = self._observe(rows, ins, ptr)
        return self._columns(rows, out, flags, W, ref)

    def _observe(self, rows, ins, ptr):
        """The observer over position rows (with their input rows), and the change detector over its
        output: where a change is decided (row k) the observer relearns its gain before row k + 1, as
        one call per position does live; a batch is run again from its start up to k for that."""
        many = len(rows) > 1
        if many:
            snap, dstate, nev = self.observer.snapshot(), self.detector.state(), len(self.detector.events)
        out, flags, W = self.observer.run(rows, ins, ptr)
        timeout = self.flight_config.thrust_timeout_s
        found = self.detector.feed(rows, ins, ptr, out, flags, W, timeout, first=True)
        if not found:
            return out, flags, W
        k = found[0].row
        if k < len(rows) - 1:  # the rows after it must see the relearnt gain: again up to k
            self.observer.restore(snap)
            self.detector.set_state(dstate)
            del self.detector.events[nev:]
            head = slice(0, k + 1)
            out, flags, W = self.observer.run(rows[head], ins[:ptr[k + 1]], ptr[:k + 2])
            found = self.detector.feed(rows[head], ins[:ptr[k + 1]], ptr[:k + 2], out, flags, W, timeout, first=True)
        e = found[0]
        self.observer.relearn_gain(e.new)
        self.changes.append(e)
        self.counts["airframe change"] += 1
        if k == len(rows) - 1:
            return out, flags, W
        o2, f2, W2 = self._observe(rows[k + 1:], ins[ptr[k + 1]:], ptr[k + 1:] - ptr[k + 1])
        return np.concatenate([out, o2]), np.concatenate([flags, f2]), np.concatenate([W, W2])

    def _columns(self, rows, out, flags, W, ref, paper_v=None, paper_w=None) -> EstimateColumns:
        """The one output of both modes; restarts the observer made itself (not at a start or a
        reset the policy asked for) are counted as gaps."""
        gaps = int((flags[:, L.F_RESTARTED] & (rows[:, L.P_RESTART] == 0.0)).sum())
        if gaps:
            self.counts["restart: gap"] += gaps
        denied = self.observer.counters.ground_denied - self.counts[GROUND_DENIED]
        if denied > 0:  # the link said landed, disarmed or idle while the track moved: a glitch
            self.counts[GROUND_DENIED] += denied
        return EstimateColumns.from_observer(rows, out, flags, W, ref, paper_v, paper_w)

    @property
    def queued(self) -> int:
        """Deferred mode: positions waiting for flush()."""
        return self._queued

    def _paper_step(self, dt: float, s: PositionSample):
        """The literal observer beside the flight one; restarted whenever it goes non-finite."""
        paper = self.paper
        assert paper is not None  # called only beside a paper observer
        try:
            v = paper.step(dt, s.pos_ned).vel_ned[0]
        except ValueError:
            return None, None
        W = paper.weights[0]
        if not (np.isfinite(v).all() and np.isfinite(W).all()):
            self.counts["paper observer diverged (restarted)"] += 1
            self.paper = paper = PaperQuadcopter()
            v = paper.step(dt, s.pos_ned).vel_ned[0]
            W = paper.weights[0]
        return v, W


_ZERO = np.zeros(1, np.int64)
_EMPTY_SEQ = np.zeros(0, np.int64)
_NO_T = np.zeros(0)
_NO_POS = np.zeros((0, 3))
_NO_LAND = np.zeros((0, 2))
_NO_INPUTS = np.zeros((0, L.IN_COLS))
_NO_ROWS = np.zeros((0, L.POS_COLS))
_PTR0 = np.zeros(1, np.int64)
_NAN3 = np.full((1, 3), np.nan)


def _tri(v) -> float:
    return -1.0 if v is None else float(bool(v))


def _count_name(code: int) -> str:
    if code < RP.C_INPUT:
        return RP.COUNT_NAMES[code]
    kind, err = divmod(code - RP.C_INPUT, 8)
    return f"skipped: {'attitude' if kind == 0 else 'thrust'} rejected by the observer ({OBSERVER_ERRORS[err]})"


_LOADED = False


def warm_up() -> None:
    """Load (or on a fresh checkout compile) the policy's kernel before the first sample (an
    Estimator does it when it is made)."""
    global _LOADED
    st, pend = RP.new_state()
    z = np.zeros(0, np.int64)
    RP.admit(st, pend, _NO_T, _NO_POS, _NO_T, _NO_T, _NO_LAND, z, _NO_INPUTS, z, z, 1.0, 3, 0.5,
             np.zeros(RP.N_COUNTS, np.int64), np.zeros(RP.N_COUNTS, np.int64), _NO_ROWS, _NO_INPUTS, z, _PTR0)
    _LOADED = True
