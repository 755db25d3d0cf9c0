"""Scores of estimates against a reference or the truth, and weight convergence (pure)."""

from __future__ import annotations

import numpy as np

from .estimator import EstimateColumns
from .studies.paper_studies import settle_time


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
    if len(cols.t_s) < 3 or cols.t_s[-1] - cols.t_s[0] <= window_s:
        return None
    t0 = cols.t_s[0]
    ts = settle_time(cols.t_s - t0, cols.weights, window_s=window_s, tol=tol)
    return ts


def scored(estimates: list, truths: list) -> tuple[EstimateColumns, np.ndarray]:
    """Estimates (a list) as columns, and the truth samples' velocity interpolated at their times."""
    cols = EstimateColumns.from_estimates(estimates)
    tt = np.array([g.t_s for g in truths], dtype=float)
    tv = np.array([g.vel_ned for g in truths], dtype=float).reshape(-1, 3)
    return cols, truth_at(cols.t_s, tt, tv)


def split_epochs(items: list, back_s: float = 1.0) -> list[list]:
    """Split a time-ordered stream where time goes back by more than back_s (a reboot)."""
    out, last = [[]], None
    for it in items:
        if last is not None and it.t_s < last - back_s:
            out.append([])
        out[-1].append(it)
        last = it.t_s
    return out
