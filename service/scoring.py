"""Scores of estimates against a reference or the truth, weight convergence, and where a
baseline beside the observer restarts (pure).

**Data breaks** (``data_breaks``): a baseline run beside the flight observer (the finite
difference, the constant-velocity Kalman filter, Savitzky-Golay, the paper's observer, in
``scripts/bench real``, ``pi-observer replay`` and the live run's report) restarts only where the
data itself breaks, for reasons that do not depend on any estimator:

- the first sample;
- the autopilot clock not moving forward: a reboot (service/epochs.py: back by more than
  ``reboot_back_s``; estimates hold no late packet, so any step back or repeat is a reboot or a
  reset, and no filter steps a dt <= 0);
- the position source changing, or its estimator's reset counter (ODOMETRY.reset_counter): a new
  frame (``PositionTrack`` gives each estimate the label of the position it came from);
- a gap over ``BREAK_GAP_S`` (10 s) without a position: no causal filter carries a track over it.

Never where the observer restarts for its own reasons (its ``gap_s``: 1 s by default): on a 1 Hz
link that is 40 % of the intervals, and a fresh baseline outputs exactly 0 there.
"""

from __future__ import annotations

import itertools
from collections.abc import Hashable, Iterable
from typing import Generic, TypeVar

import numpy as np
from numba import njit

from .epochs import DUPLICATE, OUT_OF_ORDER, REBOOT, REBOOT_BACK_S, REBOOT_CONFIRM, STALE, classify
from .estimates import EstimateColumns, TruthColumns
from .studies.paper_studies import settle_time

BREAK_GAP_S = 10.0  # s without a position after which every baseline restarts (a fixed bench constant)


def data_breaks(t_s: np.ndarray, source: np.ndarray | None = None, gap_s: float = BREAK_GAP_S) -> np.ndarray:
    """Where a baseline restarts, (K,) bool over a time-ordered stream of estimates (module
    docstring): the first, wherever the clock does not move forward or jumps by more than
    ``gap_s``, and wherever ``source`` (one label per estimate, optional) changes."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    out = np.zeros(len(t), dtype=bool)
    if len(t) == 0:
        return out
    out[0] = True
    dt = np.diff(t)
    out[1:] |= ~(dt > 0.0) | (dt > gap_s)
    if source is not None:
        s = np.asarray(source).reshape(-1)
        out[1:] |= s[1:] != s[:-1]
    return out


def data_break(last_t: float | None, t: float, last_source: Hashable = None, source: Hashable = None,
               gap_s: float = BREAK_GAP_S) -> bool:
    """``data_breaks`` for one estimate of a live stream, against the one before (None: none yet)."""
    return last_t is None or not t > last_t or t - last_t > gap_s or source != last_source


def clock_epochs(t_s: np.ndarray, back_s: float = REBOOT_BACK_S, confirm: int = REBOOT_CONFIRM) -> np.ndarray:
    """The clock epoch (0 first) of every sample of a raw stream (positions, truth: late and stale
    packets included) by service/epochs.py's reboot rule, as the Estimator applies it: the far-back
    samples that confirm a reboot start the new epoch; a stale burst that confirms none is -1."""
    verdict, ep = classify(np.asarray(t_s, dtype=float), back_s, confirm)
    out = ep.copy()
    for r in np.flatnonzero(verdict == REBOOT):
        j = r - 1
        while j >= 0 and verdict[j] in (STALE, DUPLICATE, OUT_OF_ORDER):
            if verdict[j] == STALE:
                out[j] = ep[r]
            j -= 1
    out[(verdict == STALE) & (out == ep)] = -1
    return out


@njit(cache=True)
def _match(est_t, pos_t, out):
    j = 0
    P = pos_t.shape[0]
    for k in range(est_t.shape[0]):
        i = j
        while i < P and pos_t[i] != est_t[k]:
            i += 1
        if i < P:
            out[k] = i
            j = i + 1
        else:
            out[k] = -1


class PositionTrack:
    """Every position fed to the Estimator, in feed order: its time and a label of its source and
    reset counter, to tell each estimate which position (and frame) it came from."""

    def __init__(self) -> None:
        self._codes: dict[str, int] = {}
        self._t: list[np.ndarray] = []
        self._label: list[np.ndarray] = []

    def _code(self, name: str) -> int:
        return self._codes.setdefault(name, len(self._codes))

    def add(self, t_s: float, source: str, reset_counter: int | None = None) -> None:
        """One position (a PositionSample's fields)."""
        self.add_columns(np.array([t_s], dtype=float), np.zeros(1, dtype=np.int64),
                         np.array([-1 if reset_counter is None else reset_counter], dtype=np.int64), (source,))

    def add_columns(self, t_s: np.ndarray, source: np.ndarray, reset: np.ndarray, names: Iterable[str]) -> None:
        """A batch (SampleColumns.pos_t, pos_source indexing ``names``, pos_reset with -1: none)."""
        if len(t_s) == 0:
            return
        codes = np.array([self._code(n) for n in names] or [0], dtype=np.int64)
        self._t.append(np.asarray(t_s, dtype=float).copy())
        self._label.append(codes[np.asarray(source, dtype=np.int64)] * 1024 + (np.asarray(reset, dtype=np.int64) + 1))

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self._t) > 1:
            self._t, self._label = [np.concatenate(self._t)], [np.concatenate(self._label)]
        if not self._t:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        return self._t[0], self._label[0]

    def __len__(self) -> int:
        return int(sum(len(t) for t in self._t))

    def index_of(self, est_t: np.ndarray) -> np.ndarray:
        """Per estimate (in output order), the index of the position it came from (-1: none):
        the next position in feed order with the same time (skipped positions are passed over)."""
        pos_t, _ = self._arrays()
        out = np.empty(len(est_t), dtype=np.int64)
        _match(np.ascontiguousarray(est_t, dtype=float), pos_t, out)
        return out

    def labels_at(self, est_t: np.ndarray) -> np.ndarray:
        """Per estimate, the label of its position's source and reset counter (one without a
        position keeps the label before it)."""
        _, lab = self._arrays()
        idx = self.index_of(est_t)
        if not (idx >= 0).any():
            return np.full(len(idx), -1, dtype=np.int64)
        last = np.maximum.accumulate(np.where(idx >= 0, np.arange(len(idx)), -1))  # the latest matched estimate
        return np.where(last >= 0, lab[idx[np.maximum(last, 0)]], -1)


def baseline_breaks(t_s: np.ndarray, track: PositionTrack | None = None) -> np.ndarray:
    """``data_breaks`` of estimates, with the source labels of ``track`` where it is known."""
    return data_breaks(t_s, None if track is None or len(track) == 0 else track.labels_at(t_s))


def truth_at(t_s: np.ndarray, truth_t: np.ndarray, truth_vel: np.ndarray, max_gap_s: float = 0.25) -> np.ndarray:
    """Truth velocity linearly interpolated at times t_s (K, 3); NaN where no truth brackets t
    within ``max_gap_s`` (outside the truth's span, or across a hole in it)."""
    out = np.full((len(t_s), 3), np.nan)
    if len(truth_t) < 2 or len(t_s) == 0:
        return out
    order = np.argsort(truth_t, kind="stable")
    tt, tv = truth_t[order], truth_vel[order]
    j = np.searchsorted(tt, t_s)
    ok = (j > 0) & (j < len(tt))
    jj = np.clip(j, 1, len(tt) - 1)
    ok &= (tt[jj] - tt[jj - 1]) <= max_gap_s
    for i in range(3):
        out[ok, i] = np.interp(t_s[ok], tt, tv[:, i])
    return out


def rmse(est: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """3-axis RMSE sqrt(mean |est - ref|^2) over rows where both are finite; None if there are none."""
    ok = np.isfinite(est).all(axis=1) & np.isfinite(ref).all(axis=1)
    if mask is not None:
        ok &= mask
    if not ok.any():
        return None
    return float(np.sqrt(np.mean(np.sum((est[ok] - ref[ok]) ** 2, axis=1))))


def converge_time(cols: EstimateColumns, window_s: float = 10.0, tol: float = 0.01) -> float | None:
    """Seconds from the first estimate until W's relative change over every window stays below tol."""
    return converge_time_of(cols.t_s, cols.weights, window_s, tol)


def converge_time_of(t_s: np.ndarray, W: np.ndarray, window_s: float = 10.0, tol: float = 0.01) -> float | None:
    """``converge_time`` of times (K,) and weights (K, n)."""
    t_s = np.asarray(t_s, dtype=float)
    if len(t_s) < 3 or t_s[-1] - t_s[0] <= window_s:
        return None
    return settle_time(t_s - t_s[0], np.asarray(W, dtype=float), window_s=window_s, tol=tol)


def physical_weights(W: np.ndarray, gravity: float = 9.81) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The flight weights (K, 6) as what they are: hover thrust gravity / gain (K,), drag per
    axis n, e, d in 1/s (K, 3), bias n, e in m/s^2 (K, 2) (observer.flight.WEIGHT_NAMES order)."""
    W = np.atleast_2d(np.asarray(W, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        hover = gravity / W[:, 0]
    return hover, W[:, 1:4], W[:, 4:6]


def relative_change(t_s: np.ndarray, W: np.ndarray, window_s: float = 10.0) -> np.ndarray:
    """|W(t) - W(t - window_s)| / |W(t)| per row (K,), NaN within the first window; the figure
    ``converge_time`` thresholds (t_s sorted: one clock epoch)."""
    t_s, W = np.asarray(t_s, dtype=float), np.atleast_2d(np.asarray(W, dtype=float))
    out = np.full(len(t_s), np.nan)
    j = np.searchsorted(t_s, t_s - window_s, side="right") - 1
    ok = j >= 0
    if ok.any():
        k = np.flatnonzero(ok)
        diff = np.linalg.norm(W[k] - W[j[k]], axis=1)
        out[k] = diff / np.maximum(np.linalg.norm(W[k], axis=1), 1e-12)
    return out


def scored(cols: EstimateColumns, truth: TruthColumns) -> np.ndarray:
    """The truth velocity interpolated at the estimates' times (K, 3), NaN where none brackets them."""
    return truth_at(cols.t_s, truth.t_s, truth.vel_ned)


def split_epochs(cols, back_s: float = 1.0) -> list:
    """Columns (EstimateColumns, TruthColumns) split where time goes back by more than back_s (a reboot)."""
    cuts = (np.flatnonzero(np.diff(cols.t_s) < -back_s) + 1).tolist()
    bounds = [0, *cuts, len(cols.t_s)]
    return [cols.take(slice(a, b)) for a, b in itertools.pairwise(bounds)]


_Payload = TypeVar("_Payload")


class TruthMatcher(Generic[_Payload]):
    """Live pairing of rows (estimates) with the truth interpolated at their time, within one
    clock epoch, never waiting on truth that may never come.

    Rows and truth samples each carry the autopilot clock; a step back by more than ``back_s``
    is a reboot and starts a new epoch (the stream that steps second joins the epoch the first
    one opened; a stream that was silent joins the current one). A row is released, with the
    truth of its own epoch interpolated (``truth_at``; NaN where none brackets it):

    - when truth at or after its time has arrived in its epoch;
    - when its epoch has seen ``hold_s`` more of autopilot time, or has ended (a reboot);
    - when it has waited ``wall_hold_s`` of the receiver's clock (truth may never come).
    """

    MAX_TRUTH = 4096  # truth samples kept per epoch at most (~80 s at 50 Hz)

    def __init__(self, hold_s: float = 0.5, wall_hold_s: float = 0.5, back_s: float = 1.0, max_gap_s: float = 0.25):
        self.hold_s, self.wall_hold_s, self.back_s, self.max_gap_s = hold_s, wall_hold_s, back_s, max_gap_s
        self.epoch = 0  # the newest epoch either stream opened
        self._row_epoch = self._truth_epoch = 0
        self._row_last: float | None = None
        self._truth_last: float | None = None
        self._pending: list[tuple[int, float, float, _Payload]] = []  # (epoch, t, wall arrival, payload)
        self._truth: dict[int, tuple[list[float], list[np.ndarray]]] = {}
        self._latest: dict[int, float] = {}  # latest autopilot time seen per epoch

    def _epoch_of(self, t: float, last: float | None, current: int) -> int:
        if last is None:
            return self.epoch if current < self.epoch else current
        if t < last - self.back_s:
            if current < self.epoch:  # the other stream already opened the new epoch
                return self.epoch
            self.epoch += 1
            return self.epoch
        return current

    def add_row(self, t: float, payload: _Payload, now: float) -> None:
        """Queue one row (``now``: the receiver's monotonic clock)."""
        self._row_epoch = e = self._epoch_of(t, self._row_last, self._row_epoch)
        self._row_last = t
        self._pending.append((e, float(t), now, payload))
        self._latest[e] = max(self._latest.get(e, -np.inf), t)

    def add_truth(self, t: float, vel, now: float) -> None:
        """Keep one truth sample for the rows of its epoch."""
        self._truth_epoch = e = self._epoch_of(t, self._truth_last, self._truth_epoch)
        self._truth_last = t
        tt, tv = self._truth.setdefault(e, ([], []))
        tt.append(float(t))
        tv.append(np.asarray(vel, dtype=float))
        self._latest[e] = max(self._latest.get(e, -np.inf), t)

    @property
    def pending(self) -> int:
        """Rows held now."""
        return len(self._pending)

    def release(self, now: float, everything: bool = False) -> list[tuple[float, _Payload, np.ndarray]]:
        """(t, payload, truth velocity (3,)) of every row that need wait no longer, in arrival order."""
        out_idx = []
        for k, (e, t, wall, _) in enumerate(self._pending):
            tt = self._truth.get(e, ((), ()))[0]
            if (everything or e < self.epoch or (tt and tt[-1] >= t) or self._latest.get(e, -np.inf) - t >= self.hold_s
                    or now - wall >= self.wall_hold_s):
                out_idx.append(k)
            else:
                break  # rows are released in order
        if not out_idx:
            return []
        done, self._pending = self._pending[:len(out_idx)], self._pending[len(out_idx):]
        out: list[tuple[float, _Payload, np.ndarray]] = []
        for e in dict.fromkeys(r[0] for r in done):
            rows = [r for r in done if r[0] == e]
            tt, tv = self._truth.get(e, ([], []))
            true = truth_at(np.array([r[1] for r in rows]), np.array(tt, dtype=float),
                            np.array(tv, dtype=float).reshape(-1, 3), self.max_gap_s)
            out.extend((r[1], r[3], true[i]) for i, r in enumerate(rows))
        self._prune()
        return out

    def _prune(self) -> None:
        """Forget truth no pending row can need (other epochs; older than the oldest row but one)."""
        keep_from: dict[int, float] = {}
        for e, t, _, _ in self._pending:
            keep_from.setdefault(e, t)
        for e in list(self._truth):
            if e not in keep_from and e != self._truth_epoch and e != self._row_epoch:
                del self._truth[e]
                continue
            tt, tv = self._truth[e]
            oldest = keep_from.get(e, self._row_last if self._row_last is not None else -np.inf)
            cut = max(0, int(np.searchsorted(np.array(tt), oldest)) - 1)
            cut = max(cut if cut > 64 else 0, len(tt) - self.MAX_TRUTH)  # bounded while no rows come
            if cut > 0:
                del tt[:cut], tv[:cut]
        for e in list(self._latest):
            if e not in keep_from and e not in (self._truth_epoch, self._row_epoch, self.epoch):
                del self._latest[e]
