"""Flight plans as data, and the trajectory a ground station streams for them.

A plan is a take-off height and a list of segments flown one after the other from where the last
one ended: ``Leg`` (a straight line, heading along it, a trapezoidal speed profile from rest to
rest), ``Figure8`` (a lemniscate of Bernoulli at constant speed between a ramp up and a ramp down,
heading along the path), ``Hover``. ``Trajectory`` turns a plan into setpoints (position,
velocity, acceleration, yaw) as a function of time since the first segment began: feasible by
construction (accelerations within ``accel_mps2``), so both autopilots follow it closely.
Pure: numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ACCEL_MPS2 = 2.5  # the speed profile's acceleration (PX4 MPC_ACC_HOR 3, ArduPilot WPNAV_ACCEL 2.5 m/s^2)


@dataclass(frozen=True)
class Leg:
    """A straight line of (north, east, down) metres at ``speed_mps``, from rest to rest."""

    north: float = 0.0
    east: float = 0.0
    down: float = 0.0
    speed_mps: float = 5.0


@dataclass(frozen=True)
class Figure8:
    """A figure-8 about where it starts (its crossing point), first lobe towards ``heading_deg``;
    ``radius_m`` is its tightest radius of curvature (at the tips, 3x that from the crossing), so
    the turn's acceleration is at most speed^2 / radius_m."""

    radius_m: float = 15.0
    speed_mps: float = 6.0
    laps: float = 1.0
    heading_deg: float = 0.0


@dataclass(frozen=True)
class Hover:
    seconds: float = 5.0


Segment = Leg | Figure8 | Hover


@dataclass(frozen=True)
class Plan:
    """Take off to ``takeoff_m``, fly the segments, land where the last one ends."""

    name: str
    takeoff_m: float
    segments: tuple[Segment, ...]

    @property
    def max_speed_mps(self) -> float:
        return max((s.speed_mps for s in self.segments if not isinstance(s, Hover)), default=0.0)


@dataclass(frozen=True)
class Setpoint:
    pos: np.ndarray  # (3,) NED, m, relative to the plan's start
    vel: np.ndarray  # (3,) m/s
    acc: np.ndarray  # (3,) m/s^2
    yaw: float  # rad


def _profile(length: float, speed: float, accel: float, t: float) -> tuple[float, float, float]:
    """(s, ds/dt, d2s/dt2) of a rest-to-rest trapezoidal (or triangular) profile over ``length``."""
    if length <= 0.0:
        return 0.0, 0.0, 0.0
    t_acc = speed / accel
    if accel * t_acc ** 2 > length:  # never reaches the speed: triangular
        t_acc = math.sqrt(length / accel)
        speed = accel * t_acc
    d_acc = 0.5 * accel * t_acc ** 2
    t_cruise = (length - 2.0 * d_acc) / speed
    total = 2.0 * t_acc + t_cruise
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    if t < t_acc:
        return 0.5 * accel * t * t, accel * t, accel
    if t < t_acc + t_cruise:
        return d_acc + speed * (t - t_acc), speed, 0.0
    if t < total:
        r = total - t
        return length - 0.5 * accel * r * r, accel * r, -accel
    return length, 0.0, 0.0


def _profile_seconds(length: float, speed: float, accel: float) -> float:
    if length <= 0.0:
        return 0.0
    t_acc = speed / accel
    if accel * t_acc ** 2 > length:
        return 2.0 * math.sqrt(length / accel)
    return 2.0 * t_acc + (length - accel * t_acc ** 2) / speed


class _Figure8Path:
    """The lemniscate of Bernoulli x = a sin(th) / (1 + cos^2 th), y = a sin(th) cos(th) / (1 + cos^2 th)
    (curvature 3 r / a^2 at distance r from the crossing: 3 / a at the tips; rotated by the heading),
    tabulated by arc length so a speed profile along it can be flown."""

    def __init__(self, seg: Figure8, n: int = 4000):
        th = np.linspace(0.0, 2.0 * math.pi * seg.laps, n * max(1, int(math.ceil(seg.laps))))
        a = 3.0 * seg.radius_m
        d = 1.0 + np.cos(th) ** 2
        xy = np.stack([a * np.sin(th) / d, a * np.sin(th) * np.cos(th) / d], axis=1)
        c, s = math.cos(math.radians(seg.heading_deg)), math.sin(math.radians(seg.heading_deg))
        self.ne = xy @ np.array([[c, s], [-s, c]])
        d = np.linalg.norm(np.diff(self.ne, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(d)])
        self.length = float(self.s[-1])

    def at(self, s: float, ds: float, dds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Position, velocity, acceleration (NE) and heading at arc length s with speed ds, dds."""
        h = 0.25
        p = lambda u: np.array([np.interp(u, self.s, self.ne[:, 0]), np.interp(u, self.s, self.ne[:, 1])])
        a, b = max(s - h, 0.0), min(s + h, self.length)
        tangent = (p(b) - p(a)) / max(b - a, 1e-9)
        tangent /= max(float(np.linalg.norm(tangent)), 1e-9)
        lo, hi = max(s - 1.0, 0.0), min(s + 1.0, self.length)
        mid = p(s)
        curv = (p(hi) - 2.0 * mid + p(lo)) / max(((hi - lo) / 2.0) ** 2, 1e-9)  # d2p/ds2
        return mid, tangent * ds, tangent * dds + curv * ds * ds, math.atan2(tangent[1], tangent[0])


class Trajectory:
    """Setpoints of a plan's segments as a function of time from the first segment's start."""

    def __init__(self, plan: Plan, start_yaw: float = 0.0, accel_mps2: float = ACCEL_MPS2):
        self.accel = accel_mps2
        self.pieces: list[tuple[float, float, Segment, np.ndarray, float, object]] = []  # (t0, t1, seg, p0, yaw0, path)
        t, p, yaw = 0.0, np.zeros(3), start_yaw
        for seg in plan.segments:
            path: object = None
            if isinstance(seg, Hover):
                dur = seg.seconds
                end = p
            elif isinstance(seg, Leg):
                d = np.array([seg.north, seg.east, seg.down], dtype=float)
                dur = _profile_seconds(float(np.linalg.norm(d)), seg.speed_mps, self.accel)
                end = p + d
                if math.hypot(seg.north, seg.east) > 0.5:
                    yaw = math.atan2(seg.east, seg.north)
            else:
                path = _Figure8Path(seg)
                dur = _profile_seconds(path.length, seg.speed_mps, self.accel)
                end = p.copy()
            self.pieces.append((t, t + dur, seg, p.copy(), yaw, path))
            t, p = t + dur, end
        self.duration_s = t
        self.end = p
        self.end_yaw = yaw

    def at(self, t: float) -> Setpoint:
        """The setpoint at ``t`` s (held at the end after the last segment)."""
        z3 = np.zeros(3)
        for t0, t1, seg, p0, yaw, path in self.pieces:
            if t < t1 or (t0, t1) == self.pieces[-1][:2]:
                u = min(max(t - t0, 0.0), t1 - t0)
                if isinstance(seg, Hover):
                    return Setpoint(p0.copy(), z3, z3, yaw)
                if isinstance(seg, Leg):
                    d = np.array([seg.north, seg.east, seg.down], dtype=float)
                    L = float(np.linalg.norm(d))
                    s, ds, dds = _profile(L, seg.speed_mps, self.accel, u)
                    e = d / L if L > 0 else z3
                    return Setpoint(p0 + e * s, e * ds, e * dds, yaw)
                assert isinstance(path, _Figure8Path) and isinstance(seg, Figure8)
                s, ds, dds = _profile(path.length, seg.speed_mps, self.accel, u)
                ne, v, a, heading = path.at(s, ds, dds)
                return Setpoint(p0 + np.array([ne[0], ne[1], 0.0]), np.array([v[0], v[1], 0.0]),
                                np.array([a[0], a[1], 0.0]), heading)
        return Setpoint(self.end.copy(), z3, z3, self.end_yaw)


# --- the plans the harness flies --------------------------------------------------------------------
PLANS = {
    # take-off, legs at 2-12 m/s with turns, a figure-8, a climb and a descent, hovers, landing
    "full": Plan("full", 10.0, (
        Hover(3.0), Leg(north=60.0, speed_mps=5.0), Leg(east=45.0, speed_mps=8.0),
        Leg(north=-60.0, east=-45.0, speed_mps=12.0), Hover(2.0), Figure8(radius_m=15.0, speed_mps=6.0),
        Leg(down=-10.0, speed_mps=2.0), Leg(north=20.0, down=10.0, speed_mps=3.0), Hover(3.0),
        Leg(north=-20.0, speed_mps=2.0), Hover(3.0))),
    # the same kinds of motion, shorter: the quick grid and the tests
    "quick": Plan("quick", 8.0, (
        Hover(2.0), Leg(north=30.0, speed_mps=6.0), Leg(east=-45.0, speed_mps=10.0), Hover(1.0),
        Figure8(radius_m=10.0, speed_mps=5.0), Leg(north=-30.0, east=45.0, down=3.0, speed_mps=4.0), Hover(2.0))),
    # a short hop: take-off, one leg, landing
    "hop": Plan("hop", 5.0, (Hover(2.0), Leg(north=15.0, speed_mps=4.0), Hover(2.0))),
    # a short dash: take-off, one fast leg (where an observer with a wrong model runs away), landing
    "dash": Plan("dash", 5.0, (Hover(2.0), Leg(east=40.0, speed_mps=9.0), Hover(2.0))),
}
