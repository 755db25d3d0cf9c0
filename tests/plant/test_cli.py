"""Acceptance (e, g): the ``sitl-plant`` command line: help, flag errors, runs, signals, determinism."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import ClassVar

import pytest

from sitl_plant.cli import main
from sitl_plant.tlog import read_tlog
from sitl_plant.truthlog import read_truth

SCRIPT = Path(sys.executable).with_name("sitl-plant")
CMD = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "sitl_plant.cli"]
TIMEOUT_S = 30.0


def run_cli(*args: str, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run(CMD + list(args), capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def test_help_lists_the_flags():
    r = run_cli("--help")
    assert r.returncode == 0
    for flag in ("--scenario", "--out", "--tlog", "--truth", "--speed", "--fast", "--duration", "--seed",
                 "--list-scenarios", "--rate", "udpout:", "tcpin:", "serial://", "14540"):
        assert flag in r.stdout, flag


def test_list_scenarios():
    r = run_cli("--list-scenarios")
    assert r.returncode == 0
    assert any(line.startswith("figure8\t") for line in r.stdout.splitlines())


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--speed", "-1"], "--speed"),
        (["--speed", "fast"], "--speed"),
        (["--duration", "0"], "--duration"),
        (["--duration", "soon"], "--duration"),
        (["--seed", "-4"], "--seed"),
        (["--out", "carrier-pigeon:1:2"], "--out"),
        (["--out", "udpout:127.0.0.1:99999"], "--out"),
        (["--out", "serial:///dev/no-such-tty:57600"], "--out"),
        (["--truth", "truth.txt"], "--truth"),
        (["--rate", "NOT_A_MSG=5"], "--rate"),
        (["--rate", "ATTITUDE=-3"], "--rate"),
        (["--mode", "HOVERISH"], "--mode"),
        (["--home", "100,0,0"], "--home"),
        (["--scenario", "no_such_scenario"], "--scenario"),
        (["--tlog", "/no/such/dir/x.tlog", "--fast", "--duration", "1"], "--tlog"),
        (["--fast", "--speed", "2"], "--speed"),
        (["--frobnicate"], "--frobnicate"),
    ],
)
def test_bad_flag_is_one_line_error_exit_2(args, flag):
    r = run_cli(*args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("sitl-plant: error:") and flag in lines[0]
    assert r.stdout == ""


def test_main_returns_exit_2_in_process(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--speed", "nope"])
    assert exc.value.code == 2
    assert "--speed" in capsys.readouterr().err


def test_fast_run_writes_logs_and_reports(tmp_path):
    tlog, truth = tmp_path / "f.tlog", tmp_path / "f.parquet"
    r = run_cli("--scenario", "figure8", "--fast", "--duration", "5", "--seed", "1", "--out",
                "udpout:127.0.0.1:9", "--tlog", str(tlog), "--truth", str(truth), "--rate", "ATTITUDE=20")
    assert r.returncode == 0, r.stderr
    err = r.stderr
    for text in ("udpout to 127.0.0.1:9", "scenario figure8", "finished after 1250 ticks", "sent: ", "tlog ", "truth "):
        assert text in err, text
    counts = Counter(m.get_type() for _, m in read_tlog(tlog))
    assert counts["ATTITUDE"] == 100 and counts["HEARTBEAT"] == 5
    assert f"ATTITUDE {counts['ATTITUDE']}," in err
    assert len(read_truth(truth)["t_s"]) == 1250


def test_same_seed_same_bytes_via_cli(tmp_path):
    paths = [tmp_path / f"{i}.tlog" for i in range(3)]
    for path, seed in zip(paths, ("21", "21", "22")):
        r = run_cli("--fast", "--duration", "3", "--seed", seed, "--out", "udpout:127.0.0.1:9", "--tlog", str(path))
        assert r.returncode == 0, r.stderr
    a, b, c = (p.read_bytes() for p in paths)
    assert len(a) > 10_000 and a == b and a != c


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_cleanly_and_flushes_tlog(tmp_path, sig):
    tlog = tmp_path / "s.tlog"
    wall_start_us = time.time_ns() // 1000
    proc = subprocess.Popen(CMD + ["--duration", "inf", "--out", "udpin:127.0.0.1:0", "--tlog", str(tlog)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started = time.monotonic()
        line = ""
        while "udpin listening on" not in line and time.monotonic() - started < 10:
            line = proc.stderr.readline()
        assert "udpin listening on 127.0.0.1:" in line
        time.sleep(1.0)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert f"{signal.Signals(sig).name} received: stopping" in err
    assert "stopped after" in err
    # udpin with no client: nothing to send to, but the tlog still records what was emitted
    records = read_tlog(tlog)
    assert len(records) > 100
    assert {m.get_type() for _, m in records} >= {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED"}
    stamps = [s for s, _ in records]  # real time: stamped with the wall clock (UNIX µs)
    assert wall_start_us <= stamps[0] <= stamps[-1] <= time.time_ns() // 1000


def test_a_plant_behind_real_time_answers_on_its_own_clock_not_ahead_of_it():
    """A plant that fell behind (a loaded machine) stamps its answers, and restarts the streams a
    client asks for, at the tick it has not sent yet, never at the later time its wall clock says:
    else the stream stops until the sim catches up, and the reply's time runs ahead of the telemetry."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from sitl_plant.cli import PlantOptions, PlantRunner

    runner = PlantRunner(PlantOptions(scenario="figure8", out="udpin:127.0.0.1:0", speed=1.0, duration_s=1.0))
    runner.open()
    try:
        client = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        sent: list[bytes] = []

        class Behind:  # the link: one request waiting, the answers kept
            chunks: ClassVar[list[bytes]] = [client.timesync_encode(0, 42).pack(client)
                      + client.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                   mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / 30,
                                                   0, 0, 0, 0, 0).pack(client)]

            def poll(self, timeout_s):
                out, self.chunks = self.chunks, []
                return out

            def send(self, data):
                sent.append(data)

            def close(self):
                pass

        real_link, runner.link = runner.link, Behind()
        tick_us = 5_000_000
        now = time.monotonic()
        # the wall clock says the sim should be at 100 s; the next tick to send is at 5 s
        runner._serve_until(now - 1.0, now - 100.0, 0.0, tick_us)
        runner.link = real_link
        parser = mavlink2.MAVLink(None)
        msgs = [m for d in sent for m in parser.parse_buffer(d) or []]
        sync = [m for m in msgs if m.get_type() == "TIMESYNC"]
        assert len(sync) == 1 and sync[0].ts1 == 42 and sync[0].tc1 == tick_us * 1000, sync
        assert "LOCAL_POSITION_NED" in runner.emitter.scheduler.due(tick_us)  # restarted now, not at 100 s
    finally:
        runner._close()
