"""The flight observer: the paper's filter-bank observer, extended for a quadcopter in flight.

Per NED axis, the paper's filters N(s)/P(s) turn position y, the measured thrust input u and a
constant into a regression that is linear in physical weights (docs/observer.md): a thrust
gain shared by the three axes, a drag per axis and a bias per horizontal axis (the vertical
bias is gravity, declared):

    s^n/P(s) y = W_gain s^{n-2}/P(s) u + W_drag s^{n-1}/P(s) y + W_bias s^{n-2}/P(s) 1,

i.e. y'' = W_gain u + W_drag y' + W_bias, with u the specific-thrust direction in NED
(-thrust * body z axis), so gravity and thrust enter the vertical axis. The weights are adapted
by a normalised least-squares law with forgetting, a dead zone sized from the position noise,
a covariance bound, projection onto physical bounds and an excitation gate (a drag learns only
while its axis moves faster than ``drag_min_speed_mps``). The physics-informed model
p' = v (the declared kinematic constraint), v' = W_gain u + W_drag v + W_bias is then corrected
by the measurement with a Kalman gain, and its v is the velocity estimate.

Everything is batched: the state carries a leading dimension N (independent runs), and N = 1
is the live service. The per-step arithmetic is a numba-compiled kernel (``_flight_kernel.py``);
this module holds the configuration, the state and the checks. No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _flight_kernel as _k
from .filters import characteristic_coefficients

AXES = ("north", "east", "down")
# The learned weights, in the paper's W: one thrust gain shared by the three axes (thrust/mass
# is one property of the vehicle), a drag per axis, a horizontal bias per axis (steady wind
# force, trim); the vertical bias is gravity, declared, not learned.
WEIGHT_NAMES = ("gain", "drag_n", "drag_e", "drag_d", "bias_n", "bias_e")
N_WEIGHTS = len(WEIGHT_NAMES)
N_CHANNELS = 7  # filtered channels: y_N, y_E, y_D, u_N, u_E, u_D, 1


@dataclass(frozen=True)
class FlightConfig:
    """Poles, gains and bounds of the flight observer; defaults documented in config/observer.toml."""

    poles: tuple[float, ...] = (-1.0, -1.01)
    forgetting: float = 0.9999  # RLS forgetting per accepted sample (memory ~ 1/(1-f) samples)
    initial_covariance: float = 100.0  # P(0) = this * I over the weights
    max_covariance_trace: float = 1.0e4  # covariance bound: no wind-up without excitation
    dead_zone_sigma: float = 3.0  # no adaptation while every |residual| < this * position noise
    position_noise_m: float = 0.05  # std of the position measurement (R of the correction)
    process_noise: float = 0.003  # q (m^2/s^3): white acceleration the learned model misses
    innovation_gate_sigma: float = 6.0  # reject a position whose innovation exceeds this * sqrt(S)
    gate_max_consecutive: int = 10  # after this many rejections in a row, believe y and restart v
    gap_s: float = 1.0  # a longer interval restarts filters and velocity (weights are kept)
    warmup_s: float = 3.0  # adaptation waits this long after a (re)start for filter transients
    hover_thrust: float = 0.5  # prior: normalised thrust that holds hover (PX4's MPC_THR_HOVER)
    min_flight_thrust: float = 0.1  # below this thrust setpoint the vehicle is taken to be on the ground
    gravity: float = 9.81  # declared physics: the vertical axis's bias
    gain_bounds: tuple[float, float] = (1.0, 100.0)  # projection bounds of each weight kind
    drag_bounds: tuple[float, float] = (-5.0, 0.0)
    bias_bounds: tuple[float, float] = (-30.0, 30.0)
    initial_velocity_std: float = 2.0  # m/s, velocity uncertainty at a (re)start
    disturbance_std: float = 0.1  # m/s^2, std of the acceleration the model cannot know (gusts)
    disturbance_tau_s: float = 2.0  # its correlation time
    drag_min_speed_mps: float = 0.2  # drag learns on an axis only while its filtered speed (m/s) exceeds this

    def __post_init__(self) -> None:
        poles = np.asarray(self.poles, dtype=complex)
        if poles.size < 2:
            raise ValueError("poles: the flight observer needs P(s) of degree >= 2")
        characteristic_coefficients(poles)  # raises on unstable / unpaired poles
        gaps = np.abs(poles[:, None] - poles[None, :]) + np.eye(poles.size)
        if gaps.min() < 1e-3 * np.abs(poles).max():
            raise ValueError("poles: must be distinct (separated by at least 0.1 % of their size)")
        if not 0.9 < self.forgetting <= 1.0:
            raise ValueError(f"forgetting: must be in (0.9, 1], got {self.forgetting}")
        for name in ("initial_covariance", "max_covariance_trace", "position_noise_m", "process_noise",
                     "gap_s", "innovation_gate_sigma", "initial_velocity_std", "gravity", "disturbance_tau_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        for name in ("dead_zone_sigma", "warmup_s", "disturbance_std", "min_flight_thrust", "drag_min_speed_mps"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if not self.gate_max_consecutive >= 1:
            raise ValueError(f"gate_max_consecutive: must be >= 1, got {self.gate_max_consecutive}")
        if not 0.05 <= self.hover_thrust <= 1.0:
            raise ValueError(f"hover_thrust: must be in [0.05, 1], got {self.hover_thrust}")
        for name in ("gain_bounds", "drag_bounds", "bias_bounds"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name}: need min < max, got {getattr(self, name)}")
        W0, (lo, hi) = self.initial_weights(), self.bounds()
        if np.any(W0 < lo) or np.any(W0 > hi):
            raise ValueError("gain_bounds/drag_bounds/bias_bounds must contain the prior "
                             f"weights {W0.tolist()} (gain = gravity / hover_thrust)")

    def initial_weights(self) -> np.ndarray:
        """The prior W (N_WEIGHTS,): hover thrust balances gravity, no drag, no bias."""
        W0 = np.zeros(N_WEIGHTS)
        W0[0] = self.gravity / self.hover_thrust
        return W0

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Projection box (lower, upper), each (N_WEIGHTS,)."""
        kinds = [self.gain_bounds] + [self.drag_bounds] * 3 + [self.bias_bounds] * 2
        return np.array([k[0] for k in kinds], dtype=float), np.array([k[1] for k in kinds], dtype=float)


class ModalDiscretisation:
    """Exact discretisation of the companion filter (distinct poles), in modal form.

    Zero-order hold (Gamma0) plus first-order hold (Gamma1) for inputs that vary linearly
    between samples: x+ = Ad x + Gamma0 u_k + Gamma1 (u_{k+1} - u_k).
    """

    def __init__(self, poles):
        self.lam = np.asarray(poles, dtype=complex)
        self.l = characteristic_coefficients(self.lam)
        n = self.lam.size
        self.V = np.vander(self.lam, n, increasing=True).T.copy()  # columns [1, lam, lam^2, ...]
        self.Vinv = np.linalg.inv(self.V)
        B = np.zeros(n)
        B[-1] = 1.0
        self.c = self.Vinv @ B

    def __call__(self, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ad (N,n,n), Gamma0 (N,n), Gamma1 (N,n)) for intervals dt (N,)."""
        parts = [_k.modal(self.lam, self.V, self.Vinv, self.c, float(h)) for h in np.ravel(dt)]
        return tuple(np.stack([p[j] for p in parts]) for j in range(3))


def project(W: np.ndarray, P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Projection of W (N, w) onto the box [lo, hi] in the metric of P^-1 (Ioannou and Sun's
    projection for least squares), one violated face at a time: a weight pushed past its bound is
    put on it, and the weights correlated with it move as P says, so the others stay consistent."""
    return np.stack([_k.project_one(W[i], P[i], lo, hi) for i in range(W.shape[0])])


@dataclass
class FlightEstimate:
    """One step's output for N runs: velocity and position estimates, weights, diagnostics."""

    vel_ned: np.ndarray  # (N, 3)
    pos_ned: np.ndarray  # (N, 3) the model's position
    weights: np.ndarray  # (N, N_WEIGHTS), named by WEIGHT_NAMES
    residual: np.ndarray  # (N, 3) regression residual: the output error of the filter model
    innovation: np.ndarray  # (N, 3) y - predicted position
    rejected: np.ndarray  # (N, 3) bool: position rejected by the innovation gate
    adapting: np.ndarray  # (N,) bool: the weights moved this step


@dataclass
class FlightCounters:
    """What the observer did, for logs and reports."""

    steps: int = 0
    restarts: int = 0  # runs restarted after a gap
    gated: int = 0  # positions rejected by the innovation gate
    track_resets: int = 0  # the gate gave up and believed the measurement


class FlightObserver:
    """Batched flight observer. ``step(dt, pos, quat, thrust)`` per position sample; see module doc."""

    def __init__(self, config: FlightConfig | None = None, batch: int = 1, adapt: bool = True):
        self.cfg = c = config or FlightConfig()
        self.N = int(batch)
        self.adapt = adapt  # False: the weights stay as set (the oracle uses the true ones)
        self.disc = ModalDiscretisation(c.poles)
        self.n = self.disc.lam.size
        self.counters = FlightCounters()
        self.process_noise = np.full(self.N, c.process_noise)  # q per run (a grid over runs is allowed)
        self._lo, self._hi = c.bounds()
        prm = np.zeros(_k.N_PRM)
        prm[_k.GAP], prm[_k.WARMUP] = c.gap_s, c.warmup_s
        prm[_k.DEADZONE] = c.dead_zone_sigma * c.position_noise_m
        prm[_k.R_NOISE] = c.position_noise_m ** 2
        prm[_k.GATE], prm[_k.GATE_MAX] = c.innovation_gate_sigma, c.gate_max_consecutive
        prm[_k.GRAVITY], prm[_k.FORGET], prm[_k.TRACE_MAX] = c.gravity, c.forgetting, c.max_covariance_trace
        prm[_k.DIST_VAR], prm[_k.DIST_TAU] = c.disturbance_std ** 2, c.disturbance_tau_s
        prm[_k.V0_VAR] = c.initial_velocity_std ** 2
        prm[_k.MIN_THRUST] = c.min_flight_thrust
        prm[_k.DRAG_SPEED] = c.drag_min_speed_mps
        self._prm = prm
        self.reset(weights=True)

    def reset(self, weights: bool = False) -> None:
        """Forget the filters and the velocity (the next sample starts afresh); ``weights`` too if asked."""
        N, n = self.N, self.n
        self.chi = np.zeros((N, N_CHANNELS, n))
        self.last_in = np.zeros((N, N_CHANNELS))
        self.kf_x = np.zeros((N, 3, 3))
        self.kf_P = np.zeros((N, 3, 3, 3))
        self.started = np.zeros(N, dtype=bool)
        self.since_start = np.zeros(N)
        self.gated_run = np.zeros((N, 3), dtype=np.int64)
        if weights:
            self.W = np.broadcast_to(self.cfg.initial_weights(), (N, N_WEIGHTS)).copy()
            self.P = np.broadcast_to(np.eye(N_WEIGHTS) * self.cfg.initial_covariance, (N, N_WEIGHTS, N_WEIGHTS)).copy()

    def set_weights(self, W: np.ndarray) -> None:
        """Set W (N_WEIGHTS,) or (N, N_WEIGHTS), projected onto the bounds."""
        self.W = np.clip(np.broadcast_to(np.asarray(W, dtype=float), (self.N, N_WEIGHTS)), self._lo, self._hi).copy()

    _ERRORS = {
        1: "non-finite input (NaN or inf) rejected",
        2: "sample interval must be > 0 s",
        3: "position beyond 10,000 km of the origin rejected",
        4: "attitude quaternion is far from unit norm",
        5: "thrust setpoint outside [-10, 10] rejected",
    }

    def step(self, dt, pos_ned, quat_wxyz, thrust=None) -> FlightEstimate:
        """Advance by dt (s) to a new position sample, with the latest attitude and thrust setpoint.

        Shapes: dt scalar or (N,); pos (N,3) or (3,); quat (N,4) or (4,); thrust None (the link has
        none: the hover thrust is assumed), scalar or (N,). Non-finite inputs, dt <= 0, absurd
        positions or a non-unit quaternion raise ValueError before any state changes.
        """
        N = self.N
        buf = np.empty((N, 9))
        try:
            buf[:, 0] = dt
            buf[:, 1:4] = pos_ned
            buf[:, 4:8] = quat_wxyz
            buf[:, 8] = self.cfg.hover_thrust if thrust is None else thrust
        except (ValueError, TypeError) as exc:
            raise ValueError(f"flight observer: inputs of the wrong shape or type ({exc}); state unchanged") from None
        code = _k.validate(buf)
        if code:
            raise ValueError(f"flight observer: {self._ERRORS[code]}; state unchanged")
        if self.process_noise.shape != (N,) or not self.process_noise.flags.c_contiguous:
            self.process_noise = np.ascontiguousarray(np.broadcast_to(np.asarray(self.process_noise, dtype=float).ravel(), (N,)))
        out = np.empty((N, 12))
        flags = np.empty((N, 4), dtype=np.bool_)
        counts = np.zeros(3, dtype=np.int64)
        d = self.disc
        _k.step_kernel(buf, self.adapt, self._prm, d.lam, d.V, d.Vinv, d.c, d.l, self._lo, self._hi,
                       self.process_noise, self.chi, self.last_in, self.kf_x, self.kf_P, self.started,
                       self.since_start, self.gated_run, self.W, self.P, out, flags, counts)
        c = self.counters
        c.steps += 1
        if counts.any():
            c.restarts += int(counts[0])
            c.gated += int(counts[1])
            c.track_resets += int(counts[2])
        return FlightEstimate(vel_ned=out[:, 0:3], pos_ned=out[:, 3:6], weights=self.W.copy(), residual=out[:, 6:9],
                              innovation=out[:, 9:12], rejected=flags[:, 0:3], adapting=flags[:, 3])

    def run(self, rows: np.ndarray, force_restart: np.ndarray | None = None):
        """Step one run (N = 1) through K samples in one call, exactly as K calls of step() (with
        ``reset()`` before the samples marked in ``force_restart``). ``rows`` (K, 9): dt, pos (3),
        quat (4), thrust, each row already valid (``row_error`` is None). Returns (out (K, 12):
        vel, model position, residual, innovation; flags (K, 4): rejected (3), adapting;
        restarted (K,); weights (K, 6))."""
        if self.N != 1:
            raise ValueError("FlightObserver.run is for one run (batch = 1)")
        rows = np.ascontiguousarray(rows, dtype=float)
        K = rows.shape[0]
        force = np.zeros(K, dtype=np.bool_) if force_restart is None else np.ascontiguousarray(force_restart, dtype=np.bool_)
        out, flags = np.empty((K, 12)), np.empty((K, 4), dtype=np.bool_)
        restarted, W_hist = np.empty(K, dtype=np.bool_), np.empty((K, N_WEIGHTS))
        counts = np.zeros(3, dtype=np.int64)
        if self.process_noise.shape != (1,) or not self.process_noise.flags.c_contiguous:
            self.process_noise = np.ascontiguousarray(np.broadcast_to(np.asarray(self.process_noise, dtype=float).ravel(), (1,)))
        d = self.disc
        _k.run_kernel(rows, force, self.adapt, self._prm, d.lam, d.V, d.Vinv, d.c, d.l, self._lo, self._hi,
                      self.process_noise, self.chi, self.last_in, self.kf_x, self.kf_P, self.started,
                      self.since_start, self.gated_run, self.W, self.P, out, flags, restarted, W_hist, counts)
        c = self.counters
        c.steps += K
        c.restarts += int(counts[0])
        c.gated += int(counts[1])
        c.track_resets += int(counts[2])
        return out, flags, restarted, W_hist

    def row_error(self, row: np.ndarray) -> str | None:
        """Why one packed input row (9,) would be rejected by step(), or None if it is valid."""
        code = _k.validate(row.reshape(1, 9))
        return self._ERRORS[code] if code else None


def warm_up() -> float:
    """Load the observer's compiled kernels now (the first run on a machine compiles them, which
    takes tens of seconds), so that the first telemetry sample is not delayed. Returns seconds."""
    import time

    t0 = time.perf_counter()
    row = np.array([[0.02, 0.0, 0.0, -10.0, 1.0, 0.0, 0.0, 0.0, 0.5]])
    FlightObserver().step(0.02, row[0, 1:4], row[0, 4:8], 0.5)
    FlightObserver().run(row)
    return time.perf_counter() - t0
