"""The variations the firmware benchmark flies: airframes, thrust scales, wind, GPS, link rates.

One ``Variation`` is one flight: a firmware, its boot parameters, a plan, and the stream rates the
daemon asks for on the companion port (``link_hz``: the position rate; attitude and thrust at 5x
that, 4-50 Hz, as telemetry radios group them; the daemon's --truth asks for the simulator's truth).
``GRID`` covers, for ArduCopter, every frame (+, x, hexa, octa), thrust scales ``SIM_ENGINE_MUL``
0.65-1.5 (at 0.6 its SITL sinks back onto the ground on take-off, "Potential Thrust Loss"), steady
and turbulent wind, GPS noise and a 5 Hz GPS, and links at 1, 2, 5, 10 and 20 Hz; for PX4 SIH its
airframe (``SIH_MASS``, ``SIH_T_MAX``: hover thrust 0.34-0.59; ``SIH_KDV``: drag) and the same link
rates. PX4 1.15.4's SIH has no wind model (no parameter for one). ArduCopter flies the full plan
every time; PX4, whose SIH runs at 1-4.6x on this 2-core machine (measured; it needs 34 s of its own
time before EKF2 gives an attitude), flies it once and the quick plan for its variations, to keep
the grid under 30 minutes. ``QUICK`` is one flight of each firmware at its native rate and
ArduCopter as a 2 Hz link, on the quick plan. A heavy SIH vehicle (hover thrust over 0.55) takes
off only with ``MPC_THR_HOVER`` near its hover thrust (from 0.5 at 0.59 it sat on the ground at
thrust 1.0 for 80 s), so it gets one, as its owner's would be set.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# ArduCopter: legs up to 12 m/s need WPNAV_SPEED above its 10 m/s default; the rest is the SITL default.
ARDUPILOT_COMMON = {"WPNAV_SPEED": 1200, "WPNAV_ACCEL": 300, "ANGLE_MAX": 4500}
PX4_COMMON: dict[str, float] = {}
# What PX4's onboard link streams unasked at more than a few Hz that the daemon does not read:
# stopped (a rate of -1: MAV_CMD_SET_MESSAGE_INTERVAL -1). At 1x it would not matter (about 370
# frames/s); at the harness's 5x the daemon would parse 1850 a second beside a firmware that takes
# a core, and lost a third of the datagrams in the kernel (measured: 12 of 30 positions a second).
PX4_UNREAD_STREAMS = ("ATTITUDE", "ODOMETRY", "GLOBAL_POSITION_INT", "HIGHRES_IMU", "ALTITUDE", "DISTANCE_SENSOR",
                      "SERVO_OUTPUT_RAW", "VFR_HUD", "POSITION_TARGET_LOCAL_NED", "GPS_RAW_INT")


@dataclass(frozen=True)
class Variation:
    """One flight of the benchmark."""

    name: str
    firmware: str  # "px4" | "ardupilot"
    params: dict[str, float] = field(default_factory=dict)
    frame: str = "+"
    link_hz: float | None = None  # None: the firmware's own rates (ArduCopter: 20 Hz asked)
    plan: str = "full"
    speedup: float = 0.0  # 0: the firmware's default for the harness (ArduCopter 10, PX4 5)

    @property
    def speed(self) -> float:
        """ArduCopter 5x: at 10x its 150 frames a second of its own time were 1500 of the wall's, more
        than the daemon parses beside it (its queue dropped 24 and 303 in two flights of 25)."""
        return self.speedup or 5.0

    def boot_params(self) -> dict[str, float]:
        common = ARDUPILOT_COMMON if self.firmware == "ardupilot" else PX4_COMMON
        return {**common, **self.params}

    def rates(self) -> dict[str, float]:
        """The daemon's --rate requests for this flight (its --truth asks for the simulator's truth)."""
        landed = {"EXTENDED_SYS_STATE": 2.0}
        hz = self.link_hz if self.link_hz is not None else (20.0 if self.firmware == "ardupilot" else None)
        if self.firmware == "ardupilot":  # its companion port streams only what is asked for
            att = min(max(5.0 * hz, 4.0), 50.0) if hz is not None else 50.0
            return {"LOCAL_POSITION_NED": hz or 20.0, "ATTITUDE_QUATERNION": att, "ATTITUDE_TARGET": att, **landed}
        off = {name: -1.0 for name in PX4_UNREAD_STREAMS}
        if hz is None:  # PX4's own rates for what the daemon reads (positions 30 Hz, attitude 50, thrust 10)
            return {**off, **landed}
        att = min(max(5.0 * hz, 4.0), 50.0)
        return {"LOCAL_POSITION_NED": hz, "ATTITUDE_QUATERNION": att, "ATTITUDE_TARGET": att, **off, **landed}


def _ap(name: str, link_hz: float | None = None, frame: str = "+", **params: float) -> Variation:
    return Variation(f"ardupilot-{name}", "ardupilot", dict(params), frame, link_hz)


def _px4(name: str, link_hz: float | None = None, plan: str = "quick", **params: float) -> Variation:
    hover = 9.81 * params.get("SIH_MASS", 1.0) / (4.0 * params.get("SIH_T_MAX", 5.0))
    if hover > 0.55:  # a heavy SIH vehicle takes off only from near its hover thrust (MPC_THR_HOVER 0.5 at 0.59:
        params.setdefault("MPC_THR_HOVER", round(hover, 2))  # thrust 1.0 for 80 s on the ground), as an owner's is set
    return Variation(f"px4-{name}", "px4", dict(params), "+", link_hz, plan)


GRID: tuple[Variation, ...] = (
    _ap("quad+"),
    _ap("quad-x", frame="x"), _ap("hexa", frame="hexa"), _ap("octa", frame="octa"),
    _ap("thrust-0.65", SIM_ENGINE_MUL=0.65), _ap("thrust-0.8", SIM_ENGINE_MUL=0.8),
    _ap("thrust-1.25", SIM_ENGINE_MUL=1.25), _ap("thrust-1.5", SIM_ENGINE_MUL=1.5),
    _ap("wind-5", SIM_WIND_SPD=5.0, SIM_WIND_DIR=45.0),
    _ap("wind-8-turbulent", SIM_WIND_SPD=8.0, SIM_WIND_DIR=200.0, SIM_WIND_TURB=2.0),
    _ap("gps-noise", SIM_GPS_NOISE=1.0), _ap("gps-5hz", SIM_GPS_HZ=5.0),
    _ap("link-1hz", 1.0), _ap("link-2hz", 2.0), _ap("link-5hz", 5.0), _ap("link-10hz", 10.0),
    _px4("sih", plan="full"),
    _px4("mass-1.2", SIH_MASS=1.2), _px4("mass-0.7", SIH_MASS=0.7), _px4("tmax-7", SIH_T_MAX=7.0),
    _px4("drag-3x", SIH_KDV=3.0),
    _px4("link-1hz", 1.0), _px4("link-2hz", 2.0), _px4("link-5hz", 5.0), _px4("link-10hz", 10.0),
)

QUICK: tuple[Variation, ...] = (
    Variation("ardupilot-quad+", "ardupilot", plan="quick"),
    Variation("ardupilot-link-2hz", "ardupilot", link_hz=2.0, plan="quick"),
    Variation("px4-sih", "px4", plan="quick"),
)


def select(quick: bool = False, firmware: str | None = None, names: list[str] | None = None) -> list[Variation]:
    """The flights to fly: the quick set or the full grid, one firmware or both, or named ones."""
    pool = QUICK if quick else GRID
    out = [v for v in pool if firmware in (None, v.firmware)]
    if names:  # a name of the pool asked for (quick or full), else of the other one
        known = {v.name: v for v in (GRID + QUICK if quick else QUICK + GRID)}
        missing = [n for n in names if n not in known]
        if missing:
            raise KeyError(f"unknown variation {missing[0]!r} (known: {', '.join(sorted(known))})")
        out = [known[n] for n in names if firmware in (None, known[n].firmware)]
    return out
