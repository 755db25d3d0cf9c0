"""``scripts/bench latency --firmware px4|ardupilot``: the live path against real autopilot firmware.

One flight of the firmware (its SITL at the harness's speed-up, 5x: every stream comes five times
as often per wall second as the autopilot's clock says, a harder load than real time; in its own
network namespace: pi_tools/firmware) per rate set, the daemon unmodified on the companion port
with every sink of a flight (CSV, the Rerun recording, the link capture). The figures are the
daemon's own (its ``summary`` log line): datagram arrival -> every sink done, and arrival ->
estimate, over the flight's last 4096 estimates; its queue's largest depth. Rate sets: ``own``
(the daemon's default requests: the rates a link would give it) and ``fast`` (attitude asked at
250 Hz and positions at 50 Hz by SET_MESSAGE_INTERVAL: as fast as the firmware streams on a
loopback link; the rates it measured are printed).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

FAST_RATES = {"ATTITUDE": 250.0, "ATTITUDE_QUATERNION": 250.0, "LOCAL_POSITION_NED": 50.0}
RATE_SETS = {"own": {}, "fast": FAST_RATES}
SPEEDUP = 5.0  # the harness's (its plans and the grid were flown so); at 1x PX4 SIH's offboard hand-over
# failed here (failsafe within 10 s of the switch), not investigated yet


def _summary(daemon_log: Path) -> dict | None:
    """The daemon's ``summary`` record (JSON log), None if it wrote none."""
    for line in reversed(daemon_log.read_text(errors="replace").splitlines()):
        if '"msg": "summary"' in line:
            try:
                return json.loads(line)
            except ValueError:
                return None
    return None


def _measured(daemon_log: Path) -> str:
    """The daemon's last "rates measured" text (what the firmware sent it), or ''."""
    text = ""
    for line in daemon_log.read_text(errors="replace").splitlines():
        if "rates measured" in line:
            try:
                rec = json.loads(line)
                text = rec.get("msg", "") + " " + " ".join(f"{k}={v}" for k, v in rec.items()
                                                           if k not in ("ts", "level", "logger", "msg"))
            except ValueError:
                text = line
    return text.strip()


def run_latency_firmware(firmware: str, plan: str = "quick", out: str | None = None) -> list[dict]:
    """One flight per rate set; prints and returns the figures."""
    from pi_tools.firmware import sandbox
    from pi_tools.firmware.session import SessionSpec, fly

    why = sandbox.unavailable()
    if why is not None:
        raise RuntimeError(why)
    base = Path(out) if out else Path(tempfile.mkdtemp(prefix=f"pi-observer-latency-{firmware}-"))
    rows = []
    for name, rates in RATE_SETS.items():
        t0 = time.monotonic()
        res = fly(SessionSpec(firmware, plan=plan, speedup=SPEEDUP, rates=rates, timeout_s=400.0), base / name)
        log = base / name / "daemon.log"
        s = _summary(log) if log.is_file() else None
        row = {"firmware": firmware, "rates": name, "requested": rates, "ok": res.ok, "error": res.error,
               "wall_s": round(time.monotonic() - t0, 1), "measured": _measured(log) if log.is_file() else "",
               "estimates": None if s is None else s.get("estimates"),
               "sinks_done": None if s is None else s.get("latency"),
               "estimate": None if s is None else s.get("latency_estimate"),
               "queue_max": None if s is None else s.get("queue_max"),
               "queue_drops": None if s is None else s.get("queue_drops")}
        rows.append(row)
        print(format_row(row), flush=True)
    return rows


def _ms(d: dict | None) -> str:
    if not d or d.get("p50_ms") is None:
        return "n/a"
    return f"p50 {d['p50_ms']:.3f} ms  p99 {d['p99_ms']:.3f} ms  max {d['max_ms']:.3f} ms"


def format_row(r: dict) -> str:
    head = f"{r['firmware']} at {SPEEDUP:g}x, rates {r['rates']} ({r['requested'] or 'the daemon defaults'})"
    if not r["ok"] and r["sinks_done"] is None:
        return f"{head}: the flight failed: {r['error']}"
    return "\n".join([
        head + ("" if r["ok"] else f" (the flight: {r['error']})"),
        f"  {r['measured']}",
        f"  estimates             {r['estimates']}",
        f"  arrival -> sinks done {_ms(r['sinks_done'])}",
        f"  arrival -> estimate   {_ms(r['estimate'])}",
        f"  queue depth max       {r['queue_max']} (drops {r['queue_drops']})",
    ])
