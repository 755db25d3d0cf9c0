"""`pi-observer run` ends with replay's accuracy report: LiveScore's figures are replay's scoring
of the same estimates (scoring.rmse, the constant-velocity KF baseline restarted only where the data
breaks, converge_time)."""

from __future__ import annotations

import numpy as np
import pytest

from service.estimates import EstimateColumns, TruthColumns
from service.live_score import LiveScore
from service.observer.cv_kf_offline import cv_kf_velocities
from service.replay.report import format_file
from service.replay.run import KF_CV_Q, truth_matrix
from service.scoring import converge_time, rmse


def _one(t: float, v, pos, W, ref, restarted: bool = False) -> EstimateColumns:
    """One estimate (K = 1), as the live Estimator gives it."""
    z = np.zeros((1, 3))
    row = lambda a, w: np.reshape(a, (1, w))
    return EstimateColumns(t_s=np.array([t]), vel_ned=row(v, 3), pos_ned=z, meas_pos_ned=row(pos, 3), weights=row(W, 6),
                           residual=z, innovation=z, ref_vel_ned=row(ref, 3), restarted=np.array([restarted]),
                           physics_prob=z, noise_std=z, phase=np.ones(1, dtype=np.int64))


def _run(seed: int = 0):
    """Estimates and truth of two boots (lists of lists: one per boot)."""
    rng = np.random.default_rng(seed)
    ests, truths = [], []
    for _epoch, (t0, n) in enumerate(((5.0, 900), (0.4, 600))):  # a reboot between the two
        ests.append([])
        truths.append([])
        for k in range(n):
            t = t0 + 0.033 * k
            v = np.array([np.sin(t), np.cos(t), 0.1]) + 0.05 * rng.normal(size=3)
            W = np.array([19.6, -0.3, -0.3, -0.3, 0.1, 0.0]) + np.exp(-t / 4) * rng.normal(size=6) * 0.01
            ref = np.full(3, np.nan) if k % 9 == 4 else v + 0.1 * rng.normal(size=3)
            ests[-1].append(_one(t, v, np.array([np.sin(t), t, 0.0]), W, ref, restarted=k == 0))
        for k in range(int(n * 0.033 / 0.02)):
            t = t0 + 0.02 * k
            truths[-1].append(TruthColumns.from_arrays([t], [[np.sin(t), np.cos(t), 0.1]]))
    return ests, truths


def test_live_score_equals_replay_scoring():
    boots, boot_truths = _run()
    score = LiveScore(position_noise_m=0.05, back_s=1.0)
    for ests, truths in zip(boots, boot_truths):
        j = 0
        for e in ests:  # interleaved as the link delivers them
            while j < len(truths) and truths[j].t_s[0] <= e.t_s[0] + 0.03:
                score.truth(truths[j])
                j += 1
            score.write(e, 0.0)
        for g in truths[j:]:
            score.truth(g)
    score.close()
    ests = [e for b in boots for e in b]
    truths = [g for b in boot_truths for g in b]
    rep = score.report()
    cols = EstimateColumns.concat(ests)
    kf = cv_kf_velocities(cols.t_s, cols.meas_pos_ned, np.r_[True, np.diff(cols.t_s) < 0], KF_CV_Q, 0.05)  # boots
    tr = TruthColumns.concat(truths)
    truth = truth_matrix(cols.t_s, tr.t_s, tr.vel_ned, 1.0, 0.25)
    assert rep.rmse_vs_log_mps == pytest.approx(rmse(cols.vel_ned, cols.ref_vel_ned), rel=1e-9)
    assert rep.kf_cv_rmse_vs_log_mps == pytest.approx(rmse(kf, cols.ref_vel_ned), rel=1e-9)
    assert rep.rmse_vs_truth_mps == pytest.approx(rmse(cols.vel_ned, truth), rel=1e-6)
    assert rep.kf_cv_rmse_vs_truth_mps == pytest.approx(rmse(kf, truth), rel=1e-6)
    assert rep.duration_s == pytest.approx(0.033 * 899 + 0.033 * 599, rel=1e-9)
    assert rep.samples_used == len(ests) and rep.truth_source.startswith("on the link")
    assert rep.converge_s is not None and rep.converge_s == pytest.approx(converge_time(cols), abs=1.5)
    text = format_file(rep)
    assert "velocity RMSE (m/s)" in text and "constant-velocity KF" in text and "[live]" in text


def test_live_score_without_truth_or_reference():
    score = LiveScore()
    for k in range(50):
        score.write(_one(0.02 * k, np.zeros(3), np.zeros(3), np.ones(6), np.full(3, np.nan)), 0.0)
    score.close()
    rep = score.report()
    assert rep.rmse_vs_log_mps is None and rep.rmse_vs_truth_mps is None and rep.samples_used == 50
    assert "truth: none" in format_file(rep)


def test_live_kf_runs_through_the_observer_s_restarts():
    """A 1 Hz link: every gap over the observer's 1 s restarts it (restarted), not the baseline; a
    reboot and a 12 s silence do (scoring.data_breaks)."""
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.8, 1.6, 200))
    t[120:] -= t[120] - 0.5  # a reboot
    t[160:] += 12.0  # a silence longer than BREAK_GAP_S
    restarted = np.r_[True, (np.diff(t) > 1.0) | (np.diff(t) <= 0.0)]
    pos = np.stack([3.0 * np.sin(0.05 * t), 2.0 * t, 0.1 * t], axis=1)
    ref = np.stack([0.15 * np.cos(0.05 * t), np.full(len(t), 2.0), np.full(len(t), 0.1)], axis=1)
    score = LiveScore(position_noise_m=0.05)
    ests = [_one(t[k], ref[k], pos[k], np.ones(6), ref[k], bool(restarted[k])) for k in range(len(t))]
    for e in ests:
        score.write(e, 0.0)
    score.close()
    cols = EstimateColumns.concat(ests)
    breaks = np.isin(np.arange(len(t)), [0, 120, 160])
    assert restarted.sum() > 40 and restarted[breaks].all()
    fair = rmse(cv_kf_velocities(cols.t_s, cols.meas_pos_ned, breaks, KF_CV_Q, 0.05), ref)
    coupled = rmse(cv_kf_velocities(cols.t_s, cols.meas_pos_ned, restarted, KF_CV_Q, 0.05), ref)
    assert score.report().kf_cv_rmse_vs_log_mps == pytest.approx(fair, rel=1e-9)
    assert coupled > 2 * fair  # what restarting with the observer gave
    from service.scoring import data_breaks

    assert (data_breaks(cols.t_s) == breaks).all()
