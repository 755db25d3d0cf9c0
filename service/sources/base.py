"""The one interface of live telemetry sources: an async iterator of typed samples and link events.

A source owns the bounded queue between the link and the estimation loop: when the loop falls
behind, the oldest item is dropped and counted (memory never grows). Each item carries the
receiver's ``perf_counter_ns`` at the moment its bytes arrived, for latency figures.
"""

from __future__ import annotations

import asyncio
import time
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass

from pi_common.endpoints import Endpoint, EndpointError, parse_endpoint  # noqa: F401 - EndpointError: re-exported

from ..samples import PositionSample, Sample

SOURCE_KINDS = ("udpin", "udpout", "tcpout", "serial")  # what PymavlinkSource and MavsdkSource open (no tcpin)


def parse_connect(text: str) -> Endpoint:
    """A source's connection URL (pi_common.endpoints' grammar, the kinds a source opens)."""
    return parse_endpoint(text, SOURCE_KINDS)


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """Something about the link (connected, rates granted, reboot, other system...) for logs and sinks."""

    kind: str
    text: str
    level: str = "info"
    t_s: float | None = None  # autopilot time, where known


@dataclass(frozen=True, slots=True)
class Received:
    """One item off the link with the receiver's arrival time (``time.perf_counter_ns()``)."""

    item: Sample | LinkEvent
    arrival_ns: int


class RateMeter:
    """Counts messages by name and reports the measured rate of each over the last window."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self._mark_counts: Counter[str] = Counter()
        self._mark_t = time.monotonic()

    def add(self, name: str) -> None:
        self.counts[name] += 1

    def rates(self) -> dict[str, float]:
        """Hz per message since the previous call (or construction); restarts the window."""
        now = time.monotonic()
        dt = max(now - self._mark_t, 1e-9)
        out = {k: (v - self._mark_counts[k]) / dt for k, v in self.counts.items() if v > self._mark_counts[k]}
        self._mark_counts, self._mark_t = Counter(self.counts), now
        return dict(sorted(out.items()))


def format_rates(rates: dict[str, float]) -> str:
    """``NAME 30.0 Hz, ...`` for logs."""
    return ", ".join(f"{k} {v:.1f} Hz" for k, v in rates.items()) or "nothing"


class Source(ABC):
    """Open it, iterate ``async for rx in source``, close it. Subclasses call ``_emit``."""

    name = "source"

    def __init__(self, queue_size: int = 1024):
        if queue_size < 1:
            raise ValueError(f"queue_size: must be >= 1, got {queue_size}")
        self.queue: asyncio.Queue[Received] = asyncio.Queue(maxsize=queue_size)
        self.counts: Counter[str] = Counter()  # what the source saw and did, by name
        self.queue_drops = 0
        self.queue_max = 0
        self.offered = 0  # items put in the queue (each is handled or dropped: offered = handled + queue_drops)
        self.rates = RateMeter()
        self._last_position: float | None = None  # when the last position sample was emitted (monotonic)

    @abstractmethod
    async def open(self) -> None:
        """Connect or bind and start receiving; raises OSError / EndpointError on a bad endpoint."""

    @abstractmethod
    async def close(self) -> None:
        """Stop receiving and release the link; safe to call twice."""

    def describe(self) -> str:
        """One line for logs."""
        return self.name

    def ignored(self) -> dict[str, int]:
        """What arrived but fed nothing, by reason."""
        return {}

    def failed_outputs(self) -> list[str]:
        """The source's own outputs that lost data (a link capture), named; [] when none."""
        return []

    def _emit(self, item: Sample | LinkEvent, arrival_ns: int | None = None) -> None:
        """Queue one item; when full, drop the oldest (counted) so memory and latency stay bounded."""
        rx = Received(item, time.perf_counter_ns() if arrival_ns is None else arrival_ns)
        if type(item) is PositionSample:
            self._last_position = time.monotonic()
        q = self.queue
        self.offered += 1
        if q.full():
            try:
                q.get_nowait()
                self.queue_drops += 1
            except asyncio.QueueEmpty:  # pragma: no cover - single-threaded loop
                pass
        q.put_nowait(rx)
        if q.qsize() > self.queue_max:
            self.queue_max = q.qsize()

    def _event(self, kind: str, text: str, level: str = "info", t_s: float | None = None) -> None:
        self._emit(LinkEvent(kind, text, level, t_s))

    async def _report_rates(self, window_s: float) -> None:
        """Log the rates the vehicle streams over ``window_s``; when positions were not flowing as
        the window began (the autopilot's estimator has none yet, e.g. EKF3's first 40 s), once more
        over ``window_s`` of positions flowing."""
        self.rates.rates()  # restart the measuring window
        flowing = self._positions_flowing()
        await asyncio.sleep(window_s)
        self._event("rates measured", f"vehicle streams over {window_s:g} s: {format_rates(self.rates.rates())}")
        if flowing:
            return
        while not self._positions_flowing():
            await asyncio.sleep(0.1)
        self.rates.rates()
        await asyncio.sleep(window_s)
        self._event("rates measured", f"vehicle streams over {window_s:g} s, positions flowing: "
                                      f"{format_rates(self.rates.rates())}")

    def _positions_flowing(self, within_s: float = 1.0) -> bool:
        return self._last_position is not None and time.monotonic() - self._last_position < within_s

    def __aiter__(self) -> Source:
        return self

    async def __anext__(self) -> Received:
        return await self.queue.get()
