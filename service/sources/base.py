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

from ..samples import Sample

KINDS = ("udpin", "udpout", "tcpout", "serial")
_ALIASES = {"udp": "udpin", "tcp": "tcpout"}
DEFAULT_BAUD = 57600


class EndpointError(ValueError):
    """A connection URL that cannot be used, with the reason."""


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed connection URL: kind plus host/port, or serial device/baud."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.kind}://{self.host}:{self.port}"


def parse_connect(text: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``serial:DEV:BAUD``, their
    MAVSDK forms (``udpin://``, ``udpout://``, ``tcpout://``, ``serial://DEV:BAUD``) or ``/dev/X[,BAUD]``."""
    s = text.strip()
    if not s:
        raise EndpointError("empty connection URL")
    if s.startswith("/"):
        return _serial(s.replace(",", ":", 1), text)
    scheme, sep, rest = s.partition(":")
    if not sep:
        raise EndpointError(f"{text!r}: expected KIND:HOST:PORT or KIND://HOST:PORT with KIND one of "
                            f"{', '.join(KINDS)}, udp, tcp")
    rest = rest[2:] if rest.startswith("//") else rest
    kind = _ALIASES.get(scheme.lower(), scheme.lower())
    if kind == "serial":
        return _serial(rest, text)
    if kind not in KINDS:
        raise EndpointError(f"{text!r}: unknown kind {scheme!r} (use one of {', '.join(KINDS)}, udp, tcp)")
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise EndpointError(f"{text!r}: missing :PORT")
    host = host.strip("[]")
    try:
        port = int(port_s)
    except ValueError:
        raise EndpointError(f"{text!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise EndpointError(f"{text!r}: port {port} out of range 0-65535")
    if kind != "udpin" and (not host or port == 0):
        raise EndpointError(f"{text!r}: {kind} needs a host and a non-zero port")
    if kind == "udpin" and host in ("",):
        host = "127.0.0.1"  # listening sockets bind loopback unless a host is given
    return Endpoint(kind, host=host, port=port)


def _serial(rest: str, text: str) -> Endpoint:
    device, baud = rest, DEFAULT_BAUD
    head, sep, tail = rest.rpartition(":")
    if sep and tail.isdigit():
        device, baud = head, int(tail)
    elif sep and tail and not tail.startswith("/"):
        raise EndpointError(f"{text!r}: baud {tail!r} is not a number")
    if not device:
        raise EndpointError(f"{text!r}: missing serial device")
    if baud <= 0:
        raise EndpointError(f"{text!r}: baud must be positive")
    return Endpoint("serial", device=device, baud=baud)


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
        self.rates = RateMeter()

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

    def _emit(self, item: Sample | LinkEvent, arrival_ns: int | None = None) -> None:
        """Queue one item; when full, drop the oldest (counted) so memory and latency stay bounded."""
        rx = Received(item, time.perf_counter_ns() if arrival_ns is None else arrival_ns)
        q = self.queue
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

    def __aiter__(self) -> "Source":
        return self

    async def __anext__(self) -> Received:
        return await self.queue.get()
