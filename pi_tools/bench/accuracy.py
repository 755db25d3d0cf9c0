"""Accuracy benchmark: every estimator on the plant's scenarios, velocity RMSE against truth.

Uses the plant's dynamics core directly (no network). For each scenario and seed the plant
flies once; each sensor case samples that flight; every estimator sees the same samples.

Sensor cases are either raw white-noise positions at a rate (``noise-*``, ``gps-10hz``,
``dropout-5pct``) or a link profile of ``sitl_plant.profiles`` (``px4-10hz-ekf``: EKF2-like
positions at 10 Hz with thrust; ``ardupilot-2hz``: EKF-like positions at 2 Hz, no thrust).
A case without thrust carries NaN thrust in ``Streams``; the estimators are then stepped with
``thrust=None`` and the oracle KF (which needs thrust) is skipped (its row has no figures).
With a thrust curve or battery sag (the ``mission`` scenario) the oracle's "true weights" are
those of the linear thrust model through the hover point at full battery
(``W_gain = g / hover_thrust``): exact at hover at take-off, off in slope away from hover
(THR_MDL_FAC) and by the sag as the battery drains, so it is then a strong reference rather
than a bound. ``rmse_air_mps`` / ``rmse_ground_mps`` split the score by the true ground contact.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pi_tools.bench.jsonsafe import json_safe
from service.observer import layout as L
from service.observer.baselines import (
    ConstantVelocityKF,
    FiniteDifference,
    PaperQuadcopter,
    oracle_kf,
    savgol_velocity,
    true_weights,
)
from service.observer.flight import FlightConfig, FlightObserver
from service.studies.paper_studies import settle_time
from sitl_plant.profiles import get_profile
from sitl_plant.scenario import Scenario, list_scenarios, load_scenario
from sitl_plant.sensors import SensorConfig, measure
from sitl_plant.sim import simulate

WINDOW_S = 20.0  # convergence window excluded from the scores
Q_GRID = (0.0001, 0.0003, 0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)  # m^2/s^3, for the tuned baselines
ESTIMATORS = ("flight", "paper", "fd", "kf_cv", "kf_oracle", "savgol")
STEADY = ("hover_gusts", "quiet_hover", "figure8")  # scenarios whose model does not change


@dataclass(frozen=True)
class Case:
    """One sensor setting: position noise, position rate, dropout probability, or a link profile.

    With ``profile`` the sensors are the profile's (``sitl_plant.profiles``: rates, EKF-like
    positions, thrust or not); ``noise_m`` and ``rate_hz`` then restate its white position
    noise and its position rate (the EKF-like error on top of the white noise is smooth).
    """

    name: str
    noise_m: float
    rate_hz: float
    dropout: float = 0.0
    profile: str | None = None
    sensors: SensorConfig | None = None  # the whole sensor setting (a randomized vehicle's), instead of the above


CASES = (
    Case("noise-0.02", 0.02, 50.0),
    Case("noise-0.05", 0.05, 50.0),
    Case("noise-0.2", 0.2, 50.0),
    Case("gps-10hz", 0.05, 10.0),
    Case("dropout-5pct", 0.05, 50.0, 0.05),
    Case("px4-10hz-ekf", 0.0015, 10.0, profile="px4-10hz"),
    Case("ardupilot-2hz", 0.0015, 2.0, profile="ardupilot-2hz"),
)


@dataclass
class Streams:
    """Samples of S seeds in lockstep (K samples each; seeds with dropouts are cut to the shortest).

    ``thrust`` is NaN throughout where the link has no thrust (``has_thrust`` False);
    ``landed`` is the autopilot's land detector (EXTENDED_SYS_STATE) held at each position
    time; ``on_ground`` the true ground contact then (for scoring by phase).
    """

    t: np.ndarray  # (S, K)
    pos: np.ndarray  # (S, K, 3)
    quat: np.ndarray  # (S, K, 4) attitude held at each position time
    thrust: np.ndarray  # (S, K), NaN: no thrust stream
    vel_true: np.ndarray  # (S, K, 3)
    landed: np.ndarray | None = None  # (S, K) bool
    on_ground: np.ndarray | None = None  # (S, K) bool
    events: list | None = None  # per seed: (pos_rows, in_rows, in_ptr) for the flight observer (layout.py)

    @property
    def has_thrust(self) -> bool:
        """False when the link carries no thrust setpoint (all NaN)."""
        return not bool(np.isnan(self.thrust).all())

    def seed(self, i: int) -> Streams:
        """The streams of seed i alone (S = 1)."""
        return Streams(**{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name)[i:i + 1])
                          for f in dataclasses.fields(self)})


def observer_rows(m, K: int):
    """The flight observer's rows (layout.py) for the first K positions of one seed's measurements:
    each position with the attitude and thrust samples at or before it (integrated at their own
    times) and the land detector's state then."""
    t = m.pos_t_s[:K]
    rows = np.zeros((K, L.POS_COLS))
    rows[:, L.P_T] = t
    rows[:, L.P_POS:L.P_POS + 3] = m.pos_ned[:K]
    if len(m.landed_t_s):
        rows[:, L.P_LANDED] = held(m.landed_t_s, m.landed.astype(float), t)
        rows[:, L.P_ARMED] = held(m.landed_t_s, m.armed.astype(float), t)
        before = t < m.landed_t_s[0]
        rows[before, L.P_LANDED] = rows[before, L.P_ARMED] = -1.0
    else:
        rows[:, L.P_LANDED] = rows[:, L.P_ARMED] = -1.0
    att = np.zeros((len(m.att_t_s), L.IN_COLS))
    att[:, L.I_T], att[:, L.I_KIND], att[:, L.I_VAL:L.I_VAL + 4] = m.att_t_s, L.KIND_ATTITUDE, m.att_quat_wxyz
    thr = np.zeros((len(m.thrust_t_s), L.IN_COLS))
    thr[:, L.I_T], thr[:, L.I_KIND], thr[:, L.I_VAL] = m.thrust_t_s, L.KIND_THRUST, m.thrust_sp
    ins = np.concatenate([att, thr])
    ins = ins[np.lexsort((ins[:, L.I_KIND], ins[:, L.I_T]))]
    ins = ins[ins[:, L.I_T] <= t[-1]]
    ptr = np.concatenate([[0], np.searchsorted(ins[:, L.I_T], t, side="right")]).astype(np.int64)
    return rows, ins, ptr


def run_rows(make, s: Streams, record_weights: bool = False, runs_per_seed: int = 1):
    """Step observers made by ``make(seed_index, j)`` (one run each; j < runs_per_seed) through
    each seed's rows. Returns (vel (S * runs_per_seed, K, 3), W or None), seed-major."""
    S, K = s.t.shape
    vel = np.zeros((S * runs_per_seed, K, 3))
    W = np.zeros((S * runs_per_seed, K, 6)) if record_weights else None
    for i in range(S):
        rows, ins, ptr = s.events[i]
        for j in range(runs_per_seed):
            out, _, Wk = make(i, j).run(rows, ins, ptr)
            vel[i * runs_per_seed + j] = out[:, L.O_VEL:L.O_VEL + 3]
            if W is not None:
                W[i * runs_per_seed + j] = Wk
    return vel, W


def held(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The latest value of a stream at each time t (sample and hold; the first one before it starts)."""
    idx = np.searchsorted(t_src, t, side="right") - 1
    return values[np.clip(idx, 0, len(values) - 1)]


def sensor_config(scenario: Scenario, case: Case):
    """The SensorConfig of a case on a scenario: its own, the profile's, or raw positions at noise and rate."""
    if case.sensors is not None:
        return case.sensors
    if case.profile is not None:
        return dataclasses.replace(get_profile(case.profile).apply(scenario.sensors), dropout_prob=case.dropout)
    return dataclasses.replace(scenario.sensors, position_model="raw", pos_noise_m=case.noise_m,
                               pos_rate_hz=case.rate_hz, dropout_prob=case.dropout)


def prepare(scenario: Scenario, seeds: list[int], case: Case, duration_s: float | None = None) -> Streams:
    """Fly the scenario once per seed and sample it with the case's sensors."""
    cfg = sensor_config(scenario, case)
    runs = []
    for seed in seeds:
        traj = simulate(scenario, seed=seed, duration_s=duration_s)
        m = measure(traj, cfg, seed=seed + 1000, ekf_vel_noise_mps=scenario.ekf_vel_noise_mps,
                    ekf_vel_lag_s=scenario.ekf_vel_lag_s)
        thrust = (held(m.thrust_t_s, m.thrust_sp, m.pos_t_s) if len(m.thrust_t_s)
                  else np.full(len(m.pos_t_s), np.nan))
        landed = (held(m.landed_t_s, m.landed, m.pos_t_s) if len(m.landed_t_s)
                  else np.zeros(len(m.pos_t_s), dtype=bool))
        runs.append((m.pos_t_s, m.pos_ned, held(m.att_t_s, m.att_quat_wxyz, m.pos_t_s),
                     thrust, m.pos_true_vel_ned, landed, m.pos_landed_true, m))
    K = min(len(r[0]) for r in runs)
    return Streams(*(np.stack([r[i][:K] for r in runs]) for i in range(7)),
                   events=[observer_rows(r[7], K) for r in runs])


def run_causal(est, s: Streams, repeat: int = 1, record_weights: bool = False):
    """Step a batched estimator over the streams (each seed repeated ``repeat`` times, seed-major)."""
    S, K = s.t.shape
    rep = lambda a: np.repeat(a, repeat, axis=0)
    t, pos, quat, thrust = rep(s.t), rep(s.pos), rep(s.quat), rep(s.thrust)
    vel = np.zeros((S * repeat, K, 3))
    W = None
    dt = np.concatenate([np.full((S * repeat, 1), np.median(np.diff(s.t[0]))), np.diff(t, axis=1)], axis=1)
    no_thrust = not s.has_thrust
    for k in range(K):
        # NO THRUST / LANDED: the place where every estimator, the flight observer included, is
        # stepped. A link without thrust passes thrust=None (FlightObserver then assumes the
        # hover thrust); the detector's state is in s.landed for the observer to use once its
        # API takes it (the lead wires it here).
        out = est.step(dt[:, k], pos[:, k], quat[:, k], None if no_thrust else thrust[:, k])
        vel[:, k] = out.vel_ned
        if record_weights:
            if W is None:
                W = np.zeros((S * repeat, K, out.weights.shape[1]))
            W[:, k] = out.weights
    return vel, W


def scores(t: np.ndarray, vel: np.ndarray, vel_true: np.ndarray, on_ground: np.ndarray | None = None) -> dict:
    """RMSE per axis and overall (3-axis norm), and the largest error, after the window.

    With ``on_ground`` (S, K) also the RMSE over the airborne and the ground samples after the
    window (NaN where a run has none)."""
    sel = t > WINDOW_S
    err = vel[..., sel, :] - vel_true[..., sel, :]
    out = {
        "rmse_axis": np.sqrt(np.mean(err ** 2, axis=-2)),  # (..., 3)
        "rmse": np.sqrt(np.mean(np.sum(err ** 2, axis=-1), axis=-1)),  # (...)
        "max_err": np.max(np.linalg.norm(err, axis=-1), axis=-1),
    }
    if on_ground is not None:
        e2 = np.sum(err ** 2, axis=-1)  # (..., S, K')
        g = np.broadcast_to(on_ground[:, sel], e2.shape) if e2.ndim == 2 else \
            np.broadcast_to(on_ground[:, None, sel], e2.shape)
        with np.errstate(invalid="ignore"):
            out["rmse_air"] = np.sqrt(np.sum(e2 * ~g, axis=-1) / np.sum(~g, axis=-1))
            out["rmse_ground"] = np.sqrt(np.sum(e2 * g, axis=-1) / np.sum(g, axis=-1))
    return out


def weight_figures(t: np.ndarray, W: np.ndarray) -> dict:
    """Convergence time (10 s window, 1 %), max |W|, and the largest 10-s relative change after the window."""
    conv = [settle_time(t[i], W[i], window_s=10.0, tol=0.01) for i in range(W.shape[0])]
    lag = int(round(10.0 / np.median(np.diff(t[0]))))
    after = t[0, lag:] > WINDOW_S + 10.0
    change = np.linalg.norm(W[:, lag:] - W[:, :-lag], axis=-1) / np.maximum(np.linalg.norm(W[:, lag:], axis=-1), 1e-12)
    return {
        "converge_s": None if any(c is None for c in conv) else float(np.mean(conv)),
        "converge_max_s": None if any(c is None for c in conv) else float(np.max(conv)),  # the slowest seed
        "max_abs_w": float(np.max(np.abs(W))),
        "w_change_10s": float(np.max(change[:, after])) if after.any() else None,
        "finite": bool(np.isfinite(W).all()),
    }


def evaluate(scenario: str | Scenario, case: Case, seeds: list[int], duration_s: float | None = None,
             flight_config: FlightConfig | None = None) -> list[dict]:
    """All estimators on one scenario (a name or a Scenario) and case; one result dict per estimator."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    scenario_name = sc.name
    s = prepare(sc, seeds, case, duration_s)
    S = len(seeds)
    fcfg = flight_config or FlightConfig()  # the shipped defaults: nothing told about the case's noise
    G = len(Q_GRID)
    q_rows = np.tile(np.asarray(Q_GRID), S)
    rows: dict[str, dict] = {}

    g = s.on_ground
    vel, W = run_rows(lambda i, j: FlightObserver(fcfg), s, record_weights=True)
    sc_f = scores(s.t[0], vel, s.vel_true, g)
    rows["flight"] = {"per_seed": sc_f, **weight_figures(s.t, W),
                      "final_weights": W[:, -1].mean(axis=0).round(4).tolist()}

    def tuned(est_factory=None, rows_factory=None) -> dict:
        if rows_factory is not None:
            v, _ = run_rows(rows_factory, s, runs_per_seed=G)
        else:
            v, _ = run_causal(est_factory(), s, repeat=G)
        sc_g = scores(s.t[0], v.reshape(S, G, *v.shape[1:]), s.vel_true[:, None], g)
        mean = sc_g["rmse"].mean(axis=0)
        best = int(np.argmin(mean))
        return {"per_seed": {k: val[:, best] for k, val in sc_g.items()}, "q": Q_GRID[best],
                "grid_rmse": dict(zip(Q_GRID, mean.round(4).tolist()))}

    rows["kf_cv"] = tuned(lambda: ConstantVelocityKF(q_rows, case.noise_m, batch=S * G))
    # linear thrust model through hover at full battery (module docstring: curve and sag)
    W_true = true_weights(sc.plant.hover_thrust, sc.plant.drag_per_s, sc.disturbances.wind_mean_ned, sc.plant.gravity)
    if s.has_thrust:
        rows["kf_oracle"] = tuned(rows_factory=lambda i, j: oracle_kf(W_true, Q_GRID[j], case.noise_m, config=fcfg))
        rows["kf_oracle"]["true_weights"] = W_true.round(4).tolist()
    else:
        rows["kf_oracle"] = {"per_seed": None, "skipped": "no thrust stream: the oracle's model needs thrust"}

    v_fd, _ = run_causal(FiniteDifference(batch=S), s)
    rows["fd"] = {"per_seed": scores(s.t[0], v_fd, s.vel_true, g)}
    v_sg = np.stack([savgol_velocity(s.t[i], s.pos[i]) for i in range(S)])
    rows["savgol"] = {"per_seed": scores(s.t[0], v_sg, s.vel_true, g)}

    v_p, w_max, diverged = np.zeros_like(vel), 0.0, []
    for i in range(S):
        v_p[i:i + 1], Wp = run_causal(PaperQuadcopter(), s.seed(i), record_weights=True)
        bad = ~np.isfinite(Wp[0]).all(axis=1)
        if bad.any():
            diverged.append(float(s.t[i, np.argmax(bad)] - s.t[i, 0]))
        w_max = max(w_max, float(np.nanmax(np.abs(Wp[0][~bad]))) if (~bad).any() else 0.0)
    rows["paper"] = {"per_seed": scores(s.t[0], v_p, s.vel_true, g), "max_abs_w": w_max,
                     "diverged_after_s": max(diverged) if diverged else None}

    cv = float(rows["kf_cv"]["per_seed"]["rmse"].mean())
    orc = float(rows["kf_oracle"]["per_seed"]["rmse"].mean()) if rows["kf_oracle"]["per_seed"] is not None else None
    nan = float("nan")

    def phase(ps, key):
        v = np.nanmean(ps[key]) if key in ps and np.isfinite(ps[key]).any() else nan
        return float(v)

    out = []
    for name in ESTIMATORS:
        r = rows[name]
        ps = r.pop("per_seed")
        if ps is None:  # skipped (see its "skipped" note)
            ps = {"rmse": np.array([nan]), "rmse_axis": np.full((1, 3), nan), "max_err": np.array([nan])}
        rmse = float(ps["rmse"].mean())
        axis = ps["rmse_axis"].mean(axis=0)
        out.append({
            "scenario": scenario_name, "case": case.name, "noise_m": case.noise_m, "rate_hz": case.rate_hz,
            "dropout": case.dropout, "estimator": name, "seeds": S,
            "rmse_mps": rmse, "rmse_n_mps": float(axis[0]), "rmse_e_mps": float(axis[1]), "rmse_d_mps": float(axis[2]),
            "ratio_to_kf_cv": rmse / cv, "ratio_to_oracle": rmse / orc if orc else nan,
            "max_err_mps": float(ps["max_err"].max()),
            "rmse_air_mps": phase(ps, "rmse_air"), "rmse_ground_mps": phase(ps, "rmse_ground"),
            "thrust": s.has_thrust,
            "converge_s": r.pop("converge_s", None), "max_abs_w": r.pop("max_abs_w", None), **r,
        })
    return out


RANDOM_CASE = "drawn"  # the case name of a randomized vehicle's rows (its sensors were drawn with it)


def evaluate_vehicle(seed: int, duration_s: float | None = None) -> list[dict]:
    """All estimators on randomized vehicle ``seed`` (``randomized.draw``), one flight; the rows carry
    what was drawn (``vehicle``)."""
    from .randomized import draw

    v = draw(seed)
    case = Case(RANDOM_CASE, v.sensors.pos_noise_m, v.sensors.pos_rate_hz, v.sensors.dropout_prob, sensors=v.sensors)
    rows = evaluate(v.scenario, case, [0], duration_s)
    for r in rows:
        r["vehicle"] = dict(v.drawn, seed=seed, described=v.describe())
    return rows


def _job(args):
    if args[0] == "random":
        return evaluate_vehicle(args[1], args[2])
    return evaluate(*args)


def run_all(scenarios=None, cases=None, seeds=5, duration_s=None, jobs: int = 2, progress=None,
            randomized: int = 0, bundled: bool = True) -> list[dict]:
    """Every (scenario, case) pair (``bundled``), then ``randomized`` drawn vehicles (seeds 0..N-1),
    on a process pool; returns the rows in a stable order."""
    scenarios = list(scenarios or list_scenarios())
    cases = [c for c in CASES if cases is None or c.name in cases]
    work: list[tuple] = [(sc, c, list(range(seeds)), duration_s) for sc in scenarios for c in cases] if bundled else []
    work += [("random", k, duration_s) for k in range(randomized)]
    results = []
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for i, rows in enumerate(pool.map(_job, work)):
                results.extend(rows)
                if progress:
                    progress(i + 1, len(work))
    else:
        for i, w in enumerate(work):
            results.extend(_job(w))
            if progress:
                progress(i + 1, len(work))
    return results


def format_table(rows: list[dict]) -> str:
    """One table: RMSE per axis and overall, ratios, convergence, max |W|."""
    head = (f"{'scenario':<14} {'case':<14}{'estimator':<11}{'rmse_n':>8}{'rmse_e':>8}{'rmse_d':>8}{'rmse':>8}"
            f"{'/kf_cv':>8}{'/oracle':>8}{'max_err':>8}{'conv_s':>8}{'max|W|':>9}  notes")
    lines = [head, "-" * len(head)]
    last = None
    for r in rows:
        key = (r["scenario"], r["case"])
        if last is not None and key != last:
            lines.append("")
        last = key
        conv = "-" if r["converge_s"] is None else f"{r['converge_s']:.1f}"
        if r["estimator"] == "flight" and r["converge_s"] is None:
            conv = "never"
        wmax = "-" if r["max_abs_w"] is None else f"{r['max_abs_w']:.3g}"
        notes = [f"q={r['q']:g}"] if "q" in r else []
        if r.get("skipped"):
            notes.append(f"skipped: {r['skipped']}")
        if math.isfinite(r.get("rmse_ground_mps", float("nan"))):
            notes.append(f"air {r['rmse_air_mps']:.3f} ground {r['rmse_ground_mps']:.3f}")
        if r.get("diverged_after_s") is not None:
            notes.append(f"diverged (non-finite) within {r['diverged_after_s']:.2f} s")
        if r.get("w_change_10s") is not None:
            notes.append(f"dW/10s={100 * r['w_change_10s']:.2f}%")
            if r.get("converge_max_s") is not None:
                notes[-1] += f", slowest seed settled at {r['converge_max_s']:.1f} s"
        note = "; ".join(notes)
        lines.append(f"{r['scenario']:<14} {r['case']:<14}{r['estimator']:<11}{r['rmse_n_mps']:8.3f}"
                     f"{r['rmse_e_mps']:8.3f}{r['rmse_d_mps']:8.3f}{r['rmse_mps']:8.3f}{r['ratio_to_kf_cv']:8.2f}{r['ratio_to_oracle']:8.2f}"
                     f"{r['max_err_mps']:8.2f}{conv:>8}{wmax:>9}  {note}")
    return "\n".join(lines)


def json_rows(rows: list[dict]) -> list[dict]:
    """The --json form: the keys the issue names, plus the rest, with NaN as null."""
    return [json_safe(r) for r in rows]


def randomized_summary(rows: list[dict], worst: int = 5) -> str:
    """The randomized vehicles' figure: the flight observer over the tuned constant-velocity KF,
    median and worst, and what the worst ones are."""
    fl = sorted((r for r in rows if r["estimator"] == "flight" and "vehicle" in r), key=lambda r: -r["ratio_to_kf_cv"])
    if not fl:
        return "randomized vehicles: none"
    ratio = np.array([r["ratio_to_kf_cv"] for r in fl])
    lines = [f"randomized vehicles: {len(fl)}; flight / tuned constant-velocity KF: median {np.median(ratio):.2f}, "
             f"worst {ratio.max():.2f}, over 1.0 on {int((ratio > 1.0).sum())}; the worst:"]
    lines += [f"  {r['scenario']} {r['ratio_to_kf_cv']:.2f} ({r['rmse_mps']:.3f} m/s): {r['vehicle']['described']}"
              for r in fl[:worst]]
    return "\n".join(lines)

