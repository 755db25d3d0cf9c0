"""Randomized vehicles for the accuracy benchmark: plants the observer was never tuned on (issue 19).

``draw(seed)`` turns one seed into one vehicle and its sensors, from a bundled flight (aggressive
dashes, figure-8, waypoint steps, a climbing spiral, a whole mission from the ground) with
everything else drawn: hover thrust 0.15-0.8 and a thrust curve (PX4's THR_MDL_FAC 0-0.7),
battery sag, drag 0.05-1.0 /s, attitude response 0.04-0.3 s, the controller's gains (x0.6-1.6),
tilt and speed limits and its own belief of the hover thrust (+-15 %), yaw (fixed or turning at
up to 30 deg/s), steady wind up to 6 m/s with gusts, thrust noise, and the sensors: raw positions
(0.5 cm to 30 cm of white noise) or EKF-like ones (a slowly wandering error), at 1-50 Hz, with
attitude at 10-100 Hz, thrust at 5-50 Hz or none, latency up to 80 ms, jitter and dropouts. The
same seed is the same vehicle on every machine. Nothing of the observer is told what was drawn.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from sitl_plant.scenario import Scenario, load_scenario
from sitl_plant.sensors import SensorConfig

BASES = ("aggressive", "figure8", "waypoint_steps", "spiral_climb", "mission")
POS_RATES_HZ = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 50.0)
ATT_RATES_HZ = (10.0, 20.0, 50.0, 100.0)
THRUST_RATES_HZ = (0.0, 5.0, 10.0, 25.0, 50.0)  # 0: the link carries no thrust
FAMILY_SEED = 19  # the family's own stream: draw(seed) is rng([FAMILY_SEED, seed])


@dataclass(frozen=True)
class Vehicle:
    """One drawn vehicle: the scenario it flies, the sensors that see it, and what was drawn."""

    seed: int
    scenario: Scenario
    sensors: SensorConfig
    drawn: dict

    @property
    def name(self) -> str:
        return f"random-{self.seed:03d}"

    def describe(self) -> str:
        """One line: what this vehicle is (for the benchmark's table)."""
        d = self.drawn
        pos = (f"raw {100 * d['pos_noise_m']:.1f} cm" if d["position_model"] == "raw"
               else f"EKF-like ({100 * d['ekf_pos_error_m']:.1f} cm wander)")
        thrust = "no thrust" if d["thrust_rate_hz"] == 0 else f"thrust {d['thrust_rate_hz']:g} Hz"
        return (f"{d['base']}, hover {d['hover_thrust']:.2f} (curve {d['thr_mdl_fac']:.2f}), "
                f"drag {d['drag_per_s']:.2f}/s, gains x{d['gain_scale']:.2f}, tilt {d['tilt_max_deg']:.0f} deg, "
                f"wind {d['wind_mps']:.1f} m/s, yaw rate {d['yaw_rate_deg_s']:.0f} deg/s; {pos} at "
                f"{d['pos_rate_hz']:g} Hz, att {d['att_rate_hz']:g} Hz, {thrust}, "
                f"latency {1000 * d['latency_s']:.0f} ms")


def draw(seed: int) -> Vehicle:
    """The vehicle of ``seed`` (module docstring)."""
    rng = np.random.default_rng([FAMILY_SEED, seed])

    def logu(lo: float, hi: float) -> float:
        return float(np.exp(rng.uniform(math.log(lo), math.log(hi))))

    base = load_scenario(BASES[int(rng.integers(len(BASES)))])
    hover = float(rng.uniform(0.15, 0.8))
    plant = dataclasses.replace(
        base.plant, hover_thrust=hover, drag_per_s=logu(0.05, 1.0), att_tau_s=float(rng.uniform(0.04, 0.3)),
        thr_mdl_fac=float(rng.uniform(0.0, 0.7)), thrust_sag_per_min=float(rng.uniform(0.0, 0.04)))
    g = float(rng.uniform(0.6, 1.6))
    c = base.controller
    # at most the tilt its thrust can hold level (hover / cos(tilt) <= 0.95), and at most 50 deg
    tilt = min(float(rng.uniform(25.0, 50.0)), math.degrees(math.acos(min(hover / 0.95, 1.0))))
    controller = dataclasses.replace(
        c, pos_p_xy=c.pos_p_xy * g, vel_p_xy=c.vel_p_xy * g, vel_i_xy=c.vel_i_xy * g, vel_p_z=c.vel_p_z * g,
        vel_i_z=c.vel_i_z * g, tilt_max_deg=tilt, vel_max_xy=float(rng.uniform(3.0, 12.0)),
        hover_thrust=float(np.clip(hover * rng.uniform(0.85, 1.15), 0.1, 0.9)))
    wind, heading = float(rng.uniform(0.0, 6.0)), float(rng.uniform(0.0, 2.0 * math.pi))
    dist = dataclasses.replace(
        base.disturbances, wind_mean_ned=(wind * math.cos(heading), wind * math.sin(heading), 0.0),
        gust_std_mps=float(rng.uniform(0.0, 1.5)), thrust_noise=float(rng.uniform(0.0, 0.03)))
    yaw_rate = float(rng.uniform(-30.0, 30.0)) if rng.random() < 0.5 else 0.0
    program = dataclasses.replace(base.program, yaw_deg=float(rng.uniform(0.0, 360.0)), yaw_rate_deg_s=yaw_rate)
    ekf = rng.random() < 0.4
    pos_rate = float(rng.choice(POS_RATES_HZ))
    att_rate = float(max(rng.choice(ATT_RATES_HZ), pos_rate))
    sensors = dataclasses.replace(
        base.sensors, position_model="ekf" if ekf else "raw",
        pos_noise_m=logu(0.0005, 0.005) if ekf else logu(0.005, 0.3), pos_rate_hz=pos_rate, att_rate_hz=att_rate,
        att_noise_rad=logu(0.001, 0.02), thrust_rate_hz=float(rng.choice(THRUST_RATES_HZ)),
        latency_s=float(rng.uniform(0.0, 0.08)), jitter_frac=float(rng.uniform(0.0, 0.3)),
        dropout_prob=float(rng.uniform(0.0, 0.05)), ekf_lag_s=float(rng.uniform(0.0, 0.1)),
        ekf_pos_error_m=logu(0.005, 0.1))
    scenario = dataclasses.replace(base, name=f"random-{seed:03d}", plant=plant, controller=controller,
                                   disturbances=dist, program=program, sensors=sensors,
                                   description=f"randomized vehicle {seed} on {base.name}")
    drawn = {"base": base.name, "hover_thrust": hover, "thr_mdl_fac": plant.thr_mdl_fac, "drag_per_s": plant.drag_per_s,
             "att_tau_s": plant.att_tau_s, "sag_per_min": plant.thrust_sag_per_min, "gain_scale": g,
             "tilt_max_deg": tilt, "vel_max_xy": controller.vel_max_xy, "controller_hover": controller.hover_thrust,
             "wind_mps": wind, "gust_std_mps": dist.gust_std_mps, "yaw_rate_deg_s": yaw_rate,
             "position_model": sensors.position_model, "pos_noise_m": sensors.pos_noise_m,
             "ekf_pos_error_m": sensors.ekf_pos_error_m, "pos_rate_hz": pos_rate, "att_rate_hz": att_rate,
             "thrust_rate_hz": sensors.thrust_rate_hz, "latency_s": sensors.latency_s,
             "dropout": sensors.dropout_prob}
    return Vehicle(seed, scenario, sensors, drawn)
