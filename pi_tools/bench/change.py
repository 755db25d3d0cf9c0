"""Airframe-change benchmark: the detector's delay and its false alarms (``scripts/bench change``).

- **False alarms**: every plant scenario x sensor case x seed of ``scripts/bench accuracy`` and the
  randomized vehicles, flown as they are, and every log given (default: the public logs, and any
  folders of flights such as ``scripts/bench firmware``'s) replayed as ``pi-observer replay`` does:
  every change reported there is a false one.
- **Detection**: the same plant flights and vehicles with their thrust per unit setpoint changed by
  each factor at 60 % of the flight (0.85: the hover thrust up 17.6 %; 1.15: down 13 %): detected or
  not, and the delay from the change to the decision. A link without a thrust setpoint cannot tell
  (the gain is not identifiable there): those flights are counted apart.

The observer and the detector run as the Estimator runs them (``pi_tools.bench.accuracy``'s rows,
in chunks, relearning at each change). Nothing here is tuned: the shipped defaults.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from service.observer.change import ChangeDetector
from service.observer.flight import FlightObserver
from sitl_plant.scenario import list_scenarios, load_scenario

from .accuracy import CASES, RANDOM_CASE, Case, prepare
from .jsonsafe import json_safe

STEP_AT = 0.6  # of the flight's duration
FACTORS = (0.85, 1.15)
CHUNK = 64  # positions per observer call (as the Estimator's deferred batches, smaller)


def detect(rows: np.ndarray, ins: np.ndarray, ptr: np.ndarray) -> list:
    """The observer and the detector over one flight's rows; the changes decided."""
    obs, det = FlightObserver(), ChangeDetector()
    for a in range(0, len(rows), CHUNK):
        b = min(len(rows), a + CHUNK)
        p = ptr[a:b + 1]
        r, i, pp = rows[a:b], ins[p[0]:p[-1]], p - p[0]
        out, flags, W = obs.run(r, i, pp)
        for e in det.feed(r, i, pp, out, flags, W):
            obs.relearn_gain(e.new)
    return det.events


def _flight(job: tuple) -> dict:
    """One plant flight or randomized vehicle, with its thrust changed by ``factor`` (1: as it is)."""
    kind, name, case_name, seed, factor = job
    if kind == "random":
        from .randomized import draw

        v = draw(seed)
        sc = v.scenario
        sens = v.sensors
        case = Case(RANDOM_CASE, sens.pos_noise_m, sens.pos_rate_hz, sens.dropout_prob, sensors=sens)
        seeds = [0]
    else:
        sc, case, seeds = load_scenario(name), {c.name: c for c in CASES}[case_name], [seed]
    at = STEP_AT * sc.duration_s if factor != 1.0 else -1.0
    sc = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, thrust_step_at_s=at, thrust_step_factor=factor))
    s = prepare(sc, seeds, case)
    events = detect(*s.events[0])
    return {"flight": sc.name, "case": case.name, "seed": seed, "factor": factor, "thrust": s.has_thrust,
            "change_at_s": at if at >= 0 else None, "end_s": float(s.t[0, -1]),
            "events": [{"t_s": e.t_s, "hover_old": e.hover_old, "hover_new": e.hover_new, "z": e.z} for e in events]}


def run_plant(seeds: int, randomized: int, jobs: int, progress=None) -> list[dict]:
    flights = [("plant", sc, c.name, k) for sc in list_scenarios() for c in CASES for k in range(seeds)]
    flights += [("random", f"random-{k:03d}", RANDOM_CASE, k) for k in range(randomized)]
    work = [f + (factor,) for factor in (1.0, *FACTORS) for f in flights]
    out = []
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for i, r in enumerate(pool.map(_flight, work, chunksize=4)):
            out.append(r)
            if progress and (i + 1) % 50 == 0:
                progress(f"{i + 1}/{len(work)} flights")
    return out


def run_logs(paths: list[Path]) -> list[dict]:
    """Every log through replay: the changes it reports (each a false alarm on these flights)."""
    from service.replay.run import ReplayOptions, replay_file

    out = []
    for p in paths:
        rep = replay_file(p, ReplayOptions())
        out.append({"log": str(p), "ok": rep.error is None, "error": rep.error, "events": rep.airframe_changes,
                    "duration_s": rep.duration_s})
    return out


def summarize(plant: list[dict], logs: list[dict]) -> tuple[str, dict]:
    lines, figures = [], {}
    steady = [r for r in plant if r["factor"] == 1.0]
    fa = [r for r in steady if r["events"]]
    lines.append(f"false alarms: plant and randomized flights as they are: {len(fa)} of {len(steady)} flights "
                 f"({sum(r['thrust'] for r in steady)} with thrust)")
    lines += [f"  {r['flight']} {r['case']} seed {r['seed']}: {len(r['events'])} events" for r in fa]
    figures["false_plant"] = {"flights": len(steady), "with_false_events": len(fa)}
    log_fa = [r for r in logs if r["events"]]
    lines.append(f"false alarms: logs replayed: {len(log_fa)} of {len(logs)} logs")
    lines += [f"  {r['log']}: {e}" for r in log_fa for e in r["events"]]
    figures["false_logs"] = {"logs": len(logs), "with_false_events": len(log_fa)}
    for factor in FACTORS:
        rows = [r for r in plant if r["factor"] == factor and r["thrust"]]
        delays = []
        early = 0
        for r in rows:
            after = [e["t_s"] - r["change_at_s"] for e in r["events"] if e["t_s"] > r["change_at_s"]]
            early += any(e["t_s"] <= r["change_at_s"] for e in r["events"])
            delays.append(min(after) if after else np.inf)
        d = np.array(delays)
        for label, sel in (("plant", np.array([not r["flight"].startswith("random") for r in rows])),
                           ("randomized", np.array([r["flight"].startswith("random") for r in rows]))):
            if not sel.any():
                continue
            dd = d[sel]
            ok = np.isfinite(dd)
            fig = {"flights": int(sel.sum()), "detected": int(ok.sum()), "within_10s": int((dd <= 10.0).sum()),
                   "median_delay_s": float(np.median(dd[ok])) if ok.any() else None,
                   "p90_delay_s": float(np.percentile(dd[ok], 90)) if ok.any() else None}
            figures[f"x{factor:g}_{label}"] = fig
            lines.append(f"thrust x{factor:g} at {100 * STEP_AT:.0f} % of the flight, {label} flights with thrust: "
                         f"detected {fig['detected']} of {fig['flights']}, within 10 s {fig['within_10s']}, "
                         f"delay median {_f(fig['median_delay_s'])} s, 90th percentile {_f(fig['p90_delay_s'])} s")
        lines.append(f"  before the change (false): {early}; flights without thrust (cannot tell): "
                     f"{sum(1 for r in plant if r['factor'] == factor and not r['thrust'])}")
    return "\n".join(lines), figures


def _f(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def cmd_change(args) -> int:
    """``scripts/bench change [--seeds N] [--randomized N] [--jobs N] [--json] [LOG ...]``."""
    from service.replay.run import expand

    from .real import default_logs

    def say(msg: str) -> None:
        print(f"  {time.perf_counter() - t0:6.1f} s  {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        paths = expand(args.logs) if args.logs else default_logs()
    except FileNotFoundError as exc:
        print(f"scripts/bench change: {exc}", file=sys.stderr)
        return 2
    logs = run_logs(paths)
    say(f"{len(logs)} logs replayed in {time.perf_counter() - t0:.0f} s")
    plant = run_plant(args.seeds, args.randomized, args.jobs, say)
    text, figures = summarize(plant, logs)
    print(text)
    print(f"ran in {time.perf_counter() - t0:.0f} s")
    if args.json:
        print(json.dumps(json_safe({"figures": figures, "plant": plant, "logs": logs})))
    return 0
