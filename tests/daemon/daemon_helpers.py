"""Shared helpers of the daemon tests (imported by them): an in-process plant, a collecting sink, scoring."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import numpy as np

from service.daemon import Daemon
from service.estimates import EstimateColumns, TruthColumns
from service.estimator import Estimator
from service.scoring import rmse, scored, split_epochs  # noqa: F401 (split_epochs: for the tests)
from service.sinks.base import SinkBase
from sitl_plant.cli import PlantOptions, PlantRunner


class Collect(SinkBase):
    """Test double of a sink: keeps everything it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.chunks: list[EstimateColumns] = []
        self.truth_chunks: list[TruthColumns] = []
        self.events: list[tuple[str, str]] = []
        self.closed = 0

    def write(self, cols: EstimateColumns, wall_s: float | None = None) -> None:
        self.chunks.append(cols)

    def truth(self, truth: TruthColumns, wall_s: float | None = None) -> None:
        self.truth_chunks.append(truth)

    def event(self, text: str, level: str = "info", t_s=None) -> None:
        self.events.append((level, text))

    def close(self) -> None:
        self.closed += 1

    @property
    def estimates(self) -> EstimateColumns:
        """Everything written, as one set of columns."""
        return EstimateColumns.concat(self.chunks)

    @property
    def truths(self) -> TruthColumns:
        return TruthColumns.concat(self.truth_chunks)

    def texts(self) -> str:
        return "\n".join(t for _, t in self.events)


def velocity_errors(cols: EstimateColumns, truth: TruthColumns) -> tuple[np.ndarray, np.ndarray]:
    """(t, |v_est - v_truth|) per estimate, truth interpolated at the estimate times (NaN outside)."""
    return cols.t_s, np.linalg.norm(cols.vel_ned - scored(cols, truth), axis=1)


def rmse_after(cols: EstimateColumns, truth: TruthColumns, after_s: float) -> float | None:
    """Velocity RMSE against truth over estimates later than after_s past the first one."""
    return rmse(cols.vel_ned, scored(cols, truth), cols.t_s >= cols.t_s[0] + after_s)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Plant:
    """An in-process sitl_plant run in a thread; ``stop()`` joins it."""

    def __init__(self, out: str, speed: float = 4.0, duration_s: float = 60.0, seed: int = 1, **kw):
        self.runner = PlantRunner(PlantOptions(scenario="figure8", out=out, speed=speed, duration_s=duration_s,
                                               seed=seed, **kw))
        self.runner.open()
        self.thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self.runner.local_address[1]

    def start(self) -> Plant:
        self.thread = self.runner.start()
        return self

    def stop(self) -> None:
        self.runner.stop()
        if self.thread is not None:
            self.thread.join(timeout=10.0)
            assert not self.thread.is_alive(), "plant thread did not stop"


class ProcessPlant:
    """The plant as its own process (``sitl-plant``): no GIL shared with the daemon under test, as on a
    real companion computer; ``stop()`` ends it by its pid. ``out`` as the CLI's, ``udpin`` with a port."""

    def __init__(self, out: str, speed: float = 4.0, duration_s: float = 60.0, seed: int = 1,
                 scenario: str = "figure8"):
        import subprocess
        import sys

        self.port = int(out.rsplit(":", 1)[1])
        self.argv = [sys.executable, "-m", "sitl_plant.cli", "--scenario", scenario, "--out", out, "--speed",
                     f"{speed:g}", "--duration", f"{duration_s:g}", "--seed", str(seed), "-q"]
        self.proc: subprocess.Popen | None = None
        self._subprocess = subprocess

    def start(self) -> ProcessPlant:
        self.proc = self._subprocess.Popen(self.argv, stdout=self._subprocess.DEVNULL,
                                           stderr=self._subprocess.PIPE, text=True)
        return self

    def stop(self) -> str:
        """End it (SIGTERM, then SIGKILL); its stderr."""
        if self.proc is None:
            return ""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            err = self.proc.communicate(timeout=10.0)[1]
        except self._subprocess.TimeoutExpired:
            self.proc.kill()
            err = self.proc.communicate()[1]
        return err or ""


def run_daemon(source, sinks, duration_s: float, paper: bool = False, **kw):
    """Run a Daemon for duration_s (no signal handlers) and return (daemon, summary)."""
    daemon = Daemon(source, Estimator(paper=paper), sinks, **kw)
    summary = asyncio.run(asyncio.wait_for(daemon.run(duration_s, install_signals=False), duration_s + 30.0))
    return daemon, summary


def run_daemon_while(plant: ProcessPlant, source, sinks, limit_s: float, after_s: float = 1.0, **kw):
    """Run a Daemon until ``after_s`` past the plant process's end (at most ``limit_s``): the whole
    flight whatever the plant's start-up took on a loaded machine. Returns (daemon, summary)."""
    daemon = Daemon(source, Estimator(), sinks, **kw)

    async def go():
        async def watch():
            while plant.proc is not None and plant.proc.poll() is None:
                await asyncio.sleep(0.1)
            await asyncio.sleep(after_s)
            daemon.stop()

        w = asyncio.create_task(watch())
        try:
            return await daemon.run(limit_s, install_signals=False)
        finally:
            w.cancel()

    summary = asyncio.run(asyncio.wait_for(go(), limit_s + 30.0))
    return daemon, summary


def wait_until(pred, timeout_s: float, step_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()
