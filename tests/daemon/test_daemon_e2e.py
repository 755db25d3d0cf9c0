"""Acceptance (a), (b): plant -> daemon over loopback -> sinks; velocity RMSE against truth."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from daemon_helpers import Collect, ProcessPlant, free_udp_port, rmse_after, run_daemon_while

from service.sources.base import parse_connect
from service.sources.mavsdk_source import MavsdkSource
from service.sources.pymavlink_source import PymavlinkSource

pytestmark = pytest.mark.network

RATES = {"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE_TARGET": 10.0}
SPEED = 2.0  # sim seconds per wall second: at 4x a loaded CI machine starved the in-process plant and
# daemon (the plant 0.55 s behind real time) and the RMSE after 20 s read 0.32 once (0.06 here)
FLIGHT_S = 30.0  # sim seconds: 20 s to converge, then 10 s scored


@pytest.mark.slow
def test_pymavlink_source_end_to_end_with_rerun_file(tmp_path):
    from service.sinks.rerun_sink import RerunSink

    port = free_udp_port()
    plant = ProcessPlant(f"udpout:127.0.0.1:{port}", speed=SPEED, duration_s=FLIGHT_S + 4)
    collect = Collect()
    rrd = tmp_path / "run.rrd"
    source = PymavlinkSource(parse_connect(f"udpin://127.0.0.1:{port}"), rates_hz=RATES, rate_report_s=2.0)
    plant.start()
    try:
        _daemon, summary = run_daemon_while(plant, source, [collect, RerunSink(f"save:{rrd}")], FLIGHT_S / SPEED + 30)
    finally:
        print("plant:", plant.stop().strip() or "(nothing on stderr)")
    err = rmse_after(collect.estimates, collect.truths, 20.0)
    ref = rmse_after_ref(collect)
    print(f"pymavlink e2e: {summary.estimates} estimates, RMSE after 20 s {err:.4f} m/s (EKF reference {ref:.4f})")
    explain(summary, collect)
    assert err is not None and math.isfinite(err)
    assert 0.01 < err < 0.25, err
    # ... and matches the accuracy benchmark for that scenario at the daemon's rate (within 20 %)
    bench = benchmark_rmse(rate_hz=RATES["LOCAL_POSITION_NED"], duration_s=FLIGHT_S + 4)
    print(f"accuracy benchmark, figure8 at 30 Hz, same length, 5 seeds: {bench:.4f} m/s")
    assert abs(err / bench - 1.0) < 0.2, (err, bench)
    assert summary.estimates > 0.9 * 30 * FLIGHT_S * 0.9
    assert summary.sink_errors == {} and summary.queue_drops == 0
    texts = collect.texts()
    assert "rates requested" in texts and "accepted" in texts and "rates measured" in texts
    assert collect.closed == 1
    check_rrd(rrd, collect)


def explain(summary, collect) -> None:
    """What the run saw (printed: pytest shows it when an assertion fails): the summary, the
    warnings, and the error per 2 s of autopilot time."""
    import numpy as np
    from daemon_helpers import velocity_errors

    print("\n".join(summary.lines()))
    print("\n".join(f"{lvl}: {text}" for lvl, text in collect.events if lvl != "info"))
    t, e = velocity_errors(collect.estimates, collect.truths)
    cols, tr = collect.estimates, collect.truths
    if len(cols.t_s) > 100 and len(tr.t_s) > 100:  # a timing fault shows as an error that a shift removes
        from service.scoring import rmse, truth_at
        late = cols.t_s >= cols.t_s[0] + 10.0
        lags = np.arange(-0.5, 0.501, 0.01)
        errs = [rmse(cols.vel_ned, truth_at(cols.t_s + lag, tr.t_s, tr.vel_ned), late) or np.inf for lag in lags]
        k = int(np.argmin(errs))
        print(f"truth shifted by {lags[k]:+.2f} s fits best: RMSE after 10 s {errs[k]:.3f} (unshifted "
              f"{errs[len(lags) // 2]:.3f}); weights at the end {np.round(cols.weights[-1], 3).tolist()}")
    if len(t):
        bins = np.arange(np.floor(t[0]), t[-1] + 2.0, 2.0)
        print("error per 2 s:", " ".join(f"{b:.0f}:{np.sqrt(np.nanmean(e[(t >= b) & (t < b + 2)] ** 2)):.2f}"
                                        for b in bins if ((t >= b) & (t < b + 2) & np.isfinite(e)).any()))


def check_rrd(rrd: Path, collect) -> None:
    """The .rrd passes `rerun rrd verify` and holds estimates, reference and weights for the whole run."""
    import shutil
    import subprocess
    import sys

    import numpy as np

    from pi_tools.rrd_read import as_array, read_entity
    from service.sinks import blueprint as bp

    rerun_cli = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    r = subprocess.run([rerun_cli, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    t, vals = read_entity(rrd, bp.VELOCITY["north"])
    got = as_array(vals)
    est = collect.estimates
    assert len(t) == len(est) and np.allclose(t, est.t_s, atol=1e-6)
    assert np.allclose(got[:, 0], est.vel_ned[:, 0])  # the estimate
    assert np.allclose(got[:, 1], est.ref_vel_ned[:, 0], equal_nan=True)  # the autopilot's reference
    _, w = read_entity(rrd, bp.WEIGHTS)
    assert np.allclose(as_array(w), est.weights)


def benchmark_rmse(rate_hz: float, duration_s: float) -> float:
    """The accuracy benchmark's flight-observer RMSE (after 20 s) on figure8, mean of 5 seeds."""
    from pi_tools.bench.accuracy import Case, prepare, run_causal, scores
    from service.observer.flight import FlightObserver
    from sitl_plant.scenario import load_scenario

    s = prepare(load_scenario("figure8"), [1, 2, 3, 4, 5], Case("daemon-rate", 0.05, rate_hz), duration_s=duration_s)
    vel, _ = run_causal(FlightObserver(batch=5), s)
    return float(scores(s.t[0], vel, s.vel_true)["rmse"].mean())


def rmse_after_ref(collect) -> float:

    from service.scoring import rmse, scored

    cols = collect.estimates
    return rmse(cols.ref_vel_ned, scored(cols, collect.truths), cols.t_s >= cols.t_s[0] + 20.0)


@pytest.mark.slow
@pytest.mark.parametrize("position_time", ["matched"])
def test_mavsdk_source_end_to_end(position_time, tmp_path):
    from service.sinks.rerun_sink import RerunSink

    # in real time, the plant in its own process: MAVSDK's core drops callbacks a starved Python side
    # does not take in time ("a subscriber is not keeping up"); at 4x one such stall on a loaded CI
    # machine cost 2 s of simulated attitude inside the 10 s scored (RMSE 0.31 once), at 2x it did again
    # beside the install tests on the other worker (0.311), and at 1x with the plant a thread of this
    # process (its GIL shared with the daemon) beside a wheel's kernel compile (0.309)
    speed = SPEED / 2
    plant = ProcessPlant(f"udpin:127.0.0.1:{free_udp_port()}", speed=speed, duration_s=FLIGHT_S + 4)
    collect = Collect()
    rrd = tmp_path / "run.rrd"
    source = MavsdkSource(parse_connect(f"udpout://127.0.0.1:{plant.port}"), rates_hz=RATES,
                          position_time=position_time, rate_report_s=2.0)
    plant.start()
    try:
        _daemon, summary = run_daemon_while(plant, source, [collect, RerunSink(f"save:{rrd}")], FLIGHT_S / speed + 30)
    finally:
        print("plant:", plant.stop().strip() or "(nothing on stderr)")
    check_rrd(rrd, collect)
    err = rmse_after(collect.estimates, collect.truths, 20.0)
    print(f"mavsdk e2e ({position_time}): {summary.estimates} estimates, RMSE after 20 s {err:.4f} m/s, "
          f"source {summary.source}, ignored {summary.ignored}, estimator {summary.estimator}")
    explain(summary, collect)
    assert err is not None and math.isfinite(err)
    assert 0.01 < err < 0.25, err
    bench = benchmark_rmse(rate_hz=RATES["LOCAL_POSITION_NED"], duration_s=FLIGHT_S + 4)
    # the accuracy benchmark's figure, within 30 %: MAVSDK's PositionVelocityNed carries no time, so the
    # positions are timed by arrival (ClockMap), and arrival jitters on a loaded machine (CI: +21 %)
    assert abs(err / bench - 1.0) < 0.3, (err, bench)
    assert summary.samples.get("ThrustSample", 0) > 0 and summary.samples.get("GroundTruth", 0) > 0
    assert "rates requested" in collect.texts()
