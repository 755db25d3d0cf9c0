"""One firmware flight: the autopilot, the daemon on its companion port and the ground station, run
inside the namespace of ``sandbox`` (``python -m pi_tools.firmware.session SPEC.json``), everything
it starts stopped by its pid, always.

``fly(spec, workdir)`` is the outside: it writes the spec, runs this module in a fresh namespace
and reads back ``result.json``. Inside, the session boots the firmware, starts ``pi-observer run``
(unmodified, a subprocess) on the companion port recording CSV, a Rerun recording and a capture of
the link, flies the plan with the ground station (timeline on the autopilot's clock), optionally
kills and restarts the firmware mid-flight, reads the firmware's own hover-thrust parameter after
landing, stops the daemon (SIGINT: its summary and accuracy report go to ``daemon.log``), then the
firmware, and writes the result.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from . import sandbox

RESULT = "result.json"
SPEC = "spec.json"


@dataclass
class SessionSpec:
    """What one session flies and how the daemon listens (JSON in and out)."""

    firmware: str  # "px4" | "ardupilot"
    plan: str = "quick"  # flights.PLANS
    speedup: float = 5.0
    frame: str = "+"
    params: dict[str, float] = field(default_factory=dict)  # the firmware's, given at boot
    rates: dict[str, float] = field(default_factory=dict)  # the daemon's --rate MSG=HZ (empty: its defaults)
    source: str = "pymavlink"  # the daemon's --source
    daemon: bool = True
    daemon_args: list[str] = field(default_factory=list)
    restart_after_s: float | None = None  # kill the firmware this long (autopilot s) into the plan, boot it again
    mavlink_out_port: int | None = None  # the daemon's --mavlink-out to a second listener on this port
    hold_after_landing_s: float = 3.0  # the daemon keeps listening this long after the disarm
    timeout_s: float = 240.0  # wall clock, everything included

    @classmethod
    def from_json(cls, text: str) -> SessionSpec:
        return cls(**json.loads(text))


@dataclass
class SessionResult:
    ok: bool
    error: str | None = None
    timeline: list[tuple[str, float | None, float]] = field(default_factory=list)  # (what, autopilot s, wall s)
    firmware_params: dict[str, float] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)
    daemon_returncode: int | None = None
    firmware_pids: list[int] = field(default_factory=list)
    listener: dict = field(default_factory=dict)  # what the second listener heard of the daemon's MAVLink out
    wall_s: float = 0.0


def fly(spec: SessionSpec, workdir: Path) -> SessionResult:
    """Run one session in a fresh namespace; its result (a failed one says why)."""
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / SPEC).write_text(json.dumps(dataclasses.asdict(spec)))
    (workdir / RESULT).unlink(missing_ok=True)
    done = sandbox.run([sys.executable, "-m", "pi_tools.firmware.session", str(workdir / SPEC)], workdir,
                       spec.timeout_s, workdir / "session.log")
    if (workdir / RESULT).is_file():
        res = SessionResult(**json.loads((workdir / RESULT).read_text()))
    else:
        res = SessionResult(False, "the session ended without a result"
                            + (f" (killed at its {spec.timeout_s:g} s limit)" if done.timed_out else
                               f" (exit {done.returncode}); see {workdir / 'session.log'}"))
    if done.timed_out and res.ok:
        res.ok, res.error = False, f"killed at its {spec.timeout_s:g} s limit"
    return res


# --- inside the namespace ----------------------------------------------------------------------------
class _Session:
    def __init__(self, spec: SessionSpec, workdir: Path):
        from .autopilots import Firmware

        self.spec, self.dir = spec, workdir
        self.t0 = time.monotonic()
        self.result = SessionResult(ok=False)
        self.fw = Firmware(spec.firmware, workdir / "firmware", spec.speedup, spec.frame, dict(spec.params))
        self.daemon: subprocess.Popen | None = None
        self.gcs = None
        self.listener: _Listener | None = None
        self._log = open(workdir / "gcs.log", "a")  # noqa: SIM115 - closed in close()

    def say(self, msg: str) -> None:
        self._log.write(f"{time.monotonic() - self.t0:8.2f}  {msg}\n")
        self._log.flush()

    def mark(self, what: str) -> None:
        t = self.gcs.state.t_s if self.gcs is not None else None
        self.result.timeline.append((what, t, round(time.monotonic() - self.t0, 3)))
        self.say(f"-- {what} (autopilot {t})")

    def start_daemon(self) -> None:
        ports = self.fw.ports
        url = ports.companion_mavsdk if self.spec.source == "mavsdk" else ports.companion
        files = {"csv": self.dir / "estimates.csv", "rrd": self.dir / "run.rrd"}
        cmd = [sys.executable, "-m", "service.cli", "run", "--connect", url, "--source", self.spec.source,
               "--csv", str(files["csv"]), "--rrd", str(files["rrd"]), "--log-format", "json"]
        for name, hz in self.spec.rates.items():
            cmd += ["--rate", f"{name}={hz:g}"]
        if self.spec.mavlink_out_port is not None:
            self.listener = _Listener(self.spec.mavlink_out_port)
            cmd += ["--mavlink-out", f"udpout:127.0.0.1:{self.spec.mavlink_out_port}"]
        cmd += self.spec.daemon_args
        self.result.files.update({k: str(v) for k, v in files.items()} | {"daemon_log": str(self.dir / "daemon.log")})
        with open(self.dir / "daemon.log", "ab") as out:
            self.daemon = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.say(f"daemon pid {self.daemon.pid}: {' '.join(cmd)}")

    def _wait_for_daemon(self, wall_s: float = 60.0) -> None:
        """Until the daemon hears the vehicle (its log says so): a flight it joins late has no ground
        phase and no take-off to score."""
        log = self.dir / "daemon.log"
        t_end = time.monotonic() + wall_s
        while time.monotonic() < t_end:
            if log.is_file() and '"telemetry flowing"' in log.read_text(errors="replace"):
                return
            if self.daemon is not None and self.daemon.poll() is not None:
                raise RuntimeError(f"the daemon exited ({self.daemon.returncode}) before it heard the vehicle")
            time.sleep(0.2)
        raise RuntimeError(f"the daemon heard no telemetry within {wall_s:g} s")

    def stop_daemon(self) -> None:
        d = self.daemon
        if d is None or d.poll() is not None:
            return
        d.send_signal(signal.SIGINT)  # a clean stop: sinks flushed, summary and accuracy report printed
        try:
            self.result.daemon_returncode = d.wait(timeout=30.0)
        except subprocess.TimeoutExpired:
            sandbox.stop(d)
            self.result.daemon_returncode = d.returncode

    def boot(self) -> None:
        from .gcs import GroundStation

        self.fw.start()
        assert self.fw.pid is not None
        self.result.firmware_pids.append(self.fw.pid)
        self.say(f"{self.fw.kind} pid {self.fw.pid} (start {self.fw.starts})")
        if self.gcs is None:
            self.gcs = GroundStation(self.fw.ports.gcs, self.fw.kind, self.spec.speedup, log=self.say)

    def run(self) -> None:
        from .flights import PLANS, Trajectory

        spec = self.spec
        plan = PLANS[spec.plan]
        self.boot()
        if spec.daemon:
            self.start_daemon()
        gcs = self.gcs
        assert gcs is not None
        self.mark("boot")
        gcs.wait_ready()
        self.mark("estimator ready")
        if spec.daemon:
            self._wait_for_daemon()
        origin = gcs.takeoff(plan.takeoff_m)
        self.mark("airborne")
        traj = Trajectory(plan)
        origin = origin + [0.0, 0.0, -plan.takeoff_m]
        if spec.restart_after_s is not None:
            self._restart_in_flight(traj, origin)
        else:
            gcs.fly(traj, origin)
            self.mark("plan flown")
            gcs.land()
            self.mark("landed, disarmed")
        self._read_firmware_params()
        gcs.sleep(spec.hold_after_landing_s)
        self.result.ok = True

    def _restart_in_flight(self, traj, origin) -> None:
        """Fly into the plan, kill the firmware by pid, boot it again (a reboot: the vehicle starts
        on the ground again), wait for its estimator, take off and land."""
        import threading

        gcs = self.gcs
        assert gcs is not None and self.spec.restart_after_s is not None
        t_kill = gcs.now() + self.spec.restart_after_s
        abort = threading.Event()
        flying = threading.Thread(target=_quiet(gcs.fly), args=(traj, origin, abort), daemon=True)
        flying.start()
        gcs.wait(lambda s: s.t_s is not None and s.t_s >= t_kill, self.spec.restart_after_s + 5.0, "the kill time")
        abort.set()  # no setpoint of this flight may reach the next boot
        flying.join(timeout=5.0)
        self.mark("firmware killed")
        self.fw.stop()
        gcs.forget()
        self.boot()
        self.mark("firmware restarted")
        gcs.wait_ready()
        self.mark("estimator ready again")
        gcs.takeoff(3.0)
        self.mark("airborne again")
        gcs.land()
        self.mark("landed, disarmed")

    def _read_firmware_params(self) -> None:
        gcs = self.gcs
        assert gcs is not None
        names = ("MOT_THST_HOVER",) if self.fw.kind == "ardupilot" else ("MPC_THR_HOVER",)
        for name in names:
            try:
                self.result.firmware_params[name] = gcs.param(name)
            except Exception as exc:  # a missing figure, not a failed flight
                self.say(f"parameter {name}: {exc}")

    def close(self) -> None:
        """Stop everything this session started, by pid, in order: daemon, ground station, firmware."""
        try:
            self.stop_daemon()
        finally:
            if self.listener is not None:
                self.result.listener = self.listener.close()
            if self.gcs is not None:
                self.gcs.close()
            self.fw.stop()
            self.result.files["firmware_logs"] = json.dumps([str(p) for p in self.fw.logs()])
            self.result.wall_s = round(time.monotonic() - self.t0, 3)
            self._log.close()


class _Listener:
    """A second MAVLink listener (as a ground station beside the daemon would be): what arrives
    on a UDP port, counted by message and sender, with the last DEBUG_VECT and NAMED_VALUE_FLOATs."""

    def __init__(self, port: int):
        import threading

        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega")
        self.heard: dict[str, int] = {}
        self.senders: dict[str, int] = {}
        self.last: dict[str, dict] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-out-listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            name = msg.get_type()
            if name in ("DEBUG_VECT", "NAMED_VALUE_FLOAT"):
                name = f"{name}:{msg.name}"
                self.last[name] = msg.to_dict()
            self.heard[name] = self.heard.get(name, 0) + 1
            who = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
            self.senders[who] = self.senders.get(who, 0) + 1

    def close(self) -> dict:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()
        return {"heard": self.heard, "senders": self.senders, "last": self.last}


def _quiet(fn):
    def run(*args):
        try:
            fn(*args)
        except Exception:  # the firmware was killed under it
            pass
    return run


def main(argv: list[str]) -> int:
    spec_path = Path(argv[0])
    spec = SessionSpec.from_json(spec_path.read_text())
    s = _Session(spec, spec_path.parent)
    try:
        s.run()
    except Exception as exc:  # every failure goes into the result, with its trace in the log
        s.result.ok, s.result.error = False, f"{type(exc).__name__}: {exc}"
        s.say(traceback.format_exc())
    finally:
        s.close()
        (spec_path.parent / RESULT).write_text(json.dumps(dataclasses.asdict(s.result), indent=1))
    return 0 if s.result.ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
