"""`pi-observer replay` stopped by SIGINT or SIGTERM (issue 12): the CSV holds the rows so far, the
recording passes `rerun rrd verify`, the report says interrupted, the exit status is 130 / 143."""

from __future__ import annotations

import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sitl_plant.cli import PlantOptions, PlantRunner

ROOT = Path(__file__).resolve().parents[2]
RERUN = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")


@pytest.fixture(scope="module")
def plant(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("plant")
    PlantRunner(PlantOptions(scenario="figure8", out="udpout:127.0.0.1:9", speed=0.0, duration_s=30.0, seed=3,
                             tlog=d / "plant.tlog", truth=d / "plant.csv")).run()
    return d / "plant.tlog"


def _stopped(args: list[str], sig: int, after_s: float, cwd: Path) -> subprocess.CompletedProcess:
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "replay", *args], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(after_s)
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.slow
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_realtime_replay_stopped_by_a_signal_keeps_what_it_read(plant, tmp_path, sig, status):
    c, r = tmp_path / "c.csv", tmp_path / "r.rrd"
    res = _stopped([str(plant), "--realtime", "--csv", str(c), "--rrd", str(r), "--json"], sig, 5.0, tmp_path)
    name = signal.Signals(sig).name
    assert res.returncode == status, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and f"{name}: stopping" in res.stderr
    assert f"INTERRUPTED ({name})" in res.stdout
    report = json.loads(res.stdout.strip().splitlines()[-1])["files"][0]
    assert report["interrupted"] == name and report["error"] is None
    with open(c, newline="") as f:
        rows = list(csv.DictReader(f))
    # a few seconds of a 30 s log at ~30 Hz: the rows so far, no more, no fewer than the report says
    # (how many were read in 5 s is the machine's: 4 with two CPU hogs beside the suite, ~140 quiet)
    assert 0 < len(rows) < 30 * 20 and len(rows) == report["samples_used"]
    assert float(rows[-1]["time_s"]) - float(rows[0]["time_s"]) < 20.0
    assert RERUN, "the rerun command of rerun-sdk"
    v = subprocess.run([RERUN, "rrd", "verify", str(r)], capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr


@pytest.mark.slow
def test_pool_replay_stopped_by_sigterm_reports_every_file(plant, tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    for n in ("a", "b", "c"):
        shutil.copy(plant, logs / f"{n}.tlog")
    res = _stopped([str(logs), "--speed", "1", "--jobs", "2", "--csv", str(tmp_path / "out.csv"), "--json"],
                   signal.SIGTERM, 12.0, tmp_path)
    assert res.returncode == 143, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    files = json.loads(res.stdout.strip().splitlines()[-1])["files"]
    assert [Path(f["path"]).name for f in files] == ["a.tlog", "b.tlog", "c.tlog"]
    assert all(f["interrupted"] for f in files)
    assert files[2]["interrupted"] == "SIGTERM, not started" or files[2]["samples_used"] >= 0
    written = [f for f in files if f["samples_used"]]
    assert written, files
    for f in written:
        stem = Path(f["path"]).stem
        with open(tmp_path / f"out-{stem}.csv", newline="") as fh:
            assert len(list(csv.DictReader(fh))) == f["samples_used"]
