"""The live path against real firmware (issue 18, Build 4): ``pi-observer run``, unmodified, on the
companion port of ArduCopter 4.5.7 SITL (TCP 5762) and PX4 1.15.4 SIH (UDP 14540, pymavlink and
MAVSDK) while a scripted ground station flies, each inside a private network namespace.

One short flight per fixture (module scope), asserted from several sides: first contact before the
autopilot's estimator has a position, the rates asked for and what arrived, the MAVLink output read
by a second listener, ``run``'s accuracy report with the simulator's truth, the link capture replayed
to the same estimates, the firmware killed and booted again mid-flight, a 1 Hz link, MAVSDK. Counts
are taken against what the autopilot actually sent (its own clock), never against the wall clock.
Every process a session starts is ended by its pid, and the namespace dies with the session.
"""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
from firmware_helpers import firmware_processes, flown

from pi_tools.firmware.grid import PX4_UNREAD_STREAMS
from pi_tools.firmware.session import SessionSpec

pytestmark = [pytest.mark.slow, pytest.mark.network]

AP_RATES = {"LOCAL_POSITION_NED": 20.0, "ATTITUDE_QUATERNION": 25.0, "ATTITUDE_TARGET": 25.0, "EXTENDED_SYS_STATE": 2.0}
PX4_RATES = {name: -1.0 for name in PX4_UNREAD_STREAMS}  # what the daemon does not read (grid.py says why)
LISTENER_PORT = 14601


def csv_rows(folder) -> np.ndarray:
    d = np.genfromtxt(folder / "estimates.csv", delimiter=",", names=True)
    return np.atleast_1d(d)


def speed_factor(f) -> float:
    """Autopilot seconds per wall second over the flight, from the session's timeline."""
    marks = [(t, w) for _, t, w in f.result.timeline if t is not None]
    (t0, w0), (t1, w1) = marks[0], marks[-1]
    return (t1 - t0) / (w1 - w0)


@pytest.fixture(scope="module")
def ardupilot(tmp_path_factory):
    spec = SessionSpec("ardupilot", "hop", speedup=5.0, rates=AP_RATES, mavlink_out_port=LISTENER_PORT,
                       daemon_args=["--truth", "--tlog", "link.tlog", "--link-timeout", "1"], timeout_s=180.0)
    return flown(spec, tmp_path_factory, "ardupilot")


def test_first_contact_before_the_estimator_has_a_position_says_what_is_missing(ardupilot):
    msgs = ardupilot.messages()
    first_estimate = msgs.index("telemetry flowing")
    waiting = [m for m in msgs[:first_estimate] if "no position" in m]
    assert waiting, msgs[:first_estimate]
    assert "attitude" in waiting[0] and "estimator" in waiting[0], waiting[0]


def test_rates_are_requested_accepted_measured_and_reported(ardupilot):
    requested = next(m for m in ardupilot.messages() if m.startswith("rates requested"))
    for name, hz in AP_RATES.items():
        if name != "EXTENDED_SYS_STATE":
            assert f"{name} {hz:g} Hz accepted" in requested, requested
    assert "SIM_STATE 25 Hz accepted (the simulator's truth)" in requested, requested
    # the first window closes before EKF3 has a position; the rates are measured again once positions flow
    measured = next(m for m in ardupilot.messages() if m.startswith("rates measured") and "positions flowing" in m)
    got = float(re.search(r"LOCAL_POSITION_NED ([0-9.]+) Hz", measured).group(1))
    # the measured rate is per wall second: the autopilot's 20 Hz times its speed factor
    assert got / speed_factor(ardupilot) == pytest.approx(20.0, rel=0.2), (measured, speed_factor(ardupilot))
    # and on the autopilot's own clock every position it sent at 20 Hz became an estimate
    t = csv_rows(ardupilot.folder)["time_s"]
    assert np.median(np.diff(t)) == pytest.approx(0.05, abs=0.006)


def test_the_mavlink_output_reaches_a_second_listener(ardupilot):
    heard = ardupilot.result.listener["heard"]
    rows = len(csv_rows(ardupilot.folder))
    vect = heard.get("DEBUG_VECT:PIOBS_V", 0)
    wall_s = rows / 20.0 / speed_factor(ardupilot)  # the estimates' span on the wall clock
    assert vect >= 0.5 * 10.0 * wall_s, (heard, wall_s)  # the sink sends 10 a second of wall time
    assert heard.get("NAMED_VALUE_FLOAT:PIOBS_GAIN", 0) > 0 and heard.get("HEARTBEAT", 0) > 0, heard
    assert set(ardupilot.result.listener["senders"]) == {"1/191"}
    last = ardupilot.result.listener["last"]["DEBUG_VECT:PIOBS_V"]
    assert all(np.isfinite([last["x"], last["y"], last["z"]]))


def test_the_accuracy_report_scores_against_the_simulators_truth(ardupilot):
    acc = ardupilot.record("accuracy")
    assert acc["rmse_vs_truth_mps"] is not None and acc["kf_cv_rmse_vs_truth_mps"] is not None, acc
    assert 0.0 < acc["rmse_vs_truth_mps"] < 1.0 and acc["rmse_vs_log_mps"] < 1.0, acc
    text = (ardupilot.folder / "daemon.log").read_text()
    assert re.search(r"truth: [^\n]*SIM_STATE", text), text[-2000:]
    rows = csv_rows(ardupilot.folder)
    truth = np.column_stack([rows["true_vn_mps"], rows["true_ve_mps"], rows["true_vd_mps"]])
    assert np.isfinite(truth).all(axis=1).mean() > 0.9


def test_the_link_capture_replays_to_the_live_estimates(ardupilot, tmp_path):
    out = tmp_path / "replay.csv"
    r = subprocess.run([sys.executable, "-m", "service.cli", "replay", str(ardupilot.folder / "link.tlog"),
                        "--csv", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    live, again = csv_rows(ardupilot.folder), np.atleast_1d(np.genfromtxt(out, delimiter=",", names=True))
    assert len(live) == len(again) > 100
    for c in ("time_s", "vn_mps", "ve_mps", "vd_mps"):
        assert np.array_equal(live[c], again[c]), c


def test_no_process_outlives_the_sessions(ardupilot):
    assert not firmware_processes()
    assert ardupilot.result.daemon_returncode == 0


@pytest.fixture(scope="module")
def ardupilot_restarted(tmp_path_factory):
    spec = SessionSpec("ardupilot", "hop", speedup=5.0, rates=AP_RATES, restart_after_s=4.0, daemon_args=["--truth"],
                       timeout_s=240.0)
    return flown(spec, tmp_path_factory, "ardupilot-restart")


def test_the_firmware_killed_and_booted_again_mid_flight_loses_nothing(ardupilot_restarted):
    f = ardupilot_restarted
    assert f.result.daemon_returncode == 0
    assert len(f.result.firmware_pids) == 2
    t = csv_rows(f.folder)["time_s"]
    back = np.flatnonzero(np.diff(t) < -1.0)
    assert len(back) == 1, "the CSV goes on across the reboot, on the new clock"
    assert back[0] > 20 and len(t) - back[0] > 20, (back, len(t))
    msgs = f.messages()
    assert any("link" in m and "lost" in m for m in msgs) and any(m.startswith("reboot") for m in msgs), msgs
    summary = f.record("summary")
    assert summary["estimates"] == len(t)
    skipped = sum(v for k, v in summary["estimator"].items() if k.startswith("skipped"))
    assert summary["samples"]["PositionSample"] == summary["estimates"] + skipped, summary
    assert summary["queue_drops"] == 0


@pytest.fixture(scope="module")
def ardupilot_1hz(tmp_path_factory):
    rates = {"LOCAL_POSITION_NED": 1.0, "ATTITUDE_QUATERNION": 4.0, "EXTENDED_SYS_STATE": 1.0}
    spec = SessionSpec("ardupilot", "hop", speedup=5.0, rates=rates, daemon_args=["--truth"], timeout_s=180.0)
    return flown(spec, tmp_path_factory, "ardupilot-1hz")


def test_a_1hz_link_is_estimated_position_by_position(ardupilot_1hz):
    f = ardupilot_1hz
    t = csv_rows(f.folder)["time_s"]
    assert np.median(np.diff(t)) == pytest.approx(1.0, abs=0.1)
    summary = f.record("summary")
    skipped = sum(v for k, v in summary["estimator"].items() if k.startswith("skipped"))
    assert summary["samples"]["PositionSample"] == summary["estimates"] + skipped
    acc = f.record("accuracy")
    assert acc["rmse_vs_truth_mps"] is not None and np.isfinite(acc["rmse_vs_truth_mps"]), acc


@pytest.fixture(scope="module")
def px4(tmp_path_factory):
    spec = SessionSpec("px4", "dash", speedup=5.0, rates=PX4_RATES, daemon_args=["--truth"], timeout_s=300.0)
    return flown(spec, tmp_path_factory, "px4")


def test_px4_truth_without_a_time_stamp_is_timed_and_scored(px4):
    import json

    from pyulog import ULog

    acc = px4.record("accuracy")  # the figures exist (how good the observer is there: scripts/bench firmware)
    assert acc["rmse_vs_truth_mps"] is not None and np.isfinite(acc["rmse_vs_truth_mps"]), acc
    assert acc["kf_cv_rmse_vs_truth_mps"] is not None and np.isfinite(acc["kf_cv_rmse_vs_truth_mps"]), acc
    assert "HIL_STATE_QUATERNION" in (px4.folder / "daemon.log").read_text().split("truth: ")[-1].split("\n")[0]
    rows = csv_rows(px4.folder)
    truth = np.column_stack([rows["true_vn_mps"], rows["true_ve_mps"], rows["true_vd_mps"]])
    ok = np.isfinite(truth).all(axis=1)
    # truth flows once its rate request is acked (asked last, after the estimator's streams: on a
    # loaded machine seconds of autopilot time at 5x); from then on, rows lack it only across a hole
    # over max_gap_s (0.25 s of autopilot time: 50 ms of wall time at 5x)
    assert ok.any()
    assert ok[int(np.argmax(ok)):].mean() > 0.8, (int(np.argmax(ok)), ok.mean())
    # PX4 1.15.4 sends HIL_STATE_QUATERNION with time_usec = 0: timed by its arrival, it must agree with
    # the simulator's truth that PX4 logs with its own time stamps (its ULog), to well under the flight's speeds
    ulg = ULog(json.loads(px4.result.files["firmware_logs"])[-1], ["vehicle_local_position_groundtruth"])
    gt = ulg.data_list[0].data
    t_gt = gt["timestamp"] * 1e-6
    at = np.column_stack([np.interp(rows["time_s"], t_gt, gt[k]) for k in ("vx", "vy", "vz")])
    moving = ok & (np.linalg.norm(truth, axis=1) > 0.3)
    assert moving.sum() > 50
    assert np.sqrt(np.mean(np.sum((truth[moving] - at[moving]) ** 2, axis=1))) < 0.05


def test_the_observer_holds_its_track_on_px4(px4):
    """A 9 m/s leg, where PX4 SIH's drag needs 44 degrees of tilt: against the simulator's truth the
    observer stays near the constant-velocity filter the daemon runs beside it. (It once ran to 29 m/s
    there, 20x that filter, when EKF2's reset on the ground fell among its first positions and was
    taken for noise; whether a reset falls there varies by boot, so the mechanism's own test is
    tests/observer/test_flight_phases.py::test_a_reset_among_the_first_positions_is_no_noise.)"""
    acc = px4.record("accuracy")
    assert acc["rmse_vs_truth_mps"] < 1.5 * acc["kf_cv_rmse_vs_truth_mps"] + 0.05, acc


@pytest.fixture(scope="module")
def px4_mavsdk(tmp_path_factory):
    spec = SessionSpec("px4", "hop", speedup=5.0, source="mavsdk", daemon_args=["--truth"], timeout_s=300.0)
    return flown(spec, tmp_path_factory, "px4-mavsdk")


def test_mavsdk_against_px4(px4_mavsdk):
    f = px4_mavsdk
    rows = csv_rows(f.folder)
    assert len(rows) > 200
    summary = f.record("summary")
    assert summary["estimates"] == len(rows)
    acc = f.record("accuracy")
    assert acc["rmse_vs_log_mps"] is not None and acc["rmse_vs_log_mps"] < 3.0, acc
