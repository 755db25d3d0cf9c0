"""``sitl-plant``: fly a scenario and talk MAVLink like a PX4 autopilot (real time or faster).

In-process use (tests, daemons)::

    runner = PlantRunner(PlantOptions(scenario="figure8", out="udpin:127.0.0.1:0", speed=1.0))
    runner.open(); port = runner.local_address[1]
    thread = runner.start()          # or runner.run() in the foreground
    ...; runner.stop(); thread.join()
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

from .autopilot import Autopilot, default_params
from .emitter import DEFAULT_RATES_HZ, FIXED_UNIX_EPOCH_US, PX4_MAIN_MODES, Emitter, EmitterConfig, Home, sim_us
from .frames import PlantTick
from .links import EndpointError, Link, open_link, parse_endpoint
from .profiles import PROFILES, get_profile
from .scenario import DEFAULT_SCENARIO, Scenario, ScenarioError, list_scenarios, load_scenario
from .sim import Simulation
from .tlog import TlogWriter
from .truthlog import SUFFIXES, TruthWriter

log = logging.getLogger("sitl_plant")

DEFAULT_OUT = "udpout:127.0.0.1:14540"  # PX4 SITL's offboard/API port
_MAX_LAG_S = 0.5  # real time: when this far behind, rebase the clock instead of bursting


@dataclass
class PlantOptions:
    """Everything a run needs; the CLI flags map one to one onto these fields."""

    scenario: str | Scenario = DEFAULT_SCENARIO
    out: str = DEFAULT_OUT
    speed: float = 1.0  # sim seconds per wall second; 0 = as fast as possible
    duration_s: float | None = None  # None: the scenario's duration; math.inf: until stopped
    seed: int | None = None  # None: the scenario's seed
    tlog: str | Path | None = None
    truth: str | Path | None = None
    rates_hz: dict[str, float] = field(default_factory=dict)  # overrides of DEFAULT_RATES_HZ
    mode: str = "OFFBOARD"
    home: Home | None = None  # None: the scenario's home
    profile: str | None = None  # a link profile (sitl_plant.profiles): sensors and stream rates


@dataclass
class RunStats:
    """What a run did (logged at the end, returned by ``PlantRunner.run``)."""

    ticks: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    frames_sent: int = 0
    bytes_sent: int = 0
    sent: dict[str, int] = field(default_factory=dict)
    received: dict[str, int] = field(default_factory=dict)
    tlog_records: int = 0
    truth_rows: int = 0
    stopped: bool = False


class PlantRunner:
    """Simulation + emitter + autopilot driven against one link, paced by ``speed``."""

    def __init__(self, options: PlantOptions, link: Link | None = None):
        """``link``: an already open transport to use instead of opening ``options.out``."""
        self.options = options
        sc = options.scenario
        self.scenario = load_scenario(sc) if isinstance(sc, str) else sc
        rates = dict(options.rates_hz)
        if options.profile is not None:
            prof = get_profile(options.profile)
            self.scenario = dataclasses.replace(self.scenario, sensors=prof.apply(self.scenario.sensors))
            rates = {**prof.rates_hz, **rates}  # --rate flags win over the profile
        if options.speed < 0 or not math.isfinite(options.speed):
            raise ValueError(f"speed must be >= 0 (0 = as fast as possible), got {options.speed}")
        self.sim = Simulation(self.scenario, seed=options.seed)
        s = self.scenario
        self.home = options.home or Home(s.home_lat_deg, s.home_lon_deg, s.home_alt_m)
        # Reproducible payloads from a seed; otherwise SYSTEM_TIME tells the wall time of boot.
        epoch = FIXED_UNIX_EPOCH_US if options.seed is not None else time.time_ns() // 1000
        sens = s.sensors
        pos_var = sens.pos_noise_m**2 + (sens.ekf_pos_error_m**2 if sens.position_model == "ekf" else 0.0)
        self.emitter = Emitter(
            EmitterConfig(
                home=self.home, rates_hz=rates, mode=options.mode, unix_epoch_us=epoch,
                pos_var_m2=pos_var, att_var_rad2=sens.att_noise_rad**2,
                vel_var_m2_s2=s.ekf_vel_noise_mps**2,
            )
        )
        self.autopilot = Autopilot(self.emitter, default_params(s.controller.hover_thrust))
        self.duration_s = s.duration_s if options.duration_s is None else options.duration_s
        if not self.duration_s > 0:
            raise ValueError(f"duration must be > 0, got {self.duration_s}")
        self.endpoint = parse_endpoint(options.out)
        self.link: Link | None = link
        self._opened = False
        self.stats = RunStats()
        self._stop = threading.Event()
        self._tlog: TlogWriter | None = None
        self._truth: TruthWriter | None = None
        self._last_sent_us = 0

    @property
    def fast(self) -> bool:
        """True when running as fast as possible."""
        return self.options.speed == 0

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Bound (host, port) of a UDP/TCP link after ``open`` (read the port of ``:0`` here)."""
        return getattr(self.link, "local_address", None)

    def open(self) -> None:
        """Open the link and the log files (idempotent); raises EndpointError/OSError."""
        if self._opened:
            return
        if self.link is None:
            self.link = open_link(self.endpoint)
        self._opened = True
        try:
            if self.options.tlog is not None:
                self._tlog = TlogWriter(self.options.tlog)
            if self.options.truth is not None:
                self._truth = TruthWriter(self.options.truth, self.home)
        except Exception:
            self._close()
            raise
        pace = "as fast as possible" if self.fast else f"{self.options.speed:g}x real time"
        log.info(
            "scenario %s (%s), seed %d, %s s at %g Hz, %s; home %.6f, %.6f, %.1f m",
            self.scenario.name, self.scenario.source, self.sim.seed, f"{self.duration_s:g}",
            self.scenario.internal_rate_hz, pace, self.home.lat_deg, self.home.lon_deg, self.home.alt_m,
        )
        if self.options.profile is not None:
            log.info("link profile %s: %s", self.options.profile, PROFILES[self.options.profile].description)
        log.info("MAVLink 2 as PX4 sysid %d compid %d: %s", self.emitter.config.system_id,
                 self.emitter.config.component_id, self.link.describe())
        if self._tlog:
            log.info("tlog -> %s", self._tlog.path)
        if self._truth:
            log.info("truth -> %s", self._truth.path)
        fast_rates = [n for n in DEFAULT_RATES_HZ if self.emitter.scheduler.rate_hz(n) > self.scenario.internal_rate_hz]
        if fast_rates:
            log.warning("rates above the internal rate (%g Hz) are capped: %s",
                        self.scenario.internal_rate_hz, ", ".join(fast_rates))

    def stop(self) -> None:
        """Ask a running ``run`` to finish after the current tick (thread- and signal-safe)."""
        self._stop.set()

    def start(self) -> threading.Thread:
        """``open`` then ``run`` in a daemon thread; ``stop()`` and ``join()`` it."""
        self.open()
        th = threading.Thread(target=self.run, name="sitl-plant", daemon=True)
        th.start()
        return th

    def run(self) -> RunStats:
        """Fly until the duration is reached or ``stop()``; closes link and logs; returns stats."""
        self.open()
        link = self.link
        assert link is not None
        sim, speed = self.sim, self.options.speed
        n_ticks = math.inf if math.isinf(self.duration_s) else int(round(self.duration_s / sim.dt_s))
        wall0 = time.monotonic()
        t0 = sim.t_s
        try:
            while self.stats.ticks < n_ticks and not self._stop.is_set():
                tick = sim.step()
                if speed > 0:
                    target = wall0 + (tick.truth.t_s - t0) / speed
                    self._serve_until(target, wall0, t0, sim_us(tick.truth.t_s))
                    lag = time.monotonic() - target
                    if lag > _MAX_LAG_S:
                        log.warning("%.2f s behind real time: rebasing the clock", lag)
                        wall0 += lag
                else:
                    self._serve(link.poll(0.0), self._last_sent_us)
                self._send(self.autopilot.on_tick(tick), tick)
                if self._truth is not None:
                    self._truth.write(tick)
                self.stats.ticks += 1
                self.stats.sim_s = tick.truth.t_s
        finally:
            self.stats.stopped = self._stop.is_set()
            self.stats.wall_s = time.monotonic() - wall0
            self._close()
            self._report()
        return self.stats

    # -- internals ------------------------------------------------------------------------
    def _serve_until(self, target: float, wall0: float, t0: float, tick_us: int) -> None:
        """Real time: answer clients until the wall clock reaches ``target`` (the tick at ``tick_us``).
        Answers carry the wall clock's sim time, never past the tick not yet sent: a plant that fell
        behind (a loaded machine) must not stamp a reply, or restart a stream, in its own future."""
        link = self.link
        assert link is not None
        while True:
            remaining = target - time.monotonic()
            chunks = link.poll(max(0.0, remaining) if not self._stop.is_set() else 0.0)
            if chunks:
                now = min(sim_us(t0 + (time.monotonic() - wall0) * self.options.speed), tick_us)
                self._serve(chunks, max(self._last_sent_us, now))
            if remaining <= 0 or self._stop.is_set():
                return

    def _serve(self, chunks: list[bytes], now_us: int) -> None:
        for data in chunks:
            self._send(self.autopilot.on_bytes(data, now_us), None)

    def _send(self, frames: list[bytes], tick: PlantTick | None) -> None:
        if tick is not None:
            self._last_sent_us = sim_us(tick.truth.t_s)
        if not frames:
            return
        link = self.link
        assert link is not None
        if self._tlog is not None:
            if self.fast:  # sim time on the plant's UNIX clock (the one SYSTEM_TIME reports)
                stamp = self.emitter.config.unix_epoch_us + self._last_sent_us
            else:
                stamp = time.time_ns() // 1000
        for f in frames:
            link.send(f)
            if self._tlog is not None:
                self._tlog.write(stamp, f)
        self.stats.frames_sent += len(frames)
        self.stats.bytes_sent += sum(len(f) for f in frames)

    def _close(self) -> None:
        for obj in (self._tlog, self._truth, self.link):
            if obj is None:
                continue
            try:
                obj.close()
            except Exception:  # closing must not hide the run's own error
                log.exception("error while closing %r", obj)

    def _report(self) -> None:
        st = self.stats
        st.sent = dict(self.emitter.sent_counts)
        st.received = dict(self.autopilot.received_counts)
        st.tlog_records = self._tlog.count if self._tlog else 0
        st.truth_rows = self._truth.count if self._truth else 0
        why = "stopped" if st.stopped else "finished"
        log.info("%s after %d ticks, %.2f s sim in %.2f s wall; sent %d frames (%d bytes)",
                 why, st.ticks, st.sim_s, st.wall_s, st.frames_sent, st.bytes_sent)
        log.info("sent: %s", ", ".join(f"{k} {v}" for k, v in sorted(st.sent.items())) or "nothing")
        log.info("received: %s", ", ".join(f"{k} {v}" for k, v in sorted(st.received.items())) or "nothing")
        if self.autopilot.bad_bytes:
            log.info("ignored %d bytes of garbage input", self.autopilot.bad_bytes)
        if self._tlog:
            log.info("tlog %s: %d records", self._tlog.path, st.tlog_records)
        if self._truth:
            log.info("truth %s: %d rows", self._truth.path, st.truth_rows)


# -- command line -------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``sitl-plant: error: argument --x: ...``) and exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")


def _speed(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be >= 0 (0 = as fast as possible), got {text!r}")
    return v


def _duration(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not v > 0 or math.isnan(v):
        raise argparse.ArgumentTypeError(f"must be > 0 seconds (or inf), got {text!r}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return v


def _endpoint(text: str) -> str:
    try:
        parse_endpoint(text)
    except EndpointError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _truth_path(text: str) -> Path:
    p = Path(text)
    if p.suffix.lower() not in SUFFIXES:
        raise argparse.ArgumentTypeError(f"must end in .csv or .parquet, got {text!r}")
    return p


def _rate(text: str) -> tuple[str, float]:
    name, sep, hz = text.partition("=")
    name = name.strip().upper()
    if not sep or name not in DEFAULT_RATES_HZ:
        raise argparse.ArgumentTypeError(
            f"expected MESSAGE=HZ with MESSAGE one of {', '.join(DEFAULT_RATES_HZ)}, got {text!r}"
        )
    try:
        v = float(hz)
    except ValueError:
        raise argparse.ArgumentTypeError(f"rate of {name} must be a number of Hz, got {hz!r}") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"rate of {name} must be >= 0 Hz (0 disables), got {hz!r}")
    return name, v


def _home(text: str) -> Home:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT (degrees, degrees, m AMSL), got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"latitude/longitude out of range in {text!r}")
    return Home(lat, lon, alt)


def build_parser() -> argparse.ArgumentParser:
    """The ``sitl-plant`` argument parser."""
    rates = ", ".join(f"{k} {v:g}" for k, v in DEFAULT_RATES_HZ.items())
    p = _Parser(
        prog="sitl-plant",
        description="A simulated quadcopter that flies a scenario and talks MAVLink 2 like a PX4 "
        "autopilot (sysid 1, compid 1): telemetry streams, commands, parameters, timesync.",
        epilog="connection strings: udpout:HOST:PORT, udpin:HOST:PORT, udp:HOST:PORT (= udpin), "
        "tcpin:HOST:PORT, tcp:HOST:PORT (= tcpout), or MAVSDK style udpin://, udpout://, tcpin://, "
        "tcpout://, serial://DEV:BAUD (also DEV,BAUD). Listening endpoints with no host bind 127.0.0.1; "
        "udpin/tcpin send to whoever talked last. Default rates (Hz): " + rates + ". "
        "Example: sitl-plant --scenario figure8 --out udpout:127.0.0.1:14540 --tlog run.tlog --truth run.csv",
    )
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME|PATH",
                   help=f"scenario name (see --list-scenarios) or a .toml file (default {DEFAULT_SCENARIO})")
    p.add_argument("--list-scenarios", action="store_true", help="print the bundled scenarios and exit")
    p.add_argument("--out", default=DEFAULT_OUT, type=_endpoint, metavar="URL",
                   help=f"MAVLink endpoint (default {DEFAULT_OUT}, PX4 SITL's offboard port)")
    p.add_argument("--tlog", type=Path, metavar="FILE", help="write every frame sent to a .tlog (QGC/MAVProxy format)")
    p.add_argument("--truth", type=_truth_path, metavar="FILE",
                   help="write the simulator truth per tick, keyed by time_boot_ms (.csv or .parquet)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=_speed, default=1.0, metavar="X",
                      help="sim seconds per wall second (default 1 = real time; 0 = as fast as possible)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible (same as --speed 0)")
    p.add_argument("--duration", type=_duration, metavar="S",
                   help="seconds of sim time to run (default: the scenario's; inf = until stopped)")
    p.add_argument("--seed", type=_seed, metavar="N",
                   help="random seed (default: the scenario's); a seed also fixes SYSTEM_TIME's epoch, "
                   "so the same seed gives the same bytes")
    p.add_argument("--rate", type=_rate, action="append", default=[], metavar="MSG=HZ",
                   help="stream rate of one message (repeatable; 0 disables), e.g. --rate ATTITUDE=50")
    p.add_argument("--mode", default="OFFBOARD", choices=sorted(PX4_MAIN_MODES), type=str.upper,
                   help="PX4 flight mode reported in HEARTBEAT (default OFFBOARD)")
    p.add_argument("--home", type=_home, metavar="LAT,LON,ALT", help="override the scenario's home")
    p.add_argument("--profile", choices=sorted(PROFILES), metavar="NAME",
                   help="link profile: sensors and stream rates of a real link ("
                   + "; ".join(f"{k}: {v.description}" for k, v in PROFILES.items())
                   + "); --rate flags apply on top")
    verb = p.add_mutually_exclusive_group()
    verb.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    verb.add_argument("-q", "--quiet", action="store_true", help="warnings only")
    return p


def options_from_args(args: argparse.Namespace) -> PlantOptions:
    """Map parsed flags onto PlantOptions."""
    return PlantOptions(
        scenario=args.scenario,
        out=args.out,
        speed=0.0 if args.fast else args.speed,
        duration_s=args.duration,
        seed=args.seed,
        tlog=args.tlog,
        truth=args.truth,
        rates_hz=dict(args.rate),
        mode=args.mode,
        home=args.home,
        profile=args.profile,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sitl-plant``; returns the exit status (2 for bad flags)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.list_scenarios:
        for name in list_scenarios():
            try:
                desc = load_scenario(name).description
            except ScenarioError as exc:
                desc = f"(invalid: {exc})"
            print(f"{name}\t{desc}")
        return 0
    try:
        runner = PlantRunner(options_from_args(args))
    except ScenarioError as exc:
        parser.error(f"argument --scenario: {exc}")
    except ValueError as exc:
        parser.error(str(exc))
    try:
        runner.open()
    except (EndpointError, OSError) as exc:
        flag = "--out"
        if isinstance(exc, OSError) and exc.filename is not None:
            flag = "--tlog" if str(exc.filename) == str(args.tlog) else "--truth"
        parser.error(f"argument {flag}: {exc}")

    def _on_signal(signum: int, _frame: object) -> None:
        log.info("%s received: stopping", signal.Signals(signum).name)
        runner.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)
    runner.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
