"""Quadcopter dynamics: the paper's hover linear model (25) and a nonlinear rigid-body plant.

Conventions (as in ``sitl_plant.frames``): world NED (x north, y east, z down), body FRD,
quaternions scalar-first (w, x, y, z) rotating body -> NED, ZYX Euler angles (yaw, pitch,
roll). Thrust acts along body -z; gravity is +z in NED. Pure math: no I/O, no printing.

Paper-to-NED mapping of model (25). The paper writes, in a north-west-up (FLU-like) frame,
``v_x' = g u1, v_y' = -g u2, v_z' = u4 / m`` with u1 = pitch (about the left axis, so
positive = nose down), u2 = roll (about forward), u4 = thrust deviation (N, positive = more
thrust = up). The same physics in NED/FRD, with phi/theta the FRD roll/pitch angles, is::

    v_n' = -g * theta        (u1 = -theta: FRD pitch is positive nose-up)
    v_e' = +g * phi          (u2 = +phi:   same physical roll; the paper's y is -east)
    v_d' = -dT / m           (u4 = dT:     the paper's z is up)

valid near hover at zero yaw (heading north); ``HoverLinearModel`` implements this NED form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pi_common.quaternion import body_z, quat_mul, quat_to_euler

G = 9.81
"""Gravity of the paper's model (m/s^2)."""
MASS_KG = 0.467
"""Vehicle mass of the paper's model (kg)."""


# ----------------------------------------------------------------------------- linear model
@dataclass(frozen=True)
class HoverLinearModel:
    """The paper's hover model (25) in NED: x = [p; v], x' = A x + B u, u = (theta, phi, psi, dT).

    ``theta``/``phi`` are FRD pitch/roll (rad), ``psi`` yaw (no translational effect), ``dT`` the
    thrust deviation from m*g in newtons (positive = more thrust = upward acceleration).
    """

    g: float = G
    mass_kg: float = MASS_KG

    @property
    def a(self) -> np.ndarray:
        """State matrix [[0, I3], [0, 0]] (6x6)."""
        a = np.zeros((6, 6))
        a[0:3, 3:6] = np.eye(3)
        return a

    @property
    def b(self) -> np.ndarray:
        """Input matrix G (6x4): v_n' = -g theta, v_e' = g phi, v_d' = -dT/m."""
        b = np.zeros((6, 4))
        b[3, 0] = -self.g
        b[4, 1] = self.g
        b[5, 3] = -1.0 / self.mass_kg
        return b

    def deriv(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State derivative A x + B u (broadcasts over leading axes)."""
        return np.asarray(x, float) @ self.a.T + np.asarray(u, float) @ self.b.T

    def discretize(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretisation (Phi, Gamma); A is nilpotent so exp(A dt) = I + A dt."""
        a = self.a
        phi = np.eye(6) + a * dt_s
        gamma = (np.eye(6) * dt_s + a * (dt_s * dt_s / 2.0)) @ self.b
        return phi, gamma

    def simulate(self, x0: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """States (N+1, 6) from x0 under inputs u (N, 4) held constant over each step."""
        phi, gamma = self.discretize(dt_s)
        u = np.asarray(u, float)
        xs = np.empty((len(u) + 1, 6))
        xs[0] = x0
        for k in range(len(u)):
            xs[k + 1] = phi @ xs[k] + gamma @ u[k]
        return xs

    @staticmethod
    def inputs_from_attitude(quat_wxyz: np.ndarray, thrust_n: np.ndarray, mass_kg: float = MASS_KG,
                             g: float = G) -> np.ndarray:
        """Inputs u (N, 4) = (theta, phi, psi, T - m g) from attitudes (N, 4) and thrusts (N,) in N."""
        eul = quat_to_euler(quat_wxyz)
        return np.column_stack([eul[..., 1], eul[..., 0], eul[..., 2],
                                np.asarray(thrust_n, float) - mass_kg * g])

    @staticmethod
    def paper_inputs_to_ned(u_paper: np.ndarray) -> np.ndarray:
        """Map the paper's (u1, u2, u3, u4) to this model's (theta, phi, psi, dT): (-u1, u2, -u3, u4)."""
        return np.asarray(u_paper, float) * np.array([-1.0, 1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------- nonlinear plant
@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the nonlinear plant (what the vehicle is, not how it is flown)."""

    mass_kg: float = MASS_KG
    gravity: float = G
    hover_thrust: float = 0.5  # normalised thrust that balances m*g (thrust force = u/hover * m g)
    drag_per_s: float = 0.25  # linear drag on air-relative velocity, a = -k (v - wind)
    att_tau_s: float = 0.12  # first-order attitude response to the attitude setpoint
    max_rate_rp_deg_s: float = 220.0  # roll/pitch body-rate saturation
    max_rate_yaw_deg_s: float = 200.0  # yaw body-rate saturation
    max_tilt_deg: float = 60.0  # the plant refuses attitude setpoints tilted further than this
    thr_mdl_fac: float = 0.0  # PX4 THR_MDL_FAC f: relative thrust = f u^2 + (1 - f) u (0 = linear)
    thrust_sag_per_min: float = 0.0  # battery sag: thrust per unit setpoint lost per minute armed
    thrust_step_at_s: float = -1.0  # a changed airframe: from this time on (< 0: never) the thrust per
    thrust_step_factor: float = 1.0  # unit setpoint is this times what it was (a payload, a weak motor)
    ground_z_m: float = 0.0  # NED down of the ground (home altitude = 0); used by the Simulation
    ground_friction: float = 0.8  # Coulomb friction coefficient of the ground contact


def relative_thrust(u: float, f: float) -> float:
    """PX4's thrust model: thrust relative to full thrust at normalised setpoint u, ``f u^2 + (1-f) u``."""
    return u * (f * u + 1.0 - f)


def limit_setpoint_tilt(q: tuple[float, float, float, float],
                        max_tilt_rad: float) -> tuple[float, float, float, float]:
    """Clip a setpoint's tilt to ``max_tilt_rad`` keeping its heading (swing-twist decomposition)."""
    w, x, y, z = q
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)
    if cos_tilt >= math.cos(max_tilt_rad):
        return q
    # decompose q = q_twist * q_swing with twist about body z (heading) and swing the tilt.
    tn = math.hypot(w, z)
    tw, tz = (w / tn, z / tn) if tn > 1e-12 else (1.0, 0.0)
    # swing = conj(twist) * q
    sw = tw * w + tz * z
    sx = tw * x + tz * y
    sy = tw * y - tz * x
    half = math.atan2(math.hypot(sx, sy), sw)  # tilt / 2 (the swing's z part, tw*z - tz*w, is 0 by construction)
    k = math.sin(max_tilt_rad / 2.0) / math.sin(half)
    sw, sx, sy = math.cos(max_tilt_rad / 2.0), sx * k, sy * k
    # q = twist * swing  (twist = (tw, 0, 0, tz))
    return (tw * sw, tw * sx - tz * sy, tw * sy + tz * sx, tz * sw)


class RigidBodyPlant:
    """Nonlinear translational rigid body with a first-order attitude follower, on plain floats.

    State: position/velocity NED, attitude quaternion. Each ``step`` holds the inputs (attitude
    setpoint, normalised thrust, wind, relative thrust noise) constant over dt. A setpoint tilted
    beyond ``max_tilt_deg`` is clipped to it (heading kept). The body rate is
    ``2 sign(e_w) e_vec / tau`` of the error quaternion (saturated per axis) and integrated
    exactly; position/velocity use RK4 with the thrust direction at start, middle and end.
    ``linear=True`` replaces the translational forces by the hover linear model (25) (drag and
    wind still act, so with ``drag_per_s = 0`` it is exactly (25)).

    Thrust: specific thrust = ``g * rel(u) / rel(hover_thrust) * thrust_scale * (1 + noise)``
    with PX4's curve ``rel(u) = f u^2 + (1 - f) u`` (``thr_mdl_fac`` f; f = 0 is linear), so
    ``hover_thrust`` balances gravity at ``thrust_scale = 1``; the Simulation lowers
    ``thrust_scale`` for battery sag.

    Ground (``ground_z`` NED down; ``inf`` = none, the default for a bare plant): a unilateral
    constraint. Resting on it (``pz >= ground_z``, not moving up) while the net vertical force
    (gravity, thrust, vertical drag, mid-step) points down, the ground supplies the normal force:
    ``pz = ground_z``, vertical velocity and acceleration are zero, and Coulomb friction
    ``mu N`` holds the vehicle (static: no motion while the horizontal force is below ``mu N``;
    kinetic: sliding decelerates by ``mu N`` and stops without reversing). When the net force
    points up it lifts off and flies. A step that ends below the ground is a plastic touchdown:
    ``pz = ground_z``, downward velocity zeroed. ``on_ground``: resting on the ground now.
    """

    __slots__ = (
        "_cos_max_tilt",
        "_f",
        "_g",
        "_gz",
        "_inv_tau",
        "_k",
        "_max_tilt",
        "_mu",
        "_omf",
        "_rp",
        "_scale",
        "_tm",
        "_tms",
        "_yr",
        "ax",
        "ay",
        "az",
        "dt",
        "linear",
        "p",
        "px",
        "py",
        "pz",
        "qw",
        "qx",
        "qy",
        "qz",
        "vx",
        "vy",
        "vz",
        "wx",
        "wy",
        "wz",
    )

    def __init__(self, params: PlantParams, dt_s: float, linear: bool = False,
                 ground_z: float = math.inf) -> None:
        self.p = params
        self.dt = dt_s
        self.linear = linear
        self.px = self.py = self.pz = 0.0
        self.vx = self.vy = self.vz = 0.0
        self.qw, self.qx, self.qy, self.qz = 1.0, 0.0, 0.0, 0.0
        self.ax = self.ay = self.az = 0.0  # kinematic acceleration at the start of the last step
        self.wx = self.wy = self.wz = 0.0  # body rates applied over the last step
        self._inv_tau = 1.0 / params.att_tau_s
        self._rp = math.radians(params.max_rate_rp_deg_s)
        self._yr = math.radians(params.max_rate_yaw_deg_s)
        self._f = params.thr_mdl_fac
        self._omf = 1.0 - params.thr_mdl_fac
        # specific thrust per unit relative thrust: rel(hover_thrust) balances gravity
        self._tm = params.gravity / relative_thrust(params.hover_thrust, params.thr_mdl_fac)
        self._scale = 1.0
        self._tms = self._tm  # _tm * thrust_scale
        self._gz = float(ground_z)
        self._mu = params.ground_friction
        self._k = params.drag_per_s
        self._g = params.gravity
        self._max_tilt = math.radians(params.max_tilt_deg)
        self._cos_max_tilt = math.cos(self._max_tilt)

    @property
    def thrust_scale(self) -> float:
        """Battery factor on the thrust per unit setpoint (1 = full battery; set by the Simulation)."""
        return self._scale

    @thrust_scale.setter
    def thrust_scale(self, value: float) -> None:
        self._scale = float(value)
        self._tms = self._tm * self._scale

    @property
    def on_ground(self) -> bool:
        """Resting on the ground (contact and touchdown clamp ``pz`` to the ground)."""
        return self.pz >= self._gz

    def set_state(self, pos: tuple[float, float, float], vel: tuple[float, float, float],
                  quat: tuple[float, float, float, float]) -> None:
        """Set position, velocity (NED) and attitude (normalised here)."""
        self.px, self.py, self.pz = (float(v) for v in pos)
        self.vx, self.vy, self.vz = (float(v) for v in vel)
        n = math.sqrt(sum(float(v) * float(v) for v in quat))
        self.qw, self.qx, self.qy, self.qz = (float(v) / n for v in quat)

    def _linear_force(self, q: tuple[float, float, float, float], tm: float) -> tuple[float, float, float]:
        """Specific force plus gravity of the hover linear model at attitude q (yaw-rotated)."""
        g = self._g
        roll, pitch, yaw = quat_to_euler(q)
        fn, fe = -g * pitch, g * roll
        c, s = math.cos(yaw), math.sin(yaw)
        return c * fn - s * fe, s * fn + c * fe, g - tm

    def step(self, sw: float, sx: float, sy: float, sz: float, thrust: float,
             wind_n: float, wind_e: float, wind_d: float, noise: float) -> None:
        """Advance one dt under attitude setpoint (sw..sz), normalised thrust, wind, thrust noise."""
        h = self.dt
        if 1.0 - 2.0 * (sx * sx + sy * sy) < self._cos_max_tilt:  # tilt saturation of the setpoint
            sw, sx, sy, sz = limit_setpoint_tilt((sw, sx, sy, sz), self._max_tilt)
        qw, qx, qy, qz = self.qw, self.qx, self.qy, self.qz
        # attitude follower: body rate from the error quaternion conj(q) * q_sp, saturated
        ew = qw * sw + qx * sx + qy * sy + qz * sz
        c = 2.0 * self._inv_tau if ew >= 0.0 else -2.0 * self._inv_tau
        wx = c * (qw * sx - qx * sw - qy * sz + qz * sy)
        wy = c * (qw * sy + qx * sz - qy * sw - qz * sx)
        wz = c * (qw * sz - qx * sy + qy * sx - qz * sw)
        rp, yr = self._rp, self._yr
        wx = rp if wx > rp else (-rp if wx < -rp else wx)
        wy = rp if wy > rp else (-rp if wy < -rp else wy)
        wz = yr if wz > yr else (-yr if wz < -yr else wz)
        # exact rotation at constant body rate, in two half steps (mid attitude for RK4)
        wn = math.sqrt(wx * wx + wy * wy + wz * wz)
        if wn > 1e-12:
            ang = 0.25 * wn * h
            dw = math.cos(ang)
            s = math.sin(ang) / wn
            dx, dy, dz = wx * s, wy * s, wz * s
        else:
            dw, dx, dy, dz = 1.0, 0.25 * h * wx, 0.25 * h * wy, 0.25 * h * wz
        q, d = (qw, qx, qy, qz), (dw, dx, dy, dz)
        mid = quat_mul(q, d)
        nw, nx, ny, nz = quat_mul(mid, d)
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        nw, nx, ny, nz = nw * inv, nx * inv, ny * inv, nz * inv
        # specific thrust (m/s^2) and the forces f(t) = -tm * body_z + g e3 + k wind at 3 instants
        tm = self._tms * thrust * (self._f * thrust + self._omf) * (1.0 + noise)
        k = self._k
        g = self._g
        if self.linear:
            f0x, f0y, f0z = self._linear_force(q, tm)
            f1x, f1y, f1z = self._linear_force(mid, tm)
            f2x, f2y, f2z = self._linear_force((nw, nx, ny, nz), tm)
        else:
            b0x, b0y, b0z = body_z(q)
            b1x, b1y, b1z = body_z(mid)
            b2x, b2y, b2z = body_z((nw, nx, ny, nz))
            f0x, f0y, f0z = -tm * b0x, -tm * b0y, g - tm * b0z
            f1x, f1y, f1z = -tm * b1x, -tm * b1y, g - tm * b1z
            f2x, f2y, f2z = -tm * b2x, -tm * b2y, g - tm * b2z
        kwx, kwy, kwz = k * wind_n, k * wind_e, k * wind_d
        f0x += kwx
        f0y += kwy
        f0z += kwz
        f1x += kwx
        f1y += kwy
        f1z += kwz
        f2x += kwx
        f2y += kwy
        f2z += kwz
        vx, vy, vz = self.vx, self.vy, self.vz
        if self.pz >= self._gz and vz >= 0.0 and f1z - k * vz >= 0.0:  # resting on the ground
            self._contact(h, f1x - k * vx, f1y - k * vy, f1z - k * vz)
            self.qw, self.qx, self.qy, self.qz = nw, nx, ny, nz
            self.wx, self.wy, self.wz = wx, wy, wz
            return
        # RK4 on p' = v, v' = f(t) - k v
        hh = 0.5 * h
        a1x, a1y, a1z = f0x - k * vx, f0y - k * vy, f0z - k * vz
        v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
        a2x, a2y, a2z = f1x - k * v2x, f1y - k * v2y, f1z - k * v2z
        v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
        a3x, a3y, a3z = f1x - k * v3x, f1y - k * v3y, f1z - k * v3z
        v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
        a4x, a4y, a4z = f2x - k * v4x, f2y - k * v4y, f2z - k * v4z
        h6 = h / 6.0
        self.px += h6 * (vx + 2.0 * (v2x + v3x) + v4x)
        self.py += h6 * (vy + 2.0 * (v2y + v3y) + v4y)
        pz = self.pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z)
        vz1 = vz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
        if pz > self._gz:  # touched down within the step: plastic impact
            pz = self._gz
            if vz1 > 0.0:
                vz1 = 0.0
        self.pz = pz
        self.vx = vx + h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
        self.vy = vy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
        self.vz = vz1
        self.qw, self.qx, self.qy, self.qz = nw, nx, ny, nz
        self.ax, self.ay, self.az = a1x, a1y, a1z
        self.wx, self.wy, self.wz = wx, wy, wz

    def _contact(self, h: float, fx: float, fy: float, fz: float) -> None:
        """One step resting on the ground under net specific force (fx, fy, fz), fz >= 0 (down).

        The ground's normal force cancels fz; Coulomb friction ``mu fz`` opposes the horizontal
        motion (static when at rest and |f_h| <= mu fz; kinetic otherwise, never reversing it).
        """
        fmax = self._mu * fz
        vx, vy = self.vx, self.vy
        speed = math.sqrt(vx * vx + vy * vy)
        if speed < 1e-9:
            fh = math.sqrt(fx * fx + fy * fy)
            if fh <= fmax:
                ax = ay = 0.0
            else:  # the force breaks static friction: slide along it
                ax, ay = fx - fmax * fx / fh, fy - fmax * fy / fh
            nvx, nvy = vx + h * ax, vy + h * ay
        else:
            ax, ay = fx - fmax * vx / speed, fy - fmax * vy / speed
            nvx, nvy = vx + h * ax, vy + h * ay
            if nvx * vx + nvy * vy <= 0.0 and fx * fx + fy * fy <= fmax * fmax:
                nvx = nvy = 0.0  # friction stops it within the step
        self.px += 0.5 * h * (vx + nvx)
        self.py += 0.5 * h * (vy + nvy)
        self.pz = self._gz
        self.vx, self.vy, self.vz = nvx, nvy, 0.0
        self.ax, self.ay, self.az = ax, ay, 0.0


def translational_accel(quat_wxyz: np.ndarray, thrust: np.ndarray, vel_ned: np.ndarray,
                        wind_ned: np.ndarray, params: PlantParams, thrust_scale: float = 1.0) -> np.ndarray:
    """Kinematic acceleration (..., 3) of the nonlinear model in free flight: -T/m body_z + g e3 - k (v - wind).

    Vectorised reference form of ``RigidBodyPlant`` (thrust curve and sag included; no ground).
    """
    bz = body_z(np.asarray(quat_wxyz, float))
    u = np.asarray(thrust, float)
    f = params.thr_mdl_fac
    tm = (params.gravity / relative_thrust(params.hover_thrust, f) * thrust_scale
          * (u * (f * u + 1.0 - f)))[..., None]
    g = np.array([0.0, 0.0, params.gravity])
    return -tm * bz + g - params.drag_per_s * (np.asarray(vel_ned, float) - wind_ned)
