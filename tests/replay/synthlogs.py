"""Synthetic flight logs written as real .tlog files (pymavlink MAVLink 2 frames behind tlog
stamps), for the benchmark's tests: the whole read path (tlog reader, decoder, land detector and
arming from HEARTBEAT / EXTENDED_SYS_STATE) sees them as it sees a radio link's capture.

A ``Profile`` is a list of ``Hop``s on the wall clock: armed at rest, a smooth climb, a figure in
the horizontal plane, a smooth descent, armed at rest again, disarmed. ``write_tlog`` samples it:
positions (LOCAL_POSITION_NED, the true velocity as the autopilot's) at the given times, ATTITUDE
at a fixed rate (the tilt the horizontal acceleration needs), the autopilot's HEARTBEAT (armed
flag) and a ground station's every second, and, as PX4 sends them, EXTENDED_SYS_STATE and
ATTITUDE_TARGET thrust. Boots map the wall clock to the autopilot's (a reboot: its clock restarts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mav2

from sitl_plant.tlog import TlogWriter

MAV_TYPE_QUADROTOR, MAV_TYPE_GCS = 2, 6
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_INVALID = 3, 12, 8
ARMED_FLAG, CUSTOM_MODE_FLAG = 128, 1
G = 9.81
T0_UNIX_US = 1_700_000_000_000_000


def _smooth(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothstep 3x^2 - 2x^3 on [0, 1] and its first two derivatives (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    inside = (x > 0.0) & (x < 1.0)
    return 3 * x ** 2 - 2 * x ** 3, np.where(inside, 6 * x - 6 * x ** 2, 0.0), np.where(inside, 6 - 12 * x, 0.0)


@dataclass
class Hop:
    """One arm / fly / disarm cycle (wall-clock seconds). ``t_lift is None``: armed, never flies."""

    t_arm: float
    t_disarm: float
    t_lift: float | None = None
    t_touch: float | None = None
    height_m: float = 5.0
    climb_s: float = 4.0
    north_m: float = 40.0  # the horizontal figure: out and back north, twice east
    east_m: float = 10.0
    offset_before_m: float = 0.0  # the down position the vehicle reads before arming (a height reset to 0 there)


@dataclass
class Profile:
    """The vehicle's true motion and state on the wall clock."""

    hops: list[Hop]
    hover_thrust: float = 0.55
    idle_thrust: float = 0.20  # armed on the ground after a touchdown
    idle_before: float = 0.05  # armed on the ground before the lift-off

    def motion(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True position, velocity and acceleration (K, 3) NED; the ground is at down = 0."""
        t = np.asarray(t, dtype=float)
        p, v, a = np.zeros((len(t), 3)), np.zeros((len(t), 3)), np.zeros((len(t), 3))
        for h in self.hops:
            if h.t_lift is None or h.t_touch is None:
                continue
            c = h.climb_s
            s, ds, dds = _smooth((t - h.t_lift) / c)
            d, dd, ddd = _smooth((t - (h.t_touch - c)) / c)
            up = (t >= h.t_lift) & (t <= h.t_touch)
            p[up, 2] -= h.height_m * (s - d)[up]
            v[up, 2] -= h.height_m * (ds - dd)[up] / c
            a[up, 2] -= h.height_m * (dds - ddd)[up] / c ** 2
            t1, t2 = h.t_lift + c, h.t_touch - c
            span = t2 - t1
            cruise = (t >= t1) & (t <= t2)
            for axis, amp, n in ((0, h.north_m, 1), (1, h.east_m, 2)):
                w = 2 * math.pi * n / span
                ph = w * (t[cruise] - t1)
                p[cruise, axis] += 0.5 * amp * (1 - np.cos(ph))
                v[cruise, axis] += 0.5 * amp * w * np.sin(ph)
                a[cruise, axis] += 0.5 * amp * w ** 2 * np.cos(ph)
        return p, v, a

    def hop_at(self, t: float) -> Hop | None:
        return next((h for h in self.hops if h.t_arm <= t < h.t_disarm), None)

    def armed(self, t: float) -> bool:
        return self.hop_at(t) is not None

    def airborne(self, t: float) -> bool:
        h = self.hop_at(t)
        return h is not None and h.t_lift is not None and h.t_touch is not None and h.t_lift < t < h.t_touch

    def offset(self, t: float) -> float:
        """The reported down position minus the true one: 0 while armed (reset at arming), drifting
        to the next hop's ``offset_before_m`` while disarmed."""
        if self.armed(t):
            return 0.0
        prev_end = max((h.t_disarm for h in self.hops if h.t_disarm <= t), default=None)
        nxt = next((h for h in self.hops if h.t_arm > t), None)
        if nxt is None:
            return 0.0
        if prev_end is None:
            return nxt.offset_before_m
        return nxt.offset_before_m * (t - prev_end) / (nxt.t_arm - prev_end)

    def thrust(self, t: float, a_down: float, cos_tilt: float) -> float:
        """The thrust setpoint: the linear model's in the air, idle on the ground, 0 disarmed."""
        h = self.hop_at(t)
        if h is None:
            return 0.0
        if self.airborne(t):
            return self.hover_thrust * (1.0 - a_down / G) / cos_tilt
        return self.idle_thrust if (h.t_touch is not None and t >= h.t_touch) else self.idle_before


@dataclass
class Boot:
    """Autopilot clock = wall - wall_start + clock_start over [wall_start, wall_end)."""

    wall_start: float
    wall_end: float
    clock_start: float = 0.0

    def clock(self, wall: float) -> float:
        return wall - self.wall_start + self.clock_start


@dataclass
class LinkSpec:
    """What the link carries (PX4 adds EXTENDED_SYS_STATE and ATTITUDE_TARGET; an ArduPilot radio link
    neither)."""

    autopilot: int = MAV_AUTOPILOT_ARDUPILOTMEGA
    att_hz: float = 4.0
    land_detector: bool = False  # EXTENDED_SYS_STATE at 1 Hz
    detector_lands: bool = True  # False: it never says landed after a touchdown (a log that stops first)
    thrust: bool = False  # ATTITUDE_TARGET at the attitude rate
    noise_m: float = 0.02
    gcs: bool = True
    seed: int = 1
    extra: list = field(default_factory=list)


def jittered_times(start: float, end: float, rng: np.random.Generator, fast=(0.8, 1.0), slow=(1.0, 2.4),
                   slow_share: float = 0.4) -> np.ndarray:
    """Position times about 1 Hz: intervals 0.8-1 s apart, ``slow_share`` of them 1-2.4 s (gaps over 1 s)."""
    out, t = [], start
    while t < end:
        out.append(t)
        lo, hi = slow if rng.random() < slow_share else fast
        t += rng.uniform(lo, hi)
    return np.array(out)


def write_tlog(path: Path, profile: Profile, boots: list[Boot], pos_times: np.ndarray, link: LinkSpec) -> Path:
    """The tlog of a profile: every record stamped with the wall clock, its frames carrying the
    autopilot clock of their boot (nothing is sent between boots)."""
    rng = np.random.default_rng(link.seed)
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    records: list[tuple[float, int, bytes]] = []  # (wall, order, frame)

    def add(wall: float, msg, sender=ap) -> None:
        records.append((wall, len(records), msg.pack(sender)))

    def boot_of(wall: float) -> Boot | None:
        return next((b for b in boots if b.wall_start <= wall < b.wall_end), None)

    def ms(b: Boot, wall: float) -> int:
        return int(round(b.clock(wall) * 1000.0))

    end = max(b.wall_end for b in boots)
    for wall in np.arange(0.0, end, 1.0):
        b = boot_of(wall)
        if link.gcs:
            add(wall + 0.5, mav2.MAVLink_heartbeat_message(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 0, 3), gcs)
        if b is None:
            continue
        base = CUSTOM_MODE_FLAG | (ARMED_FLAG if profile.armed(wall) else 0)
        add(wall, mav2.MAVLink_heartbeat_message(MAV_TYPE_QUADROTOR, link.autopilot, base, 0, 4, 3))
        if link.land_detector:
            h = profile.hop_at(wall)
            up = profile.airborne(wall) or (h is not None and h.t_lift is not None and h.t_lift - 1.0 <= wall
                                           and (not link.detector_lands or wall < (h.t_touch or 0.0) + 1.5))
            add(wall + 0.01, mav2.MAVLink_extended_sys_state_message(0, 2 if up else 1))
    att_t = np.arange(0.0, end, 1.0 / link.att_hz)
    _, _, acc = profile.motion(att_t)
    for wall, a in zip(att_t, acc):
        b = boot_of(wall)
        if b is None:
            continue
        roll, pitch = math.atan2(a[1], G - a[2]), -math.atan2(a[0], G - a[2])
        add(wall, mav2.MAVLink_attitude_message(ms(b, wall), roll, pitch, 0.0, 0.0, 0.0, 0.0))
        if link.thrust:
            cos_tilt = math.cos(roll) * math.cos(pitch)
            q = [math.cos(roll / 2) * math.cos(pitch / 2), math.sin(roll / 2) * math.cos(pitch / 2),
                 math.cos(roll / 2) * math.sin(pitch / 2), -math.sin(roll / 2) * math.sin(pitch / 2)]
            add(wall + 0.001, mav2.MAVLink_attitude_target_message(ms(b, wall), 0, q, 0.0, 0.0, 0.0,
                                                                   profile.thrust(wall, a[2], cos_tilt)))
    p, v, _ = profile.motion(pos_times)
    for wall, pk, vk in zip(pos_times, p, v):
        b = boot_of(wall)
        if b is None:
            continue
        y = pk + rng.normal(0.0, link.noise_m, 3)
        y[2] += profile.offset(wall)
        add(wall + 0.002, mav2.MAVLink_local_position_ned_message(ms(b, wall), *y, *vk))
    records.sort(key=lambda r: (r[0], r[1]))
    with TlogWriter(path) as w:
        for wall, _, frame in records:
            w.write(T0_UNIX_US + int(round(wall * 1e6)), frame)
    return path


# --- the logs of the tests ----------------------------------------------------------------------------------
def arducopter_1hz_profile() -> Profile:
    """Two flights, each armed at rest for seconds first (the height resets by metres at arming),
    and an arming that never leaves the ground."""
    return Profile([
        Hop(t_arm=20.3, t_lift=26.0, t_touch=74.0, t_disarm=82.0, offset_before_m=3.0),
        Hop(t_arm=100.4, t_lift=105.0, t_touch=153.0, t_disarm=159.0, offset_before_m=2.0, north_m=30.0),
        Hop(t_arm=175.6, t_disarm=190.0, offset_before_m=1.5),
    ])


def arducopter_1hz(path: Path, seed: int = 1) -> tuple[Path, Profile]:
    """An ArduCopter radio link's capture at about 1 Hz: jittered positions with gaps over 1 s in
    about 40 % of the intervals, ATTITUDE at 4 Hz, HEARTBEATs of the autopilot and of a ground
    station, arm/disarm cycles, neither EXTENDED_SYS_STATE nor ATTITUDE_TARGET."""
    prof = arducopter_1hz_profile()
    rng = np.random.default_rng(seed)
    write_tlog(path, prof, [Boot(0.0, 200.0, 0.0)], jittered_times(0.05, 199.0, rng), LinkSpec(seed=seed))
    return path, prof


def rebooted(path: Path) -> tuple[Path, Profile, list[Boot]]:
    """An ArduCopter link at 5 Hz with a reboot between two flights: the autopilot clock starts
    again from 0.5 s after 3 s of silence; the second boot is the longer one."""
    prof = Profile([
        Hop(t_arm=5.2, t_lift=10.0, t_touch=40.0, t_disarm=46.0, north_m=30.0),
        Hop(t_arm=60.3, t_lift=66.0, t_touch=110.0, t_disarm=116.0, north_m=40.0, offset_before_m=1.0),
    ])
    boots = [Boot(0.0, 50.0, 0.0), Boot(53.0, 125.0, 0.5)]
    rng = np.random.default_rng(7)
    times = np.cumsum(rng.uniform(0.18, 0.22, 700))
    write_tlog(path, prof, boots, times[times < 125.0], LinkSpec(att_hz=10.0, seed=7))
    return path, prof, boots


def px4_hop_idle_after(path: Path) -> tuple[Path, Profile]:
    """A PX4 link at 10 Hz (EXTENDED_SYS_STATE, ATTITUDE_TARGET thrust): a short hop, then 12 s
    armed at idle thrust on the ground with the land detector still saying airborne when the log
    ends (nothing said landed: a window that trusts the detector runs 12 s past the touchdown)."""
    prof = Profile([Hop(t_arm=5.0, t_lift=10.0, t_touch=18.0, t_disarm=60.0, height_m=3.0, climb_s=2.0,
                        north_m=0.0, east_m=0.0)], hover_thrust=0.55, idle_thrust=0.20, idle_before=0.05)
    times = np.arange(0.05, 30.0, 0.1)
    write_tlog(path, prof, [Boot(0.0, 30.0, 0.0)], times,
               LinkSpec(autopilot=MAV_AUTOPILOT_PX4, att_hz=20.0, land_detector=True, detector_lands=False,
                        thrust=True, noise_m=0.005, seed=3))
    return path, prof
