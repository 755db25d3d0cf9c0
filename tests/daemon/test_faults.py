"""Acceptance (c): a refused viewer, a silent link, a reboot, garbage on the link: the daemon keeps
running, says what happened, and the estimates recover within 5 s of good data."""

from __future__ import annotations

import select
import socket
import struct
import threading
import time

import numpy as np
import pytest
from daemon_helpers import (
    Collect,
    Plant,
    ProcessPlant,
    free_udp_port,
    rmse_after,
    run_daemon,
    run_daemon_while,
    split_epochs,
    velocity_errors,
)
from pymavlink.dialects.v20 import common as mavlink2

from service.sources.base import parse_connect
from service.sources.pymavlink_source import PymavlinkSource

pytestmark = pytest.mark.network

RATES = {"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE_TARGET": 10.0}
RECOVERED_MPS = 0.5  # the 95th percentile of the error once recovered; the worst sample stays under twice it
# (a CPU-starved run delays single samples: CI's 2 loaded cores gave one of 0.53 m/s where a quiet run has 0.12)


class Relay:
    """Loopback UDP relay plant <-> daemon that can go silent, and inject datagrams toward the daemon."""

    def __init__(self, daemon_port: int, garbage=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.daemon = ("127.0.0.1", daemon_port)
        self.plant: tuple | None = None
        self.paused = threading.Event()
        self.garbage = garbage  # callable(n) -> list[bytes] injected before the n-th datagram
        self.forwarded = self.injected = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.05)[0]:
                continue
            data, addr = self.sock.recvfrom(65535)
            if self.paused.is_set():
                continue
            if addr == self.daemon:
                if self.plant is not None:
                    self.sock.sendto(data, self.plant)
                continue
            self.plant = addr
            n += 1
            if self.garbage is not None:
                for junk in self.garbage(n):
                    self.sock.sendto(junk, self.daemon)
                    self.injected += 1
            self.sock.sendto(data, self.daemon)
            self.forwarded += 1

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5.0)
        self.sock.close()


def _source(port: int, **kw) -> PymavlinkSource:
    return PymavlinkSource(parse_connect(f"udpin://127.0.0.1:{port}"), rates_hz=RATES, rate_report_s=2.0, **kw)


def _recovered_after(estimates, truths, t_back: float) -> tuple[float, float]:
    """(95th percentile of the error over [t_back + 5 s, end], seconds of scored data there); asserts
    the worst sample there is under 2 * RECOVERED_MPS."""
    t, err = velocity_errors(estimates, truths)
    window = (t >= t_back + 5.0) & np.isfinite(err)
    assert window.sum() > 30, "too little data after recovery to score"
    worst = float(np.max(err[window]))
    assert worst < 2 * RECOVERED_MPS, f"worst error after recovery {worst:.3f} m/s"
    return float(np.percentile(err[window], 95)), float(t[window][-1] - t[window][0])


@pytest.mark.slow
def test_rerun_viewer_refusing_connections_does_not_stop_estimation():
    from service.sinks.rerun_sink import RerunSink

    closed = free_udp_port()  # nothing listens on this TCP port either (loopback, just probed)
    port = free_udp_port()
    # the plant as its own process, the daemon until it has landed (a fixed 3.5 s of wall time beside a
    # loaded suite once held no estimate 5 s past the first one to score)
    plant = ProcessPlant(f"udpout:127.0.0.1:{port}", speed=4.0, duration_s=14.0)
    collect = Collect()
    viewer = RerunSink(f"connect:rerun+http://127.0.0.1:{closed}/proxy")
    plant.start()
    try:
        _daemon, summary = run_daemon_while(plant, _source(port), [viewer, collect], 14.0 / 4.0 + 30.0)
    finally:
        plant.stop()
    p95, span = _recovered_after(collect.estimates, collect.truths, collect.estimates.t_s[0])
    print(f"refused viewer: {summary.estimates} estimates, p95 error after 5 s {p95:.3f} over {span:.1f} s, "
          f"rerun errors {dict(viewer.errors)}")
    # counted against what arrived (with two CPU hogs beside the suite the plant sent 265 positions, not 400)
    skipped = sum(v for k, v in summary.estimator.items() if k.startswith("skipped"))
    delivered = summary.samples["PositionSample"]
    assert delivered > 100 and summary.estimates + skipped == delivered and collect.closed == 1
    assert sum(viewer.errors.values()) >= 1  # the sink noticed (and logged) the missing viewer
    assert p95 < RECOVERED_MPS


@pytest.mark.slow
def test_link_silent_for_10_s_then_back():
    port = free_udp_port()
    relay = Relay(port)
    plant = Plant(f"udpout:127.0.0.1:{relay.port}", speed=2.0, duration_s=80.0)
    collect = Collect()
    pause = {}

    def silence():
        time.sleep(3.0)
        relay.paused.set()
        pause["t0"] = time.monotonic()
        time.sleep(10.0)
        relay.paused.clear()

    th = threading.Thread(target=silence, daemon=True)
    plant.start()
    th.start()
    try:
        _daemon, summary = run_daemon(_source(port), [collect], 3.0 + 10.0 + 5.5, link_timeout_s=2.0)
    finally:
        plant.stop()
        relay.close()
    t = collect.estimates.t_s
    gaps = np.diff(t)
    i = int(np.argmax(gaps))
    assert gaps[i] > 15.0, f"no silence seen in the estimates (largest gap {gaps[i]:.2f} s)"
    t_back = t[i + 1]
    p95, span = _recovered_after(collect.estimates, collect.truths, t_back)
    texts = collect.texts()
    print(f"silence: gap {gaps[i]:.1f} s sim, p95 error from 5 s after return {p95:.3f} m/s over {span:.1f} s; "
          f"counts {summary.estimator}")
    assert summary.link_losses == 1 and "link lost" in texts and "link back after" in texts
    assert 9.0 < summary.longest_outage_s < 13.0
    assert summary.estimator.get("restart: gap", 0) >= 1
    assert p95 < RECOVERED_MPS


@pytest.mark.slow
def test_autopilot_reboot_time_goes_back():
    port = free_udp_port()
    collect = Collect()
    first = Plant(f"udpout:127.0.0.1:{port}", speed=2.0, duration_s=60.0, seed=1)

    def reboot():
        time.sleep(3.0)
        first.stop()  # the autopilot goes away...
        time.sleep(0.5)
        Plant(f"udpout:127.0.0.1:{port}", speed=2.0, duration_s=(6.5 - 0.5) * 2.0, seed=2).start()  # ...and boots again

    first.start()
    th = threading.Thread(target=reboot, daemon=True)
    th.start()
    _daemon, summary = run_daemon(_source(port), [collect], 3.0 + 6.5)
    th.join(timeout=5.0)
    epochs = split_epochs(collect.estimates)
    truth_epochs = split_epochs(collect.truths)
    assert len(epochs) == 2 and len(truth_epochs) == 2, "expected one reboot"
    p95, span = _recovered_after(epochs[1], truth_epochs[1], epochs[1].t_s[0])
    texts = collect.texts()
    print(f"reboot: epochs {[len(e) for e in epochs]}, p95 error from 5 s after {p95:.3f} over {span:.1f} s, "
          f"counts {summary.estimator}")
    assert summary.estimator.get("reset: time went back (reboot)", 0) == 1
    assert "reboot" in texts and texts.count("rates requested") >= 2
    assert p95 < RECOVERED_MPS


def _garbage(n: int) -> list[bytes]:
    """Every 5th datagram: random bytes, a truncated frame, a frame with a bad CRC, a NaN position from
    the vehicle (valid frame, stale time), a MAVLink 1 frame from another system, an empty datagram."""
    if n % 5:
        return []
    rng = np.random.default_rng(n)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    good = mav.attitude_encode(1000, 0.1, 0.1, 0.1, 0, 0, 0).pack(mav)
    bad_crc = good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]])
    nan_pos = mav.local_position_ned_encode(n * 10, float("nan"), 0.0, 0.0, 0, 0, 0).pack(mav)
    other = mavlink2.MAVLink(None, srcSystem=42, srcComponent=1)
    mav1 = other.heartbeat_encode(6, 8, 0, 0, 4).pack(other, force_mavlink1=True)  # a GCS, MAVLink 1
    return [rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(), good[: len(good) // 2],
            bad_crc, nan_pos, mav1, b"", struct.pack("<B", 0xFD) * 7]


@pytest.mark.slow
def test_garbage_datagrams_mixed_into_the_stream():
    # the plant as its own process, the daemon until it has landed: in-process at 4x beside a busy
    # worker it fell behind real time and the daemon's 5 s saw too little flight to score
    port = free_udp_port()
    relay = Relay(port, garbage=_garbage)
    plant = ProcessPlant(f"udpout:127.0.0.1:{relay.port}", speed=4.0, duration_s=24.0)
    collect = Collect()
    plant.start()
    try:
        _daemon, summary = run_daemon_while(plant, _source(port), [collect], 24.0 / 4.0 + 30.0)
    finally:
        plant.stop()
        relay.close()
    err = rmse_after(collect.estimates, collect.truths, 10.0)
    print(f"garbage: {relay.injected} junk datagrams, RMSE {err:.3f}; source {summary.source}; "
          f"ignored {summary.ignored}")
    assert relay.injected > 1000
    assert summary.source["bad frames"] > 100 and summary.source["truncated frames"] > 100
    assert summary.ignored.get("LOCAL_POSITION_NED: non-finite position", 0) > 50
    assert summary.ignored.get("system 42 (not the target)", 0) > 50
    assert "bad data" in collect.texts() and "system 42" in collect.texts()
    assert summary.estimator.get("reset: time went back (reboot)", 0) == 0 and "reboot" not in collect.texts()
    # counted against what arrived (a plant starved of CPU sends fewer: 465 of 486 once under load), not
    # against the wall clock: the garbage costs no position that reached the estimator
    delivered = summary.samples["PositionSample"]
    assert delivered > 100 and summary.queue_drops == 0
    # every delivered position is estimated, or skipped as a repeat (a plant starved of CPU sends its
    # held sensor reading again: 12 of 590 once under load); no other reason may take one
    skipped = {k: v for k, v in summary.estimator.items() if k.startswith("skipped")}
    repeats = skipped.pop("skipped: repeated position (held between sensor updates)", 0)
    assert not skipped and summary.estimates + repeats == delivered, (summary.estimates, delivered, summary.estimator)
    assert summary.estimates >= 0.9 * delivered, (summary.estimates, delivered)
    assert err is not None and err < 0.25
