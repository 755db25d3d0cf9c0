"""The flight observer on the public real flight logs (../shared/data/logs), through the same
path as `pi-observer replay` (pi_tools/bench/real.py, the benchmark of docs/BENCHMARKS.md, "Real
logs"), with the shipped defaults: what issue 11 asks of real flights, and the one figure that
misses it, named (docs/observer.md, section 11)."""

from __future__ import annotations

import pytest

from pi_tools.bench import real

pytestmark = pytest.mark.slow

ESC_8HZ = "px4_real_flight_8hz__esc_status.ulg"  # EKF2's velocity lags its positions: parity is the floor
CORRUPTED = "px4_real_flight__corrupted.ulg"


@pytest.fixture(scope="module")
def rows(public_logs):
    results = real.run_all(real.default_logs(public_logs))
    out = {}
    for res in results:
        for r in real.json_rows([res]):
            out[(r["log"], r["link"], r["estimator"])] = r
    assert out, "no public log was scored"
    return out


def _flight(rows, link):
    return {k[0]: r for k, r in rows.items() if k[1] == link and k[2] == "flight"}


def test_five_public_logs_have_airborne_motion_and_are_scored(rows):
    assert len(_flight(rows, "native")) == 5 and len(_flight(rows, "2hz")) == 5


def test_as_a_2hz_link_the_physics_pays_on_every_log(rows):
    ratios = {log: r["ratio_to_best_simple"] for log, r in _flight(rows, "2hz").items()}
    assert max(ratios.values()) < 1.0, ratios  # better than the best simple filter on every log
    # The aim of issue 11, 0.8x, on every log but the corrupted real flight: 0.95x since the baselines
    # run through the gaps the observer restarts at (issue 18; 0.78x while they restarted with it).
    assert all(v <= 0.8 for log, v in ratios.items() if log != CORRUPTED), ratios


def test_at_the_logs_own_rate_the_observer_is_at_parity_or_better(rows):
    ratios = {log: r["ratio_to_best_simple"] for log, r in _flight(rows, "native").items()}
    assert all(v <= 1.0 for log, v in ratios.items() if log != ESC_8HZ), ratios
    # The 8 Hz real flight: 1.02 (EKF2's velocity lags the derivative of its own positions in the
    # hard accelerations; the observer, which also has the acceleration, leads it most).
    assert ratios[ESC_8HZ] <= 1.03, ratios


def test_hover_thrust_is_learned_from_priors_40_percent_off(rows):
    checked = 0
    for (log, link, est), r in rows.items():
        if est in ("flight_prior_0.3", "flight_prior_0.7") and r["hover_thrust_px4_source"] == "hover_thrust_estimate":
            assert abs(r["hover_thrust_learned"] / r["hover_thrust_px4"] - 1.0) < 0.10, (log, link, est, r)
            checked += 1
    assert checked == 8  # two logs carry PX4's estimate, two links, two priors


def test_ground_phases_leave_the_weights_alone_on_every_log(rows):
    for (log, link, est), r in rows.items():
        if est.startswith("flight"):
            assert r["ground_weight_change"], (log, link)
            assert all(g["dw_norm"] == 0.0 for g in r["ground_weight_change"]), (log, link, r["ground_weight_change"])


def test_no_transient_at_lift_off_or_touchdown(rows):
    checked = 0
    for (log, link, est), r in rows.items():
        if est != "flight":
            continue
        for key in ("max_err_liftoff_mps", "max_err_touchdown_mps"):
            if r[key] is not None:
                assert r[key] < 1.0, (log, link, key, r[key])
                checked += 1
    assert checked == 16  # both on 3 logs, touchdown only on 2 that start airborne; 2 links each
