"""The live service: source -> bounded queue -> Estimator -> sinks, in one asyncio loop.

Counts everything (samples, estimates, skips by reason, resets, queue drops, sink errors), notices
a silent link (no position for ``link_timeout_s``: logged, the service keeps waiting and says when
data returns), says what is missing while it waits (``waiting_reason``: attitude flowing without a
position, positions without an attitude, nothing at all), stops on SIGTERM/SIGINT or after a
duration (draining the queue and closing the sinks), and speaks systemd's notify protocol
(READY=1, WATCHDOG=1, STATUS=) when $NOTIFY_SOCKET is set.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .estimates import TruthColumns
from .estimator import Estimator
from .sample_columns import SampleColumns
from .samples import AttitudeSample, GroundTruth, LandedState, PositionSample, ThrustSample
from .sinks.base import Sink, SinkSet
from .sources.base import LinkEvent, Received, Source, parse_connect

log = logging.getLogger("pi_observer.daemon")
YIELD_EVERY = 16  # items handled between forced yields, so I/O is read while the queue is busy
BATCH_MIN = 16  # this many queued (the loop has fallen behind): they are handled as one batch ...
BATCH_MAX = 512  # ... of at most this many items
_BATCHED = (PositionSample, AttitudeSample, ThrustSample, LandedState, GroundTruth)  # what push_columns takes
WAITING_EVERY_S = 30.0  # how often the waiting reason is logged again while it lasts
_SAMPLE_WORDS = {"AttitudeSample": "attitude", "ThrustSample": "thrust", "LandedState": "land detector",
                 "GroundTruth": "truth"}


class SdNotify:
    """systemd's notify datagrams to $NOTIFY_SOCKET (a no-op without it)."""

    def __init__(self, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        self.path = env.get("NOTIFY_SOCKET") or None
        self.watchdog_s: float | None = None
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        if usec and usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) * 1e-6
        self.errors = 0
        self._sock: socket.socket | None = None

    def send(self, text: str) -> bool:
        """Send one notification (e.g. ``READY=1``); False without a socket or on error (counted)."""
        if not self.path:
            return False
        addr = "\0" + self.path[1:] if self.path.startswith("@") else self.path
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)
            self._sock.sendto(text.encode(), addr)
            return True
        except OSError:
            self.errors += 1
            return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class Latency:
    """Arrival -> sinks done, in ns: the last ``size`` values for percentiles, the max of all."""

    def __init__(self, size: int = 1 << 16):
        self.buf = np.zeros(size, dtype=np.int64)
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        self.buf[self.n % len(self.buf)] = ns
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def figures_ms(self) -> dict[str, float | None]:
        """p50, p99 (of the last ``size``) and max, in ms."""
        if self.n == 0:
            return {"p50_ms": None, "p99_ms": None, "max_ms": None}
        v = self.buf[: min(self.n, len(self.buf))]
        p50, p99 = np.percentile(v, [50, 99])
        return {"p50_ms": float(p50) * 1e-6, "p99_ms": float(p99) * 1e-6, "max_ms": self.max_ns * 1e-6}


@dataclass
class Summary:
    """What a run did; logged at exit."""

    wall_s: float = 0.0
    samples: dict[str, int] = field(default_factory=dict)
    estimates: int = 0
    estimator: dict[str, int] = field(default_factory=dict)  # skipped / reset / restart by reason
    source: dict[str, int] = field(default_factory=dict)
    ignored: dict[str, int] = field(default_factory=dict)
    queue_drops: int = 0
    queue_max: int = 0
    queue_size: int = 0
    sink_errors: dict[str, int] = field(default_factory=dict)  # "CsvSink: write: OSError" / "CsvSink: flush" -> count
    failed_outputs: list[str] = field(default_factory=list)  # sinks whose file lost data (exit status 1)
    link_losses: int = 0
    longest_outage_s: float = 0.0
    latency: dict[str, float | None] = field(default_factory=dict)
    latency_estimate: dict[str, float | None] = field(default_factory=dict)
    sink_ticks: dict[str, float | None] = field(default_factory=dict)  # the sinks' deferred work (loop busy)
    failed: str | None = None  # the estimation loop's fatal error, if any (exit status 1)

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        fmt = lambda d: ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "none"
        ms = lambda d: "n/a" if d.get("p50_ms") is None else \
            f"p50 {d['p50_ms']:.3f} ms, p99 {d['p99_ms']:.3f} ms, max {d['max_ms']:.3f} ms"
        return [
            f"ran {self.wall_s:.1f} s: {self.estimates} estimates from {sum(self.samples.values())} samples "
            f"({fmt(self.samples)})",
            f"estimator: {fmt(self.estimator)}",
            f"link: {fmt(self.source)}; losses {self.link_losses}, longest outage {self.longest_outage_s:.1f} s",
            f"ignored: {fmt(self.ignored)}",
            f"queue: max depth {self.queue_max} of {self.queue_size}, drops {self.queue_drops}",
            f"sink errors: {fmt(self.sink_errors)}",
            f"outputs that failed (exit status 1): {', '.join(self.failed_outputs) or 'none'}",
            f"latency arrival -> sinks: {ms(self.latency)}",
            f"sink ticks (when idle and every 0.1 s; the loop busy): {ms(self.sink_ticks)}",
        ]


class Daemon:
    """One source, one Estimator, many sinks. ``await run()``; ``stop()`` from anywhere in the loop."""

    def __init__(self, source: Source, estimator: Estimator, sinks: list[Sink], *, link_timeout_s: float = 2.0,
                 status_s: float = 10.0, notify: SdNotify | None = None, connect: str = ""):
        self.source, self.estimator, self.sinks = source, estimator, SinkSet(sinks)
        self.link_timeout_s, self.status_s = link_timeout_s, status_s
        self.notify = notify or SdNotify({})
        self.connect = connect or source.describe()
        self.samples: Counter[str] = Counter()
        self.handled = 0  # items taken from the source's queue (LinkEvents included)
        self.latency, self.latency_estimate, self.sink_ticks = Latency(), Latency(), Latency()
        self._written = False  # the sinks were given something since their last tick
        self.estimates = 0
        self._changes_told = 0  # the estimator's airframe changes already told to logs and sinks
        self.link_losses = 0
        self.longest_outage_s = 0.0
        self.lost_since: float | None = None  # monotonic time of the last position before a loss
        self.last_position: float | None = None
        self._stop = asyncio.Event()
        self._t0 = time.monotonic()
        self._rate_mark: tuple[float, Counter[str]] = (self._t0, Counter())  # (when, samples then): waiting rates
        self.running = False
        self.failed: BaseException | None = None

    def stop(self) -> None:
        """Ask the run to finish (signal-safe within the loop)."""
        self._stop.set()

    # -- the loop ----------------------------------------------------------------------------
    async def run(self, duration_s: float | None = None, install_signals: bool = True) -> Summary:
        """Serve until stopped or ``duration_s`` elapsed; always closes source and sinks."""
        loop = asyncio.get_running_loop()
        signals = []
        if install_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                try:
                    loop.add_signal_handler(sig, self._on_signal, sig)
                    signals.append(sig)
                except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
                    pass
        from .runtime import compiled_counts, warm_kernels

        took = warm_kernels()  # before serving: the first sample must not wait for a compiler
        loaded, compiled = compiled_counts()
        if took > 1.0 or compiled:
            log.info("compiled kernels ready", extra={"fields": {"seconds": round(took, 1), "from_cache": loaded,
                                                                 "compiled_now": compiled}})
        self._t0 = time.monotonic()
        self._rate_mark = (self._t0, Counter(self.samples))
        try:
            await self.source.open()
        except BaseException:
            for sig in signals:
                loop.remove_signal_handler(sig)
            self.sinks.close()
            await self.source.close()  # (its capture, if any)
            raise
        self.running = True
        log.info("serving", extra={"fields": {"source": self.source.describe(),
                                               "sinks": [type(s).__name__ for s in self.sinks],
                                               "queue_size": self.source.queue.maxsize}})
        self.notify.send(f"READY=1\nSTATUS=waiting for telemetry on {self.connect}")
        consumer = asyncio.create_task(self._consume(), name="estimation-loop")
        watch = asyncio.create_task(self._watch(consumer), name="watchdog")
        stopper = asyncio.create_task(self._stop.wait())
        try:
            await asyncio.wait([consumer, stopper], timeout=duration_s, return_when=asyncio.FIRST_COMPLETED)
            if consumer.done() and not consumer.cancelled() and consumer.exception() is not None:
                self.failed = consumer.exception()
                log.error("estimation loop failed", exc_info=self.failed)
        finally:
            self.notify.send("STOPPING=1")
            for t in (consumer, watch, stopper):
                t.cancel()
            await asyncio.gather(consumer, watch, stopper, return_exceptions=True)
            await self.source.close()
            self._drain()
            self.sinks.close()
            for sig in signals:
                loop.remove_signal_handler(sig)
            self.running = False
            self.notify.close()
        summary = self.summary()
        log.info("summary", extra={"fields": summary.__dict__})
        return summary

    def _on_signal(self, sig: int) -> None:
        log.info("stopping", extra={"fields": {"signal": signal.Signals(sig).name}})
        self.stop()

    async def _consume(self) -> None:
        n = 0
        q = self.source.queue
        async for rx in self.source:
            if q.qsize() >= BATCH_MIN and self.estimator.paper is None:  # behind: the queue as one batch
                batch = [rx] + [q.get_nowait() for _ in range(min(q.qsize(), BATCH_MAX - 1))]
                self.handle_batch(batch)
                n += len(batch)
            else:
                self.handle(rx)
                n += 1
            if self._written and self.source.queue.empty():
                self._tick_sinks()  # nothing waits: the sinks' deferred work now (the viewer logs what it held)
            if n >= YIELD_EVERY:
                n = 0
                await asyncio.sleep(0)

    def _tick_sinks(self) -> None:
        """The sinks' bounded work between samples, timed (the loop reads no datagram meanwhile)."""
        t0 = time.perf_counter_ns()
        self.sinks.tick(time.monotonic())
        self._written = False
        self.sink_ticks.add(time.perf_counter_ns() - t0)

    def _drain(self) -> None:
        """Handle what is still queued at shutdown (bounded by the queue size)."""
        q = self.source.queue
        while not q.empty():
            self.handle(q.get_nowait())

    def handle(self, rx: Received) -> None:
        """One item: events to logs and sinks, samples through the estimator, estimates to sinks."""
        item = rx.item
        self.handled += 1
        if isinstance(item, LinkEvent):
            self._link_event(item)
            return
        self.samples[type(item).__name__] += 1
        if isinstance(item, PositionSample):
            self._position_arrived()
        elif isinstance(item, GroundTruth):
            self.sinks.truth(TruthColumns.of(item), time.time())
            self._written = True
        try:
            est = self.estimator.push(item)
        except Exception as exc:  # the estimator is pure and tested; never let one sample stop the service
            self._estimator_failed(exc)
            return
        self._tell_changes()
        if est is None:
            return
        self.estimates += 1
        self.latency_estimate.add(time.perf_counter_ns() - rx.arrival_ns)
        self.sinks.write(est, time.time())
        self.latency.add(time.perf_counter_ns() - rx.arrival_ns)
        self._written = True

    def handle_batch(self, rxs: list[Received]) -> None:
        """Several items at once, when the loop has fallen behind: the samples between link events
        through ``Estimator.push_columns`` (the same estimates as one ``handle`` each, in one
        compiled call), their estimates to the sinks as one write; latency per estimate."""
        run: list[Received] = []
        for rx in rxs:
            if isinstance(rx.item, LinkEvent) or type(rx.item) not in _BATCHED:
                self._handle_run(run)
                run = []
                self.handle(rx)
            else:
                run.append(rx)
        self._handle_run(run)

    def _handle_run(self, run: list[Received]) -> None:
        if not run:
            return
        if len(run) == 1:
            self.handle(run[0])
            return
        arrival: dict[float, int] = {}
        for rx in run:
            item = rx.item
            self.handled += 1
            self.samples[type(item).__name__] += 1
            if isinstance(item, PositionSample):
                self._position_arrived()
                arrival.setdefault(item.t_s, rx.arrival_ns)
            elif isinstance(item, GroundTruth):
                self.sinks.truth(TruthColumns.of(item), time.time())
                self._written = True
        try:
            est = self.estimator.push_columns(SampleColumns.from_samples(
                [rx.item for rx in run if not isinstance(rx.item, LinkEvent)]))  # (none is: see handle_batch)
        except Exception as exc:  # as handle(): counted, logged once, the service goes on
            self._estimator_failed(exc)
            return
        self._tell_changes()
        if est is None or not len(est):
            return
        self.estimates += len(est)
        now = time.perf_counter_ns()
        first = run[0].arrival_ns
        born = [arrival.get(float(t), first) for t in est.t_s]
        for a in born:
            self.latency_estimate.add(now - a)
        self.sinks.write(est, time.time())
        now = time.perf_counter_ns()
        for a in born:
            self.latency.add(now - a)
        self._written = True

    def _estimator_failed(self, exc: Exception) -> None:
        """An estimator error: counted by type, logged the first time."""
        key = f"error: {type(exc).__name__}"
        self.estimator.counts[key] += 1
        if self.estimator.counts[key] == 1:
            log.exception("estimator error (logged once, counted)")

    def _tell_changes(self) -> None:
        """The airframe changes the estimator decided since the last call, to the log and every sink."""
        if len(self.estimator.changes) > self._changes_told:
            for e in self.estimator.changes[self._changes_told:]:
                self._event(e.text(), "warning", e.t_s, kind="airframe change", weight=e.weight, old=round(e.old, 4),
                            new=round(e.new, 4), hover_old=round(e.hover_old, 4), hover_new=round(e.hover_new, 4),
                            z=round(e.z, 1))
            self._changes_told = len(self.estimator.changes)

    def _event(self, text: str, level: str = "info", t_s: float | None = None, **fields) -> None:
        log.log(logging.getLevelName(level.upper()), text, extra={"fields": fields})
        self.sinks.event(text, level, t_s)

    def _link_event(self, ev: LinkEvent) -> None:
        self._event(f"{ev.kind}: {ev.text}", ev.level, ev.t_s, kind=ev.kind)

    def _position_arrived(self) -> None:
        now = time.monotonic()
        if self.lost_since is not None:
            outage = now - self.lost_since
            self.longest_outage_s = max(self.longest_outage_s, outage)
            self.lost_since = None
            self._event(f"link back after {outage:.1f} s without positions", "info", outage_s=round(outage, 3))
            self.notify.send("STATUS=estimating")
        elif self.last_position is None:
            self._event("telemetry flowing", "info", source=self.source.describe())
            self.notify.send("STATUS=estimating")
        self.last_position = now

    async def _watch(self, consumer: asyncio.Task) -> None:
        """Every 0.1 s: the sinks' tick, link-loss detection, status lines and the systemd watchdog."""
        last_status = last_dog = time.monotonic()
        waiting_warned = 0.0
        while True:
            await asyncio.sleep(0.1)
            self._tick_sinks()  # rows held for truth or a viewer, buffered lines: out within a bounded time
            now = time.monotonic()
            if (self.last_position is not None and self.lost_since is None
                    and now - self.last_position > self.link_timeout_s):
                self.lost_since = self.last_position
                self.link_losses += 1
                self._event(f"link lost: no position for {now - self.last_position:.1f} s; waiting", "warning",
                            source=self.source.describe())
                self.notify.send(f"STATUS=link lost, waiting for telemetry on {self.connect}")
            if now - self._t0 > self.link_timeout_s and now - waiting_warned > WAITING_EVERY_S:
                why = self.waiting_reason(now)
                if why is not None:
                    waiting_warned = now
                    log.warning(why, extra={"fields": {"source": self.source.describe(),
                                                       "waited_s": round(now - self._t0, 1)}})
                    self.notify.send(f"STATUS={why}")
            if self.notify.watchdog_s and now - last_dog >= self.notify.watchdog_s / 2 and not consumer.done():
                last_dog = now
                self.notify.send("WATCHDOG=1")
            if now - last_status >= self.status_s:
                last_status = now
                status = self.status()
                log.info("status", extra={"fields": status})
                self.notify.send(f"STATUS={'link lost' if self.lost_since else 'estimating'}: "
                                 f"{self.estimates} estimates, {self.source.queue_drops} queue drops")

    def waiting_reason(self, now: float | None = None) -> str | None:
        """Why there are no estimates yet, in words (None once estimating, or after the first one):
        nothing heard; samples flowing without a position (the autopilot's estimator has none yet:
        ArduPilot's EKF3 before GPS, about 40 s); positions without an attitude (PX4 sends its
        attitude once EKF2 has aligned: 35-60 s after boot). Rates are over the time since the
        previous call."""
        if self.estimates:
            return None
        now = time.monotonic() if now is None else now
        t_mark, before = self._rate_mark
        dt = max(now - t_mark, 1e-9)
        self._rate_mark = (now, Counter(self.samples))
        rate = lambda name: (self.samples[name] - before[name]) / dt
        if self.last_position is None:
            flowing = [f"{word} flowing at {rate(name):.0f} Hz" for name, word in _SAMPLE_WORDS.items()
                       if self.samples[name] - before[name] > 0]
            if not flowing:
                return "no telemetry yet" if not sum(self.samples.values()) else \
                    "no telemetry since the last report (and no position yet)"
            ignored = {k: v for k, v in self.source.ignored().items()
                       if k.split(":")[0] in ("LOCAL_POSITION_NED", "ODOMETRY", "GLOBAL_POSITION_INT")}
            why = (f"no position yet ({', '.join(flowing)}): the autopilot's estimator has none yet "
                   "(no LOCAL_POSITION_NED, ODOMETRY or GLOBAL_POSITION_INT taken)")
            return why + (f"; positions ignored: {', '.join(f'{k} x{v}' for k, v in ignored.items())}"
                          if ignored else "")
        skipped = self.estimator.counts["skipped: no attitude yet"]
        if skipped and not self.samples["AttitudeSample"]:
            pos = self.samples["PositionSample"] - before["PositionSample"]
            return (f"no attitude yet (positions flowing at {pos / dt:.0f} Hz, {skipped} skipped): the autopilot "
                    "sends none yet (PX4 streams its attitude once its estimator has aligned)")
        return None

    def status(self) -> dict:
        """A few live counters."""
        return {"estimates": self.estimates, "samples": sum(self.samples.values()), "queue": self.source.queue.qsize(),
                "queue_drops": self.source.queue_drops, "sink_errors": sum(self.sinks.error_counts().values()),
                "link": "lost" if self.lost_since is not None else ("up" if self.last_position else "waiting"),
                **{k: round(v, 3) if v is not None else None for k, v in self.latency.figures_ms().items()}}

    def summary(self) -> Summary:
        """The counters now, the sinks' failure counts included."""
        return Summary(
            wall_s=time.monotonic() - self._t0, samples=dict(self.samples), estimates=self.estimates,
            estimator={k: v for k, v in self.estimator.counts.items() if k != "estimates"},
            source=dict(self.source.counts), ignored=self.source.ignored(), queue_drops=self.source.queue_drops,
            queue_max=self.source.queue_max, queue_size=self.source.queue.maxsize,
            sink_errors=self.sinks.error_counts(),
            failed_outputs=self.sinks.failed_outputs() + self.source.failed_outputs(),
            link_losses=self.link_losses, longest_outage_s=self.longest_outage_s,
            latency=self.latency.figures_ms(), latency_estimate=self.latency_estimate.figures_ms(),
            sink_ticks=self.sink_ticks.figures_ms(),
            failed=None if self.failed is None else repr(self.failed),
        )


# -- wiring from configuration -------------------------------------------------------------------
def build_source(cfg) -> Source:
    """The configured source (``cfg``: a ServiceConfig), with its link capture (``[sinks] tlog``);
    a capture file that cannot be opened raises OSError."""
    s, ep = cfg.source, parse_connect(cfg.source.connect)
    target = s.target_system or None
    if s.kind == "mavsdk":
        from .sources.mavsdk_source import MavsdkSource

        if cfg.sinks.tlog:  # (run_cli refuses this first, naming the flag)
            raise ValueError("sinks.tlog: the MAVSDK source has no raw frames to capture (use the pymavlink source)")
        return MavsdkSource(ep, rates_hz=s.rates, position_time=s.mavsdk_position_time, thrust=s.mavsdk_thrust,
                            truth=s.mavsdk_truth, target_system=target, rate_report_s=s.rate_report_s,
                            queue_size=cfg.loop.queue_size, truth_hz=s.truth_hz if s.truth else 0.0)
    from .sources.pymavlink_source import PymavlinkSource

    signing = None
    if s.signing_key:
        from .sources.signing import Signing

        signing = Signing.from_file(s.signing_key, s.signing_link_id)  # SigningKeyError: a clear reason
    capture = None
    if cfg.sinks.tlog:
        from .sources.tlog_capture import TlogCapture

        try:
            capture = TlogCapture(cfg.sinks.tlog)
        except OSError as exc:
            raise SinkSetupError(f"sinks.tlog: {exc}") from None
    return PymavlinkSource(ep, target_system=target, position_source=s.position_source, rates_hz=s.rates,
                           local_port=s.local_port, bind_host=s.bind_host or None, own_system_id=s.system_id,
                           own_component_id=s.component_id, rate_report_s=s.rate_report_s,
                           queue_size=cfg.loop.queue_size, signing=signing, truth_hz=s.truth_hz if s.truth else 0.0,
                           capture=capture)


class SinkSetupError(ValueError):
    """A configured sink could not be opened (a bad path or URL), naming its key."""


def _mavlink_out(url: str, system_id: int):
    from .sinks.mavlink_out import MavlinkOutSink

    ep = parse_connect(url)
    if ep.kind != "udpout":
        raise ValueError(f"expected udpout:HOST:PORT, got {url!r}")
    return MavlinkOutSink(f"udpout:{ep.host}:{ep.port}", source_system=system_id)


def build_sinks(cfg) -> list:
    """The configured sinks; a file or URL that cannot be opened raises SinkSetupError naming the key.
    A Rerun viewer that is not there is not an error: the RerunSink logs it and keeps accepting."""
    sk = cfg.sinks
    wanted = []
    if sk.rerun != "off" or sk.rrd:
        def rerun():
            from .sinks.rerun_sink import RerunSink

            return RerunSink(sk.rerun, save_path=sk.rrd or None, paper=cfg.estimator.paper,
                             gravity=cfg.flight.gravity if cfg.flight is not None else 9.81)
        wanted.append(("sinks.rerun", rerun))
    if sk.csv:
        def csv():
            from .sinks.csv_sink import CsvSink

            return CsvSink(sk.csv)
        wanted.append(("sinks.csv", csv))
    if sk.jsonl:
        def jsonl():
            from .sinks.jsonl_sink import JsonlSink

            return JsonlSink(sk.jsonl)
        wanted.append(("sinks.jsonl", jsonl))
    if sk.mavlink_out:
        wanted.append(("sinks.mavlink_out", lambda: _mavlink_out(sk.mavlink_out, cfg.source.system_id)))
    sinks: list = []
    for key, make in wanted:
        try:
            sinks.append(make())
        except (OSError, ValueError) as exc:
            for s in sinks:
                s.close()
            raise SinkSetupError(f"{key}: {exc}") from None
    return sinks
