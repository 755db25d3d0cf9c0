"""The real-log benchmark (pi_tools/bench/real.py): the airborne-window and phase logic on
synthetic flights, the low-rate link's thinning, and one quick run of ``scripts/bench real``
on a public log (native and 2 Hz): the JSON's structure, ratio_to_best_simple computed from the
fd / kf_cv rows, an airborne window inside the log that starts after the detector let go.
The flight observer's accuracy is not asserted here (its targets are the observer's tests)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pi_tools.bench import real
from pi_tools.bench.real import (
    FLIGHT,
    GROUND,
    LANDING,
    TAKEOFF,
    airborne_mask,
    airborne_windows,
    ground_runs,
    jump_exclusion,
    phase_labels,
    reference_lag_s,
    thin,
)
from service.observer.flight import WEIGHT_NAMES
from service.samples import AttitudeSample, GroundTruth, LandedState, PositionSample, ThrustSample

REPO = Path(__file__).resolve().parents[2]


def hop(t: np.ndarray, t_up: float = 12.0, t_down: float = 40.0, height: float = 5.0, x_speed: float = 0.0,
        ground: float = 0.0) -> np.ndarray:
    """Positions (K, 3) of a vehicle that climbs at 1 m/s from t_up, holds, descends at 1 m/s to touch at t_down."""
    z = np.full(len(t), ground)
    climb = (t >= t_up) & (t < t_up + height)
    z[climb] = ground - (t[climb] - t_up)
    z[(t >= t_up + height) & (t < t_down - height)] = ground - height
    desc = (t >= t_down - height) & (t < t_down)
    z[desc] = ground - (t_down - t[desc])
    p = np.zeros((len(t), 3))
    p[:, 0] = x_speed * t
    p[:, 2] = z
    return p


def states(*pairs) -> list[LandedState]:
    return [LandedState(t, landed, armed) for t, landed, armed in pairs]


def test_detector_leads_the_lift_off_and_lags_the_touchdown():
    t = np.arange(0.0, 50.0, 0.1)
    p = hop(t)
    w = airborne_windows(t, p, states((0.0, True, True), (10.0, False, True), (42.0, True, True)))
    assert w.source == "land detector" and len(w.flights) == 1 and not w.notes
    f = w.flights[0]
    assert f.t_detector_airborne == 10.0 and f.t_detector_landed == 42.0
    assert f.t_liftoff == pytest.approx(12.3, abs=0.051) and f.liftoff_evidence == "height"
    assert f.t_touchdown == pytest.approx(39.65, abs=0.051)
    assert f.detector_lead_s == pytest.approx(2.3, abs=0.051) and f.detector_lag_s == pytest.approx(2.35, abs=0.051)
    assert (f.t_start, f.t_end) == (f.t_liftoff, f.t_touchdown) and w.airborne_s == pytest.approx(27.35, abs=0.11)
    lab = phase_labels(t, w.flights)
    for tt, want in ((5.0, GROUND), (10.2, GROUND), (10.4, TAKEOFF), (12.0, TAKEOFF), (14.2, TAKEOFF),
                     (14.4, FLIGHT), (30.0, FLIGHT), (37.7, LANDING), (41.5, LANDING), (41.7, GROUND)):
        assert lab[int(round(tt * 10))] == want, (tt, lab[int(round(tt * 10))])
    air = airborne_mask(t, w.flights)
    assert air[123] and not air[122] and air[396] and not air[397]
    assert ground_runs(lab) == [(0, 102), (416, 499)]


def test_a_log_that_starts_airborne_and_one_that_never_lifts_off():
    t = np.arange(20.0, 50.0, 0.1)
    p = hop(t, t_up=-10.0)  # already up at the first position, touches down at 40 s
    w = airborne_windows(t, p, states((20.5, False, True), (41.0, True, True)))
    f = w.flights[0]
    assert f.t_liftoff is None and f.liftoff_evidence == "starts airborne" and f.t_start == t[0]
    assert f.t_touchdown == pytest.approx(39.65, abs=0.051)
    assert TAKEOFF not in phase_labels(t, w.flights)
    # the detector lets go on the ground, the vehicle never rises: no flight, and why
    t = np.arange(0.0, 20.0, 0.1)
    w = airborne_windows(t, np.zeros((len(t), 3)), states((0.0, True, True), (5.0, False, True), (15.0, True, True)))
    assert w.flights == [] and "never 0.3 m up" in w.notes[0]


def test_a_sustained_climb_confirms_lift_off_when_the_ground_level_drifted():
    t = np.arange(0.0, 40.0, 0.1)
    p = hop(t, t_up=12.0, t_down=35.0)
    p[(t > 10.0) & (t < 12.0), 2] = 0.5  # the estimate sinks half a metre on the ground (spin-up)
    p[(t >= 12.0) & (t < 17.0), 2] += 0.5
    w = airborne_windows(t, p, states((0.0, True, True), (10.0, False, True), (37.0, True, True)))
    f = w.flights[0]
    assert f.liftoff_evidence == "climb" and f.t_liftoff == pytest.approx(12.3, abs=0.051)


def test_without_a_detector_arming_or_rest_decides():
    t = np.arange(0.0, 50.0, 0.1)
    p = hop(t)
    w = airborne_windows(t, p, [])  # no landed state at all: at rest at both ends
    assert w.source == "positions only"
    f = w.flights[0]
    assert f.t_liftoff == pytest.approx(12.3, abs=0.051) and f.t_touchdown == pytest.approx(39.65, abs=0.051)
    # armed only (ArduPilot without EXTENDED_SYS_STATE): the armed interval; a disarmed vehicle may
    # jump (an EKF origin reset), so the ground after comes from before the disarm
    p2 = p.copy()
    p2[t > 45.0] += np.array([500.0, 30.0, 8.0])
    w = airborne_windows(t, p2, states((2.0, None, True), (45.0, None, False)))
    assert w.source == "armed"
    assert w.flights[0].t_touchdown == pytest.approx(39.65, abs=0.051)
    # moving at the first position (a log cut after take-off): starts airborne
    p3 = hop(t, t_up=-10.0, x_speed=2.0)
    w = airborne_windows(t, p3, states((0.0, None, True)))
    assert w.flights[0].t_liftoff is None and w.flights[0].t_start == t[0]


def test_takeoff_and_landing_split_at_the_middle_of_a_short_hop():
    t = np.arange(0.0, 20.0, 0.1)
    p = hop(t, t_up=5.0, t_down=8.4, height=1.5)
    w = airborne_windows(t, p, states((0.0, True, True), (4.0, False, True), (10.0, True, True)))
    f = w.flights[0]
    lab = phase_labels(t, w.flights)
    mid = 0.5 * (f.t_liftoff + f.t_touchdown)
    assert FLIGHT not in lab  # 2 s either side covers the whole 2.8 s hop
    assert (lab[(t > f.t_liftoff - 1.95) & (t < mid - 0.05)] == TAKEOFF).all()
    assert (lab[(t > mid + 0.05) & (t < f.t_touchdown + 1.95)] == LANDING).all()
    assert (lab[(t < f.t_liftoff - 2.05) | (t > f.t_touchdown + 2.05)] == GROUND).all()


def test_a_position_jump_the_velocity_does_not_explain_is_excluded():
    t = np.arange(0.0, 10.0, 0.1)
    p = np.stack([t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    ref = np.tile([1.0, 0.0, 0.0], (len(t), 1))
    p[50, 1] = 513.0
    ex, n = jump_exclusion(t, p, ref, t)
    assert n == 2  # in and back
    assert ex[31:71].all() and not ex[:29].any() and not ex[73:].any()  # 2 s either side
    ex, n = jump_exclusion(t, np.stack([t, 0 * t, 0 * t], axis=1), ref, t)  # moving as the velocity says
    assert n == 0 and not ex.any()


def test_reference_lag_finds_how_far_a_velocity_lags_its_positions():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.08, 0.12, 600))  # about 10 Hz, uneven
    w = np.array([0.7, 1.1, 0.0])  # rad/s per axis; the down axis does not move
    p = np.stack([3.0 * np.sin(w[a] * t + a) for a in range(3)], axis=1)
    lag = np.array([0.04, -0.02, 0.0])  # north lags, east leads
    ref = np.stack([3.0 * w[a] * np.cos(w[a] * (t - lag[a]) + a) for a in range(3)], axis=1)
    sel = np.ones(len(t), dtype=bool)
    got = reference_lag_s(t, p, ref, sel)
    assert got[0] == pytest.approx(0.04, abs=0.006) and got[1] == pytest.approx(-0.02, abs=0.006)
    assert got[2] is None  # no motion, no timing
    ref_far = np.stack([3.0 * w[a] * np.cos(w[a] * (t - 0.5) + a) for a in range(3)], axis=1)
    assert reference_lag_s(t, p, ref_far, sel)[:2] == [None, None]  # past the search's edge: not a figure
    assert reference_lag_s(t[:3], p[:3], ref[:3], sel[:3]) == [None, None, None]


def test_thin_keeps_2hz_positions_10hz_attitude_and_every_landed_state():
    samples = []
    for k in range(500):  # 10 s at 50 Hz attitude, 10 Hz positions and thrust
        t = k * 0.02
        samples.append(AttitudeSample(t, np.array([1.0, 0, 0, 0])))
        if k % 50 == 0:
            samples.append(LandedState(t, False, True))
            samples.append(GroundTruth(t, np.zeros(3)))
        if k % 5 == 0:
            samples.append(ThrustSample(t, 0.5))
            samples.append(PositionSample(t + 0.001, np.zeros(3), np.zeros(3), "LOCAL_POSITION_NED"))
    out = thin(samples)
    pos = [s.t_s for s in out if isinstance(s, PositionSample)]
    att = [s.t_s for s in out if isinstance(s, AttitudeSample)]
    assert len(pos) == 20 and np.allclose(np.diff(pos), 0.5)
    assert len(att) == 100 and np.allclose(np.diff(att), 0.1)
    assert len([s for s in out if isinstance(s, ThrustSample)]) == 100
    assert len([s for s in out if isinstance(s, LandedState)]) == 10
    assert len([s for s in out if isinstance(s, GroundTruth)]) == 10
    assert [s.t_s for s in out] == sorted(s.t_s for s in out)


# --- one public log, through the CLI -----------------------------------------------------------------
SITL_HOP = "px4_sitl_hop__hover_thrust.ulg"
KEYS = {"log", "link", "rate_hz", "estimator", "airborne_s", "rmse_mps", "rmse_n_mps", "rmse_e_mps", "rmse_d_mps",
        "rmse_by_phase", "ratio_to_best_simple", "max_err_mps", "max_err_liftoff_mps", "max_err_touchdown_mps",
        "flights", "reference_lag_s"}
FLIGHT_KEYS = {"weights_end", "hover_thrust_learned", "hover_thrust_px4", "hover_thrust_px4_source",
               "bias_ne", "wind_ne_px4", "ground_weight_change"}
ESTIMATORS = ["flight", "flight_prior_0.3", "flight_prior_0.7", "fd", "kf_cv", "savgol", "paper"]


@pytest.fixture(scope="module")
def hop_rows(public_logs):
    log = public_logs / SITL_HOP
    proc = subprocess.run([sys.executable, "-m", "pi_tools.bench", "real", "--json", str(log)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert SITL_HOP in proc.stderr  # progress on stderr
    lines = proc.stdout.strip().splitlines()
    assert f"{SITL_HOP} [native" in proc.stdout and f"{SITL_HOP} [2hz" in proc.stdout  # the table
    return log, json.loads(lines[-1])


@pytest.mark.slow
def test_real_bench_json_structure(hop_rows):
    _log, rows = hop_rows
    assert [(r["link"], r["estimator"]) for r in rows] == [(k, e) for k in ("native", "2hz") for e in ESTIMATORS]
    for r in rows:
        assert set(r) >= KEYS, KEYS - set(r)
        assert set(r["rmse_by_phase"]) == {"ground", "takeoff", "flight", "landing"}
        assert r["log"] == SITL_HOP and r["airborne_s"] >= 5.0
        assert all(v is None or (isinstance(v, float) and math.isfinite(v)) for v in r["rmse_by_phase"].values())
        for e in ("rmse_mps", "rmse_n_mps", "rmse_e_mps", "rmse_d_mps", "max_err_mps"):
            assert r[e] is not None and r[e] >= 0.0
        assert r["rmse_mps"] == pytest.approx(math.hypot(r["rmse_n_mps"], r["rmse_e_mps"], r["rmse_d_mps"]))
        if r["estimator"].startswith("flight"):
            assert set(r) >= FLIGHT_KEYS
            assert list(r["weights_end"]) == list(WEIGHT_NAMES)
            assert r["hover_thrust_learned"] == pytest.approx(9.81 / r["weights_end"]["gain"])
            assert r["hover_thrust_px4_source"] == "hover_thrust_estimate" and 0.45 < r["hover_thrust_px4"] < 0.52
            changes = r["ground_weight_change"]
            assert changes and all(len(g["dw"]) == len(WEIGHT_NAMES) for g in changes)
    native = {r["estimator"]: r for r in rows if r["link"] == "native"}
    slow = {r["estimator"]: r for r in rows if r["link"] == "2hz"}
    assert native["flight_prior_0.3"]["hover_thrust_prior"] == 0.3
    assert native["flight_prior_0.7"]["hover_thrust_prior"] == 0.7
    assert 9.0 < native["flight"]["rate_hz"] < 11.0 and 1.8 < slow["flight"]["rate_hz"] < 2.2
    assert slow["fd"]["scored_samples"] < native["fd"]["scored_samples"] / 4  # scored at the thinned times
    assert native["kf_cv"]["q"] in real.Q_GRID and native["kf_cv"]["r_m"] > 0


@pytest.mark.slow
def test_ratio_to_best_simple_comes_from_the_fd_and_kf_cv_rows(hop_rows):
    _, rows = hop_rows
    for link in ("native", "2hz"):
        by = {r["estimator"]: r for r in rows if r["link"] == link}
        best = min(by["fd"]["rmse_mps"], by["kf_cv"]["rmse_mps"])
        for r in by.values():
            assert r["ratio_to_best_simple"] == pytest.approx(r["rmse_mps"] / best, rel=1e-12)
        assert min(by["fd"]["ratio_to_best_simple"], by["kf_cv"]["ratio_to_best_simple"]) == pytest.approx(1.0)
        # the tuned filter is tuned on this very score: never worse than any q on its grid
        grid_best = min(v for v in by["kf_cv"]["grid_rmse"].values() if v is not None)
        assert by["kf_cv"]["rmse_mps"] <= grid_best * (1 + 2e-4)


def test_the_airborne_window_is_inside_the_log_and_after_the_detector(hop_rows):
    from service.replay.ulog_reader import UlogSource

    log, rows = hop_rows
    samples = list(UlogSource(log))
    tp = [s.t_s for s in samples if isinstance(s, PositionSample)]
    air_t = [s.t_s for s in samples if isinstance(s, LandedState) and s.landed is False]
    (f,) = rows[0]["flights"]
    assert tp[0] < f["t_detector_airborne"] < f["t_start"] < f["t_end"] < f["t_detector_landed"] < tp[-1]
    assert f["t_detector_airborne"] == pytest.approx(air_t[0])
    assert 0.5 <= f["detector_lead_s"] <= 4.6 and f["t_liftoff"] == f["t_start"]
    assert f["liftoff_evidence"] in ("height", "climb") and f["ground_before_m"] is not None
    assert rows[0]["max_err_liftoff_mps"] is not None and rows[0]["max_err_touchdown_mps"] is not None
    assert all(r["flights"] == rows[0]["flights"] for r in rows)  # one window for every link and estimator


def test_logs_without_airborne_motion_are_listed_with_the_reason(public_logs):
    res = real.evaluate_log(public_logs / "px4_real_stabilized_no_gps__xy_invalid.ulg")
    assert res.rows == [] and "xy_valid=0" in res.reason
    table = real.format_table([res])
    assert "not scored" in table and "px4_real_stabilized_no_gps__xy_invalid.ulg" in table


@pytest.mark.slow
def test_cli_rejects_a_missing_log(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pi_tools.bench", "real", str(tmp_path / "nope.ulg")], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no such file" in proc.stderr
