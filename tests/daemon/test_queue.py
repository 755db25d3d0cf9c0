"""Acceptance (e): a slow sink does not grow memory: the queue stays bounded, drops are counted."""

from __future__ import annotations

import asyncio
import time
import tracemalloc

import numpy as np
import pytest
from daemon_helpers import Collect, Plant, run_daemon

from service.samples import AttitudeSample
from service.sources.base import Source, parse_connect
from service.sources.pymavlink_source import PymavlinkSource


class _Manual(Source):
    async def open(self) -> None: ...
    async def close(self) -> None: ...


def test_full_queue_drops_the_oldest_and_counts():
    async def go():
        src = _Manual(queue_size=4)
        for i in range(10):
            src._emit(AttitudeSample(float(i), np.array([1.0, 0, 0, 0])))
        return src, [(await src.__anext__()).item.t_s for _ in range(4)]

    src, kept = asyncio.run(go())
    assert kept == [6.0, 7.0, 8.0, 9.0] and src.queue_drops == 6 and src.queue_max == 4


SINK_S = 0.05  # per estimate: at most 20 estimates/s, far below what the plant offers even when starved


class SlowSink(Collect):
    """A sink that takes SINK_S per estimate (a blocking disk or a viewer that stalls)."""

    def __init__(self):
        super().__init__()
        self.called_at: list[float] = []

    def write(self, cols, wall_s: float | None = None) -> None:
        self.called_at.append(time.monotonic())
        time.sleep(SINK_S * len(cols))  # per estimate: a batch of K (the daemon behind) takes K times as long
        super().write(cols, wall_s)


@pytest.mark.slow
@pytest.mark.network
def test_slow_sink_keeps_queue_bounded_over_tcp():
    plant = Plant("tcpin:127.0.0.1:0", speed=4.0, duration_s=60.0)  # TCP: the link hands over big bursts
    sink = SlowSink()
    source = PymavlinkSource(parse_connect(f"tcpout://127.0.0.1:{plant.port}"), queue_size=64, rate_report_s=1.0)
    plant.start()
    tracemalloc.start()
    try:
        daemon, summary = run_daemon(source, [sink], 4.0)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        plant.stop()
    print(f"slow sink: {summary.estimates} estimates in {summary.wall_s:.1f} s, queue max {summary.queue_max}, "
          f"drops {summary.queue_drops}, peak traced memory {peak / 1e6:.1f} MB")
    assert summary.queue_max <= 64
    # counted against what the link delivered: every item queued was handled or dropped, and the
    # queue dropped rather than grew (each 4 KiB slice of the TCP stream is ~60 items: a stalled
    # loop overflows the 64 at once)
    assert source.offered == daemon.handled + summary.queue_drops, (source.offered, daemon.handled, source.queue_drops)
    assert summary.queue_drops > 0, (summary.queue_drops, source.offered)
    assert peak < 50e6
    # the sink's pace at most, and it kept being called all along (how many depends on the CPU left:
    # tracemalloc makes parsing ~10x slower; the TCP stream is parsed in slices so the loop stays fair)
    assert 10 < summary.estimates <= 4.0 / SINK_S + 10
    gaps = np.diff([daemon._t0, *sink.called_at])
    assert gaps.max() < 2.0, f"the sink went {gaps.max():.2f} s without a call"  # stalls of seconds: 19 s before
    assert len(sink.estimates) == summary.estimates and len(sink.chunks) <= summary.estimates
    assert summary.wall_s < 4.0 + 3.0  # stopped on time although the sink is slow
