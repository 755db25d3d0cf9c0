"""Scenarios: what the plant flies, in what weather, seen by which sensors (TOML files).

``load_scenario("figure8")`` reads ``config/scenarios/figure8.toml``; a path to a ``.toml``
file works too. The file is validated once on load; every error is a ``ScenarioError`` that
names the offending key and the file (the loader is ``pi_common.config``, the service's too). See
``config/scenarios/figure8.toml`` for the layout.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pi_common.config import ConfigError, coerce, read_toml, table_kwargs

from .commander import LandDetectorParams
from .control import PROGRAM_KINDS, ControllerParams, ProgramConfig
from .dynamics import PlantParams
from .sensors import POSITION_MODELS, SensorConfig

# The bundled scenarios: the installed copy (a wheel's sitl_plant/_scenarios, copied from
# config/scenarios by setup.py), else the checkout's config/scenarios.
_PACKAGED_SCENARIOS = Path(__file__).resolve().parent / "_scenarios"
_CHECKOUT_SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
SCENARIO_DIR = _PACKAGED_SCENARIOS if _PACKAGED_SCENARIOS.is_dir() else _CHECKOUT_SCENARIOS
DEFAULT_SCENARIO = "figure8"
MODELS = ("nonlinear", "hover_linear")


class ScenarioError(ConfigError):
    """A scenario file or value is invalid; the message names the key and the file."""


@dataclass(frozen=True)
class DisturbanceConfig:
    """Wind (mean + Ornstein-Uhlenbeck gusts) and thrust noise (relative, low-pass)."""

    wind_mean_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, air moving towards +axis
    gust_std_mps: float = 0.0  # stationary std of the horizontal gust velocity (m/s)
    gust_tau_s: float = 2.0  # gust correlation time
    gust_vertical_scale: float = 0.5  # vertical gust std relative to horizontal
    thrust_noise: float = 0.0  # stationary std of the relative thrust error (fraction)
    thrust_noise_tau_s: float = 0.05  # correlation time of the thrust error


@dataclass(frozen=True)
class Scenario:
    """One validated scenario; build variants with ``dataclasses.replace`` then ``check_scenario``."""

    name: str
    description: str = ""
    duration_s: float = 60.0
    internal_rate_hz: float = 250.0
    control_rate_hz: float = 50.0  # position-controller rate; internal_rate_hz / this is an integer
    model: str = "nonlinear"  # "nonlinear" | "hover_linear"
    seed: int = 0
    program: ProgramConfig = field(default_factory=ProgramConfig)
    controller: ControllerParams = field(default_factory=ControllerParams)
    plant: PlantParams = field(default_factory=PlantParams)
    disturbances: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    land_detector: LandDetectorParams = field(default_factory=LandDetectorParams)
    ekf_vel_noise_mps: float = 0.05  # white noise on the EKF-like velocity (streaming path)
    ekf_vel_lag_s: float = 0.1  # first-order lag of the EKF-like velocity
    home_lat_deg: float = 47.397742  # PX4 SITL default home
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    source: str = "<code>"  # the file it came from (for messages)

    @property
    def drag_per_s(self) -> float:
        """Linear drag of the plant (1/s)."""
        return self.plant.drag_per_s

    @property
    def tilt_limit_deg(self) -> float:
        """Tilt limit of the position controller (deg)."""
        return self.controller.tilt_max_deg


# (min, max, min_exclusive) per key; keys absent here are only type-checked
_RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "duration_s": (0.0, None, True),
    "internal_rate_hz": (0.0, 10000.0, True),
    "control_rate_hz": (0.0, None, True),
    "seed": (0, None, False),
    "ekf_vel_noise_mps": (0.0, None, False),
    "ekf_vel_lag_s": (0.0, None, False),
    "home_lat_deg": (-90.0, 90.0, False),
    "home_lon_deg": (-180.0, 180.0, False),
    "program.dwell_s": (0.0, None, False),
    "program.arm_at_s": (0.0, None, False),
    "program.takeoff_alt_m": (0.0, None, True),
    "program.cruise_speed_mps": (0.0, None, True),
    "program.accel_mps2": (0.0, None, True),
    "program.hover_s": (0.0, None, False),
    "program.period_s": (0.0, None, True),
    "program.radius_m": (0.0, None, False),
    "program.ramp_s": (0.0, None, True),
    "controller.tilt_max_deg": (0.0, 89.0, True),
    "controller.thr_min": (0.0, 1.0, False),
    "controller.thr_max": (0.0, 1.0, True),
    "controller.thr_xy_margin": (0.0, 1.0, False),
    "controller.hover_thrust": (0.0, 1.0, True),
    "controller.vel_max_xy": (0.0, None, True),
    "controller.vel_max_up": (0.0, None, True),
    "controller.vel_max_down": (0.0, None, True),
    "controller.vel_p_xy": (0.0, None, True),
    "controller.vel_p_z": (0.0, None, True),
    "controller.spoolup_s": (0.0, None, False),
    "controller.takeoff_ramp_s": (0.0, None, False),
    "controller.takeoff_speed_mps": (0.0, None, True),
    "controller.land_speed_mps": (0.0, None, True),
    "plant.mass_kg": (0.0, None, True),
    "plant.gravity": (0.0, None, True),
    "plant.hover_thrust": (0.0, 1.0, True),
    "plant.drag_per_s": (0.0, None, False),
    "plant.att_tau_s": (0.0, None, True),
    "plant.max_rate_rp_deg_s": (0.0, None, True),
    "plant.max_rate_yaw_deg_s": (0.0, None, True),
    "plant.max_tilt_deg": (0.0, 89.0, True),
    "plant.thr_mdl_fac": (0.0, 1.0, False),
    "plant.thrust_sag_per_min": (0.0, 0.2, False),
    "plant.thrust_step_factor": (0.2, 5.0, True),
    "plant.ground_friction": (0.0, None, False),
    "disturbances.gust_std_mps": (0.0, None, False),
    "disturbances.gust_tau_s": (0.0, None, True),
    "disturbances.gust_vertical_scale": (0.0, None, False),
    "disturbances.thrust_noise": (0.0, 0.5, False),
    "disturbances.thrust_noise_tau_s": (0.0, None, True),
    "sensors.pos_noise_m": (0.0, None, False),
    "sensors.pos_rate_hz": (0.0, None, True),
    "sensors.att_noise_rad": (0.0, None, False),
    "sensors.att_rate_hz": (0.0, None, True),
    "sensors.thrust_rate_hz": (0.0, None, False),
    "sensors.landed_rate_hz": (0.0, None, False),
    "sensors.ekf_lag_s": (0.0, 5.0, False),
    "sensors.ekf_pos_error_m": (0.0, None, False),
    "sensors.ekf_pos_error_tau_s": (0.0, None, True),
    "sensors.ekf_vel_error_tau_s": (0.0, None, True),
    "land_detector.trig_time_s": (0.0, None, True),
    "land_detector.low_thrust_frac": (0.0, 1.0, False),
    "land_detector.min_thrust_frac": (0.0, 1.0, False),
    "land_detector.z_vel_max_mps": (0.0, None, True),
    "land_detector.xy_vel_max_mps": (0.0, None, True),
    "land_detector.descend_vz_mps": (0.0, None, False),
    "sensors.latency_s": (0.0, 5.0, False),
    "sensors.dropout_prob": (0.0, 1.0, False),
    "sensors.jitter_frac": (0.0, 1.0, False),
    "sensors.gyro_noise_rad_s": (0.0, None, False),
}

# TOML table -> (Scenario field, dataclass); [ekf] and [home] map onto flat Scenario fields
_TABLES = {
    "program": ProgramConfig,
    "controller": ControllerParams,
    "plant": PlantParams,
    "disturbances": DisturbanceConfig,
    "sensors": SensorConfig,
    "land_detector": LandDetectorParams,
}
_FLAT_TABLES = {
    "ekf": {"vel_noise_mps": "ekf_vel_noise_mps", "vel_lag_s": "ekf_vel_lag_s"},
    "home": {"lat_deg": "home_lat_deg", "lon_deg": "home_lon_deg", "alt_m": "home_alt_m"},
}


def _err(src: str, key: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{src}: key '{key}': {msg}")


_TOML_KEY = {flat: f"{table}.{sub}" for table, subs in _FLAT_TABLES.items() for sub, flat in subs.items()}


def _check_range(src: str, key: str, value: Any) -> None:
    lo, hi, lo_open = _RANGES[key]
    name = _TOML_KEY.get(key, key)  # report flat fields under their TOML spelling, e.g. home.lat_deg
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise _err(src, name, f"must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise _err(src, name, f"must be <= {hi}, got {value!r}")


def check_scenario(s: Scenario) -> Scenario:
    """Validate ranges and cross-field rules of a scenario; raise ``ScenarioError``, else return it."""
    src = s.source
    for key in _RANGES:
        obj: Any = s
        parts = key.split(".")
        for part in parts:
            obj = getattr(obj, part)
        _check_range(src, key, obj)
    if s.model not in MODELS:
        raise _err(src, "model", f"must be one of {MODELS}, got {s.model!r}")
    if s.program.kind not in PROGRAM_KINDS:
        raise _err(src, "program.kind", f"must be one of {PROGRAM_KINDS}, got {s.program.kind!r}")
    if s.program.kind in ("waypoints", "mission") and not s.program.waypoints_ned:
        raise _err(src, "program.waypoints_ned", f"a {s.program.kind} program needs at least one waypoint")
    if s.program.kind == "waypoints" and s.program.dwell_s <= 0.0:
        raise _err(src, "program.dwell_s", "a waypoints program needs dwell_s > 0")
    ground = s.plant.ground_z_m
    if s.program.start_ned[2] > ground:
        raise _err(src, "program.start_ned", f"starts below the ground (plant.ground_z_m = {ground:g}; NED down)")
    if s.program.kind == "mission" and s.program.start_ned[2] != ground:
        raise _err(src, "program.start_ned",
                   f"a mission starts on the ground: its down component must be plant.ground_z_m = {ground:g}")
    if s.sensors.position_model not in POSITION_MODELS:
        raise _err(src, "sensors.position_model", f"must be one of {POSITION_MODELS}, got {s.sensors.position_model!r}")
    if s.land_detector.min_thrust_frac > s.land_detector.low_thrust_frac:
        raise _err(src, "land_detector.min_thrust_frac", "must not exceed land_detector.low_thrust_frac")
    ratio = s.internal_rate_hz / s.control_rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise _err(src, "control_rate_hz",
                   f"internal_rate_hz / control_rate_hz must be a positive integer, got {ratio:g}")
    if s.controller.thr_min >= s.controller.thr_max:
        raise _err(src, "controller.thr_min", "must be below controller.thr_max")
    if s.sensors.jitter_frac >= 1.0:
        raise _err(src, "sensors.jitter_frac", "must be below 1 (samples would reorder)")
    for key in ("pos_rate_hz", "att_rate_hz", "thrust_rate_hz", "landed_rate_hz"):
        if getattr(s.sensors, key) > s.internal_rate_hz:
            raise _err(src, f"sensors.{key}", f"must not exceed internal_rate_hz ({s.internal_rate_hz:g})")
    return s


def parse_scenario(data: dict[str, Any], source: str) -> Scenario:
    """Build and validate a Scenario from a parsed TOML document (``source`` names it in errors)."""
    hints = typing.get_type_hints(Scenario)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key in _TABLES:
            kwargs[key] = _TABLES[key](**table_kwargs(_TABLES[key], value, key, source, ScenarioError))
        elif key in _FLAT_TABLES:
            if not isinstance(value, dict):
                raise _err(source, key, f"expected a table, got {value!r}")
            for sub, v in value.items():
                if sub not in _FLAT_TABLES[key]:
                    known = ", ".join(sorted(_FLAT_TABLES[key]))
                    raise _err(source, f"{key}.{sub}", f"unknown key (known: {known})")
                name = _FLAT_TABLES[key][sub]
                kwargs[name] = coerce(v, hints[name], f"{key}.{sub}", source, ScenarioError)
        elif key in hints and key != "source" and not key.startswith(("ekf_", "home_")):
            kwargs[key] = coerce(value, hints[key], key, source, ScenarioError)
        else:
            keys = sorted([k for k in hints if k != "source" and not k.startswith(("ekf_", "home_"))]
                          + list(_FLAT_TABLES))
            raise _err(source, key, f"unknown key (known: {', '.join(keys)})")
    if "name" not in kwargs:
        raise _err(source, "name", "missing (every scenario needs a name)")
    return check_scenario(Scenario(source=source, **kwargs))


def scenario_path(name_or_path: str) -> Path:
    """The TOML file of a scenario name, or the path itself if it names a file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str = DEFAULT_SCENARIO) -> Scenario:
    """Read and validate a scenario by name (``config/scenarios/{name}.toml``) or by path."""
    path = scenario_path(name_or_path)
    if not path.is_file():
        known = ", ".join(list_scenarios())
        raise ScenarioError(f"{path}: no such scenario file (known scenarios: {known})")
    return parse_scenario(read_toml(path, ScenarioError, "scenario"), str(path))


def list_scenarios() -> list[str]:
    """Names of the bundled scenarios, sorted."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
