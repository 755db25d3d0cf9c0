"""The flight observer on the plant's new cases (issue 11): the mission's ground phases and
lift-off, the self-tuned position noise in both sensor models, and a run of bad positions on a
2 Hz link."""

from __future__ import annotations

import numpy as np
import pytest

from pi_tools.bench.accuracy import CASES, prepare
from service.observer import layout as L
from service.observer.flight import FlightObserver
from sitl_plant.scenario import load_scenario

CASE = {c.name: c for c in CASES}


def _run(scenario: str, case: str, seed: int = 0, duration_s: float | None = None):
    s = prepare(load_scenario(scenario), [seed], CASE[case], duration_s)
    obs = FlightObserver()
    out, flags, W = obs.run(*s.events[0])
    return s, out, flags, W, obs


@pytest.mark.parametrize("case", ["noise-0.05", "px4-10hz-ekf", "ardupilot-2hz"])
def test_mission_no_adaptation_on_the_ground_and_no_transient_at_liftoff(case):
    s, out, flags, W, obs = _run("mission", case)
    t, err = s.t[0], np.linalg.norm(out[:, L.O_VEL:L.O_VEL + 3] - s.vel_true[0], axis=1)
    ground = out[:, L.O_PHASE] == L.PHASE_GROUND
    assert obs.counters.liftoffs == 1 and obs.counters.touchdowns == 1
    assert not flags[ground, L.F_ADAPTING].any()
    for a, b in _runs(ground):  # the weights at the end of each ground phase are those at its start
        assert np.array_equal(W[a], W[b - 1])
    on = s.on_ground[0]
    rows = s.events[0][0]
    said = ground & on & ((rows[:, L.P_LANDED] == 1) | (rows[:, L.P_ARMED] == 0))  # the autopilot says landed
    assert said.sum() > 40 and np.abs(out[said, L.O_VEL:L.O_VEL + 3]).max() < 0.1  # the velocity held near zero
    t_lift = t[np.argmax(~on)]  # the true lift-off
    near = np.abs(t - t_lift) <= 5.0
    assert err[near].max() < 1.0, err[near].max()  # (issue 11: under 1 m/s within 5 s of the lift-off)


def _runs(mask):
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


@pytest.mark.parametrize("scenario,case,true_m", [("figure8", "noise-0.05", 0.05), ("mission", "noise-0.2", 0.2),
                                                  ("hover_gusts", "px4-10hz-ekf", 0.0015),
                                                  ("mission", "px4-10hz-ekf", 0.0015)])
def test_self_tuned_position_noise_is_the_plants(scenario, case, true_m):
    s, out, *_ = _run(scenario, case)
    est = np.median(out[s.t[0] > 30.0, L.O_NOISE:L.O_NOISE + 3], axis=0)
    assert np.all(np.abs(est / true_m - 1.0) < 0.30), (est, true_m)


def test_a_run_of_bad_positions_at_2hz_stays_bounded():
    """Four positions in a row far off (a bad fix, 2 s at 2 Hz) in the middle of figure8 on the
    ArduPilot-like link: nothing is integrated through the model for seconds, the estimate stays
    bounded meanwhile and is back within two samples of their end."""
    s = prepare(load_scenario("figure8"), [0], CASE["ardupilot-2hz"], 90.0)
    rows, ins, ptr = (a.copy() for a in s.events[0])
    k0 = int(np.searchsorted(s.t[0], 60.0))
    bad = np.arange(k0, k0 + 4)
    rows[bad, L.P_POS] += np.array([40.0, -25.0, 60.0, 35.0])
    clean_out, *_ = FlightObserver().run(*s.events[0])
    out, flags, W, = FlightObserver().run(rows, ins, ptr)[:3]
    err = np.linalg.norm(out[:, L.O_VEL:L.O_VEL + 3] - s.vel_true[0], axis=1)
    clean = np.linalg.norm(clean_out[:, L.O_VEL:L.O_VEL + 3] - s.vel_true[0], axis=1)
    assert flags[bad, L.F_REJECTED:L.F_REJECTED + 3].any(axis=1).all()
    assert err[bad].max() < 2.0, err[bad]
    assert err[k0 + 6:k0 + 40].max() < max(2.0 * clean[k0 + 6:k0 + 40].max(), 0.3), err[k0 + 4:k0 + 12]
    assert np.isfinite(W).all()


def test_a_reset_among_the_first_positions_is_no_noise():
    """PX4 SIH's EKF2 resets its position by 68 m on the ground just as the attitude starts: the
    observer's first positions are before the reset. A jump among the first second differences is
    left out of the noise estimate (a running mean took it for 2.7 m of noise, which still read 1 m
    on the first fast leg 20 s later: there the physics model ran to 29 m/s with the vehicle at 9)."""
    s = prepare(load_scenario("figure8"), [0], CASE["px4-10hz-ekf"], 60.0)
    rows, ins, ptr = (a.copy() for a in s.events[0])
    rows[:2, L.P_POS:L.P_POS + 2] += np.array([-8.0, 68.0])
    clean, *_ = FlightObserver().run(*s.events[0])
    out, *_ = FlightObserver().run(rows, ins, ptr)
    late = s.t[0] > 10.0
    est = np.median(out[late, L.O_NOISE:L.O_NOISE + 3], axis=0)
    assert np.all(est < 3 * 0.0015), est
    err = lambda o: np.sqrt(np.mean(np.sum((o[late, L.O_VEL:L.O_VEL + 3] - s.vel_true[0][late]) ** 2, axis=1)))
    assert err(out) < 1.1 * err(clean) + 0.005, (err(out), err(clean))


@pytest.mark.parametrize("claim", ["landed", "disarmed"])
def test_one_glitched_on_the_ground_sample_in_flight_changes_nothing(claim):
    """A single position row saying landed (or disarmed) mid-flight at speed, as a land detector's
    glitch or a link's stale state would: the track is moving far faster than any touchdown, so the
    claim is counted and ignored, and every estimate is the clean run's. (Before, that one row took
    the observer to the ground and held it there through level flight: RMSE 0.33 m/s over 10 s.)"""
    s = prepare(load_scenario("figure8"), [0], CASE["noise-0.05"], 60.0)
    rows, ins, ptr = (a.copy() for a in s.events[0])
    speed = np.linalg.norm(s.vel_true[0], axis=1)
    k = int(np.flatnonzero((s.t[0] > 30.0) & (speed > 3.0))[0])
    rows[k, L.P_LANDED if claim == "landed" else L.P_ARMED] = 1.0 if claim == "landed" else 0.0
    clean, *_ = FlightObserver().run(*s.events[0])
    obs = FlightObserver()
    out, *_ = obs.run(rows, ins, ptr)
    assert obs.counters.ground_denied == 1 and obs.counters.touchdowns == 0
    assert np.array_equal(out, clean)


def test_a_glitch_taken_at_rest_is_undone_by_level_flight():
    """A claim the observer cannot tell from a touchdown (the vehicle slow, as in a hover) takes it to
    the ground; when it then flies off level (no climb to see), its horizontal speed is the
    lift-off evidence: it is in the air again within a second of moving at V_FLY_XY."""
    from service.observer._flight_kernel import V_FLY_XY

    s = prepare(load_scenario("waypoint_steps"), [0], CASE["noise-0.05"], None)
    rows, ins, ptr = (a.copy() for a in s.events[0])
    t, v = s.t[0], s.vel_true[0]
    clean, *_ = FlightObserver().run(*s.events[0])
    air = clean[:, L.O_PHASE] == L.PHASE_AIR
    t_air = t[np.argmax(air)]
    speed = np.linalg.norm(v, axis=1)
    slow = np.flatnonzero(air & (t > t_air + 5.0) & (speed < 0.5))  # a hover at a waypoint
    assert len(slow), "the flight has no hover to glitch in"
    k = int(slow[0])
    rows[k, L.P_LANDED] = 1.0
    obs = FlightObserver()
    out, *_ = obs.run(rows, ins, ptr)
    assert obs.counters.touchdowns == 1 and obs.counters.liftoffs >= 1
    fast = int(np.flatnonzero((t > t[k]) & (np.linalg.norm(v[:, :2], axis=1) > V_FLY_XY))[0])
    back = int(np.flatnonzero((t > t[k]) & (out[:, L.O_PHASE] == L.PHASE_AIR))[0])
    assert t[back] - t[fast] < 1.0, (t[k], t[fast], t[back])
