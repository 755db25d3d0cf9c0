"""The estimation loop without a network: a raising sink, link loss and recovery, sd_notify, log formats."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import time

import numpy as np
from daemon_helpers import Collect

from service.daemon import Daemon, SdNotify
from service.estimator import Estimator
from service.run_cli import JsonFormatter, KvFormatter
from service.samples import AttitudeSample, PositionSample
from service.sources.base import Received, Source


class Scripted(Source):
    """A source fed by the test through ``_emit``."""

    async def open(self) -> None: ...
    async def close(self) -> None: ...


class Broken(Collect):
    def write(self, cols, wall_s: float | None = None) -> None:
        raise OSError("disk full")


def _hover(t: float) -> list:
    """An attitude and a position; the position moves a little (the same one again is a held value)."""
    return [AttitudeSample(t, np.array([1.0, 0, 0, 0])),
            PositionSample(t, np.array([0.0, 1e-3 * t, -10.0]), np.zeros(3), "LOCAL_POSITION_NED")]


def test_a_raising_sink_is_counted_and_the_others_keep_receiving(caplog):
    good, bad = Collect(), Broken()
    d = Daemon(Scripted(), Estimator(), [bad, good])
    with caplog.at_level(logging.WARNING):
        for i in range(50):
            for s in _hover(i * 0.02):
                d.handle(Received(s, time.perf_counter_ns()))
    assert len(good.estimates) == len(good.chunks) == d.estimates == 50
    assert dict(bad.errors) == {"write: OSError": 50} and not good.errors
    assert d.summary().sink_errors == {"Broken: write: OSError": 50}
    assert d.summary().failed_outputs == []  # Broken has no file to lose
    assert sum("logged once" in r.getMessage() for r in caplog.records) == 1  # logged once


def test_link_loss_is_reported_and_recovery_too():
    async def go():
        src = Scripted()
        sink = Collect()
        d = Daemon(src, Estimator(), [sink], link_timeout_s=0.3)
        run = asyncio.create_task(d.run(None, install_signals=False))
        for t in range(5):
            for s in _hover(t * 0.02):
                src._emit(s)
        await asyncio.sleep(0.8)  # silence
        assert d.lost_since is not None
        for t in range(5, 10):
            for s in _hover(t * 0.02):
                src._emit(s)
        await asyncio.sleep(0.1)
        d.stop()
        return await run, sink

    summary, sink = asyncio.run(go())
    texts = sink.texts()
    assert summary.link_losses == 1 and "link lost" in texts and "link back after" in texts
    assert summary.estimates == 10 and sink.closed == 1


class Ticks(Collect):
    """Records the order of writes and ticks."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def write(self, cols, wall_s: float | None = None) -> None:
        super().write(cols, wall_s)
        self.calls.append("write")

    def tick(self, now: float) -> None:
        self.calls.append("tick")


def test_sinks_tick_as_soon_as_nothing_is_queued():
    """The deferred work of a sink (the viewer's SDK calls) runs right after an estimate has
    reached every sink, when no sample waits, and is timed."""
    async def go():
        src, sink = Scripted(), Ticks()
        d = Daemon(src, Estimator(), [sink], link_timeout_s=5.0)
        run = asyncio.create_task(d.run(None, install_signals=False))
        while not d.running:
            await asyncio.sleep(0.01)
        for i in range(10):
            for s in _hover(i * 0.02):
                src._emit(s)
            await asyncio.sleep(0.02)  # the queue empties between estimates
        d.stop()
        return await run, sink

    summary, sink = asyncio.run(go())
    writes = [k for k, c in enumerate(sink.calls) if c == "write"]
    assert len(writes) == summary.estimates == 10
    assert all(sink.calls[k + 1] == "tick" for k in writes)  # each followed by a tick, before the next sample
    assert summary.sink_ticks["p50_ms"] is not None and summary.sink_ticks["max_ms"] < 1000.0


def test_sd_notify_datagrams(tmp_path):
    path = str(tmp_path / "n.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    n = SdNotify({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.watchdog_s == 2.0 and n.send("READY=1")
    assert srv.recv(100) == b"READY=1"
    assert SdNotify({}).send("READY=1") is False
    assert SdNotify({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5", "WATCHDOG_PID": "1"}).watchdog_s is None  # not us
    n.close()
    srv.close()


def test_log_formats_are_one_parseable_line():
    rec = logging.LogRecord("pi_observer.daemon", logging.WARNING, __file__, 1, "link lost", None, None)
    rec.fields = {"source": "pymavlink udpin://127.0.0.1:14540", "waited_s": 2.5, "n": 3}
    line = KvFormatter().format(rec)
    assert "\n" not in line and 'msg="link lost"' in line and 'source="pymavlink udpin://127.0.0.1:14540"' in line
    assert "waited_s=2.5" in line and "level=warning" in line
    d = json.loads(JsonFormatter().format(rec))
    assert d["msg"] == "link lost" and d["n"] == 3 and d["level"] == "warning"


def test_a_daemon_behind_handles_the_queue_in_batches_with_the_same_estimates(tmp_path):
    """When the loop falls behind (BATCH_MIN queued) the daemon takes what is queued as one batch
    (Estimator.push_columns): the same estimates bit for bit, the same counts, every item handled
    once, as one handle() each; link events keep their place between the samples."""
    from pi_tools.reliability.fuzz import plant_frames
    from service.daemon import BATCH_MAX
    from service.replay.tlog_reader import TlogSource
    from service.sources.base import LinkEvent

    tlog = tmp_path / "f8.tlog"
    plant_frames(20.0, seed=2, tlog=tlog)
    items = list(TlogSource(tlog))
    items.insert(len(items) // 3, LinkEvent("link", "a note between samples"))
    rxs = [Received(it, 1_000 + k) for k, it in enumerate(items)]

    def through(batch: int):
        sink = Collect()
        d = Daemon(Scripted(), Estimator(), [sink])
        if batch == 1:
            for rx in rxs:
                d.handle(rx)
        else:
            for a in range(0, len(rxs), batch):
                d.handle_batch(rxs[a:a + batch])
        return d, sink

    one, s1 = through(1)
    for batch in (37, BATCH_MAX):
        many, s2 = through(batch)
        e1, e2 = s1.estimates, s2.estimates
        assert len(e1) > 500 and len(e1) == len(e2) == one.estimates == many.estimates
        assert np.array_equal(e1.t_s, e2.t_s) and np.array_equal(e1.vel_ned, e2.vel_ned)
        assert np.array_equal(e1.weights, e2.weights)
        assert one.handled == many.handled == len(rxs) and one.samples == many.samples
        assert dict(one.estimator.counts) == dict(many.estimator.counts)
        assert [t for _, t in s1.events] == [t for _, t in s2.events]
        assert len(many.latency.figures_ms()) and many.latency.figures_ms()["p50_ms"] is not None
