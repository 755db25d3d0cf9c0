"""``pi-observer run``: the live daemon, config/service.toml with every key overridable by a flag."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import sys
import time
from pathlib import Path

from .cli import positive_float
from .config import CONFIG_DIR, ConfigError
from .service_config import LOG_FORMATS, LOG_LEVELS, SOURCES, ServiceConfig, check_rerun_mode, load_service_config

# flag dest -> (section, key) of config/service.toml
OVERRIDES = {
    "source": ("source", "kind"), "connect": ("source", "connect"), "local_port": ("source", "local_port"),
    "target_system": ("source", "target_system"), "position_source": ("source", "position_source"),
    "mavsdk_position_time": ("source", "mavsdk_position_time"), "paper": ("estimator", "paper"),
    "queue_size": ("loop", "queue_size"), "link_timeout": ("loop", "link_timeout_s"),
    "rerun": ("sinks", "rerun"), "rerun_save": ("sinks", "rerun_save"), "csv": ("sinks", "csv"),
    "jsonl": ("sinks", "jsonl"), "mavlink_out": ("sinks", "mavlink_out"),
    "log_format": ("log", "format"), "log_level": ("log", "level"), "signing_key": ("source", "signing_key"),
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
                    "sinks. Settings come from --config; every flag overrides its key. SIGTERM/SIGINT stop "
                    "cleanly (sinks flushed, exit 0).",
        epilog="URLs: udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT, serial://DEV:BAUD "
               "(or udpin:, udpout:, tcp:, /dev/ttyX,BAUD). Example: pi-observer run --connect "
               "udpin://127.0.0.1:14540 --rerun spawn --csv run.csv",
    )
    p.add_argument("--config", type=Path, default=CONFIG_DIR / "service.toml", metavar="FILE",
                   help="service configuration (default: config/service.toml)")
    p.add_argument("--connect", metavar="URL", help="telemetry link [source.connect]")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (32 bytes or 64 hex digits, mode 0600): unsigned and wrongly "
                        "signed frames are rejected and counted [source.signing_key]")
    p.add_argument("--source", choices=SOURCES, help="how the link is read [source.kind]")
    p.add_argument("--local-port", type=int, metavar="PORT", help="udpout: fixed local port [source.local_port]")
    p.add_argument("--target-system", type=int, metavar="N", help="vehicle system id, 0 = first autopilot [source.target_system]")
    p.add_argument("--position-source", metavar="MSG",
                   help="auto, LOCAL_POSITION_NED, ODOMETRY, GLOBAL_POSITION_INT [source.position_source]")
    p.add_argument("--mavsdk-position-time", choices=("matched", "receiver"), help="[source.mavsdk_position_time]")
    p.add_argument("--rate", type=_rate, action="append", default=[], metavar="MSG=HZ",
                   help="requested stream rate, repeatable; 0 = leave alone [source.rates]")
    p.add_argument("--paper", action=argparse.BooleanOptionalAction, default=None,
                   help="also run the paper's literal observer [estimator.paper]")
    p.add_argument("--queue-size", type=int, metavar="N", help="bound of the sample queue [loop.queue_size]")
    p.add_argument("--link-timeout", type=positive_float, metavar="S",
                   help="silence that counts as a lost link [loop.link_timeout_s]")
    p.add_argument("--rerun", type=_rerun_mode, metavar="MODE",
                   help="off | spawn | save:FILE | serve[:ADDR] | connect[:URL] [sinks.rerun]")
    p.add_argument("--rerun-save", metavar="FILE", help="also write the recording to an .rrd [sinks.rerun_save]")
    p.add_argument("--csv", metavar="FILE", help="estimates as CSV [sinks.csv]")
    p.add_argument("--jsonl", metavar="FILE", help="estimates as JSON lines [sinks.jsonl]")
    p.add_argument("--mavlink-out", metavar="URL", help="send estimates over MAVLink, udpout:HOST:PORT [sinks.mavlink_out]")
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
async def serve(cfg: ServiceConfig, sinks: list, duration_s: float | None = None):
    """Build source, estimator and daemon from ``cfg`` and run; returns the Summary."""
    from .daemon import Daemon, SdNotify, build_source
    from .estimator import Estimator

    source = build_source(cfg)
    est = Estimator(cfg.flight, paper=cfg.estimator.paper, reboot_back_s=cfg.estimator.reboot_back_s,
                    attitude_stale_s=cfg.estimator.attitude_stale_s)
    daemon = Daemon(source, est, sinks, link_timeout_s=cfg.loop.link_timeout_s, status_s=cfg.loop.status_s,
                    notify=SdNotify(), connect=cfg.source.connect)
    return await daemon.run(duration_s)


def _cmd_run(args) -> int:
    from .daemon import SinkSetupError

    try:
        cfg = apply_overrides(load_service_config(args.config), args)
    except ConfigError as exc:
        print(f"pi-observer run: error: {exc}", file=sys.stderr)
        return 2
    setup_logging(cfg.log.format, cfg.log.level)
    if cfg.source.signing_key:
        from .sources.signing import SigningKeyError, load_key

        try:
            load_key(cfg.source.signing_key)
        except SigningKeyError as exc:
            print(f"pi-observer run: error: source.signing_key: {exc}", file=sys.stderr)
            return 2
    try:
        from .daemon import build_sinks

        sinks = build_sinks(cfg)
    except SinkSetupError as exc:
        print(f"pi-observer run: error: {exc}", file=sys.stderr)
        return 2
    try:
        summary = asyncio.run(serve(cfg, sinks, args.duration))
    except OSError as exc:  # the link could not be opened (port in use, no such device); sinks closed
        print(f"pi-observer run: error: source.connect {cfg.source.connect}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return 130
    if cfg.log.format == "text":
        for line in summary.lines():
            print(line, file=sys.stderr)
    return 1 if summary.failed else 0
