"""The flight observer at three edges of the flight that the real logs showed (issue 11): a
lift-off inside one interval of a low-rate link, a vehicle that sits armed with no thrust and no
land detector on the link, and the first sample of a manoeuvre that the model predicts but the
gate calls an outlier."""

from __future__ import annotations

import numpy as np

from pi_tools.bench.accuracy import CASES, prepare
from service.observer import layout as L
from service.observer.flight import FlightObserver
from sitl_plant.scenario import load_scenario

CASE = {c.name: c for c in CASES}


def _rows(t, pos, landed, armed):
    rows = np.zeros((len(t), L.POS_COLS))
    rows[:, L.P_T], rows[:, L.P_POS:L.P_POS + 3] = t, pos
    rows[:, L.P_LANDED], rows[:, L.P_ARMED] = landed, armed
    return rows


def _attitude(t_pos, quat, rate_hz=10.0):
    """Attitude rows at ``rate_hz`` over the positions' span, all with ``quat``, and their CSR pointer."""
    ta = np.arange(t_pos[0] - 0.05, t_pos[-1] + 1e-9, 1.0 / rate_hz)
    ins = np.zeros((len(ta), L.IN_COLS))
    ins[:, L.I_T], ins[:, L.I_KIND], ins[:, L.I_VAL:L.I_VAL + 4] = ta, L.KIND_ATTITUDE, quat
    ptr = np.concatenate([[0], np.searchsorted(ta, t_pos, side="right")]).astype(np.int64)
    return ins, ptr


def test_a_lift_off_inside_one_interval_is_taken_from_rest():
    """At 2 Hz, on the ground 20 s (the detector says airborne for the last 2), then 0.35 m up at
    the next sample, climbing from rest at 2.8 m/s^2: the vehicle is now at 2 x 0.35 / 0.5 = 1.4 m/s,
    not the 0.7 m/s of the interval's mean that a filter still holding it at rest settles for."""
    rng = np.random.default_rng(3)
    h, a = 0.5, 2.8
    t = np.arange(0.0, 25.0, h)
    k_up = int(np.searchsorted(t, 20.0))
    tau = t[k_up:] - t[k_up - 1]  # time since the vehicle left the ground
    z = np.zeros(len(t))
    z[k_up:] = -0.5 * a * np.minimum(tau, 1.0) ** 2 - a * np.maximum(tau - 1.0, 0.0)  # then 2.8 m/s steady
    vz_true = np.zeros(len(t))
    vz_true[k_up:] = -a * np.minimum(tau, 1.0)
    pos = np.stack([np.zeros(len(t)), np.zeros(len(t)), z], axis=1) + rng.normal(0.0, 0.002, (len(t), 3))
    landed = np.where(t < 18.0, 1.0, 0.0)
    rows = _rows(t, pos, landed, 1.0)
    ins, ptr = _attitude(t, [1.0, 0.0, 0.0, 0.0])
    obs = FlightObserver()
    out = obs.run(rows, ins, ptr)[0]
    assert obs.counters.liftoffs == 1
    vz = out[:, L.O_VEL + 2]
    assert abs(vz[k_up] - vz_true[k_up]) < 0.25, (vz[k_up], vz_true[k_up])
    assert np.abs(vz[:k_up - 1]).max() < 0.05  # and nothing moved before


def test_sitting_armed_without_thrust_or_detector_learns_nothing():
    """A vehicle sitting still on a slope (10 deg of roll), armed, with no land detector and no
    thrust on the link (an ArduPilot telemetry radio): the model predicts g tan(10 deg) = 1.7 m/s^2
    sideways that the ground holds back. Nothing says it is on the ground, but at rest without
    thrust nothing is learned: the weights stay at their prior, the velocity near zero."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 60.0, 0.25)
    pos = np.array([5.0, -3.0, -0.2]) + rng.normal(0.0, 0.003, (len(t), 3))
    rows = _rows(t, pos, -1.0, 1.0)
    roll = np.radians(10.0)
    ins, ptr = _attitude(t, [np.cos(roll / 2), np.sin(roll / 2), 0.0, 0.0])
    obs = FlightObserver()
    W0 = obs.W.copy()
    out, flags, W = obs.run(rows, ins, ptr)
    assert (out[:, L.O_PHASE] == L.PHASE_AIR).all()  # (nothing says ground)
    assert not flags[:, L.F_ADAPTING].any()
    assert np.array_equal(W[-1], W0[0])
    assert np.abs(out[20:, L.O_VEL:L.O_VEL + 3]).max() < 0.1


def test_the_first_sample_of_a_predicted_manoeuvre_keeps_the_models_acceleration():
    """`aggressive` on the ArduPilot-like 2 Hz link: after 20 s of hover the vehicle dashes off at
    6 m/s^2. The model predicts the dash from the attitude to 0.1 m, yet after the hover that is
    past the gate, and the estimate reported for the outlier keeps the model's acceleration: it is
    not the interval's mean velocity (1.8 m/s behind, as it was reported before)."""
    s = prepare(load_scenario("aggressive"), [3], CASE["ardupilot-2hz"])
    out, flags, _ = FlightObserver().run(*s.events[0])
    t = s.t[0] - s.t[0][0]
    err = np.linalg.norm(out[:, L.O_VEL:L.O_VEL + 3] - s.vel_true[0], axis=1)
    dash = (t >= 24.0) & (t <= 27.0)
    assert flags[dash, L.F_REJECTED:L.F_REJECTED + 3].any()  # (the gate did call one an outlier)
    assert err[dash].max() < 0.6, err[dash].round(2)


def test_constant_velocity_never_takes_a_whole_axis_in_the_air():
    """A long quiet hover makes constant velocity the better model on every axis, but the physics
    model keeps at least 1/(1 + e^4.5) = 1.1 % (ODDS_FLOOR): the first manoeuvre after the hover
    must not wait for the evidence to climb back from nothing (docs/observer.md, section 4)."""
    s = prepare(load_scenario("quiet_hover"), [0], CASE["noise-0.05"], 40.0)
    out = FlightObserver().run(*s.events[0])[0]
    air = out[:, L.O_PHASE] == L.PHASE_AIR
    phys = out[air, L.O_PHYS:L.O_PHYS + 3]
    assert phys.min() >= 1.0 / (1.0 + np.exp(4.5)) - 1e-12, phys.min()
    assert np.median(phys[len(phys) // 2:], axis=0).max() < 0.1  # (and the hover is constant velocity's)
