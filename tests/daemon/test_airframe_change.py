"""The daemon tells of a changed airframe (issue 19): the plant's thrust per unit setpoint drops 20 %
in flight; the change is an event in the log and in every sink (Rerun's TextLog, the JSONL), and a
MAVLink STATUSTEXT from the companion that a ground station reads."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
from daemon_helpers import Collect, ProcessPlant, free_udp_port, run_daemon_while
from pymavlink.dialects.v20 import common as mavlink2

from service.sinks.mavlink_out import MavlinkOutSink
from service.sources.base import parse_connect
from service.sources.pymavlink_source import PymavlinkSource

RATES = {"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE_TARGET": 10.0}
ROOT = Path(__file__).resolve().parents[2]
STEP_AT_S = 45.0  # plant seconds: the detector arms after 20 s of flight with thrust


@pytest.mark.slow
def test_a_changed_airframe_is_told_to_logs_sinks_and_the_ground_station(tmp_path):
    scenario = tmp_path / "figure8-weak.toml"  # figure8, its thrust per unit setpoint 0.8x from STEP_AT_S
    text = (ROOT / "config" / "scenarios" / "figure8.toml").read_text()
    scenario.write_text(text.replace("[plant]\n", f"[plant]\nthrust_step_at_s = {STEP_AT_S}\n"
                                                   "thrust_step_factor = 0.8\n", 1))
    port, gcs_port = free_udp_port(), free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", gcs_port))
    gcs.settimeout(0.05)
    texts: list = []
    listening = threading.Event()
    listening.set()

    def listen() -> None:  # a ground station reads all the time (an unread socket's buffer fills and drops)
        parser = mavlink2.MAVLink(None)
        while listening.is_set():
            try:
                data = gcs.recv(65536)
            except TimeoutError:
                continue
            texts.extend(m for m in parser.parse_buffer(data) or [] if m.get_type() == "STATUSTEXT")

    reader = threading.Thread(target=listen, daemon=True)
    reader.start()
    # the plant in its own process (no GIL shared with the daemon), the daemon until it has landed
    plant = ProcessPlant(f"udpout:127.0.0.1:{port}", speed=10.0, duration_s=75.0, scenario=str(scenario))
    collect = Collect()
    out = MavlinkOutSink(f"udpout:127.0.0.1:{gcs_port}")
    source = PymavlinkSource(parse_connect(f"udpin://127.0.0.1:{port}"), rates_hz=RATES, rate_report_s=2.0)
    plant.start()
    try:
        summary = run_daemon_while(plant, source, [collect, out], 60.0)[1]
    finally:
        err = plant.stop()
    assert plant.proc is not None and plant.proc.returncode == 0, err[-2000:]
    est = collect.estimates
    assert len(est) > 0 and est.t_s[-1] > STEP_AT_S + 10.0, "the plant did not fly past the change"
    changes = [(lvl, t) for lvl, t in collect.events if t.startswith("airframe changed")]
    assert len(changes) == 1, (collect.texts(), summary.source)
    assert changes[0][0] == "warning" and "hover thrust" in changes[0][1] and "gain" in changes[0][1]
    assert summary.estimator.get("airframe change") == 1, summary.estimator
    assert out.texts_sent == 1
    # the ground station's side: STATUSTEXT chunks with one id, severity WARNING, the same text
    deadline = time.monotonic() + 2.0
    while not texts and time.monotonic() < deadline:
        time.sleep(0.05)
    listening.clear()
    reader.join(timeout=2.0)
    gcs.close()
    assert texts and all(m.severity == mavlink2.MAV_SEVERITY_WARNING for m in texts)
    assert len({m.id for m in texts}) == 1 and [m.chunk_seq for m in texts] == list(range(len(texts)))
    joined = "".join(m.text for m in texts)
    assert joined.startswith("pi-observer: airframe changed") and changes[0][1][:40] in joined
