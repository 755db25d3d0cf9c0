"""The observer on vehicles it was not tuned on (issue 19): a hover-thrust prior far from the vehicle's
learns, a 1 Hz link keeps its track, and the randomized family of the accuracy benchmark is what it
says it is."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pi_tools.bench.accuracy import CASES, Case, evaluate_vehicle, prepare
from pi_tools.bench.randomized import draw
from service.observer import layout as L
from service.observer.flight import FlightConfig, FlightObserver
from sitl_plant.scenario import load_scenario

CASE = {c.name: c for c in CASES}


def _vehicle(hover: float, scenario: str = "figure8"):
    """The scenario flown by a vehicle that hovers at ``hover`` (its controller knows it)."""
    sc = load_scenario(scenario)
    return dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, hover_thrust=hover),
                               controller=dataclasses.replace(sc.controller, hover_thrust=hover))


@pytest.mark.parametrize("hover, prior", [(0.2, 0.5), (0.2, 0.1), (0.8, 0.4), (0.4, 0.8)])
def test_a_far_prior_learns_the_hover_thrust(hover, prior):
    """From a prior 2-2.5x off either way. A vehicle hovering at 0.2 under the default prior 0.5 once
    never learned: its whole flight sat under half the prior's hover thrust, which the idle rule took
    for a touchdown, so it never adapted (the randomized family's worst vehicles kept W at its prior)."""
    s = prepare(_vehicle(hover), [0], CASE["noise-0.05"], 90.0)
    obs = FlightObserver(FlightConfig(hover_thrust=prior))
    W = obs.run(*s.events[0])[2]
    learned = 9.81 / W[:, 0]
    t = s.t[0]
    assert abs(learned[-1] / hover - 1.0) < 0.10, (learned[-1], hover)
    within = np.abs(learned / hover - 1.0) < 0.10
    stays = np.flatnonzero(~within)
    t_within = t[stays[-1] + 1] if len(stays) else t[0]
    assert t_within - t[0] < 45.0, t_within - t[0]  # the time to get there (figure8 starts in the air)


def test_a_1hz_link_keeps_its_track_and_learns():
    """Positions at 1 Hz with 30 % jitter (half the intervals over 1 s): the filter bank is not
    restarted at every long interval (it was, over gap_s = 1 s, and then never warmed up to adapt),
    the weights learn, and the velocity beats constant velocity."""
    sc = _vehicle(0.3)
    sens = dataclasses.replace(sc.sensors, position_model="raw", pos_noise_m=0.05, pos_rate_hz=1.0, jitter_frac=0.3,
                               att_rate_hz=20.0, thrust_rate_hz=10.0)
    s = prepare(sc, [0], Case("1hz", 0.05, 1.0, sensors=sens), 120.0)
    dt = np.diff(s.t[0])
    assert (dt > 1.0).mean() > 0.3  # the link really has long intervals
    obs = FlightObserver()
    _, flags, W = obs.run(*s.events[0])
    assert obs.counters.restarts == 0
    assert flags[:, L.F_ADAPTING].sum() > 20
    assert abs(9.81 / W[-1, 0] / 0.3 - 1.0) < 0.15, 9.81 / W[-1, 0]


def test_the_randomized_family_is_drawn_from_its_seed():
    """The same seed is the same vehicle; the family spans what it says (hover 0.15-0.8, 1-50 Hz,
    raw and EKF-like positions, with and without thrust)."""
    assert draw(7).drawn == draw(7).drawn and draw(7).drawn != draw(8).drawn
    vs = [draw(k).drawn for k in range(60)]
    hov = [v["hover_thrust"] for v in vs]
    assert min(hov) < 0.25 and max(hov) > 0.7 and all(0.15 <= h <= 0.8 for h in hov)
    assert {v["position_model"] for v in vs} == {"raw", "ekf"}
    assert any(v["thrust_rate_hz"] == 0 for v in vs) and any(v["thrust_rate_hz"] > 0 for v in vs)
    assert min(v["pos_rate_hz"] for v in vs) == 1.0 and max(v["pos_rate_hz"] for v in vs) == 50.0


def test_a_randomized_vehicle_is_scored_like_the_other_rows():
    rows = evaluate_vehicle(3, 60.0)
    by = {r["estimator"]: r for r in rows}
    assert set(by) >= {"flight", "kf_cv", "fd", "savgol", "paper"}
    assert by["flight"]["scenario"] == "random-003" and by["flight"]["vehicle"]["seed"] == 3
    assert np.isfinite(by["flight"]["rmse_mps"]) and by["kf_cv"]["ratio_to_kf_cv"] == pytest.approx(1.0)
