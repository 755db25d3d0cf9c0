"""The benchmarks are honest (issue 18): every estimator on the same samples, restarted only where
the data breaks; airborne windows from the vehicle's own state at 1 Hz; every boot of a rebooted
log, as ``pi-observer replay`` reads it; the hover thrust from the log over steady flight only.

Each fault is shown on a synthetic tlog written with pymavlink (tests/replay/synthlogs.py), read
through the whole path (tlog reader, decoder, HEARTBEAT arming, EXTENDED_SYS_STATE): a 1 Hz
ArduCopter radio link (jittered positions, 40 % of the gaps over the observer's 1 s, ground-station
heartbeats, two flights after a height reset at arming, an arming that never leaves the ground), a
log with a reboot between two flights, a PX4 hop whose land detector never says landed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import synthlogs as S

from pi_tools.bench import real
from service import scoring
from service.config import load_flight_config
from service.estimator import Estimator
from service.observer.cv_kf_offline import cv_kf_velocities
from service.replay.run import KF_CV_Q, replay_file
from service.replay.tlog_reader import TlogSource
from service.samples import AttitudeSample, LandedState, ThrustSample
from service.scoring import rmse


# --- the rule ------------------------------------------------------------------------------------------------
def test_data_breaks_are_the_data_s_own():
    t = np.array([0.0, 0.9, 2.4, 3.3, 15.0, 15.8, 0.4, 1.3, 1.3, 2.1, 3.0])
    src = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1])
    got = scoring.data_breaks(t, src)
    # the first; a 11.7 s gap; the clock back (a reboot); a repeated time; the source changing.
    # Not the 1.5 s gap the observer restarts at (gap_s 1 s).
    assert np.flatnonzero(got).tolist() == [0, 4, 6, 8, 9]
    assert np.flatnonzero(scoring.data_breaks(t)).tolist() == [0, 4, 6, 8]
    live, last_t, last_s = [], None, None
    for tk, sk in zip(t, src):  # the live form is the same rule
        live.append(scoring.data_break(last_t, tk, last_s, sk))
        last_t, last_s = tk, sk
    assert live == got.tolist()
    assert scoring.data_breaks(np.zeros(0)).shape == (0,)
    assert not scoring.data_breaks(np.arange(0.0, 100.0, scoring.BREAK_GAP_S - 0.01))[1:].any()


def test_position_track_gives_each_estimate_its_position_s_source():
    tr = scoring.PositionTrack()
    for t, s in ((1.0, "LOCAL_POSITION_NED"), (1.0, "LOCAL_POSITION_NED"), (2.0, "LOCAL_POSITION_NED"),
                 (1.5, "LOCAL_POSITION_NED"), (3.0, "ODOMETRY"), (4.0, "ODOMETRY")):
        tr.add(t, s, 7 if s == "ODOMETRY" else None)
    tr.add_columns(np.array([5.0, 6.0]), np.array([0, 0]), np.array([8, 8]), ("ODOMETRY",))  # a reset counter step
    est = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # the duplicate and the late 1.5 s were skipped
    assert tr.index_of(est).tolist() == [0, 2, 4, 5, 6, 7]
    assert np.flatnonzero(scoring.data_breaks(est, tr.labels_at(est))).tolist() == [0, 2, 4]


# --- fault 1: baselines restarted where the observer restarts ----------------------------------------------
@pytest.fixture(scope="module")
def ardu(tmp_path_factory):
    """The 1 Hz ArduCopter link, scored natively by the bench."""
    path, prof = S.arducopter_1hz(tmp_path_factory.mktemp("ardu") / "arducopter_1hz.tlog")
    res = real.evaluate_log(path, links=("native",))
    assert res.rows, res.reason
    return path, prof, res


def _estimates(path: Path):
    est = Estimator(load_flight_config(None), deferred=True)
    for s in TlogSource(path):
        est.push(s)
    return est.flush(), est


@pytest.mark.slow
def test_bench_baselines_run_through_the_gaps_the_observer_restarts_at(ardu):
    path, _, res = ardu
    rows = {r["estimator"]: r for r in res.rows}
    cols, _ = _estimates(path)
    dt = np.diff(cols.t_s)
    assert (dt > 1.0).mean() > 0.3 and dt.max() < 10.0  # the link's gaps: over 1 s, under BREAK_GAP_S
    # (the observer restarted its filter bank at each of them until issue 19: now it keeps it through
    # a slow link's long intervals, rows["flight"]["restarts"] is 0; the baselines never depended on it)
    # The bench's fd is a plain backward difference over every position the observer used, one run.
    fd = np.vstack([np.zeros((1, 3)), np.diff(cols.meas_pos_ned, axis=0) / dt[:, None]])
    air = real.airborne_mask(cols.t_s, res.windows.flights)
    assert rows["fd"]["rmse_mps"] == pytest.approx(rmse(fd, cols.ref_vel_ned, air), rel=1e-9)
    assert rows["fd"]["rmse_mps"] < 0.5 and rows["kf_cv"]["rmse_mps"] < 0.5  # a fresh one would say 0 at 2-3 m/s
    for name in ("fd", "kf_cv", "savgol", "paper"):
        assert rows[name]["restarts"] == 1  # the first estimate only: the data never breaks here


@pytest.mark.slow
def test_replay_constant_velocity_kf_is_restarted_only_where_the_data_breaks(ardu):
    path, _, _ = ardu
    rep = replay_file(path)
    assert rep.error is None  # (the observer restarted at the gaps over its 1 s until issue 19)
    cols, _ = _estimates(path)
    kf = cv_kf_velocities(cols.t_s, cols.meas_pos_ned, np.arange(len(cols.t_s)) == 0, KF_CV_Q,
                          load_flight_config(None).position_noise_m)
    assert rep.samples_used == len(cols.t_s)
    assert rep.kf_cv_rmse_vs_log_mps == pytest.approx(rmse(kf, cols.ref_vel_ned), rel=1e-9)
    assert rep.kf_cv_rmse_vs_log_mps < 0.6


def test_savgol_works_on_the_samples_own_times():
    """Savitzky-Golay across a link's uneven intervals: exact on a cubic (the old one took the
    median interval for all of them); on even samples the filter of baselines.savgol_velocity."""
    from service.observer.baselines import savgol_velocity

    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.8, 2.4, 60))
    p = np.stack([t ** 3 / 1000, 2 * t, -t ** 2 / 50], axis=1)
    v = np.stack([3 * t ** 2 / 1000, np.full(len(t), 2.0), -t / 25], axis=1)
    breaks = np.arange(len(t)) == 0
    assert np.abs(real.run_savgol(t, p, breaks) - v).max() < 1e-9
    t = np.arange(0.0, 20.0, 0.1)
    p = np.stack([np.sin(t), np.cos(0.5 * t), t ** 2 / 10], axis=1)
    inner = slice(6, -6)  # scipy fits the ends on a shifted window of its own
    np.testing.assert_allclose(real.run_savgol(t, p, np.arange(len(t)) == 0)[inner], savgol_velocity(t, p)[inner],
                               atol=1e-9)


# --- fault 2: airborne windows at 1 Hz ----------------------------------------------------------------------
@pytest.mark.slow
def test_windows_at_1hz_from_the_vehicle_s_own_state(ardu):
    path, prof, res = ardu
    w = res.windows
    assert w.source == "armed"
    flown = [h for h in prof.hops if h.t_lift is not None]
    assert len(w.flights) == len(flown) == 2  # the arming that never leaves the ground is no flight
    assert any("no lift-off" in n for n in w.notes)
    for f, h in zip(w.flights, flown):
        assert f.t_liftoff is not None and h.t_lift <= f.t_liftoff <= h.t_lift + 3.0  # not the arming 5-6 s before
        assert f.t_touchdown is not None and h.t_touch - 3.0 <= f.t_touchdown <= h.t_touch
        assert abs(f.ground_before_m) < 0.1  # measured after the arming (the height reset there)
    cols, _ = _estimates(path)
    air = real.airborne_mask(cols.t_s, w.flights)
    height = -prof.motion(cols.t_s)[0][:, 2]
    assert air.sum() > 60 and (height[air] > 0.05).all()  # every scored estimate is off the ground
    rows = {r["estimator"]: r for r in res.rows}
    assert rows["fd"]["scored_samples"] == int((air & np.isfinite(cols.ref_vel_ned).all(axis=1)).sum())


def test_a_height_reset_at_arming_is_no_lift_off():
    """10 Hz, arming only (ArduPilot without EXTENDED_SYS_STATE): the down position steps from 3 m
    to 0 at arming, the vehicle sits armed 6 s, then flies."""
    t = np.arange(0.0, 60.0, 0.1)
    p = np.zeros((len(t), 3))
    p[t < 10.0, 2] = 3.0  # before the arming: the height the barometer drifted to
    climb = (t >= 16.0) & (t < 21.0)
    p[climb, 2] = -(t[climb] - 16.0)
    p[(t >= 21.0) & (t < 40.0), 2] = -5.0
    desc = (t >= 40.0) & (t < 45.0)
    p[desc, 2] = -(45.0 - t[desc])
    ref = np.zeros((len(t), 3))
    ref[climb, 2], ref[desc, 2] = -1.0, 1.0
    landed = [LandedState(0.0, None, False), LandedState(10.0, None, True), LandedState(52.0, None, False)]
    for r in (None, ref):  # at rest: from the positions, then from the vehicle's velocity
        (f,) = (real.airborne_windows(t, p, landed) if r is None else real.airborne_windows(t, p, landed, r)).flights
        assert f.t_liftoff == pytest.approx(16.3, abs=0.051) and f.ground_before_m == pytest.approx(0.0)
        assert f.t_touchdown == pytest.approx(44.65, abs=0.06)


def test_at_rest_throughout_is_no_flight_even_without_a_ground_level():
    """A detector that says airborne from the log's start gives no ground level; a vehicle at rest
    at every position (1 Hz) did not fly, whatever it says."""
    t = np.array([0.0, 0.9, 2.1, 3.0, 4.2, 5.1, 6.0, 7.3])
    p = np.zeros((len(t), 3))
    w = real.airborne_windows(t, p, [LandedState(0.0, False, True)])
    assert w.flights == [] and "at rest throughout" in w.notes[0]


# --- fault 3: a log with a reboot ---------------------------------------------------------------------------
@pytest.mark.slow
def test_a_rebooted_log_is_benched_as_replay_reads_it(tmp_path):
    path, prof, boots = S.rebooted(tmp_path / "rebooted.tlog")
    cfg = load_flight_config(None)
    data = real.read_log(path)
    cols, _ = real.run_flight(data.samples, cfg)
    rep = replay_file(path)
    assert rep.error is None and rep.resets.get("reset: time went back (reboot)") == 1
    # the bench's flight observer is replay's: the same estimates of both boots
    assert len(cols.t_s) == rep.samples_used
    assert rmse(cols.vel_ned, cols.ref_vel_ned) == pytest.approx(rep.rmse_vs_log_mps, rel=1e-12)
    kf = cv_kf_velocities(cols.t_s, cols.meas_pos_ned, scoring.data_breaks(cols.t_s), KF_CV_Q, cfg.position_noise_m)
    assert rep.kf_cv_rmse_vs_log_mps == pytest.approx(rmse(kf, cols.ref_vel_ned), rel=1e-12)
    # windows per boot, on each boot's own clock
    res = real.evaluate_log(path, links=("native",))
    assert [f.boot for f in res.windows.flights] == [0, 1]
    for f, h, b in zip(res.windows.flights, prof.hops, boots):
        assert b.clock(h.t_lift) <= f.t_liftoff <= b.clock(h.t_lift) + 1.5
        assert b.clock(h.t_touch) - 1.5 <= f.t_touchdown <= b.clock(h.t_touch)
    rows = {r["estimator"]: r for r in res.rows}
    scored = rows["flight"]["scored_samples"]
    per_boot = [int(((cols.t_s >= f.t_start) & (cols.t_s <= f.t_end) & (np.arange(len(cols.t_s)) < 250 if k == 0
                     else np.arange(len(cols.t_s)) >= 250)).sum()) for k, f in enumerate(res.windows.flights)]
    assert scored == sum(per_boot) and min(per_boot) > 100  # both boots' flights scored
    assert rows["flight"]["boots"] == 2 and any("every boot scored" in n for n in res.notes)


def test_a_stale_burst_is_no_reboot_and_a_reboot_starts_with_its_first_sample():
    """The clock rule on a raw stream (positions, truth) as the Estimator applies it: a recorder's
    stale packets at the start (the public quadplane tlog's) are left out; the far-back samples
    that confirm a reboot are the new boot's."""
    from service.replay.run import truth_matrix

    tt = np.concatenate([[611.76], np.arange(610.5, 640.0, 0.25)])  # the second 1.26 s back
    tv = np.tile([1.0, 2.0, 0.0], (len(tt), 1))
    est_t = np.arange(612.0, 639.0, 0.2)
    assert np.isfinite(truth_matrix(est_t, tt, tv, 1.0, 0.6)).all()  # truth for every estimate after it
    t = np.array([611.5, 611.7, 610.5, 610.8, 611.0, 611.9, 612.1, 3.0, 3.1, 3.2, 3.3])
    assert scoring.clock_epochs(t).tolist() == [0, 0, -1, 0, 0, 0, 0, 1, 1, 1, 1]


# --- fault 4: the hover thrust from the log -----------------------------------------------------------------
def test_hover_thrust_from_the_log_leaves_out_a_window_that_ran_past_the_touchdown():
    """Flight at thrust 0.55 over 12-18 s, touchdown at 18 s, then armed at idle 0.20 until 28 s:
    the window handed in runs 8 s past the touchdown; the ground says what idle is."""
    t = np.arange(0.0, 35.0, 0.1)
    u = np.where(t < 10.0, 0.05, np.where(t < 18.0, 0.55, np.where(t < 28.0, 0.20, 0.0)))
    samples = [ThrustSample(float(tk), float(uk)) for tk, uk in zip(t, u)]
    samples += [AttitudeSample(float(tk), np.array([1.0, 0.0, 0.0, 0.0])) for tk in t]
    samples += [LandedState(0.0, None, True), LandedState(28.0, None, False)]
    ref = np.zeros((len(t), 3))
    sel = (t >= 12.0) & (t <= 26.0)  # the flight phase of a window that ran on to 28 s
    ground = (t < 8.0) | (t > 28.0 - 1e-9) | ((t > 26.0) & (t < 28.0))
    assert real.log_hover_thrust(samples, t, ref, sel, 9.81, ground) == pytest.approx(0.55)
    # steady flight only: a vertical acceleration over 1.5 m/s^2 is no hover
    ref[(t >= 12.0) & (t < 18.0), 2] = -2.0 * (t[(t >= 12.0) & (t < 18.0)] - 12.0)
    assert real.log_hover_thrust(samples, t, ref, sel, 9.81, ground) is None


@pytest.mark.slow
def test_px4_hop_whose_detector_never_says_landed(tmp_path):
    path, prof = S.px4_hop_idle_after(tmp_path / "px4_hop.tlog")
    res = real.evaluate_log(path, links=("native",))
    assert res.rows, res.reason
    rows = {r["estimator"]: r for r in res.rows}
    assert rows["flight"]["hover_thrust_from_log"] == pytest.approx(prof.hover_thrust, abs=0.01)  # not the idle
    (f,) = res.windows.flights
    hop = prof.hops[0]
    assert f.t_detector_landed is None  # the detector says airborne to the end
    assert hop.t_touch - 1.0 <= f.t_end <= hop.t_touch  # the vehicle settled: the window ends there
