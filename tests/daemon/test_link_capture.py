"""Issue 18 on the daemon's side: the waiting status says what is missing and why; the source asks
a simulator for its truth by autopilot; ``--tlog`` captures the link as a standard tlog whose
replay gives the live run's estimates (against the plant on loopback); its errors at start."""

from __future__ import annotations

import asyncio
import csv
import logging
import socket
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import Collect, Plant, free_udp_port, run_daemon
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from service.daemon import Daemon
from service.estimator import Estimator
from service.replay.run import ReplayOptions, replay_file
from service.samples import AttitudeSample, PositionSample
from service.sinks.csv_sink import format_row
from service.sources.base import LinkEvent, Received, Source, parse_connect
from service.sources.pymavlink_source import PymavlinkSource
from service.sources.tlog_capture import TlogCapture

DEAD = "/proc/pi-observer-test/x"  # a path nobody can create (root included)


class Scripted(Source):
    async def open(self) -> None: ...
    async def close(self) -> None: ...


def _att(t: float) -> AttitudeSample:
    return AttitudeSample(t, np.array([1.0, 0.0, 0.0, 0.0]))


def _pos(t: float) -> PositionSample:
    return PositionSample(t, np.array([0.0, 1e-3 * t, -10.0]), np.zeros(3), "LOCAL_POSITION_NED")


# --- the waiting status -----------------------------------------------------------------------------
def test_waiting_says_what_is_missing_and_why():
    d = Daemon(Scripted(), Estimator(), [])
    d._rate_mark = (100.0, Counter())
    assert d.waiting_reason(100.5) == "no telemetry yet"
    for k in range(48):  # one second of attitude, no position (ArduPilot before EKF3 has GPS)
        d.handle(Received(_att(k / 48), 0))
    why = d.waiting_reason(101.5)
    assert why.startswith("no position yet (attitude flowing at 48 Hz): the autopilot's estimator has none")
    assert d.waiting_reason(102.5) == "no telemetry since the last report (and no position yet)"

    px4 = Daemon(Scripted(), Estimator(), [])  # PX4 before EKF2 aligns: positions, no attitude
    px4._rate_mark = (0.0, Counter())
    for k in range(60):
        px4.handle(Received(_pos(k / 30), 0))
    why = px4.waiting_reason(2.0)
    assert why.startswith("no attitude yet (positions flowing at 30 Hz, 60 skipped): the autopilot sends none")
    for k in range(60, 70):
        px4.handle(Received(_att(k / 30), 0))
        px4.handle(Received(_pos(k / 30 + 0.001), 0))
    assert px4.estimates > 0 and px4.waiting_reason(3.0) is None  # estimating: nothing to explain


def test_the_running_daemon_logs_the_reason_while_it_waits(caplog):
    async def go():
        src = Scripted()
        d = Daemon(src, Estimator(), [Collect()], link_timeout_s=0.3)
        run = asyncio.create_task(d.run(None, install_signals=False))
        for k in range(40):
            src._emit(_att(k * 0.02))
            await asyncio.sleep(0.02)
        d.stop()
        await run

    with caplog.at_level(logging.WARNING, logger="pi_observer.daemon"):
        asyncio.run(go())
    msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(m.startswith("no position yet (attitude flowing at ") for m in msgs), msgs
    assert "no telemetry yet" not in msgs


# --- asking for the truth -----------------------------------------------------------------------------
class Vehicle:
    """A scripted autopilot on loopback UDP that acks every SET_MESSAGE_INTERVAL and notes it."""

    def __init__(self, autopilot: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.autopilot = autopilot
        self.asked: list[tuple[int, float]] = []

    async def serve(self, until: float) -> None:
        loop = asyncio.get_running_loop()
        peer = None
        while time.monotonic() < until:
            try:
                data, peer = await asyncio.wait_for(loop.sock_recvfrom(self.sock, 65535), 0.2)
            except TimeoutError:
                data = b""
            if peer is None:
                continue
            out = [self.mav.heartbeat_encode(2, self.autopilot, 0, 0, 4)]
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                    self.asked.append((int(m.param1), round(1e6 / m.param2, 3)))
                    out.append(self.mav.command_ack_encode(m.command, 0, 0, 0, 255, 191))
            for msg in out:
                await loop.sock_sendto(self.sock, msg.pack(self.mav), peer)
                self.mav.seq = (self.mav.seq + 1) % 256


@pytest.mark.network
@pytest.mark.parametrize("autopilot, rates, expect", [
    (3, {"LOCAL_POSITION_NED": 30.0}, [(32, 30.0), (108, 25.0), (245, 2.0)]),  # ArduPilot: SIM_STATE
    (12, {"LOCAL_POSITION_NED": 30.0}, [(32, 30.0), (115, 25.0), (245, 2.0)]),  # PX4: HIL_STATE_QUATERNION
    (3, {"SIM_STATE": 50.0}, [(108, 50.0), (245, 2.0)]),  # the rates name it: their rate, asked once
])
def test_the_source_asks_for_the_truth_of_its_autopilot(autopilot, rates, expect):
    async def go():
        veh = Vehicle(autopilot)
        src = PymavlinkSource(parse_connect(f"udpout://127.0.0.1:{veh.port}"), local_port=0, rates_hz=rates,
                              rate_report_s=0.2, truth_hz=25.0)
        await src.open()
        try:
            await veh.serve(time.monotonic() + 2.5)
        finally:
            await src.close()
        events = []
        while not src.queue.empty():
            item = src.queue.get_nowait().item
            if isinstance(item, LinkEvent):
                events.append(item.text)
        return veh.asked, events

    asked, events = asyncio.run(go())
    assert asked[:len(expect)] == expect, asked
    if len(rates) == 1 and "SIM_STATE" not in rates:
        name = "SIM_STATE" if autopilot == 3 else "HIL_STATE_QUATERNION"
        assert any(f"{name} 25 Hz accepted (the simulator's truth)" in e for e in events), events


# --- the capture -----------------------------------------------------------------------------------
def test_capture_is_on_disk_within_a_second_and_a_bad_path_fails_at_once(tmp_path):
    cap = TlogCapture(tmp_path / "c.tlog", flush_s=0.5, fsync=False)
    frame = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mavlink2.MAVLink(None, 1, 1))
    for k in range(100):
        cap.write(1_700_000_000_000_000 + k, frame)
    time.sleep(1.0)
    assert (tmp_path / "c.tlog").stat().st_size == 100 * (8 + len(frame))  # written before close
    cap.close()
    cap.close()
    assert not cap.failed and cap.frames == 100
    small = TlogCapture(tmp_path / "s.tlog", max_buffer=3 * (8 + len(frame)), flush_s=30.0)
    for k in range(5):
        small.write(k, frame)
    small.close()
    assert small.dropped == 2 and small.failed and "2 frames dropped" in small.describe_failure()
    with pytest.raises(OSError):
        TlogCapture(DEAD)


@pytest.mark.slow
@pytest.mark.network
def test_a_capture_replays_to_the_live_estimates(tmp_path):
    port = free_udp_port()
    speed, flight_s = 4.0, 16.0
    plant = Plant(f"udpout:127.0.0.1:{port}", speed=speed, duration_s=flight_s + 4)
    path = tmp_path / "link" / "capture.tlog"
    source = PymavlinkSource(parse_connect(f"udpin://127.0.0.1:{port}"), rate_report_s=1.0, queue_size=1 << 16,
                             rates_hz={"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 50.0},
                             capture=TlogCapture(path))
    live = Collect()
    plant.start()
    try:
        _daemon, summary = run_daemon(source, [live], flight_s / speed)
    finally:
        plant.stop()
    assert summary.queue_drops == 0 and summary.failed_outputs == []
    # every frame received is in the capture, as a standard tlog that pymavlink reads
    conn = mavutil.mavlink_connection(str(path))
    names: Counter[str] = Counter()
    stamps = []
    while (m := conn.recv_match()) is not None:
        names[m.get_type()] += 1
        stamps.append(m._timestamp)
    assert sum(names.values()) == source.counts["frames"] > 500
    assert names["LOCAL_POSITION_NED"] > 100 and names["HIL_STATE_QUATERNION"] > 100
    assert np.all(np.diff(stamps) >= 0) and abs(stamps[-1] - time.time()) < 60.0  # the wall clock, in order
    # pi-observer replay of the capture: the live run's estimates, row for row
    out = tmp_path / "replay" / "estimates.csv"
    rep = replay_file(path, ReplayOptions(csv=str(out)))
    assert rep.error is None, rep.error
    est = live.estimates
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    assert rep.samples_used == len(est) == len(rows) > 100
    for k, row in enumerate(rows):
        mine = format_row(est.t_s[k], est.vel_ned[k], est.ref_vel_ned[k], np.full(3, np.nan), 0.0).split(",")
        assert row[:7] == mine[:7], (k, row, mine)
    assert rep.truth_source == "HIL_STATE_QUATERNION" and rep.rmse_vs_truth_mps is not None


def _main(capsys, *args: str) -> tuple[int, str]:
    from service.cli import main

    try:
        rc = main(list(args))
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def test_tlog_errors_at_start_name_the_flag_or_key(tmp_path, capsys):
    rc, err = _main(capsys, "run", "--tlog", f"{DEAD}.tlog", "--duration", "1")
    assert rc == 2 and err.count("\n") == 1 and "--tlog" in err and DEAD in err
    rc, err = _main(capsys, "run", "--source", "mavsdk", "--tlog", str(tmp_path / "x.tlog"), "--duration", "1")
    assert rc == 2 and err.count("\n") == 1 and "--tlog" in err and "MAVSDK" in err and "pymavlink" in err
    cfg = tmp_path / "service.toml"
    cfg.write_text(f'[sinks]\ntlog = "{DEAD}.tlog"\n')
    rc, err = _main(capsys, "run", "--config", str(cfg), "--duration", "1")
    assert rc == 2 and "sinks.tlog" in err and str(cfg) in err
    cfg.write_text('[source]\ntruth = true\ntruth_hz = 0\n')
    rc, err = _main(capsys, "run", "--config", str(cfg), "--duration", "1")
    assert rc == 2 and "source.truth_hz" in err


def test_help_says_the_mavsdk_source_has_no_frames(capsys):
    from service.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--tlog FILE" in out and "MAVSDK hands over no raw frames" in out and "--truth" in out


def test_config_keys_reach_the_source(tmp_path):
    from service.daemon import build_source
    from service.service_config import load_service_config

    cfg = tmp_path / "service.toml"
    cfg.write_text(f'[source]\ntruth = true\ntruth_hz = 10\n[sinks]\ntlog = "{tmp_path / "c.tlog"}"\n')
    src = build_source(load_service_config(cfg))
    try:
        assert src.truth_hz == 10.0 and src.capture is not None and Path(src.capture.path) == tmp_path / "c.tlog"
    finally:
        asyncio.run(src.close())
    assert not load_service_config().source.truth  # off by default: a real vehicle has no truth
