"""A changed airframe, detected (issue 19): a thrust step in flight is reported within seconds, with
the weight, the old and new value and how sure; the observer then learns the new gain; a steady
flight raises nothing; live and replay decide the same at the same sample."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pi_tools.bench.accuracy import CASES, prepare
from service.estimates import EstimateColumns
from service.estimator import Estimator
from service.observer import layout as L
from service.observer.change import ChangeDetector
from service.observer.flight import FlightObserver
from service.samples import AttitudeSample, PositionSample, ThrustSample
from sitl_plant.scenario import load_scenario

CASE = {c.name: c for c in CASES}


def _stepped(scenario: str, at_s: float, factor: float):
    sc = load_scenario(scenario)
    plant = dataclasses.replace(sc.plant, thrust_step_at_s=at_s, thrust_step_factor=factor)
    return dataclasses.replace(sc, plant=plant)


def _fly(streams, chunk: int = 64):
    """The observer and the detector over one seed's rows, in chunks (relearning at each change)."""
    rows, ins, ptr = streams.events[0]
    obs, det, W_all = FlightObserver(), ChangeDetector(), []
    for a in range(0, len(rows), chunk):
        b = min(len(rows), a + chunk)
        p = ptr[a:b + 1]
        r, i, pp = rows[a:b], ins[p[0]:p[-1]], p - p[0]
        out, flags, W = obs.run(r, i, pp)
        W_all.append(W)
        for e in det.feed(r, i, pp, out, flags, W):
            obs.relearn_gain(e.new)
    return det.events, np.concatenate(W_all)


@pytest.mark.parametrize("scenario, case", [("figure8", "px4-10hz-ekf"), ("hover_gusts", "noise-0.05"),
                                            ("figure8", "noise-0.2")])
def test_a_thrust_step_in_flight_is_detected_and_learned(scenario, case):
    """Thrust per unit setpoint down 15 % at 60 % of the flight (the hover thrust up 17.6 %)."""
    at = 0.6 * load_scenario(scenario).duration_s
    s = prepare(_stepped(scenario, at, 0.85), [0], CASE[case])
    events, W = _fly(s)
    assert len(events) == 1, [e.text() for e in events]
    e = events[0]
    assert 0.0 < e.t_s - at < 10.0, e.t_s - at
    assert e.weight == "gain" and e.hover_new > e.hover_old and e.z >= 6.0
    assert e.hover_new == pytest.approx(0.5 / 0.85, rel=0.05)  # the plant's new hover thrust
    assert e.hover_old == pytest.approx(0.5, rel=0.05)
    assert "airframe changed" in e.text() and "gain" in e.text()
    t = s.t[0]
    later = t > e.t_s + 10.0
    assert np.abs(9.81 / W[later, 0] / (0.5 / 0.85) - 1.0).max() < 0.05  # the observer learned the new vehicle


@pytest.mark.parametrize("scenario, case", [("figure8", "px4-10hz-ekf"), ("aggressive", "noise-0.05"),
                                            ("mission", "noise-0.05"), ("waypoint_steps", "gps-10hz")])
def test_a_steady_airframe_raises_nothing(scenario, case):
    s = prepare(load_scenario(scenario), [0, 1], CASE[case])
    for k in range(2):
        events, _ = _fly(s.seed(k))
        assert not events, [e.text() for e in events]


def test_live_and_replay_decide_the_same_change_at_the_same_sample():
    """One push per sample (live) and batches of 700 (replay's deferred stepping) give the same
    estimates, bit for bit, with the relearning at the decided sample in both."""
    s = prepare(_stepped("figure8", 60.0, 0.85), [0], CASE["noise-0.05"], 100.0)
    rows, ins, ptr = s.events[0]

    def samples():
        for k in range(len(rows)):
            for j in range(ptr[k], ptr[k + 1]):
                r = ins[j]
                if r[L.I_KIND] == L.KIND_ATTITUDE:
                    yield AttitudeSample(float(r[L.I_T]), np.array(r[L.I_VAL:L.I_VAL + 4]))
                else:
                    yield ThrustSample(float(r[L.I_T]), float(r[L.I_VAL]))
            pos = np.array(rows[k, L.P_POS:L.P_POS + 3])
            yield PositionSample(float(rows[k, L.P_T]), pos, None, "LOCAL_POSITION_NED")

    live = Estimator()
    lv = EstimateColumns.concat([e for x in samples() if (e := live.push(x)) is not None])
    rep, chunks = Estimator(deferred=True), []
    for x in samples():
        rep.push(x)
        if rep.queued >= 700:
            chunks.append(rep.flush())
    chunks.append(rep.flush())
    rv = EstimateColumns.concat([c for c in chunks if c is not None])
    assert len(live.changes) == 1 and [e.text() for e in live.changes] == [e.text() for e in rep.changes]
    assert live.counts["airframe change"] == 1
    assert np.array_equal(lv.vel_ned, rv.vel_ned) and np.array_equal(lv.weights, rv.weights)


def test_the_change_benchmark_counts_detections_and_false_alarms():
    from pi_tools.bench.change import _flight, summarize

    plant = [_flight(("plant", "hover_gusts", "noise-0.05", 0, f)) for f in (1.0, 0.85, 1.15)]
    text, fig = summarize(plant, [{"log": "x.tlog", "ok": True, "error": None, "events": [], "duration_s": 1.0}])
    assert fig["false_plant"] == {"flights": 1, "with_false_events": 0}
    assert fig["false_logs"] == {"logs": 1, "with_false_events": 0}
    assert fig["x0.85_plant"]["detected"] == 1 and 0.0 < fig["x0.85_plant"]["median_delay_s"] < 10.0
    assert "false alarms" in text and "thrust x0.85" in text
