"""MAVLink messages -> typed samples: the telemetry rules, written once, for the live link and replay.

Each message the service reads has ONE rule function below (compiled): it takes a record of that
message (service/wire.py: the payload in wire order) and applies the message's rules (finite
values, unit quaternion, PX4's thrust in 0..1 and ArduPilot's read as the collective, unit
scaling, ODOMETRY frames, a body-frame velocity rotated to NED, SIM_STATE's degE7 positions).
``decode_frames`` runs them over a batch of frames in arrival order with the rules that span
messages, in one compiled pass (``_decode``): K = 1 for the live link (``MavlinkDecoder.decode``:
one pymavlink message), K = a chunk of a log in replay, and MAVSDK's values as records of the
same messages. Each frame may carry its arrival time (``arrival_s``: the receiver's clock live,
the recorder's stamp in a tlog; NaN where unknown). The rules that span messages:

- the vehicle: the configured system id, or the first autopilot heartbeat (one place: the live
  source asks ``accepted`` instead of filtering again);
- one position source (LOCAL_POSITION_NED, else ODOMETRY, else GLOBAL_POSITION_INT; in auto mode
  a better one turning up replaces the current one, and the estimator restarts on the change);
- GLOBAL_POSITION_INT (and truth positions) to local NED about HOME_POSITION or the first fix
  taken (PX4's projection, pi_common.geodesy);
- the land detector and arming (LandedState) from EXTENDED_SYS_STATE.landed_state and the
  autopilot's HEARTBEAT ``base_mode & MAV_MODE_FLAG_SAFETY_ARMED``. Neither message carries a
  time: a LandedState takes the latest autopilot time the decoder has read from the vehicle's
  used messages (``time_s``: the time of ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
  GLOBAL_POSITION_INT, ATTITUDE_TARGET, taken or not, but not those whose values their rule rejects:
  a NaN position with a wrong time stamped the next LandedState with it, a jump of the clock that the
  source took for a reboot; or of an ODOMETRY sample);
  before any, the state is held, not emitted. Each carries the latest value of the other.
- the autopilot (HEARTBEAT ``autopilot``): ArduPilot's ATTITUDE_TARGET.thrust is the throttle
  before angle boost, read as the motors' collective (``ardupilot_collective``); PX4's is already
  the collective;
- truth velocity without a time (SIM_STATE; HIL_STATE_QUATERNION with ``time_usec`` 0, as PX4
  1.15 sends it) is timed by its arrival, mapped onto the autopilot clock through the timed
  frames of the vehicle (``_clock_map``, ``_arrival_time``: the latest timed frame and the
  measured rate of the autopilot clock against the arrival clock, the simulator may run N x
  faster than the wall clock); without an arrival time, the latest autopilot time. SIMSTATE
  (positions, differentiated into truth) takes the latest autopilot time.

Everything ignored is counted by reason (``ignored``, in order of first occurrence). No I/O.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import numpy as np
from numba import njit

from pi_common.geodesy import geodetic_to_ned
from pi_common.quaternion import euler_to_quat_floats, rotate_floats

from .sample_columns import KIND_ATTITUDE, KIND_THRUST, SampleColumns
from .samples import AttitudeSample, GroundTruth, LandedState, PositionSample, Sample, ThrustSample
from .wire import ID_NAMES, SPECS, USED_MESSAGE_IDS, record_from_message

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_LOCAL_FRD = 20
MAV_MODE_FLAG_SAFETY_ARMED = 128
# MAV_LANDED_STATE -> LandedState.landed: 0 undefined, 1 on ground, 2 in air, 3 takeoff, 4 landing
LANDED_STATE = {0: None, 1: True, 2: False, 3: False, 4: False}
POSITION_PRIORITY = ("LOCAL_POSITION_NED", "ODOMETRY", "GLOBAL_POSITION_INT")
_euler_to_quat = njit(cache=True)(euler_to_quat_floats)
_rotate = njit(cache=True)(rotate_floats)

# --- reasons (the ``ignored`` keys), by code; {v}: the frame's value, {a}/{b}: position sources --
WHY = {1: "before the first autopilot heartbeat", 2: "other system", 3: "{a} (position taken from {b})",
       4: "LOCAL_POSITION_NED: non-finite position", 5: "ODOMETRY: frame_id {v} not local NED",
       6: "ODOMETRY: non-finite position", 7: "GLOBAL_POSITION_INT: no fix (0, 0)", 8: "ATTITUDE: non-finite",
       9: "ATTITUDE_QUATERNION: not a unit quaternion", 10: "ATTITUDE_TARGET: thrust outside 0..1",
       11: "EXTENDED_SYS_STATE: unknown landed_state {v}",
       12: "SIMSTATE: before the first timed message / position origin",
       13: "ATTITUDE_TARGET: non-finite thrust", 14: "SIM_STATE: non-finite velocity",
       15: "SIM_STATE: before the first timed message",
       16: "HIL_STATE_QUATERNION: no time (time_usec 0) before the first timed message"}
(W_BEFORE, W_OTHER, W_NOT_TAKEN, W_LOCAL, W_ODO_FRAME, W_ODO, W_NOFIX, W_ATT, W_ATTQ, W_THRUST, W_LANDED,
 W_SIM, W_THRUST_NAN, W_SIM_STATE, W_SIM_STATE_EARLY, W_HIL_EARLY) = range(1, 17)

# --- the decoder's state (one float64 vector) and its output rows ---------------------------------
S_TARGET, S_SOURCE, S_AUTO, S_HAS_ORIGIN, S_ORIGIN, S_TIME, S_LANDED, S_ARMED = 0, 1, 2, 3, 4, 7, 8, 9
S_AUTOPILOT = 10  # the vehicle's HEARTBEAT autopilot (MAV_AUTOPILOT), -1 before one
# the arrival -> autopilot clock map: the map point (arrival, autopilot time), the two anchors the
# clock rate is measured between (older, newer) and the rate (autopilot s per arrival s)
S_MAP_ARR, S_MAP_AP, S_ANC_ARR, S_ANC_AP, S_NEW_ARR, S_NEW_AP, S_RATIO = 11, 12, 13, 14, 15, 16, 17
S_STEP = 18  # the mean autopilot-time step between consecutive timed frames (NaN before two)
N_STATE = 19
MAP_BACK_S = 1.0  # a timed frame this far behind the map: the autopilot rebooted, the map starts over
RATE_WINDOW_S = 4.0  # arrival seconds between the anchors of the clock rate (measured over 4-8 s)
RATE_MIN_S = 0.2  # the shortest baseline the rate is measured over (before it: 1.0)
STEP_GAIN = 0.05  # of the running mean of the timed frames' steps
STEPS_AHEAD = 2.0  # an untimed frame is mapped at most this many mean steps past the latest timed one
NO_SOURCE = len(POSITION_PRIORITY)
# position rows: seq, t, x, y, z (lat, lon, alt when GEO), reference velocity (3), source, reset, GEO
P_SEQ, P_T, P_XYZ, P_REF, P_SRC, P_RESET, P_GEO, P_COLS = 0, 1, 2, 5, 8, 9, 10, 11
I_SEQ, I_T, I_KIND, I_VAL, I_COLS = 0, 1, 2, 3, 7  # input rows: seq, t, kind, value (4)
L_SEQ, L_T, L_LANDED, L_ARMED, L_COLS = 0, 1, 2, 3, 4  # land-detector rows (tri-state -1/0/1)
T_SEQ, T_T, T_VEL, T_GEO, T_COLS = 0, 1, 2, 5, 8  # truth rows: velocity; lat, lon, alt (NaN: no position)
M_SEQ, M_T, M_GEO, M_COLS = 0, 1, 2, 4  # SIMSTATE rows: lat, lng


# --- the rules, one per message (one record) ------------------------------------------------------
@njit(cache=True)
def _finite3(a: float, b: float, c: float) -> bool:
    return math.isfinite(a) and math.isfinite(b) and math.isfinite(c)


@njit(cache=True)
def heartbeat(r) -> tuple[bool, int]:
    """(from the autopilot, not a camera/gimbal/companion; armed 1/0)."""
    return r["autopilot"] != MAV_AUTOPILOT_INVALID, 1 if r["base_mode"] & MAV_MODE_FLAG_SAFETY_ARMED else 0


@njit(cache=True)
def extended_sys_state(r) -> tuple[int, int]:
    """(landed 1/0/-1 not known, why): an unknown MAV_LANDED_STATE is counted and not known."""
    s = r["landed_state"]
    if s == 1:
        return 1, 0
    if s == 2 or s == 3 or s == 4:
        return 0, 0
    return -1, 0 if s == 0 else W_LANDED


@njit(cache=True)
def home_position(r) -> tuple[bool, float, float, float]:
    """(holds a fix, lat deg, lon deg, alt m): the position origin."""
    fix = r["latitude"] != 0 or r["longitude"] != 0
    return fix, r["latitude"] * 1e-7, r["longitude"] * 1e-7, r["altitude"] * 1e-3


@njit(cache=True)
def local_position_ned(r, out) -> int:
    """out[P_XYZ:P_RESET+1] <- position, reference velocity (NaN when not finite); why (0: taken)."""
    x, y, z = np.float64(r["x"]), np.float64(r["y"]), np.float64(r["z"])
    if not _finite3(x, y, z):
        return W_LOCAL
    vx, vy, vz = np.float64(r["vx"]), np.float64(r["vy"]), np.float64(r["vz"])
    ok = _finite3(vx, vy, vz)
    out[P_XYZ], out[P_XYZ + 1], out[P_XYZ + 2] = x, y, z
    out[P_REF] = vx if ok else np.nan
    out[P_REF + 1] = vy if ok else np.nan
    out[P_REF + 2] = vz if ok else np.nan
    out[P_RESET] = -1
    return 0


@njit(cache=True)
def odometry_frame(r) -> int:
    """Why an ODOMETRY message is no position at all (0: local NED, FRD)."""
    return 0 if r["frame_id"] == MAV_FRAME_LOCAL_NED or r["frame_id"] == MAV_FRAME_LOCAL_FRD else W_ODO_FRAME


@njit(cache=True)
def odometry(r, out) -> int:
    """As local_position_ned; a body-frame (FRD) velocity is rotated to NED with the message's q."""
    x, y, z = np.float64(r["x"]), np.float64(r["y"]), np.float64(r["z"])
    if not _finite3(x, y, z):
        return W_ODO
    v: tuple[float, float, float] = (np.float64(r["vx"]), np.float64(r["vy"]), np.float64(r["vz"]))
    q = r["q"]
    w, a, b, c = np.float64(q[0]), np.float64(q[1]), np.float64(q[2]), np.float64(q[3])
    n = math.sqrt(w * w + a * a + b * b + c * c)
    if r["child_frame_id"] == MAV_FRAME_BODY_FRD and _finite3(w, a, b) and math.isfinite(c) and n > 0.5:
        v = _rotate(w / n, a / n, b / n, c / n, v[0], v[1], v[2])
    ok = _finite3(v[0], v[1], v[2])
    out[P_XYZ], out[P_XYZ + 1], out[P_XYZ + 2] = x, y, z
    for k in range(3):
        out[P_REF + k] = v[k] if ok else np.nan
    out[P_RESET] = r["reset_counter"]
    return 0


@njit(cache=True)
def global_position_int(r, out) -> int:
    """A fix as latitude, longitude (deg), altitude (m) (P_GEO: the decoder takes it to local NED);
    velocity cm/s -> m/s."""
    out[P_XYZ], out[P_XYZ + 1], out[P_XYZ + 2] = r["lat"] * 1e-7, r["lon"] * 1e-7, r["alt"] * 1e-3
    out[P_REF], out[P_REF + 1], out[P_REF + 2] = r["vx"] * 0.01, r["vy"] * 0.01, r["vz"] * 0.01
    out[P_RESET] = -1
    out[P_GEO] = 1.0
    return 0


@njit(cache=True)
def attitude(r, out) -> int:
    """ZYX Euler angles -> quaternion (w, x, y, z) in out[I_VAL:]."""
    roll, pitch, yaw = np.float64(r["roll"]), np.float64(r["pitch"]), np.float64(r["yaw"])
    if not _finite3(roll, pitch, yaw):
        return W_ATT
    out[I_VAL], out[I_VAL + 1], out[I_VAL + 2], out[I_VAL + 3] = _euler_to_quat(roll, pitch, yaw)
    return 0


@njit(cache=True)
def unit_quaternion(w: float, x: float, y: float, z: float, out) -> bool:
    """out[:4] <- q / |q| when q is finite with 0.5 < |q| < 2; whether it was."""
    if not (_finite3(w, x, y) and math.isfinite(z)):
        return False
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not 0.5 < n < 2.0:
        return False
    out[0], out[1], out[2], out[3] = w / n, x / n, y / n, z / n
    return True


@njit(cache=True)
def attitude_quaternion(r, out) -> int:
    q1, q2, q3, q4 = np.float64(r["q1"]), np.float64(r["q2"]), np.float64(r["q3"]), np.float64(r["q4"])
    ok = unit_quaternion(q1, q2, q3, q4, out[I_VAL:I_VAL + 4])
    return 0 if ok else W_ATTQ


@njit(cache=True)
def ardupilot_collective(th: float, w: float, x: float, y: float, z: float) -> float:
    """ArduCopter's ATTITUDE_TARGET.thrust (the throttle the position controller asks for, before
    angle boost: ``get_throttle_in()``, negative on the ground) as the motors' collective 0..1:
    clipped below at 0, times AC_AttitudeControl_Multi's angle boost clamp(10 c, 0, 1) /
    clamp(c, 0.1, 1) with c the cosine of the tilt (here of the message's target attitude q; the
    firmware takes the body's, which tracks it), held to 0..1 as AP_Motors holds its throttle.
    A q that is not a finite, roughly unit quaternion gives no boost."""
    th = th if th > 0.0 else 0.0  # -5.96e-08 and -0.0 on the ground, down to -0.17 at a touchdown
    n2 = w * w + x * x + y * y + z * z
    c = 1.0
    if math.isfinite(n2) and 0.25 < n2 < 4.0:
        c = (w * w + z * z - x * x - y * y) / n2  # NED z of the body z axis: cos(roll) cos(pitch)
    inverted = min(max(10.0 * c, 0.0), 1.0)
    out = th * inverted / min(max(c, 0.1), 1.0)
    return min(out, 1.0)


@njit(cache=True)
def attitude_target(r, out, ardupilot: bool) -> int:
    """The collective thrust, normalised 0..1: PX4's ``thrust`` as it is (out of 0..1 rejected),
    ArduPilot's through ``ardupilot_collective`` (only a non-finite value rejected)."""
    th: float = np.float64(r["thrust"])
    if ardupilot:
        if not math.isfinite(th):
            return W_THRUST_NAN
        q = r["q"]
        th = ardupilot_collective(th, np.float64(q[0]), np.float64(q[1]), np.float64(q[2]), np.float64(q[3]))
    elif not (math.isfinite(th) and 0.0 <= th <= 1.0):
        return W_THRUST
    out[I_VAL], out[I_VAL + 1], out[I_VAL + 2], out[I_VAL + 3] = th, 0.0, 0.0, 0.0
    return 0


@njit(cache=True)
def hil_state_quaternion(r, out, has_origin: bool) -> None:
    """Simulator truth: velocity cm/s -> m/s; the position (lat, lon, alt) where there is an origin."""
    out[T_VEL], out[T_VEL + 1], out[T_VEL + 2] = r["vx"] * 0.01, r["vy"] * 0.01, r["vz"] * 0.01
    fix = has_origin and (r["lat"] != 0 or r["lon"] != 0)
    out[T_GEO] = r["lat"] * 1e-7 if fix else np.nan
    out[T_GEO + 1] = r["lon"] * 1e-7 if fix else np.nan
    out[T_GEO + 2] = r["alt"] * 1e-3 if fix else np.nan


@njit(cache=True)
def sim_state(r, out, has_origin: bool) -> int:
    """ArduPilot's simulator truth (common SIM_STATE, 108): velocity vn, ve, vd (m/s); the position
    where there is an origin, from lat_int/lon_int (degE7, MAVLink 2 extensions), else lat/lon
    (float: degrees by the message's definition, degE7 as ArduCopter 4.5 fills them), alt (m).
    Returns why it gave nothing (0: taken)."""
    vn, ve, vd = np.float64(r["vn"]), np.float64(r["ve"]), np.float64(r["vd"])
    if not _finite3(vn, ve, vd):
        return W_SIM_STATE
    out[T_VEL], out[T_VEL + 1], out[T_VEL + 2] = vn, ve, vd
    if r["lat_int"] != 0 or r["lon_int"] != 0:
        lat, lon = r["lat_int"] * 1e-7, r["lon_int"] * 1e-7
    else:
        lat, lon = np.float64(r["lat"]), np.float64(r["lon"])
        if abs(lat) > 90.0 or abs(lon) > 180.0:
            lat, lon = lat * 1e-7, lon * 1e-7
    alt = np.float64(r["alt"])
    fix = has_origin and (lat != 0 or lon != 0) and _finite3(lat, lon, alt)
    out[T_GEO] = lat if fix else np.nan
    out[T_GEO + 1] = lon if fix else np.nan
    out[T_GEO + 2] = alt if fix else np.nan
    return 0


@njit(cache=True)
def simstate(r, out) -> None:
    """ArduPilot's simulator position (lat/lng, no time, no altitude): truth for scoring."""
    out[M_GEO], out[M_GEO + 1] = r["lat"] * 1e-7, r["lng"] * 1e-7


# --- the rules across messages, over a batch of frames ----------------------------------------------
@njit(cache=True)
def _clock_map(st, t: float, a: float) -> None:
    """A timed frame of the vehicle (autopilot time ``t``, arrival ``a``) becomes the point of the
    arrival -> autopilot clock map (the latest timed frame: truth sent beside it shares its
    delays); the rate is the autopilot time over the arrival time elapsed between two anchors
    RATE_WINDOW_S apart (a simulator's speed factor, which a loaded machine does not hold); the
    mean step of the timed frames' times bounds how far an untimed one is put past the latest.
    The autopilot clock stepping back (a reboot), or the arrival clock, starts the map over (the
    rate is kept). Keeping a less delayed point for a while instead was measured and is worse (a
    rate that changes makes its extrapolation wrong: docs/observer.md section 8)."""
    if math.isnan(a) or math.isnan(t):
        return
    step = t - st[S_MAP_AP]
    if 0.0 < step < 1.0:
        st[S_STEP] = step if math.isnan(st[S_STEP]) else st[S_STEP] + STEP_GAIN * (step - st[S_STEP])
    if math.isnan(st[S_MAP_AP]) or t < st[S_MAP_AP] - MAP_BACK_S or a < st[S_MAP_ARR]:
        st[S_MAP_ARR], st[S_MAP_AP] = a, t
        st[S_ANC_ARR], st[S_ANC_AP], st[S_NEW_ARR], st[S_NEW_AP] = a, t, a, t
        return
    if a - st[S_NEW_ARR] >= RATE_WINDOW_S:
        st[S_ANC_ARR], st[S_ANC_AP] = st[S_NEW_ARR], st[S_NEW_AP]
        st[S_NEW_ARR], st[S_NEW_AP] = a, t
    base = a - st[S_ANC_ARR]
    if base >= RATE_MIN_S:
        r = (t - st[S_ANC_AP]) / base
        if r > 0.0 and math.isfinite(r):
            st[S_RATIO] = r
    st[S_MAP_ARR], st[S_MAP_AP] = a, t


@njit(cache=True)
def _arrival_time(st, a: float) -> float:
    """The autopilot time of an untimed frame that arrived at ``a``: the clock map's (the latest
    timed frame's time plus the arrival time since, at the clock rate, but at most STEPS_AHEAD mean
    steps of the timed frames: a wait that was the link's or the receiver's, a TCP chunk held back,
    is no autopilot time), else (no arrival time, or no timed frame with one yet) the latest
    autopilot time; NaN before any."""
    if not math.isnan(a) and not math.isnan(st[S_MAP_AP]):
        ahead = st[S_RATIO] * (a - st[S_MAP_ARR])
        if not math.isnan(st[S_STEP]) and ahead > STEPS_AHEAD * st[S_STEP]:
            ahead = STEPS_AHEAD * st[S_STEP]
        return st[S_MAP_AP] + ahead
    return st[S_TIME]


@njit(cache=True)
def _vehicle(st, m: int, s: int, r0, k: int) -> int:
    """Why a frame is not the vehicle's (0: it is): the configured system id, else the first
    autopilot heartbeat's."""
    if st[S_TARGET] < 0:
        if m == 0 and r0[k]["autopilot"] != MAV_AUTOPILOT_INVALID:
            st[S_TARGET] = s
        else:
            return W_BEFORE
    return 0 if s == st[S_TARGET] else W_OTHER


@njit(cache=True)
def _position(st, m: int, j: int, k: int, t_over: float, r32, r33, r331, why, val, P, n) -> float:
    """One position message: the checks before the source choice, the choice, the message's
    rule. Returns the time it gives the clock (NaN: none)."""
    rank = 0 if m == 32 else 1 if m == 331 else 2
    t = r32[k]["time_boot_ms"] * 1e-3 if m == 32 else r331[k]["time_usec"] * 1e-6 if m == 331 else \
        r33[k]["time_boot_ms"] * 1e-3
    if not math.isnan(t_over):
        t = t_over
    clock = np.nan if m == 331 else t  # ODOMETRY has no time_boot_ms: only its samples set the clock
    if m == 331 and odometry_frame(r331[k]):
        why[j], val[j] = W_ODO_FRAME, r331[k]["frame_id"]
        return clock
    if m == 33 and r33[k]["lat"] == 0 and r33[k]["lon"] == 0:
        why[j] = W_NOFIX
        return clock
    src = st[S_SOURCE]
    if src == NO_SOURCE or (st[S_AUTO] > 0 and rank < src):  # one source: the best one streamed
        st[S_SOURCE] = src = rank
    if rank != src:
        why[j], val[j] = W_NOT_TAKEN, rank * 8 + int(src)
        return clock
    out = P[n[0]]
    out[P_GEO] = 0.0
    w = local_position_ned(r32[k], out) if m == 32 else odometry(r331[k], out) if m == 331 else \
        global_position_int(r33[k], out)
    if w:  # a value its rule rejects (NaN, out of range): its time is no better, it sets no clock
        why[j] = w
        return np.nan
    if m == 33 and st[S_HAS_ORIGIN] == 0:  # the first fix taken is the origin (without HOME_POSITION)
        st[S_HAS_ORIGIN] = 1.0
        st[S_ORIGIN:S_ORIGIN + 3] = out[P_XYZ:P_XYZ + 3]
    out[P_SEQ], out[P_T], out[P_SRC] = j, t, rank
    n[0] += 1
    return t


@njit(cache=True)
def _input(st, m: int, j: int, k: int, t_over: float, r30, r31, r83, why, I, n) -> float:
    """ATTITUDE, ATTITUDE_QUATERNION or ATTITUDE_TARGET; returns the time it gives the clock."""
    out = I[n[1]]
    if m == 30:
        t, w, kind = r30[k]["time_boot_ms"] * 1e-3, attitude(r30[k], out), KIND_ATTITUDE
    elif m == 31:
        t, w, kind = r31[k]["time_boot_ms"] * 1e-3, attitude_quaternion(r31[k], out), KIND_ATTITUDE
    else:
        ardupilot = st[S_AUTOPILOT] == MAV_AUTOPILOT_ARDUPILOTMEGA
        t, w, kind = r83[k]["time_boot_ms"] * 1e-3, attitude_target(r83[k], out, ardupilot), KIND_THRUST
    if not math.isnan(t_over):
        t = t_over
    if w:  # rejected values: their time sets no clock (a corrupt or forged frame would move it)
        why[j] = w
        return np.nan
    out[I_SEQ], out[I_T], out[I_KIND] = j, t, kind
    n[1] += 1
    return t


@njit(cache=True)
def _landed(st, m: int, j: int, k: int, r0, r245, why, val, L, n) -> None:
    """HEARTBEAT (the autopilot's) or EXTENDED_SYS_STATE: a LandedState with the latest of both,
    stamped with the latest autopilot time (held before there is one)."""
    if m == 0:
        vehicle, armed = heartbeat(r0[k])
        if not vehicle:  # a camera, gimbal or companion of the vehicle
            return
        st[S_ARMED] = armed
        st[S_AUTOPILOT] = r0[k]["autopilot"]
    else:
        landed, w = extended_sys_state(r245[k])
        if w:
            why[j], val[j] = w, r245[k]["landed_state"]
        st[S_LANDED] = landed
    if math.isnan(st[S_TIME]):
        return
    out = L[n[2]]
    out[L_SEQ], out[L_T], out[L_LANDED], out[L_ARMED] = j, st[S_TIME], st[S_LANDED], st[S_ARMED]
    n[2] += 1


@njit(cache=True)
def _decode(msgid, sysid, row, t_over, arrival, r0, r30, r31, r32, r33, r83, r108, r115, r164, r242, r245, r331, st,
            why, val, accepted, P, I, L, T, M):
    """Frames in arrival order -> rows of P (positions), I (inputs), L (land detector), T (truth),
    M (SIMSTATE); why/val: the reason a frame gave nothing. Returns the rows written per kind.
    msgid -1: a frame of the vehicle without a used record (counted in ``seen`` only); t_over:
    times the source gives (NaN: the message's), arrival: arrival times (NaN: unknown)."""
    n = np.zeros(5, np.int64)
    for j in range(msgid.shape[0]):
        m, k = msgid[j], row[j]
        why[j], val[j], accepted[j] = 0, 0, False
        w = _vehicle(st, m, sysid[j], r0, k)
        if w:
            why[j] = w
            continue
        accepted[j] = True
        t = np.nan  # what the frame gives the clock
        if m == 32 or m == 331 or m == 33:
            t = _position(st, m, j, k, t_over[j], r32, r33, r331, why, val, P, n)
        elif m == 30 or m == 31 or m == 83:
            t = _input(st, m, j, k, t_over[j], r30, r31, r83, why, I, n)
        elif m == 0 or m == 245:
            _landed(st, m, j, k, r0, r245, why, val, L, n)
        elif m == 242:
            fix, lat, lon, alt = home_position(r242[k])
            if fix and st[S_HAS_ORIGIN] == 0:
                st[S_HAS_ORIGIN], st[S_ORIGIN], st[S_ORIGIN + 1], st[S_ORIGIN + 2] = 1.0, lat, lon, alt
        elif m == 115 or m == 108:
            tt = t_over[j]
            if math.isnan(tt) and m == 115 and r115[k]["time_usec"] != 0:
                tt = r115[k]["time_usec"] * 1e-6
            if math.isnan(tt):
                tt = _arrival_time(st, arrival[j])
            out = T[n[3]]
            if math.isnan(tt):
                why[j] = W_HIL_EARLY if m == 115 else W_SIM_STATE_EARLY
            elif m == 115:
                hil_state_quaternion(r115[k], out, st[S_HAS_ORIGIN] > 0)
            else:
                why[j] = sim_state(r108[k], out, st[S_HAS_ORIGIN] > 0)
            if not why[j]:
                out[T_SEQ], out[T_T] = j, tt
                n[3] += 1
        elif m == 164:
            # SIMSTATE's positions are differentiated (SimstateTruth): a time off by 1 ms is 0.1 m/s
            # at 27 m/s and 4 Hz, so it takes the latest timed frame's time (sent in the same loop),
            # not its arrival, whose jitter is the recorder's (the quadplane tlog: the non-causal
            # Savitzky-Golay against this truth 0.071 m/s, against arrival-timed truth 0.134)
            ts = st[S_TIME]
            if math.isnan(ts) or st[S_HAS_ORIGIN] == 0:
                why[j] = W_SIM
            else:
                out = M[n[4]]
                simstate(r164[k], out)
                out[M_SEQ], out[M_T] = j, ts
                n[4] += 1
        if not math.isnan(t):
            st[S_TIME] = t
            _clock_map(st, t, arrival[j])
    return n


# --- the decoder ----------------------------------------------------------------------------------
_EMPTY_RECORDS = {i: np.zeros(0, SPECS[i].dtype) for i in sorted(ID_NAMES)}
_REC_ORDER = (0, 30, 31, 32, 33, 83, 108, 115, 164, 242, 245, 331)
assert set(_REC_ORDER) == set(ID_NAMES)
_TRI = {None: -1.0, False: 0.0, True: 1.0}
_FROM_TRI = {-1: None, 0: False, 1: True}


class FrameBatch:
    """Frames of one stream in arrival order: message ids (-1: no used record), senders, and each
    frame's row in the records of its id (service.wire.SPECS dtypes); ``t_s``: times given by
    the source instead of the messages' own (NaN: the message's); ``arrival_s``: when each frame
    arrived, on any clock that does not step (the receiver's, a tlog's recorder stamps; NaN:
    unknown), which times the truth that has no time of its own."""

    __slots__ = ("arrival_s", "msgid", "records", "row", "sysid", "t_s")

    def __init__(self, msgid: np.ndarray, sysid: np.ndarray, row: np.ndarray, records: dict[int, np.ndarray],
                 t_s: np.ndarray | None = None, arrival_s: np.ndarray | None = None):
        self.msgid = np.ascontiguousarray(msgid, dtype=np.int64)
        self.sysid = np.ascontiguousarray(sysid, dtype=np.int64)
        self.row = np.ascontiguousarray(row, dtype=np.int64)
        self.records = records
        n = len(self.msgid)
        self.t_s = np.full(n, np.nan) if t_s is None else np.ascontiguousarray(t_s, dtype=float)
        self.arrival_s = np.full(n, np.nan) if arrival_s is None else np.ascontiguousarray(arrival_s, dtype=float)

    @classmethod
    def of(cls, sysid: int, name: str, fields: dict, t_s: float = np.nan, arrival_s: float = np.nan) -> FrameBatch:
        """One message given by its field values (MAVSDK's, a JSON body; missing fields are 0)."""
        msgid = USED_MESSAGE_IDS[name]
        rec = np.zeros(1, SPECS[msgid].dtype)
        for k, v in fields.items():
            rec[k] = v
        return cls(np.array([msgid]), np.array([sysid]), np.zeros(1), {msgid: rec}, np.array([t_s]),
                   np.array([arrival_s]))

    def __len__(self) -> int:
        return len(self.msgid)


class MavlinkDecoder:
    """Stateful decoder of one vehicle's telemetry: ``decode(msg)`` (one pymavlink message, 0 or 1
    samples) and ``decode_frames(batch)`` (many frames, SampleColumns) apply the same rules."""

    def __init__(self, target_system: int | None = None, position_source: str = "auto"):
        if position_source not in ("auto",) + POSITION_PRIORITY:
            raise ValueError(f"position_source: expected auto or one of {POSITION_PRIORITY}, got {position_source!r}")
        self._st = np.zeros(N_STATE)
        self._st[[S_TARGET, S_TIME, S_LANDED, S_ARMED, S_AUTOPILOT]] = -1.0, np.nan, -1.0, -1.0, -1.0
        self._st[[S_MAP_ARR, S_MAP_AP, S_ANC_ARR, S_ANC_AP, S_NEW_ARR, S_NEW_AP, S_STEP]] = np.nan
        self._st[S_RATIO] = 1.0
        self._st[S_AUTO] = position_source == "auto"
        self._st[S_SOURCE] = NO_SOURCE if position_source == "auto" else POSITION_PRIORITY.index(position_source)
        self.target_system = target_system
        self.ignored: Counter[str] = Counter()
        self.seen: Counter[str] = Counter()
        self.other_systems: Counter[int] = Counter()
        self.truth_from: Counter[str] = Counter()  # truth samples by the message that gave them
        self.accepted = False  # the last message decode() took came from the vehicle
        self._scratch = _scratch(1)
        if not _LOADED:  # load (or compile) the kernel now, not at the first message
            warm_up()

    # the state, by name
    @property
    def target_system(self) -> int | None:
        return None if self._st[S_TARGET] < 0 else int(self._st[S_TARGET])

    @target_system.setter
    def target_system(self, sysid: int | None) -> None:
        self._st[S_TARGET] = -1.0 if sysid is None else float(sysid)

    position_source = property(lambda self: None if self._st[S_SOURCE] == NO_SOURCE
                               else POSITION_PRIORITY[int(self._st[S_SOURCE])],
                               doc="The position message taken (None until one came, in auto mode).")
    origin = property(lambda self: tuple(float(v) for v in self._st[S_ORIGIN:S_ORIGIN + 3])
                      if self._st[S_HAS_ORIGIN] else None, doc="(lat, lon, alt) of local NED, for GLOBAL_POSITION_INT.")
    time_s = property(lambda self: None if math.isnan(self._st[S_TIME]) else float(self._st[S_TIME]),
                      doc="The vehicle's latest autopilot time (stamps the untimed messages).")
    landed = property(lambda self: _FROM_TRI[int(self._st[S_LANDED])])
    armed = property(lambda self: _FROM_TRI[int(self._st[S_ARMED])])
    autopilot = property(lambda self: None if self._st[S_AUTOPILOT] < 0 else int(self._st[S_AUTOPILOT]),
                         doc="The vehicle's MAV_AUTOPILOT (HEARTBEAT), None before its first heartbeat.")
    clock_rate = property(lambda self: float(self._st[S_RATIO]),
                          doc="Autopilot seconds per arrival second (1.0 until measured; a simulator's speed).")

    @property
    def truth_source(self) -> str | None:
        """The message(s) the truth samples came from, most first ("SIM_STATE"), None before any."""
        return " + ".join(name for name, _ in self.truth_from.most_common()) or None

    def decode(self, msg, arrival_s: float = np.nan) -> Sample | None:
        """The sample in one pymavlink message (arrived at ``arrival_s``), or None (counted in ``ignored``)."""
        fb = self._one(msg, arrival_s)
        if fb is None:
            return None
        rows = self._run(fb, self._scratch)
        return next((_sample(kind, r[0], self.origin) for kind, r in zip(_KINDS, rows) if len(r)), None)

    def decode_message(self, msg, arrival_s: float = np.nan) -> SampleColumns:
        """One pymavlink message as columns (K = 1; SIMSTATE rows included)."""
        fb = self._one(msg, arrival_s)
        return SampleColumns() if fb is None else self._columns(*self._run(fb, self._scratch))

    def _one(self, msg, arrival_s: float = np.nan) -> FrameBatch | None:
        name = msg.get_type()
        if name == "BAD_DATA":
            self.ignored["bad data"] += 1
            self.accepted = False
            return None
        rec = record_from_message(msg)
        fb = FrameBatch.__new__(FrameBatch)  # one message: its arrays are made right here
        fb.sysid, fb.row, fb.t_s = np.array([msg.get_srcSystem()], np.int64), _ZERO, _NAN
        fb.arrival_s = np.array([arrival_s], float)
        if rec is None:  # not a used message: only the vehicle check and ``seen``
            fb.msgid, fb.records = _MINUS_ONE, {}
            self._run(fb, self._scratch)
            if self.accepted:
                self.seen[name] += 1
            return None
        fb.msgid, fb.records = np.array([msg.get_msgId()], np.int64), {msg.get_msgId(): rec}
        return fb

    def decode_frames(self, fb: FrameBatch) -> SampleColumns:
        """The samples of a batch of frames (arrival order), every rule applied; counts updated."""
        return self._columns(*self._run(fb, _scratch(len(fb))))

    def _run(self, fb: FrameBatch, scratch) -> list[np.ndarray]:
        """The compiled pass over the batch; the rows it wrote per kind (P, I, L, T, M)."""
        why, val, accepted, out = scratch
        recs = [fb.records.get(i, _EMPTY_RECORDS[i]) for i in _REC_ORDER]
        # mypy cannot count the items of a list unpacked before further positional arguments
        n = _decode(fb.msgid, fb.sysid, fb.row, fb.t_s, fb.arrival_s, *recs, self._st, why, val,  # type: ignore[call-arg]
                    accepted, *out)
        self.accepted = bool(accepted[-1]) if len(fb) else False
        self._count(fb, why, val, accepted)
        rows = [o[:c] for o, c in zip(out, n.tolist())]
        if len(rows[3]):
            for (m, _), c in _first_counts(fb.msgid[rows[3][:, T_SEQ].astype(np.int64)]):
                self.truth_from[ID_NAMES[m]] += c
        return rows

    def _count(self, fb: FrameBatch, why: np.ndarray, val: np.ndarray, accepted: np.ndarray) -> None:
        """``seen`` by message, ``ignored`` by reason and ``other_systems``, in order of first occurrence."""
        if len(fb) == 1:  # the live link: one message
            if accepted[0] and fb.msgid[0] >= 0:
                self.seen[ID_NAMES[int(fb.msgid[0])]] += 1
            if why[0]:
                self.ignored[_reason(int(why[0]), int(val[0]))] += 1
                if why[0] == W_OTHER:
                    self.other_systems[int(fb.sysid[0])] += 1
            return
        for (m, _), c in _first_counts(fb.msgid[accepted & (fb.msgid >= 0)]):
            self.seen[ID_NAMES[m]] += c
        j = np.flatnonzero(why)
        for (w, v), c in _first_counts(why[j], val[j] & 0xFFFFFFFF):
            self.ignored[_reason(w, v)] += c
        for (s, _), c in _first_counts(fb.sysid[why == W_OTHER]):
            self.other_systems[s] += c

    def _columns(self, P, I, L, T, M) -> SampleColumns:
        """The kernel's rows as SampleColumns (geodetic rows taken to local NED about the origin)."""
        ned = P[:, P_XYZ:P_XYZ + 3].copy()
        geo = np.flatnonzero(P[:, P_GEO])
        if len(geo):
            ned[geo] = to_ned(P[geo, P_XYZ:P_XYZ + 3], self.origin)
        tpos = np.full((len(T), 3), np.nan)
        has = np.flatnonzero(np.isfinite(T[:, T_GEO]))
        if len(has):
            tpos[has] = to_ned(T[has, T_GEO:T_GEO + 3], self.origin)
        i64, i8 = np.int64, np.int8
        return SampleColumns(
            POSITION_PRIORITY, pos_seq=P[:, P_SEQ].astype(i64), pos_t=P[:, P_T].copy(), pos_ned=ned,
            pos_ref=P[:, P_REF:P_REF + 3].copy(), pos_source=P[:, P_SRC].astype(i64),
            pos_reset=P[:, P_RESET].astype(i64),
            in_seq=I[:, I_SEQ].astype(i64), in_t=I[:, I_T].copy(), in_kind=I[:, I_KIND].astype(i64),
            in_val=I[:, I_VAL:I_VAL + 4].copy(), land_seq=L[:, L_SEQ].astype(i64), land_t=L[:, L_T].copy(),
            land_landed=L[:, L_LANDED].astype(i8), land_armed=L[:, L_ARMED].astype(i8),
            truth_seq=T[:, T_SEQ].astype(i64),
            truth_t=T[:, T_T].copy(), truth_vel=T[:, T_VEL:T_VEL + 3].copy(), truth_pos=tpos,
            sim_seq=M[:, M_SEQ].astype(i64), sim_t=M[:, M_T].copy(),
            sim_ne=to_ned(np.column_stack([M[:, M_GEO:M_GEO + 2], np.zeros(len(M))]), self.origin, True)[:, :2])


_KINDS = ("pos", "in", "land", "truth", "sim")
_ZERO, _MINUS_ONE, _NAN = np.zeros(1, np.int64), np.full(1, -1, np.int64), np.full(1, np.nan)


def _scratch(N: int):
    """The kernel's work and output arrays for N frames."""
    return (np.zeros(N, np.int64), np.zeros(N, np.int64), np.zeros(N, np.bool_),
            [np.empty((N, c)) for c in (P_COLS, I_COLS, L_COLS, T_COLS, M_COLS)])


def _sample(kind: str, r: np.ndarray, origin) -> Sample | None:
    """The typed sample of one kernel row (the live link's one message)."""
    if kind == "pos":
        p = r[P_XYZ:P_XYZ + 3]
        ned = to_ned(p[None], origin)[0] if r[P_GEO] else p.copy()
        ref = r[P_REF:P_REF + 3].copy()
        return PositionSample(float(r[P_T]), ned, ref if np.isfinite(ref).all() else None,
                              POSITION_PRIORITY[int(r[P_SRC])], None if r[P_RESET] < 0 else int(r[P_RESET]))
    if kind == "in":
        if r[I_KIND] == KIND_ATTITUDE:
            return AttitudeSample(float(r[I_T]), r[I_VAL:I_VAL + 4].copy())
        return ThrustSample(float(r[I_T]), float(r[I_VAL]))
    if kind == "land":
        return LandedState(float(r[L_T]), _FROM_TRI[int(r[L_LANDED])], _FROM_TRI[int(r[L_ARMED])])
    if kind == "truth":
        pos = to_ned(r[None, T_GEO:T_GEO + 3], origin)[0] if np.isfinite(r[T_GEO]) else None
        return GroundTruth(float(r[T_T]), r[T_VEL:T_VEL + 3].copy(), pos)
    return None  # SIMSTATE: truth for the tlog reader, not a sample


def _reason(w: int, v: int) -> str:
    if w == W_NOT_TAKEN:
        return WHY[w].format(a=POSITION_PRIORITY[v // 8], b=POSITION_PRIORITY[v % 8])
    return WHY[w].format(v=v)


def _first_counts(keys: np.ndarray, vals: np.ndarray | None = None) -> list[tuple[tuple[int, int], int]]:
    """Distinct (key, value) pairs (values are < 2**32) with their counts, in order of first occurrence."""
    if not len(keys):
        return []
    k = keys << 32 | (vals if vals is not None else 0)
    u, first, cnt = np.unique(k, return_index=True, return_counts=True)
    return [((int(u[i]) >> 32, int(u[i]) & 0xFFFFFFFF), int(cnt[i])) for i in np.argsort(first, kind="stable")]


def to_ned(geo: np.ndarray, origin: tuple[float, float, float] | None, alt_from_origin: bool = False) -> np.ndarray:
    """Geodetic rows (K, 3: lat, lon deg, alt m) to local NED about ``origin`` (PX4's projection)."""
    geo = np.asarray(geo, dtype=float).reshape(-1, 3)
    if not len(geo):
        return np.empty((0, 3))
    assert origin is not None, "geodetic rows without an origin"  # the kernel writes them only once it has one
    return geodetic_to_ned(geo[:, 0], geo[:, 1], origin[2] if alt_from_origin else geo[:, 2], origin).reshape(-1, 3)


_RULE_OF: dict[int, Callable[[np.ndarray, np.ndarray], int]] = {
    32: local_position_ned, 331: odometry, 33: global_position_int, 30: attitude, 31: attitude_quaternion,
    83: lambda r, out: attitude_target(r, out, False)}  # (PX4's rule: MAVSDK talks to PX4)


def rule_reason(name: str, fields: dict) -> str | None:
    """Why the message's own rule rejects these field values (None: it takes them), for a source
    that must know before it sends the message on (MAVSDK's pairing of positions with times)."""
    fb = FrameBatch.of(0, name, fields)
    w = _RULE_OF[int(fb.msgid[0])](fb.records[int(fb.msgid[0])][0], np.zeros(P_COLS))
    return _reason(int(w), 0) if w else None


_LOADED = False


def warm_up() -> None:
    """Load (or on a fresh checkout compile) the decoder's kernel before the first message (a
    decoder does it when it is made)."""
    global _LOADED
    st = np.zeros(N_STATE)
    z = np.zeros(0, np.int64)
    why, val, accepted, out = _scratch(0)
    # mypy cannot count the items of an iterable unpacked before further positional arguments
    _decode(z, z, z, np.zeros(0), np.zeros(0), *(_EMPTY_RECORDS[i] for i in _REC_ORDER), st, why, val,  # type: ignore[call-arg]
            accepted, *out)
    _LOADED = True
