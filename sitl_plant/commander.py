"""PX4's commander, navigator, takeoff handling and land detector, as far as the plant needs them.

``Commander.update`` runs at the position-controller rate. It turns the scenario's program into
setpoints, runs the ``PositionController`` and applies what PX4 does around the ground:

- Arming: a ``mission`` starts disarmed (thrust 0, level), arms at ``arm_at_s``, idles the
  motors for ``spoolup_s`` (MPC_SPOOLUP_TIME, thrust 0), then ramps the upward speed limit over
  ``takeoff_ramp_s`` (MPC_TKO_RAMP_T) from ``-g / vel_p_z`` (the speed demand that gives zero
  thrust) to ``takeoff_speed_mps`` with the minimum thrust at 0, as PX4's TakeoffHandling does.
  The thrust rises through the ramp while the vehicle still sits on the ground; it lifts off
  when the thrust exceeds its weight. Other programs start armed and flying.
- Land detector (PX4 MulticopterLandDetector, simplified): three stages, each needing its
  condition to hold for ``trig_time_s / 3`` (false at once when it fails):
  ground contact = thrust <= thr_min + ``low_thrust_frac`` (hover - thr_min), a commanded
  descent (trajectory vz > ``descend_vz_mps``) unless already maybe-landed/landed,
  |vz| <= ``z_vel_max_mps`` (x2.5 once maybe-landed) and |v_xy| <= ``xy_vel_max_mps``;
  maybe landed = ground contact and thrust <= thr_min + ``min_thrust_frac`` (hover - thr_min);
  landed = maybe landed. Disarmed: landed. On takeoff the detector says "airborne" as soon as
  the ramped thrust passes the minimal-thrust level, i.e. 0.5-3 s before the vehicle is 0.3 m
  up (its *lead*); on landing it says "landed" ``trig_time_s`` plus the time the thrust takes
  to fall below the low-thrust level after touchdown (its *lag*).
- Landing: descend at ``land_speed_mps`` (vertical velocity control); on ground contact while
  flying PX4 idles the thrust at MPC_THR_MIN and resets the integrators; once landed the
  thrust is 0, and ``disarm_after_s`` (COM_DISARM_LAND) later the vehicle disarms.
- Battery sag: the plant's thrust per unit setpoint falls by ``thrust_sag_per_min`` per minute
  armed; the controller's integrator makes up for it, so the hover setpoint creeps up. A changed
  airframe (``thrust_step_at_s``, ``thrust_step_factor``) multiplies it from then on.

The detector's velocities are the true ones (PX4 uses EKF2's); rotation checks are left out.
Programs other than ``mission`` start armed in the air and feed no descent velocity forward, so
the detector keeps saying "in air" for them (they never land). Pure: plain floats, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .control import Command, ControllerParams, G, PositionController, ProgramConfig, Setpoint, SetpointProgram
from .dynamics import PlantParams, RigidBodyPlant, relative_thrust

# MAV_LANDED_STATE (EXTENDED_SYS_STATE.landed_state)
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4

# Phases of the commander (``Commander.phase``)
DISARMED, SPOOLUP, RAMP, CLIMB, LEGS, HOVER, LAND, LANDED, DONE, FLIGHT = range(10)
PHASE_NAMES = ("disarmed", "spoolup", "ramp", "climb", "legs", "hover", "land", "landed", "done", "flight")
_NOT_TAKEN_OFF = (DISARMED, SPOOLUP, LANDED, DONE)
# MAV_LANDED_STATE of each phase while the detector does not say "landed"
_PHASE_STATE = (LANDED_IN_AIR, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_TAKEOFF, LANDED_IN_AIR, LANDED_IN_AIR,
                LANDED_LANDING, LANDED_IN_AIR, LANDED_IN_AIR, LANDED_IN_AIR)

TAKEOFF_ACCEPT_M = 0.5  # the takeoff altitude counts as reached within this (PX4 NAV_MC_ALT_RAD ~0.8)


@dataclass(frozen=True)
class LandDetectorParams:
    """PX4's multicopter land detector (LNDMC_*) and auto-disarm (COM_DISARM_LAND)."""

    trig_time_s: float = 1.0  # LNDMC_TRIG_TIME: ground contact -> maybe landed -> landed, a third each
    # ground contact below thr_min + frac (hover - thr_min); PX4: 0.6 with a valid hover-thrust estimate, 0.3 without
    low_thrust_frac: float = 0.6
    min_thrust_frac: float = 0.1  # maybe landed below thr_min + frac (hover - thr_min); above it: airborne
    z_vel_max_mps: float = 0.25  # LNDMC_Z_VEL_MAX (x2.5 once maybe landed)
    xy_vel_max_mps: float = 1.5  # LNDMC_XY_VEL_MAX
    descend_vz_mps: float = 0.3  # "in descend": the trajectory's downward velocity exceeds this
    disarm_after_s: float = 2.0  # COM_DISARM_LAND: disarm this long after landing (< 0: never)


def hover_setpoint(plant: PlantParams, thrust_scale: float) -> float:
    """The normalised thrust that balances gravity at a battery factor ``thrust_scale``."""
    f = plant.thr_mdl_fac
    c = relative_thrust(plant.hover_thrust, f) / thrust_scale
    if f <= 0.0:
        return c
    b = 1.0 - f
    return (-b + math.sqrt(b * b + 4.0 * f * c)) / (2.0 * f)


def _trapezoid(d: float, v: float, a: float) -> tuple[float, float, float, float]:
    """(accel time, cruise time, total time, peak speed) of a rest-to-rest move of length d."""
    if d * a >= v * v:
        ta = v / a
        tc = (d - v * v / a) / v
        return ta, tc, 2.0 * ta + tc, v
    ta = math.sqrt(d / a)
    return ta, 0.0, 2.0 * ta, a * ta


class _Legs:
    """Straight legs with trapezoidal speed, overlapped over the decel of blended corners.

    Position = start + sum_i D_i s_i(t - t_i)/d_i with s_i each leg's rest-to-rest profile;
    velocity and acceleration are its exact derivatives (the controller's feed-forward).
    """

    def __init__(self, start: tuple[float, float, float], points: list[tuple[float, float, float]],
                 t0: float, speed: float, accel: float, dwell: float) -> None:
        self.start = start
        self.legs: list[tuple[float, float, float, float, float, float, float, float, float]] = []
        t, prev = t0, start
        for p in points:
            dx, dy, dz = p[0] - prev[0], p[1] - prev[1], p[2] - prev[2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            if d < 1e-6:
                t += dwell
                continue
            ta, tc, tt, vp = _trapezoid(d, speed, accel)
            self.legs.append((t, ta, tc, tt, vp, accel, dx / d, dy / d, dz / d))
            t += tt + dwell if dwell > 0.0 else tt - ta
            prev = p
        self.end_point = prev
        self.t_end = max((leg[0] + leg[3] for leg in self.legs), default=t0)
        self._first = 0  # legs before this one are complete
        self._base = start

    def __call__(self, t: float) -> tuple[float, float, float, float, float, float, float, float, float]:
        """(pos n, e, d, vel n, e, d, acc n, e, d) at time t."""
        legs = self.legs
        # fold legs finished before t into the base position
        while self._first < len(legs) and t >= legs[self._first][0] + legs[self._first][3]:
            t0, ta, tc, tt, vp, a, ux, uy, uz = legs[self._first]
            d = vp * (ta + tc)
            bx, by, bz = self._base
            self._base = (bx + d * ux, by + d * uy, bz + d * uz)
            self._first += 1
        px, py, pz = self._base
        vx = vy = vz = ax = ay = az = 0.0
        for i in range(self._first, len(legs)):
            t0, ta, tc, tt, vp, a, ux, uy, uz = legs[i]
            tau = t - t0
            if tau <= 0.0:
                break
            if tau < ta:
                s, sd, sdd = 0.5 * a * tau * tau, a * tau, a
            elif tau < ta + tc:
                s, sd, sdd = 0.5 * vp * ta + vp * (tau - ta), vp, 0.0
            else:
                r = tt - tau
                s, sd, sdd = vp * (ta + tc) - 0.5 * a * r * r, a * r, -a
            px += s * ux
            py += s * uy
            pz += s * uz
            vx += sd * ux
            vy += sd * uy
            vz += sd * uz
            ax += sdd * ux
            ay += sdd * uy
            az += sdd * uz
        return (px, py, pz, vx, vy, vz, ax, ay, az)


class Commander:
    """Arming, takeoff, mission legs, landing, land detector and battery sag (see module doc).

    ``update(t, plant)`` returns the controller command for the next control period and leaves
    ``sp`` (the setpoint), ``armed``, ``landed`` (the detector's output), ``landed_state``
    (MAV_LANDED_STATE), ``phase`` and ``hover_thrust_true`` (the setpoint that balances gravity
    now: thrust curve and sag) on the object.
    """

    def __init__(self, program: ProgramConfig, ctrl_params: ControllerParams, plant_params: PlantParams,
                 detector: LandDetectorParams, controller: PositionController, dt_s: float) -> None:
        self.cfg = program
        self.cp = ctrl_params
        self.pp = plant_params
        self.det = detector
        self.ctrl = controller
        self.dt = dt_s
        self.program = SetpointProgram(program)
        self.mission = program.kind == "mission"
        thr_min, hov = ctrl_params.thr_min, ctrl_params.hover_thrust
        self._low = thr_min + detector.low_thrust_frac * (hov - thr_min)
        self._minthr = thr_min + detector.min_thrust_frac * (hov - thr_min)
        self._t3 = detector.trig_time_s / 3.0 - 1e-9
        self._sag = plant_params.thrust_sag_per_min / 60.0
        self.t_armed = 0.0
        self.hover_thrust_true = hover_setpoint(plant_params, 1.0)
        x0, y0, z0 = program.start_ned
        self._start = (x0, y0, z0)
        self._z_tko = z0 - program.takeoff_alt_m
        self._v_init = G / ctrl_params.vel_p_z  # PX4: the speed demand of zero thrust
        self._legs: _Legs | None = None
        self._t_phase = 0.0
        self._t_landed = 0.0
        self._hold = self._start
        if self.mission:
            self.phase, self.armed, self.flew = DISARMED, False, False
            self.gc = self.ml = self.landed = True
            self._gc_t = self._ml_t = self._ld_t = detector.trig_time_s
        else:
            self.phase, self.armed, self.flew = FLIGHT, True, True
            self.gc = self.ml = self.landed = False
            self._gc_t = self._ml_t = self._ld_t = 0.0
        self.landed_state = LANDED_ON_GROUND if self.landed else LANDED_IN_AIR
        self.sp: Setpoint = self.program(0.0)

    # -- setpoints -------------------------------------------------------------------------
    def _mission_setpoint(self, t: float, pz: float) -> Setpoint:
        c, ctrl = self.cfg, self.ctrl
        yaw = math.radians(c.yaw_deg)
        ph = self.phase
        if ph == DISARMED and not self.flew and t >= c.arm_at_s - 1e-9:
            self.armed, ph, self._t_phase = True, SPOOLUP, t
        if ph == SPOOLUP and t - self._t_phase >= self.cp.spoolup_s - 1e-9:
            ph, self._t_phase = RAMP, t
            ctrl.thr_min = 0.0
        if ph == RAMP:
            prog = (t - self._t_phase) / self.cp.takeoff_ramp_s if self.cp.takeoff_ramp_s > 0 else 1.0
            if prog >= 1.0:
                ph = CLIMB
                ctrl.thr_min = self.cp.thr_min
                ctrl.vel_max_up = self.cp.takeoff_speed_mps
            else:
                ctrl.vel_max_up = -self._v_init + prog * (self.cp.takeoff_speed_mps + self._v_init)
        if ph == CLIMB and abs(pz - self._z_tko) < TAKEOFF_ACCEPT_M:
            ph = LEGS
            ctrl.vel_max_up = self.cp.vel_max_up
            x0, y0, z0 = self._start
            pts = [(x0 + w[0], y0 + w[1], z0 + w[2]) for w in c.waypoints_ned]
            self._legs = _Legs((x0, y0, self._z_tko), pts, t, c.cruise_speed_mps, c.accel_mps2, c.dwell_s)
        if ph == LEGS:
            legs = self._legs
            assert legs is not None  # set on entering LEGS
            if t >= legs.t_end:
                ph, self._t_phase = HOVER, t
                self._hold = legs.end_point
            else:
                self.phase = ph
                return (*legs(t), yaw)
        if ph == HOVER and t - self._t_phase >= c.hover_s - 1e-9:
            ph = LAND
        self.phase = ph
        if ph in (DISARMED, SPOOLUP, RAMP, CLIMB):
            x0, y0, _ = self._start
            return (x0, y0, self._z_tko, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, yaw)
        hx, hy, hz = self._hold
        if ph == HOVER:
            return (hx, hy, hz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, yaw)
        if ph == LAND:  # vertical velocity control (PX4 logs a NaN position setpoint then)
            return (hx, hy, math.nan, 0.0, 0.0, self.cp.land_speed_mps, 0.0, 0.0, 0.0, yaw)
        return (hx, hy, self._start[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, yaw)  # landed / done

    # -- one control period ----------------------------------------------------------------
    def update(self, t: float, pl: RigidBodyPlant) -> Command:
        """Command for the control period starting at ``t`` from the plant's state."""
        sp = self._mission_setpoint(t, pl.pz) if self.mission else self.program(t)
        self.sp = sp
        cmd = self.ctrl.update(sp, pl.px, pl.py, pl.pz, pl.vx, pl.vy, pl.vz, pl.ax, pl.ay, pl.az)
        if not self.armed or self.phase in _NOT_TAKEN_OFF:
            # not taken off: idle, no corrections (PX4: thrust 0, integrators reset, level)
            self.ctrl.reset()
            half = 0.5 * sp[9]
            cmd = (math.cos(half), 0.0, 0.0, math.sin(half), 0.0, 0.0, 0.0, 0.0)
        elif self.gc and self.phase != RAMP:
            # flying but ground contact: PX4 idles at MPC_THR_MIN, level, integrators reset
            self.ctrl.reset()
            half = 0.5 * sp[9]
            cmd = (math.cos(half), 0.0, 0.0, math.sin(half), self.cp.thr_min, cmd[5], cmd[6], cmd[7])
        if cmd[4] <= self._low or self.gc or self.ml or self.landed or not self.armed:
            self._detect(t, cmd[4], sp[5], pl)  # else the common in-flight case: every stage stays false
        self.landed_state = LANDED_ON_GROUND if self.landed else _PHASE_STATE[self.phase]
        if self.armed:
            self.t_armed += self.dt
            step = self.pp.thrust_step_factor if 0.0 <= self.pp.thrust_step_at_s <= t else 1.0
            if self._sag or step != 1.0:
                scale = max(1.0 - self._sag * self.t_armed, 0.5) * step
                pl.thrust_scale = scale
                self.hover_thrust_true = hover_setpoint(self.pp, scale)
        return cmd

    def _detect(self, t: float, thr: float, ffvz: float, pl: RigidBodyPlant) -> None:
        """Advance the land detector one period with the thrust just commanded (PX4's stages
        read the previous period's states)."""
        dt, t3, det = self.dt, self._t3, self.det
        if not self.armed:
            self.gc = self.ml = self.landed = True
            self._gc_t = self._ml_t = self._ld_t = det.trig_time_s
        else:
            vthr = det.z_vel_max_mps * (2.5 if self.ml else 1.0)
            c = (thr <= self._low and (ffvz > det.descend_vz_mps or self.ml or self.landed)
                 and abs(pl.vz) <= vthr and pl.vx * pl.vx + pl.vy * pl.vy <= det.xy_vel_max_mps ** 2)
            self._gc_t = self._gc_t + dt if c else 0.0
            gc_prev = self.gc
            self.gc = c and self._gc_t >= t3
            c = thr <= self._minthr and gc_prev
            self._ml_t = self._ml_t + dt if c else 0.0
            ml_prev = self.ml
            self.ml = c and self._ml_t >= t3
            c = ml_prev
            self._ld_t = self._ld_t + dt if c else 0.0
            self.landed = c and self._ld_t >= t3
        if not self.landed:
            if self.armed:
                self.flew = True
        elif self.flew and self.armed:
            if self.phase != LANDED:
                self.phase, self._t_landed = LANDED, t
            elif 0.0 <= det.disarm_after_s <= t - self._t_landed + 1e-9:
                self.armed, self.phase = False, DONE
