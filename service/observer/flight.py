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
from . import layout as L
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
    """Poles, gains and bounds of the flight observer; defaults documented in config/observer.toml.

    The noise settings are starting values: the position noise, each model's process noise and
    the choice between the physics model and constant velocity are estimated online
    (docs/observer.md sec. 3), so no constant here is tuned to a vehicle."""

    poles: tuple[float, ...] = (-1.0, -1.01)
    forgetting: float = 0.9999  # RLS forgetting per accepted sample (memory ~ 1/(1-f) samples)
    initial_weight_std: tuple[float, float, float] = (10.0, 0.5, 2.0)  # prior std of the gain, each drag, each bias
    max_covariance_trace: float = 1000.0  # covariance bound: no wind-up without excitation
    dead_zone_sigma: float = 3.0  # no adaptation while every |residual| < this * position noise
    residual_clip_sigma: float = 3.0  # bounded influence: a residual counts at most this many running RMSs
    position_noise_m: float = 0.05  # starting std of the position measurement (estimated online)
    min_position_noise_m: float = 0.0003  # floor of the estimated position noise
    process_noise: float = 0.003  # q (m^2/s^3): starting white acceleration the learned model misses
    cv_process_noise: float = 1.0  # starting q of the constant-velocity model (m^2/s^3)
    process_noise_range: tuple[float, float] = (1.0e-6, 1.0e3)  # bounds of the online scale of each q
    adapt_noise: bool = True  # estimate position noise and process noise online
    use_imm: bool = True  # weigh the physics model against constant velocity per axis (False: physics only)
    noise_memory_s: float = 20.0  # memory of the position-noise estimate
    noise_adapt_s: float = 2.0  # time constant of the process-noise matching
    lf_window_s: float = 2.0  # time constant of the low-passed innovation (process-noise matching)
    llr_max: float = 5.0
    model_switch_s: float = 5.0  # mean time between switches of the model weighting (IMM)
    innovation_gate_sigma: float = 5.0  # a position whose innovation exceeds this * sqrt(S) is an outlier
    gap_s: float = 1.0  # a longer interval (and over 3 typical ones) restarts the filter bank (the track goes on)
    track_gap_s: float = 10.0  # a longer interval restarts the track too (velocity unknown)
    warmup_s: float = 3.0  # adaptation waits this long after a (re)start or lift-off for filter transients
    hover_thrust: float = 0.5  # prior: normalised thrust that holds hover (PX4's MPC_THR_HOVER)
    drag_prior: float = -0.2  # prior of the horizontal drags (1/s): the rotor drag of small multirotors is 0.1-0.5
    min_flight_thrust: float = 0.1  # below this thrust setpoint the vehicle is taken to be on the ground
    landing_thrust_fraction: float = 0.5  # no adaptation while thrust < this x the learned hover thrust
    liftoff_height_m: float = 0.3  # lift-off is confirmed this far above the ground level
    thrust_timeout_s: float = 1.0  # without a thrust setpoint this recent, the link has none
    gravity: float = 9.81  # declared physics: the vertical axis's bias
    gain_bounds: tuple[float, float] = (1.0, 100.0)  # projection bounds of each weight kind
    drag_bounds: tuple[float, float] = (-5.0, 0.0)
    bias_bounds: tuple[float, float] = (-30.0, 30.0)
    initial_velocity_std: float = 2.0  # m/s, velocity uncertainty at a (re)start
    disturbance_std: float = 0.1  # m/s^2, starting std of the acceleration the model cannot know (gusts)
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
        if not all(v > 0 for v in self.initial_weight_std):
            raise ValueError(f"initial_weight_std: must be positive, got {self.initial_weight_std}")
        for name in ("track_gap_s", "max_covariance_trace", "position_noise_m", "min_position_noise_m",
                     "process_noise", "cv_process_noise", "gap_s", "innovation_gate_sigma", "initial_velocity_std",
                     "gravity", "disturbance_tau_s", "noise_memory_s", "noise_adapt_s", "model_switch_s",
                     "residual_clip_sigma", "thrust_timeout_s", "liftoff_height_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        for name in ("dead_zone_sigma", "warmup_s", "disturbance_std", "min_flight_thrust", "drag_min_speed_mps",
                     "landing_thrust_fraction"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if not 0.05 <= self.hover_thrust <= 1.0:
            raise ValueError(f"hover_thrust: must be in [0.05, 1], got {self.hover_thrust}")
        for name in ("gain_bounds", "drag_bounds", "bias_bounds", "process_noise_range"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name}: need min < max, got {getattr(self, name)}")
        if not self.process_noise_range[0] > 0:
            raise ValueError(f"process_noise_range: must be positive, got {self.process_noise_range}")
        W0, (lo, hi) = self.initial_weights(), self.bounds()
        if np.any(lo > W0) or np.any(hi < W0):
            raise ValueError("gain_bounds/drag_bounds/bias_bounds must contain the prior "
                             f"weights {W0.tolist()} (gain = gravity / hover_thrust)")

    def initial_weights(self) -> np.ndarray:
        """The prior W (N_WEIGHTS,): hover thrust balances gravity, a typical rotor drag in the
        horizontal plane (none assumed vertically, where it is not rotor drag), no bias."""
        W0 = np.zeros(N_WEIGHTS)
        W0[0] = self.gravity / self.hover_thrust
        W0[1:3] = self.drag_prior
        return W0

    def initial_weight_variance(self) -> np.ndarray:
        """Diagonal of the weights' prior covariance (N_WEIGHTS,)."""
        g, d, b = self.initial_weight_std
        return np.array([g, d, d, d, b, b], dtype=float) ** 2

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Projection box (lower, upper), each (N_WEIGHTS,)."""
        kinds = [self.gain_bounds] + [self.drag_bounds] * 3 + [self.bias_bounds] * 2
        return np.array([k[0] for k in kinds], dtype=float), np.array([k[1] for k in kinds], dtype=float)

    def params(self) -> np.ndarray:
        """The kernel's parameter vector (indices in _flight_kernel)."""
        prm = np.zeros(_k.N_PRM)
        prm[_k.GAP], prm[_k.TRACK_GAP], prm[_k.WARMUP] = self.gap_s, self.track_gap_s, self.warmup_s
        prm[_k.DEADZONE], prm[_k.CLIP] = self.dead_zone_sigma, self.residual_clip_sigma
        prm[_k.R0], prm[_k.R_FLOOR] = self.position_noise_m ** 2, self.min_position_noise_m ** 2
        prm[_k.GATE], prm[_k.GRAVITY] = self.innovation_gate_sigma, self.gravity
        prm[_k.FORGET], prm[_k.TRACE_MAX] = self.forgetting, self.max_covariance_trace
        prm[_k.DIST_VAR], prm[_k.DIST_TAU] = self.disturbance_std ** 2, self.disturbance_tau_s
        prm[_k.V0_VAR] = self.initial_velocity_std ** 2
        prm[_k.MIN_THRUST], prm[_k.LAND_FRAC] = self.min_flight_thrust, self.landing_thrust_fraction
        prm[_k.DRAG_SPEED] = self.drag_min_speed_mps
        prm[_k.Q_PHYS], prm[_k.Q_CV] = self.process_noise, self.cv_process_noise
        prm[_k.Q_SCALE_MIN], prm[_k.Q_SCALE_MAX] = self.process_noise_range
        prm[_k.TAU_Q], prm[_k.TAU_R], prm[_k.LF_S] = self.noise_adapt_s, self.noise_memory_s, self.lf_window_s
        prm[_k.SWITCH_S], prm[_k.LIFT_M] = self.model_switch_s, self.liftoff_height_m
        prm[_k.THRUST_TIMEOUT] = self.thrust_timeout_s
        prm[_k.ADAPT_NOISE], prm[_k.TWO_MODELS] = float(self.adapt_noise), float(self.use_imm)
        prm[_k.LLR_MAX] = self.llr_max
        return prm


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
        Ad, G0, G1 = (np.stack([p[j] for p in parts]) for j in range(3))
        return Ad, G0, G1


def project(W: np.ndarray, P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Projection of W (N, w) onto the box [lo, hi] in the metric of P^-1 (Ioannou and Sun's
    projection for least squares), one violated face at a time: a weight pushed past its bound is
    put on it, and the weights correlated with it move as P says, so the others stay consistent."""
    return np.stack([_k.project_one(W[i].copy(), P[i], lo, hi) for i in range(W.shape[0])])


@dataclass
class FlightEstimate:
    """One step's output for N runs: velocity and position estimates, weights, diagnostics."""

    vel_ned: np.ndarray  # (N, 3)
    pos_ned: np.ndarray  # (N, 3) the model's position
    weights: np.ndarray  # (N, N_WEIGHTS), named by WEIGHT_NAMES
    residual: np.ndarray  # (N, 3) regression residual: the output error of the filter model
    innovation: np.ndarray  # (N, 3) y - predicted position
    rejected: np.ndarray  # (N, 3) bool: position rejected as an outlier
    adapting: np.ndarray  # (N,) bool: the weights moved this step
    physics_prob: np.ndarray  # (N, 3) probability of the physics model against constant velocity
    noise_std: np.ndarray  # (N, 3) self-tuned position-noise std, m
    phase: np.ndarray  # (N,) layout.PHASE_GROUND or PHASE_AIR


class FlightCounters:
    """What the observer did, for logs and reports: the kernels add their events (layout.C_*)
    straight into ``counts``."""

    def __init__(self) -> None:
        self.counts = np.zeros(L.N_COUNTS, dtype=np.int64)
        self.steps = 0

    restarts = property(lambda self: int(self.counts[L.C_RESTARTS]), doc="runs restarted after a gap")
    gated = property(lambda self: int(self.counts[L.C_GATED]), doc="axis-samples rejected as outliers")
    track_resets = property(lambda self: int(self.counts[L.C_TRACK_RESETS]),
                            doc="the track re-anchored on the measurements (two outliers in a row, not one jump)")
    jumps = property(lambda self: int(self.counts[L.C_JUMPS]),
                     doc="position jumps absorbed (the track moved with them)")
    liftoffs = property(lambda self: int(self.counts[L.C_LIFTOFFS]))
    ground_denied = property(lambda self: int(self.counts[L.C_GROUND_DENIED]),
                             doc='samples said on the ground while the track moved (ignored)')
    touchdowns = property(lambda self: int(self.counts[L.C_TOUCHDOWNS]))


_ERRORS = {
    1: "non-finite input (NaN or inf) rejected",
    2: "sample interval must be > 0 s",
    3: "position beyond 10,000 km of the origin rejected",
    4: "attitude quaternion is far from unit norm",
    5: "thrust setpoint outside [-10, 10] rejected",
    6: "unknown input row kind",
    7: "one position row per run expected",
}


class FlightObserver:
    """Batched flight observer over N runs. ``run`` (one run, K position rows with their input
    rows, layout.py) is the form the service uses; ``step`` is the one-sample-per-run form."""

    def __init__(self, config: FlightConfig | None = None, batch: int = 1, adapt: bool = True):
        self.cfg = c = config or FlightConfig()
        self.N = int(batch)
        self.adapt = adapt  # False: the weights stay as set (the oracle uses the true ones)
        self.disc = ModalDiscretisation(c.poles)
        self.n = self.disc.lam.size
        # (a plain tuple: numba types a named one from Python much more slowly, at every call)
        self._disc = (self.disc.lam, self.disc.V, self.disc.Vinv, self.disc.c, self.disc.l)
        self.counters = FlightCounters()
        self._lo, self._hi = c.bounds()
        self._prm = c.params()
        self._bufs, self.state = _k.new_state(self.N, self.n)
        self._work = _k.new_work(self.n)
        self.reset(weights=True)

    # the named state, for tests and plots
    W = property(lambda self: self.state.W)
    P = property(lambda self: self.state.Pw)

    def reset(self, weights: bool = False) -> None:
        """Forget filters, velocity and outlier state (the next sample starts afresh); the weights,
        noise estimates and process-noise scales too if ``weights``."""
        st, c = self.state, self.cfg
        st.started[:] = False
        if weights:
            st.W[:] = c.initial_weights()
            st.Pw[:] = np.diag(c.initial_weight_variance())
            st.R[:] = c.position_noise_m ** 2
            st.rstat[:] = 0.0
            st.logq[:] = 0.0
            st.logd[:] = 0.0
            st.res_rms[:] = 0.0
            st.t_thrust[:] = -np.inf
            st.thr_air[:] = 0.0
            st.h_typ[:] = 0.0

    def set_weights(self, W: np.ndarray) -> None:
        """Set W (N_WEIGHTS,) or (N, N_WEIGHTS), projected onto the bounds."""
        self.state.W[:] = np.clip(np.broadcast_to(np.asarray(W, dtype=float), (self.N, N_WEIGHTS)), self._lo, self._hi)

    def snapshot(self) -> tuple:
        """A copy of the whole state (to go back to with ``restore``)."""
        return tuple(b.copy() for b in self._bufs) + (self.counters.counts.copy(), self.counters.steps)

    def restore(self, snap: tuple) -> None:
        """Back to a ``snapshot`` (the views of ``state`` stay valid: the buffers are copied into)."""
        for b, c in zip(self._bufs, snap[:3]):
            b[:] = c
        self.counters.counts[:] = snap[3]
        self.counters.steps = snap[4]

    def relearn_gain(self, gain: float) -> None:
        """A changed airframe (observer.change): the thrust gain starts again at ``gain`` with its
        prior's uncertainty and no correlation with the other weights, so it learns the new vehicle in
        seconds instead of the minutes its memory would take."""
        st = self.state
        st.W[:, 0] = np.clip(gain, self._lo[0], self._hi[0])
        st.Pw[:, 0, :] = 0.0
        st.Pw[:, :, 0] = 0.0
        st.Pw[:, 0, 0] = self.cfg.initial_weight_variance()[0]

    def set_noise(self, position_noise_m=None, process_noise=None) -> None:
        """Fix the noise per run (the tuned baselines' grid): position-noise std and the physics
        model's q, each a scalar or (N,); with ``adapt_noise = False`` they then stay put."""
        st = self.state
        if position_noise_m is not None:
            st.R[:] = np.broadcast_to(np.asarray(position_noise_m, dtype=float) ** 2, (self.N,))[:, None]
        if process_noise is not None:
            q = np.broadcast_to(np.asarray(process_noise, dtype=float), (self.N,))
            st.logq[:, :, _k.PHYS] = np.log(q / self.cfg.process_noise)[:, None]
            st.logd[:, :] = np.log(q / self.cfg.process_noise)[:, None]

    def _call(self, kernel_batch: bool, pos_rows, in_rows, in_ptr):
        pos_rows = np.ascontiguousarray(pos_rows, dtype=float)
        in_rows = np.ascontiguousarray(in_rows, dtype=float).reshape(-1, L.IN_COLS)
        in_ptr = np.ascontiguousarray(in_ptr, dtype=np.int64)
        K = pos_rows.shape[0]
        out = np.empty((K, L.OUT_COLS))
        flags = np.zeros((K, L.FLAG_COLS), dtype=np.bool_)
        counts = self.counters.counts
        d = self._disc
        # the kernels check every row first (values, and time going forward) and change nothing
        # when one is bad: the error code says which
        if kernel_batch:
            code = _k.batch_kernel(self._bufs, self.N, pos_rows, in_rows, in_ptr, self.adapt, self._prm, d,
                                   self._lo, self._hi, self._work, out, flags, counts)
            W_hist = None
        else:
            W_hist = np.empty((K, N_WEIGHTS))
            code = _k.run_kernel(self._bufs, self.N, pos_rows, in_rows, in_ptr, self.adapt, self._prm, d,
                                 self._lo, self._hi, self._work, out, flags, W_hist, counts)
        if code:
            raise ValueError(f"flight observer: {_ERRORS[code]}; state unchanged")
        self.counters.steps += 1 if kernel_batch else K
        return out, flags, W_hist

    def run(self, pos_rows: np.ndarray, in_rows: np.ndarray | None = None, in_ptr: np.ndarray | None = None):
        """One run (N = 1) through K position rows (layout.P_*), each after its input rows
        ``in_rows[in_ptr[k]:in_ptr[k+1]]`` (layout.I_*). Returns (out (K, OUT_COLS), flags
        (K, FLAG_COLS), W (K, 6) after each row). Invalid rows raise ValueError, state unchanged."""
        if self.N != 1:
            raise ValueError("FlightObserver.run is for one run (batch = 1)")
        K = np.asarray(pos_rows).shape[0]
        if in_rows is None:
            in_rows, in_ptr = np.empty((0, L.IN_COLS)), np.zeros(K + 1, dtype=np.int64)
        return self._call(False, pos_rows, in_rows, in_ptr)

    def step_rows(self, pos_rows: np.ndarray, in_rows: np.ndarray, in_ptr: np.ndarray):
        """One position row per run (N, POS_COLS), with each run's input rows (CSR by ``in_ptr``,
        N + 1). Returns (out (N, OUT_COLS), flags (N, FLAG_COLS))."""
        out, flags, _ = self._call(True, pos_rows, in_rows, in_ptr)
        return out, flags

    def step(self, dt, pos_ned, quat_wxyz, thrust=None, landed=None, armed=None) -> FlightEstimate:
        """Advance every run by dt (s) to a new position sample, with the attitude and thrust
        setpoint measured at that instant (so the input varies linearly over the interval).

        Shapes: dt scalar or (N,); pos (N,3) or (3,); quat (N,4) or (4,); thrust None (the link has
        none) or scalar or (N,); landed / armed None, bool or (N,) of the
        autopilot's detector. Invalid input raises ValueError before any state changes.
        """
        N = self.N
        srows = np.empty((N, L.STEP_COLS))
        try:  # (numpy's assignment broadcasts and raises on a wrong shape)
            srows[:, L.S_DT] = dt
            srows[:, L.S_POS:L.S_POS + 3] = pos_ned
            srows[:, L.S_LANDED] = -1.0 if landed is None else landed  # -1: not known
            srows[:, L.S_ARMED] = -1.0 if armed is None else armed
            srows[:, L.S_QUAT:L.S_QUAT + 4] = quat_wxyz
            srows[:, L.S_THRUST] = 0.0 if thrust is None else thrust
        except (ValueError, TypeError) as exc:
            raise ValueError(f"flight observer: inputs of the wrong shape or type ({exc}); state unchanged") from None
        out = np.empty((N, L.OUT_COLS))
        flags = np.empty((N, L.FLAG_COLS), dtype=np.bool_)
        code = _k.step_kernel(self._bufs, N, srows, thrust is not None, self.adapt, self._prm, self._disc, self._lo,
                              self._hi, self._work, out, flags, self.counters.counts)
        if code:
            raise ValueError(f"flight observer: {_ERRORS[code]}; state unchanged")
        self.counters.steps += 1
        return estimate_from(out, flags, self.state.W.copy())


def estimate_from(out: np.ndarray, flags: np.ndarray, W: np.ndarray) -> FlightEstimate:
    """A FlightEstimate view of kernel output rows (layout.O_*, F_*)."""
    return FlightEstimate(
        vel_ned=out[:, L.O_VEL:L.O_VEL + 3], pos_ned=out[:, L.O_POS:L.O_POS + 3], weights=W,
        residual=out[:, L.O_RESID:L.O_RESID + 3], innovation=out[:, L.O_INNOV:L.O_INNOV + 3],
        rejected=flags[:, L.F_REJECTED:L.F_REJECTED + 3], adapting=flags[:, L.F_ADAPTING],
        physics_prob=out[:, L.O_PHYS:L.O_PHYS + 3], noise_std=out[:, L.O_NOISE:L.O_NOISE + 3],
        phase=out[:, L.O_PHASE].astype(np.int64))


def input_error(row: np.ndarray) -> str | None:
    """Why one input row (layout.I_*) would be rejected, or None if it is valid."""
    code = _k.validate(np.zeros((0, L.POS_COLS)), np.asarray(row, dtype=float).reshape(1, L.IN_COLS))
    return _ERRORS[code] if code else None


def position_error(row: np.ndarray) -> str | None:
    """Why one position row (layout.P_*) would be rejected (the values alone), or None."""
    code = _k.validate(np.asarray(row, dtype=float).reshape(1, L.POS_COLS), np.zeros((0, L.IN_COLS)))
    return _ERRORS[code] if code else None


def warm_up() -> float:
    """Load the observer's compiled kernels now (the first run on a machine compiles them, which
    takes tens of seconds), so that the first telemetry sample is not delayed. Returns seconds."""
    import time

    t0 = time.perf_counter()
    obs = FlightObserver()
    obs.step(0.02, [0.0, 0.0, -10.0], [1.0, 0.0, 0.0, 0.0], 0.5)
    obs.step(0.02, [0.0, 0.0, -10.0], [1.0, 0.0, 0.0, 0.0], 0.5)
    one = FlightObserver()
    rows = np.array([[0.02, 0.0, 0.0, -10.0, -1.0, -1.0, 0.0], [0.04, 0.0, 0.0, -10.0, -1.0, -1.0, 0.0]])
    ins = np.array([[0.02, L.KIND_ATTITUDE, 1.0, 0.0, 0.0, 0.0], [0.03, L.KIND_THRUST, 0.5, 0.0, 0.0, 0.0]])
    one.run(rows, ins, np.array([0, 1, 2]))
    return time.perf_counter() - t0
