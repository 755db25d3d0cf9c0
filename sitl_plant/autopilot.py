"""The plant's answers to what clients ask: commands, parameters, timesync (PX4's behaviour).

Pure: bytes in -> frames out, with the caller's clock. Unknown commands get COMMAND_ACK
MAV_RESULT_UNSUPPORTED (PX4's commander does so); REQUEST_MESSAGE for a message the plant
cannot produce gets MAV_RESULT_DENIED and a bad SET_MESSAGE_INTERVAL MAV_RESULT_FAILED (PX4's
mavlink_receiver). A PARAM_REQUEST_READ by an unknown *name* gets no answer at all (PX4's
send_param(PARAM_INVALID) returns silently); by an unknown *index* a STATUSTEXT
"[pm] unknown param ID: N"; a PARAM_SET of an unknown name a STATUSTEXT "[pm] unknown param: NAME".
Garbage bytes are dropped by the parser.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from .emitter import Emitter, message_name, sim_us
from .frames import PlantTick

log = logging.getLogger(__name__)

INT32 = mavlink2.MAV_PARAM_TYPE_INT32
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32


@dataclass(slots=True)
class Param:
    """One parameter: PX4 name, MAVLink type (INT32 or REAL32) and value."""

    name: str
    ptype: int
    value: float | int


def default_params(hover_thrust: float = 0.5) -> list[Param]:
    """A small PX4-like parameter set (PX4 defaults, x500 airframe), sorted by name like PX4."""
    params = [
        Param("COM_RC_IN_MODE", INT32, 1),
        Param("MAV_COMP_ID", INT32, 1),
        Param("MAV_SYS_ID", INT32, 1),
        Param("MAV_TYPE", INT32, mavlink2.MAV_TYPE_QUADROTOR),
        Param("MPC_ACC_HOR", REAL32, 3.0),
        Param("MPC_THR_HOVER", REAL32, float(hover_thrust)),
        Param("MPC_THR_MAX", REAL32, 1.0),
        Param("MPC_THR_MIN", REAL32, 0.08),
        Param("MPC_TILTMAX_AIR", REAL32, 45.0),
        Param("MPC_XY_CRUISE", REAL32, 5.0),
        Param("MPC_XY_VEL_MAX", REAL32, 12.0),
        Param("MPC_Z_VEL_MAX_DN", REAL32, 1.5),
        Param("MPC_Z_VEL_MAX_UP", REAL32, 3.0),
        Param("SYS_AUTOSTART", INT32, 4001),
        Param("SYS_HITL", INT32, 0),
    ]
    return sorted(params, key=lambda p: p.name)


def encode_param_value(p: Param) -> float:
    """PX4's bytewise encoding: an INT32 travels as the float with the same four bytes."""
    if p.ptype == REAL32:
        return float(p.value)
    return struct.unpack("<f", struct.pack("<i", int(p.value)))[0]


def decode_param_value(ptype: int, wire: float) -> float | int:
    """Inverse of ``encode_param_value`` for a received PARAM_SET."""
    if ptype == REAL32:
        return float(wire)
    return struct.unpack("<i", struct.pack("<f", wire))[0]


def _param_id(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


class Autopilot:
    """The firmware face of the plant: streams the emitter's messages and answers requests."""

    def __init__(self, emitter: Emitter, params: list[Param] | None = None):
        self.emitter = emitter
        self.params = params if params is not None else default_params()
        self._by_name = {p.name: i for i, p in enumerate(self.params)}
        self._parser = mavlink2.MAVLink(None, srcSystem=0, srcComponent=0)
        self._parser.robust_parsing = True
        self.received_counts: dict[str, int] = {}
        self.bad_bytes = 0
        self.peers: set[tuple[int, int]] = set()
        self.now_us = 0

    @property
    def sysid(self) -> int:
        return self.emitter.config.system_id

    @property
    def compid(self) -> int:
        return self.emitter.config.component_id

    # -- entry points ---------------------------------------------------------------------
    def on_tick(self, tick: PlantTick) -> list[bytes]:
        """Frames streamed at this tick's sim time."""
        self.now_us = sim_us(tick.truth.t_s)
        return [self.emitter.encode(m) for m in self.emitter.scheduled(tick)]

    def on_bytes(self, data: bytes, now_us: int | None = None) -> list[bytes]:
        """Parse what a client sent; frames to answer with. ``now_us``: plant clock (µs since boot)."""
        if now_us is not None:
            self.now_us = now_us
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as exc:  # the robust parser should not raise; never let input crash us
            log.debug("parser error on %d bytes: %s", len(data), exc)
            self.bad_bytes += len(data)
            return []
        out: list[bytes] = []
        for msg in msgs:
            name = msg.get_type()
            if name == "BAD_DATA" or name.startswith("UNKNOWN_"):
                self.bad_bytes += len(getattr(msg, "data", b"") or b"")
                continue
            self.received_counts[name] = self.received_counts.get(name, 0) + 1
            try:
                replies = self.handle(msg)
            except Exception:  # a malformed-but-valid-CRC message must not stop the plant
                log.exception("failed to handle %s", name)
                continue
            out.extend(self.emitter.encode(r) for r in replies)
        return out

    def handle(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        """Answers to one decoded message (empty when none is due)."""
        name = msg.get_type()
        if name == "HEARTBEAT":
            peer = (msg.get_srcSystem(), msg.get_srcComponent())
            if peer not in self.peers:
                self.peers.add(peer)
                log.info("client sysid %d compid %d connected (type %d)", peer[0], peer[1], msg.type)
            return []
        if name in ("COMMAND_LONG", "COMMAND_INT"):
            return self._command(msg)
        if name == "TIMESYNC":
            return self._timesync(msg)
        if name == "PARAM_REQUEST_LIST":
            return self._param_list(msg)
        if name == "PARAM_REQUEST_READ":
            return self._param_read(msg)
        if name == "PARAM_SET":
            return self._param_set(msg)
        return []

    # -- commands -------------------------------------------------------------------------
    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, self.compid)

    def _ack(self, msg: mavlink2.MAVLink_message, command: int, result: int) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _command(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        if not self._for_me(msg.target_system, msg.target_component):
            return []
        cmd = msg.command
        p1, p2 = float(msg.param1), float(msg.param2)
        if cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self._set_interval(p1, p2)
            return [self._ack(msg, cmd, mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_FAILED)]
        if cmd == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
            return [self._message_interval(p1), self._ack(msg, cmd, mavlink2.MAV_RESULT_ACCEPTED)]
        if cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(msg, cmd, p1, p2)
        if cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(msg, cmd, float(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0.0)
        if cmd == mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return self._request_message(msg, cmd, 300.0, 0.0)
        if cmd == mavlink2.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(msg, cmd, float(mavlink2.MAVLINK_MSG_ID_HOME_POSITION), 0.0)
        log.info("unsupported command %d from %d/%d", cmd, msg.get_srcSystem(), msg.get_srcComponent())
        return [self._ack(msg, cmd, mavlink2.MAV_RESULT_UNSUPPORTED)]

    def _set_interval(self, p1: float, interval_us: float) -> bool:
        if not (math.isfinite(p1) and math.isfinite(interval_us)):
            return False
        mid = int(round(p1))
        name = message_name(mid)
        if mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT or name is None:
            return False  # PX4 refuses HEARTBEAT and ids it has no stream for
        sched = self.emitter.scheduler
        if not sched.knows(name):
            return False
        sched.set_interval_us(name, interval_us, self.now_us)
        log.info("%s interval set to %s µs (now %.1f Hz)", name, interval_us, sched.rate_hz(name))
        return True

    def _message_interval(self, p1: float) -> mavlink2.MAVLink_message:
        mid = int(round(p1)) if math.isfinite(p1) else 0
        name = message_name(mid)
        sched = self.emitter.scheduler
        interval = sched.interval_us(name) if name is not None and sched.knows(name) else 0
        return mavlink2.MAVLink_message_interval_message(mid & 0xFFFF, interval)

    def _request_message(
        self, msg: mavlink2.MAVLink_message, cmd: int, p1: float, p2: float
    ) -> list[mavlink2.MAVLink_message]:
        if not math.isfinite(p1):
            return [self._ack(msg, cmd, mavlink2.MAV_RESULT_DENIED)]
        mid = int(round(p1))
        if mid == mavlink2.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return [self._message_interval(p2), self._ack(msg, cmd, mavlink2.MAV_RESULT_ACCEPTED)]
        name = message_name(mid)
        built = self.emitter.build(name) if name is not None and self.emitter.can_build(name) else None
        if built is None:
            return [self._ack(msg, cmd, mavlink2.MAV_RESULT_DENIED)]
        return [built, self._ack(msg, cmd, mavlink2.MAV_RESULT_ACCEPTED)]

    # -- timesync -------------------------------------------------------------------------
    def _timesync(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        if msg.tc1 == 0:  # a request: answer with our clock, echo theirs
            return [mavlink2.MAVLink_timesync_message(self.now_us * 1000, msg.ts1)]
        return []  # an answer to one of ours; the plant does not need the offset

    # -- parameters -----------------------------------------------------------------------
    def _param_value(self, index: int) -> mavlink2.MAVLink_message:
        p = self.params[index]
        return mavlink2.MAVLink_param_value_message(
            p.name.encode("ascii"), encode_param_value(p), p.ptype, len(self.params), index
        )

    def _statustext(self, text: str) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_INFO, text.encode("ascii")[:50], 0, 0)

    def _param_list(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        if not self._for_me(msg.target_system, msg.target_component):
            return []
        return [self._param_value(i) for i in range(len(self.params))]

    def _param_read(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        if not self._for_me(msg.target_system, msg.target_component):
            return []
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                return [self._param_value(msg.param_index)]
            return [self._statustext(f"[pm] unknown param ID: {msg.param_index}")]
        index = self._by_name.get(_param_id(msg.param_id))
        if index is None:
            log.info("PARAM_REQUEST_READ of unknown %r: no answer (as PX4)", _param_id(msg.param_id))
            return []
        return [self._param_value(index)]

    def _param_set(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        if not self._for_me(msg.target_system, msg.target_component):
            return []
        name = _param_id(msg.param_id)
        index = self._by_name.get(name)
        if index is None:
            return [self._statustext(f"[pm] unknown param: {name}")]
        p = self.params[index]
        p.value = decode_param_value(p.ptype, float(msg.param_value))
        log.info("param %s set to %s", name, p.value)
        return [self._param_value(index)]

