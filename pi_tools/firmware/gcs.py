"""A scripted ground station over MAVLink (pymavlink): waits for the autopilot's estimator, arms,
takes off, streams a ``flights.Trajectory`` as position/velocity/acceleration setpoints, lands, and
waits for the disarm; reads and sets parameters.

Everything is timed on the autopilot's own clock (``time_boot_ms`` of what it sends), so a flight is
the same at any speed factor. PX4 flies the trajectory in OFFBOARD (after its AUTO take-off), ArduCopter
in GUIDED (after MAV_CMD_NAV_TAKEOFF); both land in their own landing mode and disarm by themselves.
A reader thread keeps the vehicle's latest state; waits raise ``FlightError`` with what was awaited
and the autopilot's last messages.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from .flights import Trajectory

M = mavutil.mavlink
GCS_SYSTEM, GCS_COMPONENT = 255, 190  # MAV_COMP_ID_MISSIONPLANNER
# PX4 custom modes (main << 16 | sub << 24) and ArduCopter's mode numbers
PX4_OFFBOARD, PX4_AUTO, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF = 6, 4, 3, 2
AP_GUIDED, AP_LAND = 4, 9
SETPOINT_HZ = 20.0  # autopilot-clock rate of the streamed setpoints
MIN_STREAM_WALL_HZ = 10.0  # PX4 drops OFFBOARD after COM_OF_LOSS_T (0.5 s of wall time at any speed factor)
TYPE_MASK_NO_YAW_RATE = 0x800  # SET_POSITION_TARGET_LOCAL_NED: position, velocity, acceleration and yaw used


class FlightError(RuntimeError):
    """A step of the flight did not happen in time (with what the autopilot said last)."""


@dataclass
class VehicleState:
    """What the ground station last heard (autopilot clock in seconds)."""

    t_s: float | None = None
    pos: np.ndarray | None = None  # LOCAL_POSITION_NED (m)
    vel: np.ndarray | None = None
    armed: bool = False
    custom_mode: int | None = None
    landed_state: int | None = None
    heard: dict[str, int] = field(default_factory=dict)
    texts: deque = field(default_factory=lambda: deque(maxlen=20))
    acks: dict[int, int] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)


class GroundStation:
    """One vehicle's ground station on ``url`` (``kind``: px4 or ardupilot); ``speedup`` only sizes
    the wall-clock limits of the waits."""

    def __init__(self, url: str, kind: str, speedup: float = 1.0, connect_timeout_s: float = 30.0, log=None):
        self.kind, self.speedup = kind, max(float(speedup), 1.0)
        self.log = log or (lambda msg: None)
        self.state = VehicleState()
        self._cv = threading.Condition()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self.target = (1, 1)
        deadline = time.monotonic() + connect_timeout_s
        while True:  # ArduPilot opens its TCP port a moment after it starts
            try:
                self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSTEM, source_component=GCS_COMPONENT,
                                                       dialect="ardupilotmega", autoreconnect=True)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise FlightError(f"cannot connect the ground station to {url}") from None
                time.sleep(0.2)
        self._threads = [threading.Thread(target=self._read, name="gcs-read", daemon=True),
                         threading.Thread(target=self._beat, name="gcs-heartbeat", daemon=True)]
        for t in self._threads:
            t.start()

    def forget(self) -> None:
        """Drop what was heard (the autopilot rebooted: nothing of the old boot holds)."""
        with self._cv:
            self.state = VehicleState()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass

    # --- the link ------------------------------------------------------------------------------
    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                time.sleep(0.05)
                continue
            if msg is None or msg.get_srcSystem() != self.target[0]:
                continue
            self._take(msg)

    def _take(self, msg) -> None:
        name = msg.get_type()
        with self._cv:
            st = self.state
            st.heard[name] = st.heard.get(name, 0) + 1
            t_ms = getattr(msg, "time_boot_ms", None)
            if t_ms is not None and name != "SET_POSITION_TARGET_LOCAL_NED":
                st.t_s = t_ms * 1e-3
            if name == "LOCAL_POSITION_NED":
                st.pos = np.array([msg.x, msg.y, msg.z])
                st.vel = np.array([msg.vx, msg.vy, msg.vz])
            elif name == "HEARTBEAT" and msg.get_srcComponent() == 1:
                if msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                    st.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                    st.custom_mode = int(msg.custom_mode)
            elif name == "EXTENDED_SYS_STATE":
                st.landed_state = int(msg.landed_state)
            elif name == "STATUSTEXT":
                st.texts.append(msg.text)
                self.log(f"autopilot: {msg.text}")
            elif name == "COMMAND_ACK":
                st.acks[int(msg.command)] = int(msg.result)
            elif name == "PARAM_VALUE":
                st.params[msg.param_id] = float(msg.param_value)
            self._cv.notify_all()

    def _beat(self) -> None:
        while not self._stop.wait(1.0):
            self.send("heartbeat_send", M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def send(self, method: str, *args) -> None:
        with self._send_lock:
            try:
                getattr(self.conn.mav, method)(*args)
            except OSError:
                pass

    # --- waiting -----------------------------------------------------------------------------------
    def wait(self, pred, sim_s: float, what: str) -> None:
        """Until ``pred(state)`` holds; at most ``sim_s`` of autopilot time (at least that much of
        wall time divided by the speed factor, plus 5 s: the autopilot may be slow to start)."""
        deadline = time.monotonic() + sim_s / self.speedup * 2.0 + 5.0
        with self._cv:
            while not pred(self.state):
                left = deadline - time.monotonic()
                if left <= 0:
                    last = "; ".join(list(self.state.texts)[-3:]) or "nothing"
                    raise FlightError(f"{what}: not within {sim_s:g} s (the autopilot said last: {last})")
                self._cv.wait(min(left, 0.2))

    def now(self) -> float:
        """The autopilot's latest time (waits for the first timed message)."""
        self.wait(lambda s: s.t_s is not None, 30.0, "the autopilot's clock")
        assert self.state.t_s is not None
        return self.state.t_s

    def sleep(self, sim_s: float) -> None:
        """``sim_s`` of autopilot time."""
        t_end = self.now() + sim_s
        self.wait(lambda s: s.t_s is not None and s.t_s >= t_end, sim_s + 2.0, f"{sim_s:g} s of autopilot time")

    # --- commands and parameters ----------------------------------------------------------------------
    def command(self, cmd: int, *params: float, tries: int = 5) -> int:
        """COMMAND_LONG until acknowledged; the MAV_RESULT (raises when never acknowledged)."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(tries):
            with self._cv:
                self.state.acks.pop(cmd, None)
            self.send("command_long_send", *self.target, cmd, attempt, *p)
            try:
                self.wait(lambda s: cmd in s.acks, 1.0 * self.speedup, f"the answer to command {cmd}")
            except FlightError:
                continue
            self.log(f"command {cmd} {p}: result {self.state.acks[cmd]}")
            return self.state.acks[cmd]
        raise FlightError(f"command {cmd}: no answer after {tries} tries")

    def message_interval(self, name: str, hz: float) -> int:
        return self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(M, f"MAVLINK_MSG_ID_{name}"), 1e6 / hz)

    def param(self, name: str, tries: int = 5) -> float:
        """A parameter's value, read from the autopilot."""
        for _ in range(tries):
            with self._cv:
                self.state.params.pop(name, None)
            self.send("param_request_read_send", *self.target, name.encode(), -1)
            try:
                self.wait(lambda s: name in s.params, 1.0 * self.speedup, f"parameter {name}")
                return self.state.params[name]
            except FlightError:
                continue
        raise FlightError(f"parameter {name}: no answer")

    def set_param(self, name: str, value: float, tries: int = 5) -> None:
        for _ in range(tries):
            with self._cv:
                self.state.params.pop(name, None)
            self.send("param_set_send", *self.target, name.encode(), float(value), M.MAV_PARAM_TYPE_REAL32)
            try:
                self.wait(lambda s: name in s.params, 1.0 * self.speedup, f"parameter {name} set")
            except FlightError:
                continue
            if math.isclose(self.state.params[name], value, rel_tol=1e-5, abs_tol=1e-6):
                return
        raise FlightError(f"parameter {name}: not set to {value}")

    # --- the flight ----------------------------------------------------------------------------------
    def request_streams(self) -> None:
        """What the ground station itself needs on its link (the companion link is the daemon's)."""
        for name, hz in (("LOCAL_POSITION_NED", 10.0), ("EXTENDED_SYS_STATE", 2.0), ("ATTITUDE", 10.0)):
            try:
                self.message_interval(name, hz)
            except FlightError:
                pass  # PX4 streams them on its GCS link anyway

    def wait_ready(self, sim_s: float = 120.0) -> None:
        """Until the autopilot's estimator gives a position (and, for PX4, its attitude flows)."""
        self.wait(lambda s: s.heard.get("HEARTBEAT", 0) > 0, 30.0, "the autopilot's heartbeat")
        self.request_streams()
        self.wait(lambda s: s.pos is not None and s.heard.get("ATTITUDE", 0) > 0, sim_s,
                  "a position from the autopilot's estimator")

    def set_mode(self, mode: int, sub: int = 0) -> None:
        if self.kind == "px4":
            self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, sub)
            want = (mode << 16) | (sub << 24)
        else:
            self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
            want = mode
        self.wait(lambda s: s.custom_mode == want, 10.0, f"mode {mode}/{sub}")

    def arm(self, sim_s: float = 90.0) -> None:
        """Arm, retrying while the pre-arm checks still fail (the estimator settling)."""
        t_end = time.monotonic() + sim_s / self.speedup * 2.0 + 5.0
        while not self.state.armed:
            if self.kind == "ardupilot":
                self.set_mode(AP_GUIDED)  # ArduCopter takes off in GUIDED; arm in it
            result = self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if result == M.MAV_RESULT_ACCEPTED:
                try:
                    self.wait(lambda s: s.armed, 3.0, "armed")
                    break
                except FlightError:
                    pass
            if time.monotonic() > t_end:
                raise FlightError(f"arming refused (the autopilot said last: {'; '.join(list(self.state.texts)[-3:])})")
            self.sleep(1.0)

    def takeoff(self, height_m: float) -> np.ndarray:
        """Arm and climb to ``height_m`` above the current position; the ground position."""
        assert self.state.pos is not None
        ground = self.state.pos.copy()
        if self.kind == "px4":
            self.set_param("MIS_TAKEOFF_ALT", height_m)
        self.arm()
        if self.kind == "px4":
            nan = float("nan")
            result = self.command(M.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, nan)
        else:
            result = self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height_m)
        if result != M.MAV_RESULT_ACCEPTED:
            raise FlightError(f"the take-off command was refused (MAV_RESULT {result}; the autopilot said last: "
                              f"{'; '.join(list(self.state.texts)[-3:])})")
        self.wait(lambda s: s.pos is not None and ground[2] - s.pos[2] >= height_m - 0.5, 60.0,
                  f"the take-off to {height_m:g} m")
        self.sleep(2.0)
        return ground

    def fly(self, traj: Trajectory, origin: np.ndarray, abort: threading.Event | None = None) -> None:
        """Stream the trajectory (positions relative to ``origin``, NED) on the autopilot's clock,
        until it ends or ``abort`` is set."""
        abort = abort or threading.Event()
        def send(sp) -> None:
            p, v, a = origin + sp.pos, sp.vel, sp.acc
            self.send("set_position_target_local_ned_send", 0, *self.target, M.MAV_FRAME_LOCAL_NED,
                      TYPE_MASK_NO_YAW_RATE, *p, *v, *a, sp.yaw, 0.0)

        period = min(1.0 / SETPOINT_HZ, self.speedup / MIN_STREAM_WALL_HZ)  # autopilot seconds
        if self.kind == "px4":  # OFFBOARD needs setpoints flowing before it is entered
            hold = traj.at(0.0)
            t_hold = self.now() + 1.0
            while self.now() < t_hold and not abort.is_set():
                send(hold)
                time.sleep(period / self.speedup)
            self.set_mode(PX4_OFFBOARD)
        t0 = self.now()
        while not abort.is_set():
            t = self.now() - t0
            send(traj.at(t))
            if t > traj.duration_s:
                break
            t_next = t0 + t + period
            try:
                self.wait(lambda s, t_next=t_next: s.t_s is not None and s.t_s >= t_next, 2.0 * period + 1.0,
                          "the autopilot clock")
            except FlightError:
                time.sleep(period / self.speedup)

    def land(self, sim_s: float = 90.0) -> None:
        """Land where it is and wait for the autopilot to disarm."""
        if self.kind == "px4":
            nan = float("nan")
            self.command(M.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan)
        else:
            self.set_mode(AP_LAND)
        self.wait(lambda s: not s.armed, sim_s, "the landing and disarm")
