"""MAVLink over UDP, TCP or serial, parsed with pymavlink inside asyncio (no reader threads).

Bytes arrive through an ``asyncio.DatagramProtocol`` (UDP), an ``asyncio.Protocol`` (TCP, made again
when it drops or stays silent ``TCP_SILENCE_S``: ArduPilot SITL accepts a companion before it is
ready and may then never speak on that connection) or ``loop.add_reader`` (serial); pymavlink's v2.0
parser (which also reads MAVLink 1 frames) turns them into messages, and ``MavlinkDecoder`` into
samples stamped with the autopilot's own ``time_boot_ms``/``time_usec``. The source sends a
HEARTBEAT every second (so PX4 learns this client's address), asks for the configured stream rates
with MAV_CMD_SET_MESSAGE_INTERVAL once the vehicle is heard (again after a reboot or a silence; a
rate of -1 stops a stream), and reports the rates the vehicle actually streams (again once positions
flow, when the first window had none). EXTENDED_SYS_STATE (the land detector, which not every link
streams by default) is also requested, at ``landed_state_hz``, unless the configured rates name it:
sent once per request round without waiting for its answer. With ``truth_hz`` > 0 the simulator's
truth is asked for too, by autopilot (HEARTBEAT): SIM_STATE from ArduPilot, HIL_STATE_QUATERNION
from PX4 (unless the configured rates name it).

Each frame's arrival is stamped with the receiver's wall clock in µs (taken once against the
monotonic clock, so it never steps): the decoder times the truth that has no time of its own by
it, and ``capture`` (a TlogCapture, ``--tlog``) records every frame received with that stamp,
so a replay of the capture gives the same samples as the live run.

``udpout:HOST:PORT`` binds a fixed local port (``local_port``, default 14541): PX4 keeps
answering the first address it heard, so a restarted daemon must come back on the same one.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from typing import cast

from pymavlink.dialects.v20 import common as mavlink2

from ..decode import MavlinkDecoder
from ..epochs import REBOOT, REBOOT_BACK_S, REBOOT_CONFIRM, RebootDetector
from ..samples import AttitudeSample, GroundTruth, PositionSample, ThrustSample
from .base import Endpoint, EndpointError, Source

log = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = 191
LANDED_STATE_HZ = 2.0  # EXTENDED_SYS_STATE, requested beside the configured rates (landed state)
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4 = 3, 12
TRUTH_MESSAGE = {MAV_AUTOPILOT_ARDUPILOTMEGA: "SIM_STATE", MAV_AUTOPILOT_PX4: "HIL_STATE_QUATERNION"}
RECEIVE_BUFFER_BYTES = 4 << 20  # a UDP socket's kernel buffer: telemetry that comes while the loop is busy
# (a loaded companion computer, a stall of the process) waits there; the default (208 KiB, about 200
# datagrams) overflows within a second at 250 Hz streams. The kernel caps it at net.core.rmem_max.
AUTOPILOT_WAIT_S = 3.0  # how long the truth request waits for the vehicle's heartbeat (its autopilot)
SILENCE_REREQUEST_S = 3.0  # after this long without telemetry from the vehicle, ask for the rates again
ACK_TIMEOUT_S = 1.0
ACK_TRIES = 3
_MAV_RESULT = {0: "accepted", 1: "temporarily rejected", 2: "denied", 3: "unsupported", 4: "failed",
               5: "in progress", 6: "cancelled"}


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, src: PymavlinkSource):
        self.src = src

    def datagram_received(self, data: bytes, addr) -> None:
        self.src._on_datagram(data, addr, time.perf_counter_ns())

    def error_received(self, exc: Exception) -> None:
        self.src.counts[f"udp error: {type(exc).__name__}"] += 1


TCP_SILENCE_S = 5.0  # a TCP connection without a byte for this long is made again
STREAM_SLICE = 4096  # bytes of a TCP or serial stream parsed per turn of the event loop


class _Tcp(asyncio.Protocol):
    """A TCP stream parsed ``STREAM_SLICE`` bytes per turn of the loop, reading paused meanwhile
    (TCP's own back-pressure): a burst (what the kernel buffered while the loop was busy, up to
    256 KiB a read) never holds the loop for long, so the estimation loop, the sinks' ticks, the
    watchdog and a stop keep their turns. Bytes are parsed in order; none is dropped here."""

    def __init__(self, src: PymavlinkSource):
        self.src = src
        self.loop = asyncio.get_running_loop()
        self.lost: asyncio.Future = self.loop.create_future()
        self.transport: asyncio.Transport | None = None
        self.pending = bytearray()
        self.arrival_ns = 0  # when the oldest pending byte arrived
        self.parsing = False
        self.lost_exc: Exception | None = None
        self.closed = False
        self.last_rx = time.monotonic()  # connected, or the last bytes

    def connection_made(self, transport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self.last_rx = time.monotonic()
        if not self.pending:
            self.arrival_ns = time.perf_counter_ns()
        self.pending += data
        if not self.parsing:
            self.parsing = True
            self._parse_slice()

    def _parse_slice(self) -> None:
        if self.src._closed:  # closed with bytes pending: nothing is emitted after close (it was drained)
            self.pending.clear()
            self.parsing = False
            self._set_lost()
            return
        chunk = bytes(self.pending[:STREAM_SLICE])
        del self.pending[:STREAM_SLICE]
        # every slice keeps the arrival of the oldest pending byte: the wait here counts as latency
        self.src._on_bytes(chunk, self.arrival_ns)
        tr = self.transport  # reading is paused and resumed only on an open transport
        if tr is not None and tr.is_closing():
            tr = None
        if self.pending:
            if tr is not None:
                tr.pause_reading()
            self.loop.call_soon(self._parse_slice)
            return
        self.parsing = False
        if self.closed:
            self._set_lost()
        elif tr is not None and not tr.is_reading():
            tr.resume_reading()

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed, self.lost_exc = True, exc
        if not self.parsing:  # else the last slice reports it: the bytes before the loss come first
            self._set_lost()

    def _set_lost(self) -> None:
        if not self.lost.done():
            self.lost.set_result(self.lost_exc)


class PymavlinkSource(Source):
    """Telemetry of one vehicle over a pymavlink-parsed link; see the module docstring."""

    name = "pymavlink"

    def __init__(self, endpoint: Endpoint, *, target_system: int | None = None, position_source: str = "auto",
                 rates_hz: dict[str, float] | None = None, local_port: int = 14541, bind_host: str | None = None,
                 own_system_id: int = 1, own_component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 rate_report_s: float = 5.0, heartbeat_s: float = 1.0, reconnect_s: float = 1.0,
                 queue_size: int = 1024, signing=None, landed_state_hz: float = LANDED_STATE_HZ,
                 truth_hz: float = 0.0, capture=None):
        super().__init__(queue_size)
        self.endpoint = endpoint
        self.decoder = MavlinkDecoder(target_system, position_source)
        self.rates_hz = dict(rates_hz or {})
        for name in self.rates_hz:
            if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{name}"):
                raise ValueError(f"rates: unknown MAVLink message {name!r}")
        self.landed_state_hz = landed_state_hz
        self.truth_hz = truth_hz
        self.receive_buffer: int | None = None  # the UDP socket's kernel buffer, bytes (as granted)
        self.capture = capture  # a TlogCapture, or None
        self._wall_offset_ns = time.time_ns() - time.perf_counter_ns()  # arrival (perf) -> wall clock
        self.local_port, self.bind_host = local_port, bind_host
        self.rate_report_s, self.heartbeat_s, self.reconnect_s = rate_report_s, heartbeat_s, reconnect_s
        self.mav = self._parser(own_system_id, own_component_id)
        self._own = (own_system_id, own_component_id)
        self._transport: asyncio.DatagramTransport | asyncio.Transport | None = None  # udp*, tcpout
        self._peer: tuple | None = None  # where UDP frames go
        self._fixed_peer = False
        self._fd: int | None = None
        self._tasks: list[asyncio.Task] = []
        self._rate_task: asyncio.Task | None = None
        self._ack: asyncio.Future | None = None
        self._closed = False
        self._last_seq: dict[tuple[int, int], int] = {}
        self._clock = RebootDetector(REBOOT_BACK_S, REBOOT_CONFIRM)  # the vehicle's clock (service.epochs)
        self._last_telemetry = 0.0  # when the vehicle's last sample came (monotonic)
        self._connected = False
        self._known_others: set[int] = set()
        self._garbage_reported = 0.0
        self.granted: dict[str, str] = {}
        if signing is not None:  # MAVLink 2 signing: unsigned and wrongly signed frames rejected, counted
            from .signing import enable

            enable(self, signing)

    @staticmethod
    def _parser(sysid: int, compid: int) -> mavlink2.MAVLink:
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.robust_parsing = True  # bad bytes come back as BAD_DATA instead of raising
        return mav

    def describe(self) -> str:
        where = str(self.endpoint)
        if self._transport is not None and self.endpoint.kind.startswith("udp"):
            host, port = self._transport.get_extra_info("sockname")[:2]
            where += f" (local {host}:{port})"
        return f"pymavlink {where}"

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound UDP (host, port) after ``open`` (read the port of ``udpin:...:0`` here)."""
        if self._transport is None or not self.endpoint.kind.startswith("udp"):
            return None
        return self._transport.get_extra_info("sockname")[:2]

    def ignored(self) -> dict[str, int]:
        out = dict(self.decoder.ignored)
        for sysid, n in self.decoder.other_systems.items():
            out[f"system {sysid} (not the target)"] = n
        if hasattr(self, "signing_counts"):
            out.update({f"signing: {k}": v for k, v in self.signing_counts().items() if k != "accepted"})
        return out

    # -- opening and closing -----------------------------------------------------------------
    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.kind == "udpin":
            self._transport, _ = await loop.create_datagram_endpoint(lambda: _Udp(self), local_addr=(ep.host, ep.port))
        elif ep.kind == "udpout":
            infos = await loop.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM)
            if not infos:
                raise EndpointError(f"{ep}: cannot resolve {ep.host!r}")
            family, _, _, _, addr = infos[0]
            self._peer, self._fixed_peer = addr[:2], True
            anywhere = "::" if family == socket.AF_INET6 else "0.0.0.0"
            bind = self.bind_host or ("127.0.0.1" if _is_loopback(str(addr[0])) else anywhere)
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), local_addr=(bind, self.local_port), family=family)
        elif ep.kind == "tcpout":
            self._tasks.append(asyncio.create_task(self._tcp_loop(), name="pymavlink-tcp"))
        elif ep.kind == "serial":
            self._open_serial()
        else:  # pragma: no cover - parse_connect rejects other kinds
            raise EndpointError(f"{ep}: unsupported kind {ep.kind}")
        if self._transport is not None:
            self.receive_buffer = _grow_receive_buffer(self._transport.get_extra_info("socket"))
        self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name="pymavlink-heartbeat"))
        log.info("listening on %s", self.describe(),
                 extra={"fields": {"receive_buffer_bytes": self.receive_buffer}})

    async def close(self) -> None:
        self._closed = True
        tasks = self._tasks + ([self._rate_task] if self._rate_task else [])
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self._tasks, self._rate_task = [], None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._close_serial()
        if self.capture is not None:
            self.capture.close()

    def failed_outputs(self) -> list[str]:
        """The source's own outputs that lost data (the tlog capture), named."""
        cap = self.capture
        return [cap.describe_failure()] if cap is not None and cap.failed else []

    # -- transports --------------------------------------------------------------------------
    async def _tcp_loop(self) -> None:
        """Connect, read until the connection drops, wait ``reconnect_s``, repeat (logged)."""
        loop = asyncio.get_running_loop()
        ep, failures = self.endpoint, 0
        while not self._closed:
            try:
                transport, proto = await loop.create_connection(lambda: _Tcp(self), ep.host, ep.port)
            except OSError as exc:
                failures += 1
                if failures == 1:
                    self._event("link", f"tcp {ep.host}:{ep.port}: cannot connect ({exc.strerror or exc}); retrying "
                                        f"every {self.reconnect_s:g} s", "warning")
                await asyncio.sleep(self.reconnect_s)
                continue
            failures = 0
            self._transport = transport
            self._connected = False  # a new connection: its peer may be a new process, asked again at first contact
            self._event("link", f"tcp connected to {ep.host}:{ep.port}")
            lost = await self._until_lost_or_silent(transport, proto)
            self._transport = None
            if not self._closed:
                self._event("link", f"tcp connection to {ep.host}:{ep.port} lost ({lost or 'closed by peer'}); "
                                    f"reconnecting", "warning")
                await asyncio.sleep(self.reconnect_s)

    async def _until_lost_or_silent(self, transport, proto: _Tcp):
        """Wait for the connection to drop; one that stays silent ``TCP_SILENCE_S`` (not even a
        heartbeat: a server that accepted before it was ready, a half-open connection) is closed
        here, to be made again."""
        while True:
            try:
                return await asyncio.wait_for(asyncio.shield(proto.lost), 0.5)
            except TimeoutError:
                silent = time.monotonic() - proto.last_rx
                if silent > TCP_SILENCE_S:
                    transport.close()
                    await proto.lost
                    return f"silent for {silent:.1f} s"

    def _open_serial(self) -> None:
        import termios
        import tty

        ep = self.endpoint
        fd = os.open(ep.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            if os.isatty(fd):
                tty.setraw(fd)
                attrs = termios.tcgetattr(fd)
                speed = getattr(termios, f"B{ep.baud}", None)
                if speed is None:
                    raise EndpointError(f"{ep}: baud {ep.baud} not supported by termios")
                attrs[4] = attrs[5] = speed
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        asyncio.get_running_loop().add_reader(fd, self._serial_readable)

    def _close_serial(self) -> None:
        if self._fd is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._fd)
            except RuntimeError:  # loop already closed
                pass
            os.close(self._fd)
            self._fd = None

    def _serial_readable(self) -> None:
        fd = self._fd
        assert fd is not None  # the reader is removed before the fd is closed
        err: OSError | None
        try:
            data = os.read(fd, STREAM_SLICE)  # one slice a turn: a burst never holds the loop
        except BlockingIOError:
            return
        except OSError as exc:
            data, err = b"", exc
        else:
            err = None
        if data:
            self._on_bytes(data, time.perf_counter_ns())
            return
        self._close_serial()
        self._event("link", f"serial {self.endpoint.device}: {err or 'closed'}; reopening", "warning")
        self._tasks.append(asyncio.create_task(self._reopen_serial()))

    async def _reopen_serial(self) -> None:
        while not self._closed and self._fd is None:
            await asyncio.sleep(self.reconnect_s)
            try:
                self._open_serial()
                self._event("link", f"serial {self.endpoint.device} reopened")
            except OSError:
                pass

    def _send(self, data: bytes) -> bool:
        """Write one frame to the vehicle; False when there is nowhere to send yet."""
        try:
            if self._fd is not None:
                os.write(self._fd, data)
            elif self._transport is None or self._transport.is_closing():
                return False
            elif self.endpoint.kind.startswith("udp"):  # the datagram endpoint's transport
                if self._peer is None:
                    return False
                cast(asyncio.DatagramTransport, self._transport).sendto(data, self._peer)
            else:
                cast(asyncio.Transport, self._transport).write(data)
        except OSError as exc:
            self.counts[f"send error: {type(exc).__name__}"] += 1
            return False
        self.counts["frames sent"] += 1
        return True

    def _send_msg(self, msg) -> bool:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return self._send(buf)

    # -- receiving ---------------------------------------------------------------------------
    def _on_datagram(self, data: bytes, addr, arrival_ns: int) -> None:
        self.counts["datagrams"] += 1
        if self._fixed_peer:
            assert self._peer is not None  # udpout: open() set both
            if (addr[0], addr[1]) != (self._peer[0], self._peer[1]):
                self.counts["datagrams from an unexpected address"] += 1
                return
        good = self._on_bytes(data, arrival_ns)
        if self.mav.buf_len() > 0:  # a datagram holds whole frames: the rest of this one is not coming
            self.counts["truncated frames"] += 1
            self._garbage("a datagram ending mid-frame")
            self.mav.buf, self.mav.buf_index = bytearray(), 0
            self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        if good and not self._fixed_peer:
            self._peer = addr  # udpin: answer whoever sent MAVLink last

    def _on_bytes(self, data: bytes, arrival_ns: int) -> bool:
        """Parse a chunk and emit its samples; True if it held at least one good frame."""
        self.counts["bytes"] += len(data)
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some malformed input even when robust
            self.counts[f"parser error: {type(exc).__name__}"] += 1
            self.mav = self._parser(*self._own)
            self._garbage(f"parser error ({exc})")
            return False
        good = False
        stamp_us = (arrival_ns + self._wall_offset_ns) // 1000
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.counts["bad frames"] += 1
                self.decoder.decode(msg)
                self._garbage("malformed MAVLink data")
                continue
            good = True
            if self.capture is not None:
                self.capture.write(stamp_us, msg.get_msgbuf())
            self._on_message(msg, arrival_ns, stamp_us * 1e-6)
        return good

    def _garbage(self, what: str) -> None:
        now = time.monotonic()
        if now - self._garbage_reported > 10.0:
            self._garbage_reported = now
            self._event("bad data", f"{what} on {self.endpoint}: ignored (counted)", "warning")

    def _on_message(self, msg, arrival_ns: int, arrival_s: float = float("nan")) -> None:
        self.counts["frames"] += 1
        sample = self.decoder.decode(msg, arrival_s)
        if not self.decoder.accepted:  # the decoder's vehicle rule said no (counted there)
            target, src = self.decoder.target_system, msg.get_srcSystem()
            if target is not None and src not in self._known_others and src != self._own[0]:
                self._known_others.add(src)
                self._event("other system", f"MAVLink from system {src} ignored (target is {target}); counted",
                            "warning")
            return
        self._track(msg, isinstance(sample, _TIMED))
        if sample is not None:
            if not isinstance(sample, GroundTruth):
                self._check_time(sample.t_s, msg.get_type())
            self._emit(sample, arrival_ns)

    def _check_time(self, t: float, name: str = "") -> None:
        """A reboot is the autopilot clock going back and staying back (service.epochs: one stale
        or forged frame is not a reboot): the rates are asked for again. ``name``: the message
        that confirmed it (said in the event)."""
        last = self._clock.last
        if self._clock.see(t) == REBOOT:
            by = f" ({name})" if name else ""
            self._event("reboot", f"autopilot time went back {last:.2f} -> {t:.2f} s{by}: reboot", "warning", t)
            self._start_rate_requests("reboot")

    def _track(self, msg, telemetry: bool) -> None:
        """Per-vehicle bookkeeping: connection, lost frames, reboots, acks, measured rates. A vehicle
        heard without telemetry for ``SILENCE_REREQUEST_S`` (a firmware booted again streams only its
        heartbeat until asked) is asked for the rates again, at most that often."""
        name = msg.get_type()
        self.rates.add(name)
        now = time.monotonic()
        silent = self._connected and now - self._last_telemetry > SILENCE_REREQUEST_S
        if telemetry or silent:
            self._last_telemetry = now
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(key)
        if last is not None:
            gap = (seq - last - 1) % 256
            if 0 < gap < 128:  # larger: a reordered or repeated frame
                self.counts["sequence gaps (frames lost, or forged)"] += gap
        self._last_seq[key] = seq
        if not self._connected:
            self._connected, self._last_telemetry = True, now
            self._event("connected", f"vehicle: system {key[0]} ({self.describe()})")
            self._start_rate_requests("first contact")
        elif silent:
            self._start_rate_requests(f"no telemetry for {SILENCE_REREQUEST_S:g} s")
        if (name == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
                and self._ack is not None and not self._ack.done()):
            self._ack.set_result(msg.result)

    # -- periodic jobs -----------------------------------------------------------------------
    async def _heartbeat_loop(self) -> None:
        hb = self.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                                       0, 0, mavlink2.MAV_STATE_ACTIVE)
        while True:
            try:
                self._send_msg(hb)
            except Exception as exc:  # keep beating whatever one send did
                self.counts[f"heartbeat error: {type(exc).__name__}"] += 1
            await asyncio.sleep(self.heartbeat_s)

    def _start_rate_requests(self, why: str) -> None:
        if self._rate_task is not None:
            self._rate_task.cancel()
        self._rate_task = asyncio.get_running_loop().create_task(self._request_rates(why), name="pymavlink-rates")

    async def _request_rates(self, why: str) -> None:
        """SET_MESSAGE_INTERVAL for each configured rate (retried until acked), then measure."""
        target = self.decoder.target_system or 1
        granted = {}
        for name, hz in self.rates_hz.items():
            if hz == 0:  # leave the vehicle's rate alone
                continue
            granted[name] = await self._set_interval(target, getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"), hz)
        if self.truth_hz > 0:
            truth = await self._truth_message()
            if truth is None:
                granted["truth"] = f"not asked for (autopilot {self.decoder.autopilot}: not ArduPilot or PX4)"
            elif truth not in self.rates_hz:
                granted[truth] = await self._set_interval(target, getattr(mavlink2, f"MAVLINK_MSG_ID_{truth}"),
                                                          self.truth_hz) + " (the simulator's truth)"
        if "EXTENDED_SYS_STATE" not in self.rates_hz and self.landed_state_hz > 0:
            # The land detector (LandedState): sent once, its answer not awaited (so it never delays
            # the configured rates); "rates measured" shows whether it streams.
            self._send_msg(self.mav.command_long_encode(target, 0, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                        mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                                        1e6 / self.landed_state_hz, 0, 0, 0, 0, 0))
            granted["EXTENDED_SYS_STATE"] = f"{self.landed_state_hz:g} Hz sent (answer not awaited)"
        self.granted = granted
        if granted:
            self._event("rates requested", f"({why}) " + ", ".join(f"{k} {v}" for k, v in granted.items()))
        await self._report_rates(self.rate_report_s)


    async def _set_interval(self, target: int, msg_id: int, hz: float) -> str:
        """SET_MESSAGE_INTERVAL for one message (a negative rate: interval -1, stop it), retried
        until acked: "HZ Hz RESULT" or "stopped RESULT"."""
        cmd = self.mav.command_long_encode(target, 0, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           msg_id, 1e6 / hz if hz > 0 else -1, 0, 0, 0, 0, 0)
        result = "no answer"
        for _ in range(ACK_TRIES):
            self._ack = asyncio.get_running_loop().create_future()
            self._send_msg(cmd)
            try:
                code = await asyncio.wait_for(self._ack, ACK_TIMEOUT_S)
            except TimeoutError:
                continue
            result = _MAV_RESULT.get(code, f"result {code}")
            break
        return f"{hz:g} Hz {result}" if hz > 0 else f"stopped {result}"

    async def _truth_message(self) -> str | None:
        """The simulator-truth message of the vehicle's autopilot (waits a little for its heartbeat)."""
        for _ in range(int(AUTOPILOT_WAIT_S / 0.1)):
            if self.decoder.autopilot is not None:
                break
            await asyncio.sleep(0.1)
        return TRUTH_MESSAGE.get(self.decoder.autopilot)


_TIMED = (PositionSample, AttitudeSample, ThrustSample)  # telemetry: what carries the autopilot's own time


def _grow_receive_buffer(sock) -> int | None:
    """Ask for RECEIVE_BUFFER_BYTES of kernel buffer on a UDP socket; what it granted (None: unknown)."""
    if sock is None:
        return None
    try:
        if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < RECEIVE_BUFFER_BYTES:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return None


def _is_loopback(host: str) -> bool:
    return host.startswith("127.") or host == "::1"

