"""Fault injection through a loopback UDP proxy (plant -> proxy -> daemon), the plant sped up.

Acceptance (issue 7): under 10 % loss with reordering and duplicates the velocity RMSE vs truth
stays within 1.5x of the clean run with the same seed; after a link loss, a reboot or a clock
jump the estimates are back within 5 s of good data; a second vehicle on the link never changes
the first one's estimates. The outage lasts PI_OBSERVER_OUTAGE_S seconds (default 10; 60 for the
long case: ``PI_OBSERVER_OUTAGE_S=60 pytest tests/reliability/test_faults_proxy.py -k dies``).
"""

from __future__ import annotations

import os
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from faultproxy import FaultProxy, epochs, errors, fly, free_udp_port, plant, recovery_s, rmse_between, run_with

from service.estimates import EstimateColumns
from service.estimator import Estimator
from service.sources.tlog_capture import TlogCapture

pytestmark = [pytest.mark.network, pytest.mark.slow]

SPEED = 4.0
DURATION_S = 40.0
SCORE_FROM_S = 10.0  # RMSE after convergence
RECOVER_S = 5.0
BOUND_MPS = 0.5


def _flight(setup=None, during=None, speed=SPEED, duration_s=DURATION_S, second=None, seed=1, **source_kw):
    """One plant flight through a FaultProxy into a daemon: (daemon, summary, sink, proxy.counts).
    ``setup(proxy)`` before the flight, ``during(proxy, runner)`` in a thread while it flies,
    ``second``: (seed, scenario, start delay s) of a second plant sending to proxy.port2."""
    dport = free_udp_port()
    proxy = FaultProxy(dport, seed=seed)
    if setup:
        setup(proxy)

    def script():
        runner = plant(proxy.port, speed, duration_s, seed=seed)
        runner.open()
        others = []
        if second is not None:
            r2 = plant(proxy.port2, speed, duration_s, seed=second[0], scenario=second[1])
            r2.open()

            def fly_later(r2=r2, delay=second[2]):
                time.sleep(max(0.0, delay))
                fly(r2)
            others.append(threading.Thread(target=fly_later, daemon=True))
        if during is not None:
            others.append(threading.Thread(target=during, args=(proxy, runner), daemon=True))
        for t in others:
            t.start()
        if second is not None and second[2] < 0:
            time.sleep(-second[2])  # the second vehicle is heard first
        fly(runner)
        for t in others:
            t.join(timeout=duration_s / speed + 70)

    try:
        daemon, summary, sink = run_with(script, dport, timeout_s=duration_s / speed + 120, **source_kw)
    finally:
        proxy.close()
    assert summary.failed is None
    return daemon, summary, sink, proxy.counts


@pytest.fixture(scope="module")
def clean():
    _d, _s, sink, counts = _flight()
    r = rmse_between(sink.estimates, sink.truths, SCORE_FROM_S)
    print(f"\nclean: {len(sink.estimates)} estimates, RMSE {r:.4f} m/s, proxy {dict(counts)}")
    return sink, r


def _ratio(sink, clean_rmse):
    r = rmse_between(sink.estimates, sink.truths, SCORE_FROM_S)
    return r, r / clean_rmse


def test_loss_reorder_duplicates_within_1_5x_of_clean(clean):
    def setup(p):
        p.loss, p.reorder, p.dup, p.jitter_s = 0.10, 0.10, 0.05, 0.002

    _, summary, sink, counts = _flight(setup)
    r, ratio = _ratio(sink, clean[1])
    print(f"\n10% loss + 10% reorder + 5% dup: RMSE {r:.4f} m/s = {ratio:.3f}x clean; proxy {dict(counts)}; "
          f"estimator {summary.estimator}")
    assert counts["lost"] > 0.07 * counts["plant -> daemon"] and counts["reordered"] > 0 and counts["duplicated"] > 0
    assert summary.estimator.get("skipped: duplicate", 0) > 0 and summary.estimator.get("skipped: out of order", 0) > 0
    assert ratio <= 1.5


@pytest.mark.parametrize("loss", [0.01, 0.30])
def test_loss_range(clean, loss):
    _, _summary, sink, counts = _flight(lambda p: setattr(p, "loss", loss))
    r, ratio = _ratio(sink, clean[1])
    print(f"\n{loss:.0%} loss: RMSE {r:.4f} m/s = {ratio:.3f}x clean; proxy {dict(counts)}")
    assert np.isfinite(r) and ratio <= (1.5 if loss <= 0.1 else 3.0)


def test_bursts_delay_jitter(clean):
    def setup(p):
        p.burst_p, p.burst_len, p.delay_s, p.jitter_s = 0.01, (5, 30), 0.02, 0.02

    _, summary, sink, counts = _flight(setup)
    r, ratio = _ratio(sink, clean[1])
    print(f"\nbursts + 20 ms delay + 20 ms jitter: RMSE {r:.4f} m/s = {ratio:.3f}x clean; proxy {dict(counts)}; "
          f"estimator {summary.estimator}")
    assert counts["bursts"] >= 3
    assert ratio <= 1.5


def test_flood_of_unrelated_messages(clean):
    _, summary, sink, counts = _flight(lambda p: setattr(p, "flood", 5))
    r, ratio = _ratio(sink, clean[1])
    print(f"\nflood x5: RMSE {r:.4f} m/s = {ratio:.3f}x clean; proxy {dict(counts)}; queue drops {summary.queue_drops}")
    assert counts["flood frames"] > 10_000
    assert ratio <= 1.5 and summary.queue_drops == 0


def test_link_dies_and_comes_back():
    outage = float(os.environ.get("PI_OBSERVER_OUTAGE_S", "10"))
    speed, before, after = 1.0, 8.0, 12.0
    marks = {}

    def during(p, runner):
        time.sleep(before)
        p.dead = True
        time.sleep(outage)
        p.dead = False
        marks["back_t"] = runner.sim.t_s  # autopilot time when good data resumes

    _daemon, summary, sink, counts = _flight(during=during, speed=speed, duration_s=before + outage + after)
    rec = recovery_s(sink.estimates, sink.truths, marks["back_t"], BOUND_MPS)
    t, err = errors(sink.estimates, sink.truths)
    print(f"\nlink dead {outage:g} s: recovered in {rec:.2f} s (error < {BOUND_MPS} m/s after that); "
          f"link losses {summary.link_losses}, longest outage {summary.longest_outage_s:.1f} s; proxy {dict(counts)}; "
          f"back at {marks['back_t']:.2f} s; the last errors {np.round(err[-8:], 2)} at {np.round(t[-8:], 2)}; "
          f"estimator {summary.estimator}")
    from service.scoring import scored
    print("the last estimates", np.round(sink.estimates.vel_ned[-8:], 2).tolist(), "truth there",
          np.round(scored(sink.estimates.take(slice(-8, None)), sink.truths), 2).tolist(),
          "truth times", np.round(sink.truths.t_s[-12:], 3).tolist())
    assert summary.link_losses == 1 and summary.longest_outage_s >= outage - 0.5
    assert rec <= RECOVER_S


def test_autopilot_reboot():
    dport = free_udp_port()
    proxy = FaultProxy(dport)
    t_first = 20.0

    def script():
        a = plant(proxy.port, SPEED, t_first, seed=1)
        fly(a)  # flies 20 s and closes: the autopilot is gone
        time.sleep(1.0)
        b = plant(proxy.port, SPEED, 30.0, seed=2)  # boots again: time_boot_ms from 0
        fly(b)

    try:
        _daemon, summary, sink = run_with(script, dport, timeout_s=60.0)
    finally:
        proxy.close()
    ep_est, ep_truth = epochs(sink.estimates), epochs(sink.truths)
    assert len(ep_est) == 2 and len(ep_truth) == 2
    rec = recovery_s(ep_est[1], ep_truth[1], ep_est[1].t_s[0], BOUND_MPS)
    print(f"\nreboot: recovered in {rec:.2f} s of the new boot; estimator {summary.estimator}")
    assert summary.estimator.get("reset: time went back (reboot)", 0) == 1
    assert rec <= RECOVER_S


@pytest.mark.parametrize("jump_s", [30.0, -15.0])
def test_autopilot_clock_jump(jump_s):
    marks = {}

    def during(p, runner):
        time.sleep(20.0 / SPEED)
        marks["t"] = runner.sim.t_s + jump_s
        p.clock_offset_ms = int(jump_s * 1000)

    _, summary, sink, _counts = _flight(during=during)
    ep_est = epochs(sink.estimates)
    ep_truth = epochs(sink.truths)
    est, truth = ep_est[-1], ep_truth[-1]
    rec = recovery_s(est, truth, marks["t"], BOUND_MPS)
    print(f"\nclock jump {jump_s:+g} s: recovered in {rec:.2f} s; estimator {summary.estimator}")
    assert rec <= RECOVER_S


def _first_vehicle_alone(capture: Path) -> EstimateColumns:
    """The estimates of the frames the daemon received from system 1 alone (its capture of the
    link with the other system's frames taken out), through a fresh Estimator as replay runs it."""
    from pymavlink import mavutil

    from service.replay.tlog_reader import TlogSource

    alone = capture.with_name("alone.tlog")
    log = mavutil.mavlink_connection(str(capture), dialect="ardupilotmega")
    with open(alone, "wb") as out:
        while (m := log.recv_match()) is not None:
            if m.get_type() != "BAD_DATA" and m.get_srcSystem() == 1:
                out.write(struct.pack(">Q", int(round(m._timestamp * 1e6))) + m.get_msgbuf())
    est = Estimator(deferred=True)
    for sample in TlogSource(alone):
        est.push(sample)
    return est.flush()


@pytest.mark.parametrize("delay_s, target", [(1.0, None), (-1.0, 1)],
                         ids=["second-heard-later-auto-target", "second-heard-first-target-1"])
def test_second_vehicle_changes_nothing(tmp_path, delay_s, target):
    """Auto target locks onto the first autopilot heard; with the second vehicle heard first the
    service must be told the target (source.target_system), and then nothing changes either: the
    first vehicle's estimates are those its own frames give without the second's (its frames as the
    daemon received them, from its capture of the link: what a loaded machine dropped, it dropped
    for both)."""
    capture = tmp_path / "link.tlog"
    _, summary, sink, counts = _flight(second=(9, "aggressive", delay_s), target_system=target,
                                       capture=TlogCapture(capture, fsync=False))
    assert counts["second vehicle"] > 1000
    assert summary.ignored.get("system 2 (not the target)", 0) > 1000
    base = _first_vehicle_alone(capture)
    got = sink.estimates
    assert len(got) > 1000
    assert np.array_equal(base.t_s, got.t_s), "the second vehicle changed which estimates the first one got"
    dv = float(np.max(np.abs(base.vel_ned - got.vel_ned)))
    dw = float(np.max(np.abs(base.weights - got.weights)))
    print(f"\nsecond vehicle ({delay_s:+g} s, target {target}): {counts['second vehicle']} of its datagrams, "
          f"ignored {summary.ignored.get('system 2 (not the target)')}, max |dv| {dv:.3g}, max |dW| {dw:.3g}")
    assert dv <= 1e-9 and dw <= 1e-9
