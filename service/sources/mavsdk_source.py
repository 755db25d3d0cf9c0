"""The same samples through MAVSDK 4 (the native ctypes binding): its telemetry plugin.

What comes from where:

- position and the EKF reference velocity: ``telemetry.position_velocity_ned`` (PX4's
  LOCAL_POSITION_NED). MAVSDK drops the message's ``time_boot_ms``, so the time is assigned by
  ``position_time``:

  * ``"matched"`` (default): MAVSDK's MavlinkDirect plugin also delivers the raw
    LOCAL_POSITION_NED; the telemetry sample is paired with the raw message carrying the very
    same position (both are the same float32 values, so the match is exact) and takes its
    ``time_boot_ms``. A sample with no partner within 0.25 s is dropped and counted while the raw
    stream flows (MAVSDK dropped that frame's callback: a slow Python side; timed by the receiver
    clock among exactly timed neighbours it went back and forth by a second, which the estimator
    took for reboots, against PX4 at 5x); with no raw LOCAL_POSITION_NED for ``RAW_ALIVE_S`` it
    falls back to the receiver clock (below), counted.
  * ``"receiver"``: the receiver's monotonic clock at delivery, mapped onto the autopilot's
    clock with the offset seen on the attitude stream (which does carry ``time_boot_ms``):
    offset = the smallest (receipt - autopilot time) over the last 2 s, i.e. the least delayed
    attitude. Delivery jitter (loop and MAVSDK threads, ~0.1-1 ms) becomes time noise.
- attitude: ``telemetry.attitude_quaternion`` (its ``timestamp_us`` is the autopilot's).
- thrust setpoint: the telemetry plugin has none (ACTUATOR_CONTROL_TARGET is not PX4's
  ATTITUDE_TARGET), so ATTITUDE_TARGET through MavlinkDirect when ``thrust`` is on; otherwise
  the observer uses its hover-thrust prior. It is read as PX4's (the HEARTBEAT record below says PX4:
  MAVSDK is PX4's SDK); an ArduPilot's, whose thrust is the throttle before angle boost, needs
  the pymavlink source.
- simulator truth: ``telemetry.ground_truth`` has only lat/lon/alt, so HIL_STATE_QUATERNION's
  velocity through MavlinkDirect when ``truth`` is on (asked for at ``truth_hz`` when > 0). PX4
  1.15 sends it with ``time_usec`` 0: the decoder times it by its delivery, mapped onto the
  autopilot clock by the attitude stream's (each value carries its delivery time, except the
  positions, whose delivery is not that of the message that timed them).
- no raw frames: MAVSDK hands over decoded values, so this source cannot capture the link
  (``--tlog`` needs the pymavlink source).

- land detector and arming: ``telemetry.landed_state`` and ``telemetry.armed`` (EXTENDED_SYS_STATE
  and HEARTBEAT underneath, rate set with ``set_rate_landed_state``); neither carries a time, so
  the LandedState takes the latest autopilot time decoded (as on the pymavlink link).

Every value goes through the telemetry rules of service/decode.py as a record of its MAVLink
message (``MavlinkDecoder.decode_frames``: finite positions, unit quaternions, thrust in 0..1,
unit scaling, the land-detector table), so MAVSDK and pymavlink give the same samples of the
same messages; a reboot is the rule of service/epochs.py on the attitude clock.

MAVSDK picks the first autopilot (or waits for ``target_system``); other systems are not seen.
Rates: ``set_rate_position_velocity_ned``, ``set_rate_attitude_quaternion`` and a
SET_MESSAGE_INTERVAL COMMAND_LONG for ATTITUDE_TARGET.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import OrderedDict, deque
from typing import Any

import numpy as np

from ..decode import MAV_MODE_FLAG_SAFETY_ARMED, FrameBatch, MavlinkDecoder, rule_reason
from ..epochs import REBOOT, REBOOT_BACK_S, REBOOT_CONFIRM, RebootDetector
from ..wire import USED_MESSAGE_IDS
from .base import Endpoint, Source

log = logging.getLogger(__name__)

MATCH_WAIT_S = 0.25
RAW_ALIVE_S = 2.0  # a raw LOCAL_POSITION_NED within this long: the matched timing is working
OFFSET_WINDOW_S = 2.0
LANDED_STATE_HZ = 2.0
MAV_AUTOPILOT_PX4 = 12  # the HEARTBEAT record MAVSDK's armed flag is decoded as
MSG_ID = USED_MESSAGE_IDS  # the message-id table (service/wire.py)


def mavsdk_url(ep: Endpoint) -> str:
    """The MAVSDK connection URL for an endpoint."""
    if ep.kind == "serial":
        return f"serial://{ep.device}:{ep.baud}"
    host = f"[{ep.host}]" if ":" in ep.host else ep.host
    return f"{ep.kind}://{host}:{ep.port}"


class DecayingLog:
    """Rate limit for a message that repeats (a dead link: MAVSDK says "Connect error" every
    second): the first is logged, then the next after 1, 2, 4 ... s (at most every ``max_s``),
    each with the number held back since; a message quiet for twice its interval starts over."""

    def __init__(self, first_s: float = 1.0, max_s: float = 300.0, clock=time.monotonic, keys: int = 256):
        self.first_s, self.max_s, self.clock, self.keys = first_s, max_s, clock, keys
        self._state: OrderedDict[str, list] = OrderedDict()  # key -> [next due, interval, held back, last seen]

    def check(self, key: str) -> tuple[bool, int]:
        """(log it now?, how many of it were held back before this one)."""
        now = self.clock()
        st = self._state.get(key)
        if st is None or now - st[3] > 2 * st[1]:
            self._state[key] = [now + self.first_s, self.first_s, 0, now]
            self._state.move_to_end(key)
            while len(self._state) > self.keys:
                self._state.popitem(last=False)
            return True, 0
        st[3] = now
        if now < st[0]:
            st[2] += 1
            return False, st[2]
        held, st[2] = st[2], 0
        st[1] = min(st[1] * 2, self.max_s)
        st[0] = now + st[1]
        return True, held

    def held_back(self, key: str) -> int:
        """How many of ``key`` were held back since it was last logged."""
        st = self._state.get(key)
        return 0 if st is None else st[2]


_MAVSDK_LIMIT = DecayingLog()
_CAPTURE: list[tuple[int, str]] | None = None  # MAVSDK's errors while a connection is being added


def _forward_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines to Python logging instead of stdout; a repeating line is
    logged at a decaying rate (DecayingLog); while ``_CAPTURE`` is a list, its errors go there."""
    from mavsdk.logging import LogLevel, log_subscribe

    mlog = logging.getLogger("mavsdk")
    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING,
              LogLevel.ERROR: logging.ERROR}

    def handler(level, message, file, line) -> bool:
        lvl = levels.get(level, logging.INFO)
        if _CAPTURE is not None and lvl >= logging.WARNING:
            _CAPTURE.append((lvl, str(message)))
            return True
        if lvl < logging.WARNING:
            mlog.log(lvl, "%s", message)
            return True
        ok, held = _MAVSDK_LIMIT.check(str(message))
        if ok:
            mlog.log(lvl, "%s%s", message, f" (repeated {held} times since the last report)" if held else "")
        return True

    log_subscribe(handler)


# MAVSDK's ConnectionResult codes, in words
_CONNECTION_RESULTS = {"BIND_ERROR": "cannot bind (the port is in use, or the address is not this machine's)",
                       "DESTINATION_IP_UNKNOWN": "unknown host", "SOCKET_ERROR": "socket error",
                       "CONNECTION_ERROR": "cannot open the connection", "NOT_IMPLEMENTED": "not supported",
                       "SOCKET_CONNECTION_ERROR": "cannot connect", "CONNECTION_URL_INVALID": "invalid URL",
                       "BAUDRATE_UNKNOWN": "unknown baud rate", "TIMEOUT": "timed out"}


class ClockMap:
    """Receiver monotonic time -> autopilot time, from (receipt, autopilot time) pairs."""

    def __init__(self) -> None:
        self._pairs: deque[tuple[float, float]] = deque()

    def add(self, recv_s: float, auto_s: float) -> None:
        self._pairs.append((recv_s, recv_s - auto_s))
        while self._pairs and recv_s - self._pairs[0][0] > OFFSET_WINDOW_S:
            self._pairs.popleft()

    def reset(self) -> None:
        self._pairs.clear()

    def to_autopilot(self, recv_s: float) -> float | None:
        if not self._pairs:
            return None
        return recv_s - min(off for _, off in self._pairs)


class MavsdkSource(Source):
    """Telemetry of the first autopilot MAVSDK finds; see the module docstring for time."""

    name = "mavsdk"

    def __init__(self, endpoint: Endpoint, *, rates_hz: dict[str, float] | None = None, position_time: str = "matched",
                 thrust: bool = True, truth: bool = True, target_system: int | None = None,
                 rate_report_s: float = 5.0, discover_timeout_s: float = 5.0, queue_size: int = 1024,
                 truth_hz: float = 0.0):
        super().__init__(queue_size)
        if position_time not in ("matched", "receiver"):
            raise ValueError(f"position_time: expected 'matched' or 'receiver', got {position_time!r}")
        self.endpoint, self.url = endpoint, mavsdk_url(endpoint)
        self.rates_hz = dict(rates_hz or {})
        self.position_time, self.want_thrust, self.want_truth = position_time, thrust, truth
        self.truth_hz = truth_hz if truth else 0.0
        self.target_system = target_system
        self.rate_report_s, self.discover_timeout_s = rate_report_s, discover_timeout_s
        self._sdk: Any | None = None  # a mavsdk.asyncio.Mavsdk while open (mavsdk has no type information)
        self._tasks: list[asyncio.Task] = []
        self._stamps: OrderedDict[tuple, float] = OrderedDict()  # LOCAL_POSITION_NED xyz -> time
        self._pending: deque = deque()  # telemetry positions waiting for their raw message
        self._raw_seen = float("-inf")  # monotonic time of the last raw LOCAL_POSITION_NED
        self._clock = ClockMap()
        self._att_clock = RebootDetector(REBOOT_BACK_S, REBOOT_CONFIRM)  # the attitude stream's clock
        self.decoder = MavlinkDecoder(position_source="LOCAL_POSITION_NED")  # target: the system MAVSDK found
        self._ignored: dict[str, int] = {}
        self._tel = self._direct_plugin = None  # the vehicle's plugins, once _run found it
        self._sysid: int | None = None

    def describe(self) -> str:
        return f"mavsdk {self.url} (position time: {self.position_time})"

    def ignored(self) -> dict[str, int]:
        return dict(self._ignored) | dict(self.decoder.ignored)

    def _decode(self, name: str, fields: dict, arrival: int, t_s: float = np.nan,
                timed_by_arrival: bool = True) -> None:
        """One message's values through the decoder's rules (``arrival``, perf_counter ns, is also
        the decoder's arrival time unless ``timed_by_arrival`` is False); its sample is emitted."""
        sysid = self._sysid
        assert sysid is not None  # _run sets it before any stream starts
        arrival_s = arrival * 1e-9 if timed_by_arrival else np.nan
        for sample in self.decoder.decode_frames(FrameBatch.of(sysid, name, fields, t_s, arrival_s)).to_samples():
            self._emit(sample, arrival)

    def _skip(self, why: str) -> None:
        self._ignored[why] = self._ignored.get(why, 0) + 1

    async def open(self) -> None:
        from pi_common.extras import require

        mavsdk = require("mavsdk", "mavsdk", "the MAVSDK source")
        from mavsdk.asyncio import Configuration, Mavsdk

        global _CAPTURE
        _forward_mavsdk_logs()
        config = Configuration.create_with_component_type(mavsdk.ComponentType.COMPANION_COMPUTER)
        self._sdk = sdk = Mavsdk(config)
        captured: list[tuple[int, str]] = []
        _CAPTURE = captured
        try:
            await sdk.add_any_connection(self.url)
        except Exception as exc:
            sdk.destroy()
            self._sdk = None
            code = str(exc).rsplit(":", 1)[-1].strip()
            why = _CONNECTION_RESULTS.get(code, "")
            detail = "; ".join(dict.fromkeys(m for _, m in captured))
            raise OSError(f"MAVSDK: {why + ' ' if why else ''}({code}{': ' + detail if detail else ''})") from None
        finally:
            _CAPTURE = None
        for lvl, message in captured:  # what MAVSDK said while connecting, now that it worked
            logging.getLogger("mavsdk").log(lvl, "%s", message)
        self._tasks.append(asyncio.create_task(self._run(), name="mavsdk-source"))
        log.info("listening on %s", self.describe())

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        if self._sdk is not None:
            self._sdk.destroy()
            self._sdk = None

    # -- discovery and subscriptions ---------------------------------------------------------
    async def _find_system(self):
        sdk = self._sdk
        assert sdk is not None  # open() made it before it started _run
        waited = 0.0
        while True:
            if self.target_system is None:
                system = await sdk.first_autopilot(timeout_s=self.discover_timeout_s)
                if system is not None:
                    return system
            else:
                for system in await sdk.get_systems():
                    if await system.get_system_id() == self.target_system and await system.has_autopilot():
                        return system
                await asyncio.sleep(0.5)
            waited += self.discover_timeout_s
            if waited <= self.discover_timeout_s:
                self._event("link", f"no autopilot yet on {self.url}; still waiting", "warning")

    async def _run(self) -> None:
        from mavsdk.asyncio.plugins.mavlink_direct.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync

        system = await self._find_system()
        sysid = await system.get_system_id()
        self._sysid = self.decoder.target_system = sysid
        self._event("connected", f"vehicle: system {sysid} ({self.describe()})")
        tel = TelemetryAsync(system)
        wants_frames = self.position_time == "matched" or self.want_thrust or self.want_truth
        direct = MavlinkDirectAsync(system) if wants_frames else None
        jobs = [self._positions(tel), self._attitudes(tel), self._connection(system), self._landed_states(tel),
                self._request_rates(tel, direct, sysid, "first contact")]
        if self.position_time == "matched":
            jobs.append(self._direct(direct, "LOCAL_POSITION_NED", self._on_local_position))
        if self.want_thrust:
            jobs.append(self._direct(direct, "ATTITUDE_TARGET", self._on_attitude_target))
        if self.want_truth:
            jobs.append(self._direct(direct, "HIL_STATE_QUATERNION", self._on_hil_state))
        self._tel, self._direct_plugin, self._sysid = tel, direct, sysid
        await asyncio.gather(*jobs)

    async def _connection(self, system) -> None:
        first = True
        async for connected in system.is_connected_state():
            if first and connected:
                first = False
                continue
            first = False
            state = "connected" if connected else "disconnected (heartbeats stopped)"
            self._event("link", f"MAVSDK: vehicle {state}", "info" if connected else "warning")

    async def _positions(self, tel) -> None:
        async for pv in tel.subscribe_position_velocity_ned():
            arrival = time.perf_counter_ns()
            self.rates.add("position_velocity_ned")
            p, v = pv.position, pv.velocity
            pos = {"x": p.north_m, "y": p.east_m, "z": p.down_m}
            ref = {"vx": v.north_m_s, "vy": v.east_m_s, "vz": v.down_m_s}
            why = rule_reason("LOCAL_POSITION_NED", pos)
            if why:  # rejected whatever its time: it waits for no match
                self._skip(why)
                continue
            key = (p.north_m, p.east_m, p.down_m)
            if self.position_time == "matched":
                t = self._stamps.pop(key, None)
                if t is None:
                    self._pending.append((key, pos, ref, arrival, time.monotonic()))
                    self._flush_pending()
                    continue
                self._emit_position(t, pos, ref, arrival)
            else:
                self._emit_by_clock(pos, ref, arrival, time.monotonic())

    def _emit_position(self, t: float, pos: dict, ref: dict, arrival: int) -> None:
        # its delivery is not the arrival of the raw message whose time it took: no clock-map point
        self._decode("LOCAL_POSITION_NED", pos | ref, arrival, t, timed_by_arrival=False)

    def _emit_by_clock(self, pos, ref, arrival: int, recv_s: float) -> None:
        t = self._clock.to_autopilot(recv_s)
        if t is None:
            self._skip("position before any attitude (no clock to map receipt onto)")
            return
        self._emit_position(t, pos, ref, arrival)

    def _flush_pending(self) -> None:
        """Emit waiting positions whose raw message came; time out the rest onto the receiver clock."""
        now = time.monotonic()
        while self._pending:
            key, pos, ref, arrival, recv_s = self._pending[0]
            t = self._stamps.pop(key, None)
            if t is not None:
                self._pending.popleft()
                self._emit_position(t, pos, ref, arrival)
            elif now - recv_s > MATCH_WAIT_S:
                self._pending.popleft()
                if now - self._raw_seen <= RAW_ALIVE_S:  # its own raw frame was dropped: no time for it
                    self.counts["positions dropped (their raw frame never came: MAVSDK dropped it)"] += 1
                    continue
                self.counts["positions timed by the receiver clock (no raw match)"] += 1
                self._emit_by_clock(pos, ref, arrival, recv_s)
            else:
                break

    async def _attitudes(self, tel) -> None:
        async for q in tel.subscribe_attitude_quaternion():
            arrival = time.perf_counter_ns()
            self.rates.add("attitude_quaternion")
            t = q.timestamp_us * 1e-6
            why = rule_reason("ATTITUDE_QUATERNION", {"q1": q.w, "q2": q.x, "q3": q.y, "q4": q.z})
            if why:
                self._skip(why)
                continue
            last = self._att_clock.last
            if self._att_clock.see(t) == REBOOT:
                self._event("reboot", f"autopilot time went back {last:.2f} -> {t:.2f} s: reboot", "warning", t)
                self._clock.reset()
                self._stamps.clear()
                sysid = self._sysid
                assert sysid is not None  # _run sets it before any stream starts
                self._tasks.append(asyncio.create_task(
                    self._request_rates(self._tel, self._direct_plugin, sysid, "reboot")))
            self._clock.add(time.monotonic(), t)
            self._decode("ATTITUDE_QUATERNION", {"q1": q.w, "q2": q.x, "q3": q.y, "q4": q.z}, arrival, t)

    # -- land detector and arming (LandedState) ----------------------------------------------
    async def _landed_states(self, tel) -> None:
        """LandedState on every telemetry.landed_state and telemetry.armed update (as the records of
        EXTENDED_SYS_STATE and HEARTBEAT they come from), each carrying the latest value of the other;
        stamped by the decoder with the latest autopilot time."""
        try:
            await asyncio.wait_for(tel.set_rate_landed_state(LANDED_STATE_HZ), 5.0)
        except Exception as exc:  # TelemetryError, timeout: the default rate may still stream it
            self._skip(f"landed_state rate request failed ({type(exc).__name__})")

        async def landed() -> None:
            async for state in tel.subscribe_landed_state():  # MAV_LANDED_STATE
                self._decode("EXTENDED_SYS_STATE", {"landed_state": int(state)}, time.perf_counter_ns())

        async def armed() -> None:
            async for is_armed in tel.subscribe_armed():
                self._decode("HEARTBEAT", {"autopilot": MAV_AUTOPILOT_PX4,
                                           "base_mode": MAV_MODE_FLAG_SAFETY_ARMED if is_armed else 0},
                             time.perf_counter_ns())

        await asyncio.gather(landed(), armed())

    async def _direct(self, direct, name: str, handler) -> None:
        async for m in direct.subscribe_message(name):
            arrival = time.perf_counter_ns()
            if self._sysid is not None and m.system_id != self._sysid:
                self._skip(f"{name} from system {m.system_id} (not the target)")
                continue
            self.rates.add(name)
            try:
                fields = json.loads(m.fields_json)
                handler(fields, arrival)
            except (ValueError, KeyError, TypeError) as exc:
                self._skip(f"{name}: malformed ({type(exc).__name__})")

    def _on_local_position(self, f: dict, arrival: int) -> None:
        self._raw_seen = time.monotonic()
        self._stamps[(float(f["x"]), float(f["y"]), float(f["z"]))] = f["time_boot_ms"] * 1e-3
        while len(self._stamps) > 64:
            self._stamps.popitem(last=False)
        self._flush_pending()

    def _on_attitude_target(self, f: dict, arrival: int) -> None:
        self._decode("ATTITUDE_TARGET", {"time_boot_ms": f["time_boot_ms"], "thrust": float(f["thrust"])}, arrival)

    def _on_hil_state(self, f: dict, arrival: int) -> None:
        """Truth velocity only (no position origin on this link)."""
        self._decode("HIL_STATE_QUATERNION", {"time_usec": f["time_usec"], "vx": f["vx"], "vy": f["vy"],
                                              "vz": f["vz"]}, arrival)

    async def _request_rates(self, tel, direct, sysid: int, why: str) -> None:
        """Ask for the configured rates, report the answers, then the rates measured."""
        results = {}

        async def attempt(name: str, call) -> None:
            try:
                await asyncio.wait_for(call, 5.0)
                results[name] = "accepted"
            except Exception as exc:  # TelemetryError, MavlinkDirectError, timeout
                results[name] = f"failed ({type(exc).__name__}: {exc})"

        r = self.rates_hz
        if r.get("LOCAL_POSITION_NED", 0) > 0:
            await attempt("LOCAL_POSITION_NED", tel.set_rate_position_velocity_ned(r["LOCAL_POSITION_NED"]))
        if r.get("ATTITUDE_QUATERNION", 0) > 0:
            await attempt("ATTITUDE_QUATERNION", tel.set_rate_attitude_quaternion(r["ATTITUDE_QUATERNION"]))
        for name in ("ATTITUDE_TARGET", "HIL_STATE_QUATERNION", "ATTITUDE"):
            if r.get(name, 0) > 0 and direct is not None:
                await attempt(name, self._set_interval(direct, sysid, name, r[name]))
        if self.truth_hz > 0 and "HIL_STATE_QUATERNION" not in r and direct is not None:  # PX4's truth
            r = dict(r, HIL_STATE_QUATERNION=self.truth_hz)
            await attempt("HIL_STATE_QUATERNION", self._set_interval(direct, sysid, "HIL_STATE_QUATERNION",
                                                                     self.truth_hz))
        for name, hz in r.items():  # -1: stop a stream the vehicle sends unasked
            if hz < 0 and name in MSG_ID and direct is not None:
                await attempt(name, self._set_interval(direct, sysid, name, hz))
        if results:
            self._event("rates requested", f"({why}) " + ", ".join(
                f"{k} {r[k]:g} Hz {v}" if r[k] > 0 else f"{k} stopped {v}" for k, v in results.items()))
        await self._report_rates(self.rate_report_s)

    @staticmethod
    async def _set_interval(direct, sysid: int, name: str, hz: float) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        fields = {"target_system": sysid, "target_component": 1, "command": 511, "confirmation": 0,
                  "param1": MSG_ID[name], "param2": 1e6 / hz if hz > 0 else -1, "param3": 0, "param4": 0, "param5": 0,
                  "param6": 0, "param7": 0}
        ack = await direct.send_command(MavlinkMessage(message_name="COMMAND_LONG", system_id=0, component_id=0,
                                                       target_system_id=sysid, target_component_id=1,
                                                       fields_json=json.dumps(fields)))
        result = json.loads(ack.fields_json).get("result") if ack.fields_json else None
        if result != 0:
            raise RuntimeError(f"COMMAND_ACK result {result}")
