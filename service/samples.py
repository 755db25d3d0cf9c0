"""The typed samples every source yields: one shape for live links, logs and the plant.

Times are the autopilot's own clock in seconds since its boot (``time_boot_ms / 1000`` or
``time_usec / 1e6``), never the receiver's wall clock, except where a source says otherwise
(MAVSDK, see service/sources/mavsdk_source.py). Frames: local NED, body FRD, quaternions
scalar-first rotating body -> NED (helpers: ``pi_common.quaternion``); GLOBAL_POSITION_INT is
mapped to local NED by PX4's projection (``pi_common.geodesy``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class PositionSample:
    """A position fix: what the observer is fed. ``ref_vel_ned`` is the autopilot's own velocity
    estimate (PX4 EKF2) from the same message, kept as a reference and never fed to the observer."""

    t_s: float
    pos_ned: np.ndarray  # (3,) m
    ref_vel_ned: np.ndarray | None  # (3,) m/s or None
    source: str  # message or topic it came from
    reset_counter: int | None = None  # ODOMETRY's estimator reset counter


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """The measured attitude: the physical input of the translational dynamics."""

    t_s: float
    quat_wxyz: np.ndarray  # (4,)


@dataclass(frozen=True, slots=True)
class ThrustSample:
    """The collective thrust setpoint, normalised 0..1 (PX4's ATTITUDE_TARGET.thrust; ArduPilot's
    read as the motors' collective, service/decode.py ``ardupilot_collective``)."""

    t_s: float
    thrust: float


@dataclass(frozen=True, slots=True)
class LandedState:
    """The autopilot's land detector and arming state (ULog ``vehicle_land_detected`` and
    ``vehicle_status``; MAVLink EXTENDED_SYS_STATE.landed_state and HEARTBEAT base_mode).

    ``landed`` is True while the detector says the vehicle is on the ground, False while it says
    airborne (MAV_LANDED_STATE 2 in air, 3 takeoff, 4 landing), None when it does not know; the
    detector leads the real lift-off by seconds, so the observer confirms it (docs/observer.md).
    ``armed`` is None where the message does not carry it."""

    t_s: float
    landed: bool | None
    armed: bool | None = None


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """Simulator truth (HIL_STATE_QUATERNION, SIM_STATE, a truth sidecar): for scoring only. Truth
    without a time of its own is timed by its arrival (service/decode.py)."""

    t_s: float
    vel_ned: np.ndarray  # (3,) m/s
    pos_ned: np.ndarray | None = None  # (3,) m, where known


Sample = PositionSample | AttitudeSample | ThrustSample | LandedState | GroundTruth
