"""Estimates as CSV, one row per estimate, with the autopilot reference and interpolated truth.

Columns (``CSV_COLUMNS``, the same as the replay's --csv): time_s (autopilot clock), vn/ve/vd_mps
(the estimate), ref_vn/ve/vd_mps (the autopilot EKF, empty where absent), true_vn/ve/vd_mps
(simulator truth interpolated at time_s with ``scoring.truth_at``, empty where absent), w_norm.
Live, a row waits until a truth sample at or after its time arrives or ``hold_s`` of autopilot
time passed, so it can be interpolated; ``write_csv`` writes a whole run and gives the same text.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path

import numpy as np

from ..estimator import Estimate, EstimateColumns
from ..samples import GroundTruth
from .base import count_failure
from ..scoring import truth_at

log = logging.getLogger(__name__)

CSV_COLUMNS = ("time_s", "vn_mps", "ve_mps", "vd_mps", "ref_vn_mps", "ref_ve_mps", "ref_vd_mps",
               "true_vn_mps", "true_ve_mps", "true_vd_mps", "w_norm")
HEADER = ",".join(CSV_COLUMNS) + "\n"


def _num(x: float) -> str:
    """A finite number to 9 significant digits; NaN or inf -> empty cell."""
    return format(float(x), ".9g") if np.isfinite(x) else ""


def format_row(t_s: float, vel: np.ndarray, ref: np.ndarray, true: np.ndarray, w_norm: float) -> str:
    """One CSV line (with newline); NaN entries of ref/true become empty cells."""
    cells = [format(float(t_s), ".6f")] + [_num(v) for v in (*vel, *ref, *true)] + [_num(w_norm)]
    return ",".join(cells) + "\n"


def write_csv(path: str | Path, cols: EstimateColumns, truth_t, truth_vel) -> int:
    """Write a whole run (columns + truth arrays, may be empty) in one go; returns the row count."""
    truth_t = np.asarray(truth_t, dtype=float).reshape(-1)
    truth_vel = np.asarray(truth_vel, dtype=float).reshape(-1, 3)
    true = truth_at(cols.t_s, truth_t, truth_vel)
    w_norm = cols.w_norm
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(HEADER)
        f.writelines(format_row(cols.t_s[k], cols.vel_ned[k], cols.ref_vel_ned[k], true[k], w_norm[k])
                     for k in range(len(cols.t_s)))
    return len(cols.t_s)


class CsvSink:
    """Live CSV writer: rows held up to ``hold_s`` of autopilot time for truth, flushed every
    ``flush_s`` of wall time and on close. I/O errors are logged once, counted, rows dropped."""

    def __init__(self, path: str | Path, hold_s: float = 0.5, flush_s: float = 1.0):
        self.path = Path(path)
        self.hold_s = hold_s
        self.flush_s = flush_s
        self.errors: Counter[str] = Counter()
        self.rows = 0
        self._pending: list[tuple[float, np.ndarray, np.ndarray, float]] = []
        self._truth_t: list[float] = []
        self._truth_v: list[np.ndarray] = []
        self._latest = -np.inf  # latest autopilot time seen (estimates and truth)
        self._last_row_t = -np.inf  # time of the last row written (later rows need truth from here on)
        self._last_flush = time.monotonic()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", encoding="utf-8", newline="")  # a bad path fails at startup
        self._write(HEADER)

    def estimate(self, est: Estimate, wall_s: float) -> None:
        """Queue the row; write those whose truth is complete or that waited hold_s."""
        ref = np.full(3, np.nan) if est.ref_vel_ned is None else np.asarray(est.ref_vel_ned, dtype=float)
        self._pending.append((est.t_s, np.asarray(est.vel_ned, dtype=float), ref, est.w_norm))
        self._latest = max(self._latest, est.t_s)
        self._release()

    def truth(self, gt: GroundTruth) -> None:
        """Keep the truth sample for interpolation; release the rows it completes."""
        self._truth_t.append(float(gt.t_s))
        self._truth_v.append(np.asarray(gt.vel_ned, dtype=float))
        self._latest = max(self._latest, gt.t_s)
        self._release()

    def event(self, text: str, level: str = "info", t_s: float | None = None) -> None:
        """CSV has no event column (see JsonlSink)."""

    def _release(self, everything: bool = False) -> None:
        last_truth = self._truth_t[-1] if self._truth_t else -np.inf
        n = 0
        for t, *_ in self._pending:
            if not (everything or t <= last_truth or self._latest - t >= self.hold_s):
                break
            n += 1
        if n:
            out, self._pending = self._pending[:n], self._pending[n:]
            tt = np.array(self._truth_t)
            tv = np.array(self._truth_v).reshape(-1, 3)
            true = truth_at(np.array([r[0] for r in out]), tt, tv)
            self._write("".join(format_row(t, v, ref, true[k], wn) for k, (t, v, ref, wn) in enumerate(out)))
            self.rows += n
            self._last_row_t = out[-1][0]
            self._prune()
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._flush()

    def _prune(self) -> None:
        """Drop truth older than what the pending rows (and a bracket before them) can need."""
        oldest = self._pending[0][0] if self._pending else self._last_row_t
        keep = next((i for i, t in enumerate(self._truth_t) if t >= oldest), len(self._truth_t))
        keep = max(0, keep - 1)  # the sample just before: the left end of the bracket
        if keep > 64:
            del self._truth_t[:keep], self._truth_v[:keep]

    def _write(self, text: str) -> None:
        if self._f is None:
            return
        try:
            self._f.write(text)
        except (OSError, ValueError) as exc:
            self._fail("write", exc)

    def _flush(self) -> None:
        self._last_flush = time.monotonic()
        if self._f is None:
            return
        try:
            self._f.flush()
        except (OSError, ValueError) as exc:
            self._fail("flush", exc)

    def close(self) -> None:
        """Write every held row (truth empty where none brackets it), flush, close; safe twice."""
        if self._f is None:
            return
        self._release(everything=True)
        self._flush()
        try:
            self._f.close()
        except OSError as exc:
            self._fail("close", exc)
        self._f = None

    def _fail(self, kind: str, exc: BaseException) -> None:
        count_failure(self.errors, kind, "csv", self.path, exc, log)
