"""The configuration file: the live service's sections and the observer's, validated once at start.

One TOML may carry [source] [estimator] [loop] [sinks] [log] and the flight observer's [flight]
(else [estimator] observer_config names a file with it, else the packaged observer.toml).
``pi-observer run`` uses every section, ``pi-observer replay`` and ``scripts/demo`` use [estimator]
and [flight] and check the rest. Errors name the key and the file; unknown keys are errors.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pi_common.endpoints import parse_endpoint

from .config import CONFIG_DIR, ConfigError, build_dataclass, load_flight_config, read_toml
from .rerun_mode import check_rerun_mode
from .sources.base import EndpointError, parse_connect

SOURCES = ("pymavlink", "mavsdk")
LOG_FORMATS = ("text", "kv", "json")
LOG_LEVELS = ("debug", "info", "warning", "error")
DEFAULT_RATES_HZ = {"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE_TARGET": 10.0}


def _check_rates(rates: Any) -> dict[str, float]:
    from pymavlink.dialects.v20 import common as mavlink2

    if not isinstance(rates, dict):
        raise ValueError(f"rates: expected a table MESSAGE = HZ, got {rates!r}")
    out = {}
    for name, hz in rates.items():
        if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{name}"):
            raise ValueError(f"rates: {name!r} is not a MAVLink message name")
        if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not (0 <= hz <= 1000 or hz == -1):
            raise ValueError(f"rates: {name} must be a number of Hz in 0..1000, or -1 (stop it), got {hz!r}")
        out[name] = float(hz)
    return out


@dataclass(frozen=True)
class SourceConfig:
    """[source]: where telemetry comes from and what is asked of the vehicle."""

    kind: str = "pymavlink"
    connect: str = "udpin://127.0.0.1:14540"
    local_port: int = 14541
    bind_host: str = ""
    target_system: int = 0
    position_source: str = "auto"
    system_id: int = 1
    component_id: int = 191
    rate_report_s: float = 5.0
    mavsdk_position_time: str = "matched"
    mavsdk_thrust: bool = True
    mavsdk_truth: bool = True
    rates: dict = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    truth: bool = False  # ask for the simulator's truth (SIM_STATE / HIL_STATE_QUATERNION, by autopilot)
    truth_hz: float = 25.0
    signing_key: str = ""  # MAVLink 2 signing key file (mode 0600); "" = signing off
    signing_link_id: int = 0

    def __post_init__(self) -> None:
        if self.kind not in SOURCES:
            raise ValueError(f"kind: expected one of {', '.join(SOURCES)}, got {self.kind!r}")
        try:
            parse_connect(self.connect)
        except EndpointError as exc:
            raise ValueError(f"connect: {exc}") from None
        if not 0 <= self.local_port <= 65535:
            raise ValueError(f"local_port: must be 0..65535, got {self.local_port}")
        if not 0 <= self.target_system <= 255:
            raise ValueError(f"target_system: must be 0 (first autopilot) or 1..255, got {self.target_system}")
        if self.position_source not in ("auto", "LOCAL_POSITION_NED", "ODOMETRY", "GLOBAL_POSITION_INT"):
            raise ValueError(f"position_source: expected auto, LOCAL_POSITION_NED, ODOMETRY or GLOBAL_POSITION_INT, "
                             f"got {self.position_source!r}")
        if not 1 <= self.system_id <= 255 or not 1 <= self.component_id <= 255:
            raise ValueError("system_id: own system/component ids must be 1..255, "
                             f"got {self.system_id}/{self.component_id}")
        if not self.rate_report_s > 0:
            raise ValueError(f"rate_report_s: must be > 0, got {self.rate_report_s}")
        if self.mavsdk_position_time not in ("matched", "receiver"):
            raise ValueError("mavsdk_position_time: expected 'matched' or 'receiver', "
                             f"got {self.mavsdk_position_time!r}")
        if not 0 < self.truth_hz <= 1000:
            raise ValueError(f"truth_hz: must be a number of Hz in (0, 1000], got {self.truth_hz!r}")
        object.__setattr__(self, "rates", _check_rates(self.rates))


@dataclass(frozen=True)
class EstimatorConfig:
    """[estimator]: the observers and the reset policy."""

    observer_config: str = ""  # a file with [flight] ("" = [flight] of this file, else the packaged observer.toml)
    paper: bool = False
    reboot_back_s: float = 1.0
    attitude_stale_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.reboot_back_s > 0:
            raise ValueError(f"reboot_back_s: must be > 0, got {self.reboot_back_s}")
        if not self.attitude_stale_s > 0:
            raise ValueError(f"attitude_stale_s: must be > 0, got {self.attitude_stale_s}")


@dataclass(frozen=True)
class LoopConfig:
    """[loop]: queue bound, link-loss detection and status reporting."""

    queue_size: int = 1024
    link_timeout_s: float = 2.0
    status_s: float = 10.0

    def __post_init__(self) -> None:
        if not 1 <= self.queue_size <= 1_000_000:
            raise ValueError(f"queue_size: must be 1..1000000, got {self.queue_size}")
        if not self.link_timeout_s > 0:
            raise ValueError(f"link_timeout_s: must be > 0, got {self.link_timeout_s}")
        if not self.status_s > 0:
            raise ValueError(f"status_s: must be > 0, got {self.status_s}")


@dataclass(frozen=True)
class SinksConfig:
    """[sinks]: where estimates go ("" = off)."""

    rerun: str = "off"
    rrd: str = ""
    csv: str = ""
    jsonl: str = ""
    mavlink_out: str = ""
    tlog: str = ""  # every frame the pymavlink source receives, as a .tlog (a capture of the link)

    def __post_init__(self) -> None:
        try:
            check_rerun_mode(self.rerun)
        except ValueError as exc:
            raise ValueError(f"rerun: {exc}") from None
        if self.mavlink_out:
            try:
                parse_endpoint(self.mavlink_out, ("udpout",))  # what MavlinkOutSink sends on
            except EndpointError as exc:
                raise ValueError(f"mavlink_out: {exc}") from None


@dataclass(frozen=True)
class LogConfig:
    """[log]: structured logs on stderr."""

    format: str = "kv"
    level: str = "info"

    def __post_init__(self) -> None:
        if self.format not in LOG_FORMATS:
            raise ValueError(f"format: expected one of {', '.join(LOG_FORMATS)}, got {self.format!r}")
        if self.level not in LOG_LEVELS:
            raise ValueError(f"level: expected one of {', '.join(LOG_LEVELS)}, got {self.level!r}")


SECTIONS = {"source": SourceConfig, "estimator": EstimatorConfig, "loop": LoopConfig, "sinks": SinksConfig,
            "log": LogConfig}


@dataclass(frozen=True)
class ServiceConfig:
    """The whole configuration file plus the flight observer's configuration it holds or names."""

    source: SourceConfig = field(default_factory=SourceConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    sinks: SinksConfig = field(default_factory=SinksConfig)
    log: LogConfig = field(default_factory=LogConfig)
    path: Path | None = None
    flight: Any = None  # FlightConfig

    def replace(self, section: str, **changes) -> ServiceConfig:
        """A copy with some keys of one section changed (validated; ValueError names the key)."""
        return dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **changes)})


def load_service_config(path: Path | str | None = None) -> ServiceConfig:
    """Read and validate one configuration file (default: the packaged service.toml) and the
    observer configuration it holds ([flight]) or names ([estimator] observer_config)."""
    from .observer.flight import FlightConfig

    path = Path(path) if path is not None else CONFIG_DIR / "service.toml"
    data = read_toml(path)
    known = (*SECTIONS, "flight")
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{path}: unknown section or key '{unknown[0]}' (known: {', '.join(known)})")
    parts = {name: build_dataclass(cls, data.get(name, {}), name, path) for name, cls in SECTIONS.items()}
    named = parts["estimator"].observer_config
    if "flight" in data:
        if named:
            raise ConfigError(f"{path}: [flight] and key 'estimator.observer_config' both give the observer's "
                              f"settings: keep one")
        flight = build_dataclass(FlightConfig, data["flight"], "flight", path)
    elif named:
        obs = Path(named)
        obs = obs if obs.is_absolute() else path.parent / obs
        flight = load_flight_config(obs)
        _only_flight(obs)
    else:
        flight = load_flight_config(CONFIG_DIR / "observer.toml")
    return ServiceConfig(**parts, path=path, flight=flight)


def _only_flight(path: Path) -> None:
    """A file named by observer_config holds [flight] only (anything else there would be ignored)."""
    extra = sorted(set(read_toml(path)) - {"flight"})
    if extra:
        raise ConfigError(f"{path}: unknown section or key '{extra[0]}' in an observer configuration "
                          f"(known: flight); put service sections in the --config file")
