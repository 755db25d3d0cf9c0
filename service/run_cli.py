"""``pi-observer run``: the live daemon; one configuration file (--config), every key overridable by a flag."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import sys
import time

from .cli_args import add_config, add_csv, add_paper, add_rrd, add_sysid, positive_float, usage_error
from .config import ConfigError
from .rerun_mode import check_rerun_mode
from .service_config import LOG_FORMATS, LOG_LEVELS, SOURCES, ServiceConfig, load_service_config

PROG = "pi-observer run"
# flag dest -> (section, key) of the configuration file
OVERRIDES = {
    "source": ("source", "kind"), "connect": ("source", "connect"), "local_port": ("source", "local_port"),
    "sysid": ("source", "target_system"), "position_source": ("source", "position_source"),
    "mavsdk_position_time": ("source", "mavsdk_position_time"), "paper": ("estimator", "paper"),
    "queue_size": ("loop", "queue_size"), "link_timeout": ("loop", "link_timeout_s"),
    "rerun": ("sinks", "rerun"), "rrd": ("sinks", "rrd"), "csv": ("sinks", "csv"),
    "jsonl": ("sinks", "jsonl"), "mavlink_out": ("sinks", "mavlink_out"),
    "log_format": ("log", "format"), "log_level": ("log", "level"), "signing_key": ("source", "signing_key"),
    "tlog": ("sinks", "tlog"), "truth": ("source", "truth"),
}


def _rerun_mode(text: str) -> str:
    try:
        return check_rerun_mode(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _rate(text: str) -> tuple[str, float]:
    name, sep, hz = text.partition("=")
    try:
        return name.strip().upper(), float(hz) if sep else math.nan
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MESSAGE=HZ, got {text!r}") from None


def add_run_command(sub) -> None:
    """Register ``pi-observer run`` on the subcommand parsers."""
    p = sub.add_parser(
        "run", help="the live daemon: MAVLink telemetry -> observer -> Rerun / CSV / MAVLink",
        description="Read position and attitude telemetry from a PX4/MAVLink autopilot, run the flight "
                    "observer (and optionally the paper's) in real time and stream the estimates to the "
                    "sinks. Settings come from --config; every flag overrides its key [section.key]. Every "
                    "output is checked before the link is opened (exit 2, naming the flag). SIGTERM/SIGINT "
                    "stop cleanly: sinks flushed, the summary and the accuracy report (as replay's) printed; "
                    "exit 0, or 1 when an output lost data or the estimation loop failed.",
        epilog="URLs: udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT, serial://DEV:BAUD "
               "(or udpin:, udpout:, tcp:, /dev/ttyX,BAUD). Example: pi-observer run --connect "
               "udpin://127.0.0.1:14540 --rerun serve --rrd run.rrd --csv run.csv",
    )
    add_config(p)
    p.add_argument("--connect", metavar="URL", help="telemetry link [source.connect]")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (32 bytes or 64 hex digits, mode 0600): unsigned and wrongly "
                        "signed frames are rejected and counted [source.signing_key]")
    p.add_argument("--source", choices=SOURCES, help="how the link is read [source.kind]")
    p.add_argument("--local-port", type=int, metavar="PORT", help="udpout: fixed local port [source.local_port]")
    add_sysid(p, "vehicle system id, 0 = the first autopilot heard [source.target_system]")
    p.add_argument("--position-source", metavar="MSG",
                   help="auto, LOCAL_POSITION_NED, ODOMETRY, GLOBAL_POSITION_INT [source.position_source]")
    p.add_argument("--mavsdk-position-time", choices=("matched", "receiver"), help="[source.mavsdk_position_time]")
    p.add_argument("--rate", type=_rate, action="append", default=[], metavar="MSG=HZ",
                   help="requested stream rate, repeatable; 0 = leave alone, -1 = stop it [source.rates]")
    p.add_argument("--truth", action=argparse.BooleanOptionalAction, default=None,
                   help="ask a simulator for its truth, by autopilot: SIM_STATE (ArduPilot), HIL_STATE_QUATERNION "
                        "(PX4), at [source.truth_hz]; scored in the report (default off: a real vehicle has none) "
                        "[source.truth]")
    add_paper(p, None, " [estimator.paper]")
    p.add_argument("--queue-size", type=int, metavar="N", help="bound of the sample queue [loop.queue_size]")
    p.add_argument("--link-timeout", type=positive_float, metavar="S",
                   help="silence that counts as a lost link [loop.link_timeout_s]")
    p.add_argument("--rerun", type=_rerun_mode, metavar="MODE",
                   help="live viewer: off | spawn | connect[:URL] | serve[:HOST[:PORT]] [sinks.rerun]")
    add_rrd(p, "write the Rerun recording to FILE, with or without a live viewer [sinks.rrd]")
    p.add_argument("--rerun-save", dest="rrd", metavar="FILE", help=argparse.SUPPRESS)  # the old name of --rrd
    add_csv(p, "estimates as CSV, on disk within 1 s [sinks.csv]")
    p.add_argument("--jsonl", metavar="FILE", help="estimates, truth and events as JSON lines [sinks.jsonl]")
    p.add_argument("--mavlink-out", metavar="URL",
                   help="send estimates over MAVLink, udpout:HOST:PORT [sinks.mavlink_out]")
    p.add_argument("--tlog", metavar="FILE",
                   help="capture every MAVLink frame received as a .tlog (receiver's wall-clock stamps, frames as "
                        "received; on disk within 1 s); `pi-observer replay FILE` gives this run's estimates. "
                        "pymavlink source only (MAVSDK hands over no raw frames) [sinks.tlog]")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="stop by itself after S seconds (default: run until stopped)")
    p.add_argument("--log-format", choices=LOG_FORMATS, help="stderr log format [log.format]")
    p.add_argument("--log-level", choices=LOG_LEVELS, help="[log.level]")
    p.set_defaults(func=_cmd_run)


def apply_overrides(cfg: ServiceConfig, args: argparse.Namespace) -> ServiceConfig:
    """The config with the flags given on the command line; ConfigError names the flag."""
    for dest, (section, key) in OVERRIDES.items():
        value = getattr(args, dest, None)
        if value is None:
            continue
        try:
            cfg = cfg.replace(section, **{key: value})
        except ValueError as exc:
            raise ConfigError(f"--{dest.replace('_', '-')}: {str(exc).split(':', 1)[-1].strip()}") from None
    if getattr(args, "rate", None):
        rates = dict(cfg.source.rates)
        for name, hz in args.rate:
            rates[name] = hz
        try:
            cfg = cfg.replace("source", rates=rates)
        except ValueError as exc:
            raise ConfigError(f"--rate: {str(exc).split(':', 1)[-1].strip()}") from None
    return cfg


def _named(args: argparse.Namespace, dest: str, cfg: ServiceConfig) -> str:
    """How the user said it: the flag if given, else the configuration key and file."""
    if getattr(args, dest, None) is not None:
        return f"--{dest.replace('_', '-')}"
    section, key = OVERRIDES[dest]
    return f"{cfg.path}: {section}.{key}"


def preflight(cfg: ServiceConfig, args: argparse.Namespace) -> None:
    """Every output checked before the link is opened; PreflightError names the flag or key."""
    from .preflight import PreflightError, check_extra, check_output_file, check_rerun_live

    if cfg.source.kind == "mavsdk":
        check_extra("mavsdk", "mavsdk", f"{_named(args, 'source', cfg)} mavsdk")
        if cfg.sinks.tlog:
            raise PreflightError(f"{_named(args, 'tlog', cfg)}: the MAVSDK source hands over no raw MAVLink frames "
                                 f"to capture; use the pymavlink source ({_named(args, 'source', cfg)} pymavlink)")
    sk = cfg.sinks
    if sk.rerun != "off":
        check_rerun_live(sk.rerun, _named(args, "rerun", cfg))
    for dest in ("rrd", "csv", "jsonl", "tlog"):
        if getattr(sk, dest):
            check_output_file(getattr(sk, dest), _named(args, dest, cfg))


# -- structured logs -------------------------------------------------------------------------------
def _kv(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (int, bool)) or v is None:
        return json.dumps(v)
    if isinstance(v, str):
        return v if v and all(c not in v for c in ' ="\n\t') else json.dumps(v)
    return json.dumps(v, default=str, separators=(",", ":"))


def _record_fields(record: logging.LogRecord) -> dict:
    out = {"ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(record.created)) + f".{int(record.msecs):03d}",
           "level": record.levelname.lower(), "logger": record.name, "msg": record.getMessage()}
    out.update(getattr(record, "fields", None) or {})
    return out


class KvFormatter(logging.Formatter):
    """key=value per line (logfmt)."""

    def format(self, record: logging.LogRecord) -> str:
        line = " ".join(f"{k}={_kv(v)}" for k, v in _record_fields(record).items())
        if record.exc_info:
            line += " exc=" + json.dumps(self.formatException(record.exc_info))
        return line


class JsonFormatter(logging.Formatter):
    """One JSON object per line."""

    def format(self, record: logging.LogRecord) -> str:
        d = _record_fields(record)
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


class TextFormatter(logging.Formatter):
    """Human: time level logger: message key=value..."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        fields = getattr(record, "fields", None)
        if fields and record.getMessage() != "summary":
            line += " " + " ".join(f"{k}={_kv(v)}" for k, v in fields.items())
        return line


def setup_logging(fmt: str = "kv", level: str = "info") -> None:
    """Route all logging to stderr in the chosen format."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter({"kv": KvFormatter, "json": JsonFormatter, "text": TextFormatter}[fmt]())
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=[handler], force=True)
    if level != "debug":
        logging.getLogger("mavsdk").setLevel(logging.WARNING)


# -- the command ------------------------------------------------------------------------------------
def build_daemon(cfg: ServiceConfig, sinks: list, notify=None):
    """The daemon ``pi-observer run`` serves: source, estimator and loop from ``cfg``, writing to
    ``sinks`` (``notify``: systemd's notify socket by default)."""
    from .daemon import Daemon, SdNotify, build_source
    from .estimator import Estimator

    est = Estimator(cfg.flight, paper=cfg.estimator.paper, reboot_back_s=cfg.estimator.reboot_back_s,
                    attitude_stale_s=cfg.estimator.attitude_stale_s)
    return Daemon(build_source(cfg), est, sinks, link_timeout_s=cfg.loop.link_timeout_s, status_s=cfg.loop.status_s,
                  notify=SdNotify() if notify is None else notify, connect=cfg.source.connect)


async def serve(cfg: ServiceConfig, sinks: list, duration_s: float | None = None, daemon=None):
    """Build the daemon from ``cfg`` (unless given) and run it; returns (Summary, Daemon)."""
    daemon = build_daemon(cfg, sinks) if daemon is None else daemon
    return await daemon.run(duration_s), daemon


def _cmd_run(args) -> int:
    from .daemon import SinkSetupError
    from .preflight import PreflightError

    try:
        cfg = apply_overrides(load_service_config(args.config), args)
        preflight(cfg, args)
    except (ConfigError, PreflightError) as exc:
        return usage_error(PROG, exc)
    setup_logging(cfg.log.format, cfg.log.level)
    if cfg.source.signing_key:
        from .sources.signing import SigningKeyError, load_key

        try:
            load_key(cfg.source.signing_key)
        except SigningKeyError as exc:
            return usage_error(PROG, f"source.signing_key: {exc}")
    try:
        from .daemon import build_sinks

        sinks = build_sinks(cfg)
    except SinkSetupError as exc:
        return usage_error(PROG, exc)
    from .live_score import LiveScore

    score = LiveScore(cfg.flight.position_noise_m, cfg.estimator.reboot_back_s, label=cfg.source.connect)
    try:
        daemon = build_daemon(cfg, sinks + [score])  # the link capture ([sinks] tlog) opens here
    except SinkSetupError as exc:
        for s in sinks:
            s.close()
        return usage_error(PROG, exc)
    try:
        summary, daemon = asyncio.run(serve(cfg, [], args.duration, daemon))
    except OSError as exc:  # the link could not be opened (port in use, no such device); sinks closed
        print(f"{PROG}: error: source.connect {cfg.source.connect}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return 130
    from .replay.report import format_file

    # the message(s) the truth came in, for the report's "truth:" line (SIM_STATE, HIL_STATE_QUATERNION)
    vars(score)["truth_name"] = getattr(getattr(daemon.source, "decoder", None), "truth_source", None)
    report = score.report(daemon.estimator, f"{cfg.source.connect} (live)")
    logging.getLogger("pi_observer.daemon").info("accuracy", extra={"fields": {
        k: getattr(report, k) for k in ("duration_s", "samples_used", "rmse_vs_log_mps", "rmse_vs_truth_mps",
                                        "kf_cv_rmse_vs_log_mps", "kf_cv_rmse_vs_truth_mps", "converge_s")}})
    if cfg.log.format == "text":
        for line in summary.lines():
            print(line, file=sys.stderr)
    print(format_file(report), flush=True)
    for name in summary.failed_outputs:
        print(f"{PROG}: error: output failed, data lost: {name}", file=sys.stderr)
    return 1 if summary.failed or summary.failed_outputs else 0
