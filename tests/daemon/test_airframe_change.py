"""The daemon tells of a changed airframe (issue 19): the plant's thrust per unit setpoint drops 20 %
in flight; the change is an event in the log and in every sink (Rerun's TextLog, the JSONL), and a
MAVLink STATUSTEXT from the companion that a ground station reads."""

from __future__ import annotations

import dataclasses
import socket
import time

import pytest
from daemon_helpers import Collect, free_udp_port, run_daemon
from pymavlink.dialects.v20 import common as mavlink2

from service.sinks.mavlink_out import MavlinkOutSink
from service.sources.base import parse_connect
from service.sources.pymavlink_source import PymavlinkSource
from sitl_plant.cli import PlantOptions, PlantRunner
from sitl_plant.scenario import load_scenario

RATES = {"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE_TARGET": 10.0}
STEP_AT_S = 45.0  # plant seconds: the detector arms after 20 s of flight with thrust


@pytest.mark.slow
def test_a_changed_airframe_is_told_to_logs_sinks_and_the_ground_station():
    sc = load_scenario("figure8")
    sc = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, thrust_step_at_s=STEP_AT_S,
                                                           thrust_step_factor=0.8))
    port, gcs_port = free_udp_port(), free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", gcs_port))
    gcs.setblocking(False)
    runner = PlantRunner(PlantOptions(scenario=sc, out=f"udpout:127.0.0.1:{port}", speed=10.0, duration_s=75.0,
                                      seed=1))
    runner.open()
    thread = runner.start()
    collect = Collect()
    out = MavlinkOutSink(f"udpout:127.0.0.1:{gcs_port}")
    try:
        source = PymavlinkSource(parse_connect(f"udpin://127.0.0.1:{port}"), rates_hz=RATES, rate_report_s=2.0)
        summary = run_daemon(source, [collect, out], 15.0)[1]
    finally:
        runner.stop()
        thread.join(timeout=10.0)
        assert not thread.is_alive()
    est = collect.estimates
    assert len(est) > 0 and est.t_s[-1] > STEP_AT_S + 10.0, "the plant did not fly past the change"
    changes = [(lvl, t) for lvl, t in collect.events if t.startswith("airframe changed")]
    assert len(changes) == 1, collect.texts()
    assert changes[0][0] == "warning" and "hover thrust" in changes[0][1] and "gain" in changes[0][1]
    assert summary.estimator.get("airframe change") == 1, summary.estimator
    assert out.texts_sent == 1
    # the ground station's side: STATUSTEXT chunks with one id, severity WARNING, the same text
    parser, texts = mavlink2.MAVLink(None), []
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        try:
            data = gcs.recv(4096)
        except BlockingIOError:
            if texts:
                break
            time.sleep(0.05)
            continue
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() == "STATUSTEXT":
                texts.append(msg)
    gcs.close()
    assert texts and all(m.severity == mavlink2.MAV_SEVERITY_WARNING for m in texts)
    assert len({m.id for m in texts}) == 1 and [m.chunk_seq for m in texts] == list(range(len(texts)))
    joined = "".join(m.text for m in texts)
    assert joined.startswith("pi-observer: airframe changed") and changes[0][1][:40] in joined
