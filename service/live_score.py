"""The live run's accuracy, scored as ``pi-observer replay`` scores a log (the same report).

A sink: it keeps what arrived (a list append per write, off the latency path) and, every
``tick``, pairs the rows with the truth of their own clock epoch (``scoring.TruthMatcher``),
steps the constant-velocity Kalman filter baseline replay uses (``KF_CV_Q``, r = the observer's
position noise, restarted only where the data breaks: ``scoring.data_break`` on the estimates'
times, the first one, the clock not moving forward (a reboot), a gap over ``BREAK_GAP_S``; never
at the observer's own restarts; the estimates carry no position source, so a source change on a
live link is not seen here) and adds squared errors to running sums: the RMSE of all rows with
the same formula as ``scoring.rmse``, in bounded memory. Weights are kept every
``WEIGHT_EVERY_S`` of autopilot time (24 h at most) for the convergence time.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from .estimates import EstimateColumns, TruthColumns
from .observer.baselines import ConstantVelocityKF
from .scoring import TruthMatcher, converge_time_of, data_break
from .sinks.base import SinkBase

WEIGHT_EVERY_S = 0.5
WEIGHT_KEEP = int(24 * 3600 / WEIGHT_EVERY_S)
_Row = tuple[np.ndarray, np.ndarray, np.ndarray]  # (estimate, autopilot reference, CV-KF velocity) of a held row


class _Sse:
    """Running sum of squared 3-axis errors over rows where both sides are finite."""

    def __init__(self) -> None:
        self.sse, self.n = 0.0, 0

    def add(self, est: np.ndarray, ref: np.ndarray | None) -> None:
        if ref is None or not (np.isfinite(est).all() and np.isfinite(ref).all()):
            return
        self.sse += float(np.sum((est - ref) ** 2))
        self.n += 1

    @property
    def rmse(self) -> float | None:
        return float(np.sqrt(self.sse / self.n)) if self.n else None


class LiveScore(SinkBase):
    """Scores the live estimates against the autopilot's velocity and the truth when present."""

    def __init__(self, position_noise_m: float = 0.05, back_s: float = 1.0, label: str = "live"):
        from .replay.run import KF_CV_Q

        super().__init__()
        self.label = label
        self.q, self.r = KF_CV_Q, position_noise_m
        self.back_s = back_s
        self._match: TruthMatcher[_Row] = TruthMatcher(hold_s=0.5, wall_hold_s=2.0, back_s=back_s)
        self._new: list[EstimateColumns | TruthColumns] = []
        self._queued = 0  # rows in _new
        self._kf: ConstantVelocityKF | None = None
        self._kf_t: float | None = None
        self.obs_log, self.kf_log, self.obs_truth, self.kf_truth = _Sse(), _Sse(), _Sse(), _Sse()
        self.truth_samples = 0
        self.estimates = 0
        self._epochs: list[list[float]] = []  # [first, last] autopilot time per clock epoch
        self._run_t = 0.0  # the autopilot clock, continued across reboots (for the convergence time)
        self._weights: deque[tuple[float, np.ndarray]] = deque(maxlen=WEIGHT_KEEP)
        self.longest_gap_s: float | None = None

    # -- the Sink protocol --
    def write(self, cols: EstimateColumns, wall_s: float | None = None) -> None:
        self._new.append(cols)
        self._queued += len(cols)
        if self._queued >= 256:
            self.tick()

    def truth(self, truth: TruthColumns, wall_s: float | None = None) -> None:
        self._new.append(truth)

    def tick(self, now: float | None = None) -> None:
        """Take in what arrived; score the rows that need wait no longer for truth."""
        now = time.monotonic() if now is None else now
        new, self._new, self._queued = self._new, [], 0
        for item in new:
            if isinstance(item, TruthColumns):
                self.truth_samples += len(item)
                for k in range(len(item)):
                    self._match.add_truth(item.t_s[k], item.vel_ned[k], now)
                continue
            for k in range(len(item)):
                self._row(item.t_s[k], item.vel_ned[k], item.ref_vel_ned[k], item.meas_pos_ned[k], item.weights[k],
                          now)
        self._score(self._match.release(now))

    def close(self) -> None:
        self.tick()
        self._score(self._match.release(time.monotonic(), everything=True))

    # -- inside --
    def _row(self, t, vel, ref, pos, W, now) -> None:
        self.estimates += 1
        ep = self._epochs
        if not ep or t < ep[-1][1] - self.back_s:
            if ep:
                self._run_t += 1.0  # a reboot: the continued clock just steps on
            ep.append([t, t])
        else:
            gap = t - ep[-1][1]
            self.longest_gap_s = gap if self.longest_gap_s is None else max(self.longest_gap_s, gap)
            self._run_t += max(gap, 0.0)
            ep[-1][1] = t
        if self._kf is None or self._kf_t is None or data_break(self._kf_t, t):
            self._kf, dt = ConstantVelocityKF(self.q, self.r), 1.0  # as cv_kf_velocities: a fresh filter
        else:
            dt = t - self._kf_t
        try:
            kfv = self._kf.step(dt, pos).vel_ned[0]
        except ValueError:
            kfv = np.full(3, np.nan)
        self._kf_t = t
        if not self._weights or self._run_t - self._weights[-1][0] >= WEIGHT_EVERY_S:
            self._weights.append((self._run_t, np.array(W, dtype=float)))
        self._match.add_row(t, (vel, ref, kfv), now)

    def _score(self, released) -> None:
        for _, (vel, ref, kfv), true in released:
            self.obs_log.add(vel, ref)
            self.kf_log.add(kfv, ref)
            self.obs_truth.add(vel, true)
            self.kf_truth.add(kfv, true)

    def report(self, estimator=None, source: str | None = None):
        """A replay FileReport of the run (``estimator``: the daemon's, for counts)."""
        from .replay.run import FileReport

        rep = FileReport(path=source or self.label, format="live")
        rep.duration_s = float(sum(b - a for a, b in self._epochs)) if self._epochs else None
        rep.longest_gap_s = self.longest_gap_s
        rep.rmse_vs_log_mps, rep.kf_cv_rmse_vs_log_mps = self.obs_log.rmse, self.kf_log.rmse
        rep.rmse_vs_truth_mps, rep.kf_cv_rmse_vs_truth_mps = self.obs_truth.rmse, self.kf_truth.rmse
        rep.truth_source = f"on the link ({vars(self).get('truth_name') or 'truth'})" if self.truth_samples else None
        if self._weights:
            t = np.array([w[0] for w in self._weights])
            rep.converge_s = converge_time_of(t, np.array([w[1] for w in self._weights]))
        rep.samples_used = self.estimates
        if estimator is not None:
            counts = estimator.counts
            rep.skipped = {k: v for k, v in counts.items() if k.startswith("skipped")}
            rep.noted = {k: v for k, v in counts.items() if k == "attitude stale"}
            rep.resets = {k: v for k, v in counts.items() if k.startswith("reset")}
            rep.gaps = int(counts["restart: gap"])
            rep.gated = int(estimator.observer.counters.gated)
        return rep
