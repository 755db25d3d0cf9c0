"""MavlinkOutSink against a loopback pymavlink receiver: values, ids, rate limit, refused port."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil

from service.estimator import Estimate
from service.sinks.mavlink_out import MavlinkOutSink, parse_udpout

pytestmark = pytest.mark.network


def est(t: float, k: int) -> Estimate:
    z = np.zeros(3)
    return Estimate(t_s=t, vel_ned=np.array([0.5 + k, -1.25, 0.125 * k]), pos_ned=np.array([1.0, 2.0, -3.0]),
                    meas_pos_ned=z, weights=np.array([19.5, -0.25, -0.2, 0.0, 0.3, 0.1 * k]), residual=z,
                    innovation=z, ref_vel_ned=None)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def receive(conn, until: float) -> list:
    msgs = []
    while time.monotonic() < until:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_type() != "BAD_DATA":
            msgs.append(m)
    return msgs


def test_parse_udpout():
    assert parse_udpout("udpout:127.0.0.1:14551") == ("127.0.0.1", 14551)
    for bad in ("udpin:127.0.0.1:1", "udpout:127.0.0.1", "tcp:127.0.0.1:5760"):
        with pytest.raises(ValueError):
            parse_udpout(bad)


def test_receiver_gets_values_from_the_configured_ids_at_the_rate():
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    try:
        sink = MavlinkOutSink(f"udpout:127.0.0.1:{port}", source_system=42, source_component=191, rate_hz=10,
                              weights=True, odometry=True)
        sent = [est(5.0 + 0.02 * k, k) for k in range(50)]  # 50 Hz for 1 s of (given) wall clock
        for k, e in enumerate(sent):
            sink.estimate(e, 1000.0 + 0.02 * k)
        sink.close()
        msgs = receive(rx, time.monotonic() + 1.0)
    finally:
        rx.close()
    assert sink.published == 10 and sink.skipped == 40  # 10 Hz of a 50 Hz stream
    assert not sink.errors
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(42, 191)}
    vects = [m for m in msgs if m.get_type() == "DEBUG_VECT"]
    assert [m.name for m in vects] == ["PIOBS_V"] * 10
    chosen = [sent[k] for k in range(0, 50, 5)]
    for m, e in zip(vects, chosen):
        assert m.time_usec == round(e.t_s * 1e6)
        np.testing.assert_allclose([m.x, m.y, m.z], e.vel_ned, rtol=1e-6)
    named = [m for m in msgs if m.get_type() == "NAMED_VALUE_FLOAT"]
    wn = [m for m in named if m.name == "PIOBS_WN"]
    np.testing.assert_allclose([m.value for m in wn], [e.w_norm for e in chosen], rtol=1e-6)
    assert [m.time_boot_ms for m in wn] == [round(e.t_s * 1e3) for e in chosen]
    gain = [m.value for m in named if m.name == "PIOBS_GAIN"]
    np.testing.assert_allclose(gain, [19.5] * 10, rtol=1e-6)
    assert {m.name for m in named} == {"PIOBS_WN", "PIOBS_GAIN", "PIOBS_DN", "PIOBS_DE", "PIOBS_DD", "PIOBS_BN",
                                       "PIOBS_BE"}
    odo = [m for m in msgs if m.get_type() == "ODOMETRY"]
    assert len(odo) == 10 and odo[0].estimator_type == mavutil.mavlink.MAV_ESTIMATOR_TYPE_NAIVE
    np.testing.assert_allclose([odo[0].vx, odo[0].x, odo[0].z], [0.5, 1.0, -3.0], rtol=1e-6)
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert len(hb) == 1 and hb[0].type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER  # 1 Hz, 0.98 s of clock


def test_refused_port_is_counted_not_raised():
    port = free_udp_port()  # nobody listens: loopback answers ICMP port unreachable
    sink = MavlinkOutSink(f"udpout:127.0.0.1:{port}", rate_hz=0)
    for k in range(20):
        sink.estimate(est(k * 0.1, k), k * 0.1)
        time.sleep(0.002)
    sink.close()
    sink.close()
    assert sink.published == 20
    assert sum(n for kind, n in sink.errors.items() if kind.startswith("send")) > 0
