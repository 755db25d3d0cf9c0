"""The flight observer: the paper's filter-bank observer, extended for a quadcopter in flight.

Per NED axis, the paper's filters N(s)/P(s) turn position y, the measured thrust input u and a
constant into a regression that is linear in three physical weights (docs/observer.md):

    s^n/P(s) y = W_gain s^{n-2}/P(s) u + W_drag s^{n-1}/P(s) y + W_bias s^{n-2}/P(s) 1,

i.e. y'' = W_gain u + W_drag y' + W_bias, with u the specific-thrust direction in NED
(-thrust * body z axis), so gravity and thrust enter the vertical axis. The weights are adapted
by a normalised least-squares law with forgetting, a dead zone sized from the position noise,
a covariance bound and projection onto physical bounds. The physics-informed model
p' = v (the declared kinematic constraint), v' = W_gain u + W_drag v + W_bias is then corrected
by the measurement with a Kalman gain, and its v is the velocity estimate.

Everything is batched: the state carries a leading dimension N (independent runs), and N = 1
is the live service. Pure numpy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    gravity: float = 9.81  # declared physics: the vertical axis's bias
    gain_bounds: tuple[float, float] = (1.0, 100.0)  # projection bounds of each weight kind
    drag_bounds: tuple[float, float] = (-5.0, 0.0)
    bias_bounds: tuple[float, float] = (-30.0, 30.0)
    initial_velocity_std: float = 2.0  # m/s, velocity uncertainty at a (re)start
    disturbance_std: float = 0.1  # m/s^2, std of the acceleration the model cannot know (gusts)
    disturbance_tau_s: float = 2.0  # its correlation time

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
        for name in ("dead_zone_sigma", "warmup_s", "disturbance_std"):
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


def regression_matrix(phi_u: np.ndarray, phi_v: np.ndarray, phi_1: np.ndarray) -> np.ndarray:
    """Phi (N, 3, N_WEIGHTS): row a maps the weights to s^n/P y_a (minus gravity for down)."""
    N = phi_u.shape[0]
    Phi = np.zeros((N, 3, N_WEIGHTS))
    Phi[:, :, 0] = phi_u
    Phi[:, 0, 1], Phi[:, 1, 2], Phi[:, 2, 3] = phi_v[:, 0], phi_v[:, 1], phi_v[:, 2]
    Phi[:, 0, 4] = Phi[:, 1, 5] = phi_1
    return Phi


def model_coefficients(W: np.ndarray, gravity: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis (gain, drag, bias), each (N, 3), of v' = gain u + drag v + bias."""
    N = W.shape[0]
    gain = np.repeat(W[:, 0:1], 3, axis=1)
    drag = W[:, 1:4]
    bias = np.concatenate([W[:, 4:6], np.full((N, 1), gravity)], axis=1)
    return gain, drag, bias


class ModalDiscretisation:
    """Exact discretisation of the companion filter for many intervals at once (distinct poles).

    Zero-order hold (Gamma0) plus first-order hold (Gamma1) for inputs that vary linearly
    between samples: x+ = Ad x + Gamma0 u_k + Gamma1 (u_{k+1} - u_k).
    """

    def __init__(self, poles):
        self.lam = np.asarray(poles, dtype=complex)
        coeffs = characteristic_coefficients(self.lam)
        self.l = coeffs
        n = self.lam.size
        self.V = np.vander(self.lam, n, increasing=True).T  # columns [1, lam, lam^2, ...]
        self.Vinv = np.linalg.inv(self.V)
        B = np.zeros(n)
        B[-1] = 1.0
        self.c = self.Vinv @ B
        self._cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def __call__(self, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ad (N,n,n), Gamma0 (N,n), Gamma1 (N,n)) for intervals dt (N,)."""
        if dt.size and np.all(dt == dt.flat[0]):
            key = float(dt.flat[0])
            hit = self._cache.get(key)
            if hit is None:
                hit = self._compute(np.array([key]))
                if len(self._cache) > 256:
                    self._cache.clear()
                self._cache[key] = hit
            Ad, G0, G1 = hit
            N = dt.size
            return np.broadcast_to(Ad, (N,) + Ad.shape[1:]), np.broadcast_to(G0, (N, G0.shape[1])), np.broadcast_to(G1, (N, G1.shape[1]))
        return self._compute(dt)

    def _compute(self, dt: np.ndarray):
        lt = self.lam[None, :] * dt[:, None]
        E = np.exp(lt)
        f0 = (E - 1.0) / self.lam[None, :]
        f1 = (E - 1.0 - lt) / (self.lam[None, :] ** 2 * dt[:, None])
        Ad = np.einsum("ij,Nj,jk->Nik", self.V, E, self.Vinv).real
        G0 = np.einsum("ij,Nj->Ni", self.V, f0 * self.c[None, :]).real
        G1 = np.einsum("ij,Nj->Ni", self.V, f1 * self.c[None, :]).real
        return Ad, G0, G1


def thrust_vector_ned(quat_wxyz: np.ndarray, thrust: np.ndarray) -> np.ndarray:
    """u = -thrust * (body z axis in NED): the direction and size of the specific thrust (N, 3)."""
    w, x, y, z = (quat_wxyz[:, i] for i in range(4))
    bz = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    return -thrust[:, None] * bz


def project(W: np.ndarray, P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Projection of W (N, w) onto the box [lo, hi] in the metric of P^-1 (Ioannou and Sun's
    projection for least squares), one violated face at a time: a weight pushed past its bound is
    put on it, and the weights correlated with it move as P says, so the others stay consistent."""
    W = W.copy()
    for i in range(W.shape[1]):
        over = np.where(W[:, i] > hi[i], W[:, i] - hi[i], np.where(W[:, i] < lo[i], W[:, i] - lo[i], 0.0))
        if over.any():
            W -= P[:, :, i] * (over / P[:, i, i])[:, None]
    return np.clip(W, lo, hi)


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
        self.cfg = config or FlightConfig()
        self.N = int(batch)
        self.adapt = adapt  # False: the weights stay as set (the oracle uses the true ones)
        self.disc = ModalDiscretisation(self.cfg.poles)
        self.n = self.disc.lam.size
        self.counters = FlightCounters()
        self.process_noise = self.cfg.process_noise  # scalar, or (N, 1) for a grid over runs
        self._lo, self._hi = self.cfg.bounds()
        c = self.cfg
        self._P0 = np.diag([c.position_noise_m ** 2, c.initial_velocity_std ** 2, c.disturbance_std ** 2 + 1e-12])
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

    def _start(self, mask: np.ndarray, y: np.ndarray, inputs: np.ndarray) -> None:
        """(Re)start the runs in ``mask``: filters at rest for the current inputs, velocity unknown."""
        rest = np.zeros((int(mask.sum()), N_CHANNELS, self.n))
        rest[:, :, 0] = inputs[mask] / self.disc.l[0]  # rest of chi' = A chi + B c is chi = (c / l0) e1
        self.chi[mask] = rest
        self.last_in[mask] = inputs[mask]
        self.kf_x[mask] = 0.0
        self.kf_x[mask, :, 0] = y[mask]
        self.kf_P[mask] = self._P0
        self.started[mask] = True
        self.since_start[mask] = 0.0
        self.gated_run[mask] = 0

    def _inputs(self, dt, pos_ned, quat_wxyz, thrust):
        """Validate and broadcast one step's inputs; raise ValueError before any state changes."""
        N = self.N
        dt = np.broadcast_to(np.asarray(dt, dtype=float), (N,))
        y = np.broadcast_to(np.asarray(pos_ned, dtype=float), (N, 3))
        q = np.broadcast_to(np.asarray(quat_wxyz, dtype=float), (N, 4))
        T = np.broadcast_to(np.asarray(self.cfg.hover_thrust if thrust is None else thrust, dtype=float), (N,))
        if not (np.isfinite(dt).all() and np.isfinite(y).all() and np.isfinite(q).all() and np.isfinite(T).all()):
            raise ValueError("flight observer: non-finite input (NaN or inf) rejected; state unchanged")
        if (dt <= 0.0).any():
            raise ValueError(f"flight observer: sample interval must be > 0 s, got {float(dt[dt <= 0.0][0])!r}; "
                             "state unchanged")
        qn = np.sqrt(np.einsum("Ni,Ni->N", q, q))[:, None]
        if (qn < 0.5).any() or (qn > 2.0).any():
            raise ValueError("flight observer: attitude quaternion is far from unit norm; state unchanged")
        u = thrust_vector_ned(q / qn, T)
        return dt, y, u, np.concatenate([y, u, np.ones((N, 1))], axis=1)

    def step(self, dt, pos_ned, quat_wxyz, thrust=None) -> FlightEstimate:
        """Advance by dt (s) to a new position sample, with the latest attitude and thrust setpoint.

        Shapes: dt scalar or (N,); pos (N,3) or (3,); quat (N,4) or (4,); thrust None (the link has
        none: the hover thrust is assumed), scalar or (N,). Non-finite inputs, dt <= 0 or a
        non-unit quaternion raise ValueError before any state changes.
        """
        dt, y, u, inputs = self._inputs(dt, pos_ned, quat_wxyz, thrust)
        cfg, N, n = self.cfg, self.N, self.n
        restart = ~self.started | (dt > cfg.gap_s)
        if restart.any():
            self.counters.restarts += int((restart & self.started).sum())
            self._start(restart, y, inputs)
        run = ~restart

        # 1. The physics-informed model p' = v, v' = gain u + drag v + bias + d, corrected by y;
        #    a position the innovation gate rejects is replaced by the prediction downstream.
        prev = self.last_in
        innov, gated, p_pred = self._correct(dt, y, 0.5 * (prev[:, 3:6] + u), restart)
        if gated.any():
            y = np.where(gated, p_pred, y)
            inputs = inputs.copy()
            inputs[:, 0:3] = y

        # 2. The filter bank (9) on every channel, first-order hold between samples.
        Ad, G0, G1 = self.disc(dt)
        chi = (np.einsum("Nij,Ncj->Nci", Ad, self.chi) + prev[:, :, None] * G0[:, None, :]
               + (inputs - prev)[:, :, None] * G1[:, None, :])
        chi[restart] = self.chi[restart]
        self.chi = chi
        self.since_start[run] += dt[run]

        # 3. The regression s^n/P y = W . Phi (declared gravity moved to the left side), and the
        #    update law; no adaptation on a step with a rejected position.
        chi_y, chi_u, chi_1 = chi[:, 0:3, :], chi[:, 3:6, :], chi[:, 6, n - 2]
        zeta = y - np.einsum("Naj,j->Na", chi_y, self.disc.l)
        zeta[:, 2] -= cfg.gravity * chi_1
        Phi = regression_matrix(chi_u[:, :, n - 2], chi_y[:, :, n - 1], chi_1)
        resid = zeta - np.einsum("Naw,Nw->Na", Phi, self.W)
        delta = cfg.dead_zone_sigma * cfg.position_noise_m
        active = (np.abs(resid) > delta).any(axis=1) & run & (self.since_start >= cfg.warmup_s) & ~gated.any(axis=1)
        if self.adapt and active.any():
            self._adapt(active, Phi, resid, delta)

        self.last_in = inputs
        self.counters.steps += 1
        return FlightEstimate(vel_ned=self.kf_x[..., 1].copy(), pos_ned=self.kf_x[..., 0].copy(),
                              weights=self.W.copy(), residual=resid, innovation=innov, rejected=gated,
                              adapting=active & self.adapt)

    def _adapt(self, active: np.ndarray, Phi: np.ndarray, resid: np.ndarray, delta: float) -> None:
        """Normalised least squares with forgetting (Lyapunov V = W~' P^-1 W~), dead zone,
        covariance bound and projection onto the box of physical bounds."""
        f = self.cfg.forgetting
        Pa, Phia, ea = self.P[active], Phi[active], resid[active]
        e_dz = np.sign(ea) * np.maximum(np.abs(ea) - delta, 0.0)
        PPhiT = np.einsum("Nij,Naj->Nia", Pa, Phia)  # P Phi^T (N, w, 3)
        S = f * np.eye(3) + np.einsum("Nai,Nib->Nab", Phia, PPhiT)  # normalisation
        K = np.linalg.solve(S, np.swapaxes(PPhiT, 1, 2))  # (N, 3, w) = S^-1 Phi P
        K = np.swapaxes(K, 1, 2)  # P Phi^T S^-1 (N, w, 3)
        Wn = project(self.W[active] + np.einsum("Nia,Na->Ni", K, e_dz), Pa, self._lo, self._hi)
        Pn = (Pa - np.einsum("Nia,Naj->Nij", K, np.swapaxes(PPhiT, 1, 2))) / f
        Pn = 0.5 * (Pn + np.swapaxes(Pn, 1, 2))
        tr = np.trace(Pn, axis1=1, axis2=2)
        Pn *= np.minimum(1.0, self.cfg.max_covariance_trace / np.maximum(tr, 1e-300))[:, None, None]
        self.W[active] = Wn
        self.P[active] = Pn

    def _correct(self, dt, y, u_mean, restart):
        """Kalman predict with the learned model, then update with y (gated); returns the
        innovation, the gate's verdict and the predicted position.

        State per axis [p, v, d]: p' = v, v' = gain u + drag v + bias + d, where d is the
        acceleration the model cannot know (gusts), a first-order Gauss-Markov process. The
        transition is exact in the drag for p and v; d enters as a held acceleration.
        """
        cfg = self.cfg
        gain, a, bias = model_coefficients(self.W, cfg.gravity)
        dtt = dt[:, None]
        ad = a * dtt
        small = np.abs(ad) < 1e-6
        ea = np.exp(ad)
        a_safe = np.where(small, 1.0, a)
        f1 = np.where(small, dtt * (1 + ad / 2), (ea - 1.0) / a_safe)
        f2 = np.where(small, dtt ** 2 / 2 * (1 + ad / 3), (ea - 1.0 - ad) / a_safe ** 2)
        ed = np.exp(-dtt / cfg.disturbance_tau_s)
        Nn = self.N
        F = np.zeros((Nn, 3, 3, 3))
        F[..., 0, 0] = 1.0
        F[..., 0, 1], F[..., 0, 2] = f1, f2
        F[..., 1, 1], F[..., 1, 2] = ea, f1
        F[..., 2, 2] = ed
        c = gain * u_mean + bias
        x, P = self.kf_x, self.kf_P
        x_pred = np.einsum("Naij,Naj->Nai", F, x)
        x_pred[..., 0] += f2 * c
        x_pred[..., 1] += f1 * c
        q = self.process_noise
        Qd = np.zeros_like(P)
        Qd[..., 0, 0] = q * dtt ** 3 / 3
        Qd[..., 0, 1] = Qd[..., 1, 0] = q * dtt ** 2 / 2
        Qd[..., 1, 1] = q * dtt
        Qd[..., 2, 2] = cfg.disturbance_std ** 2 * (1.0 - ed ** 2)
        P_pred = np.einsum("Naij,Najk,Nalk->Nail", F, P, F) + Qd
        R = cfg.position_noise_m ** 2
        S = P_pred[..., 0, 0] + R
        innov = y - x_pred[..., 0]
        gated = np.abs(innov) > cfg.innovation_gate_sigma * np.sqrt(S)
        self.gated_run = np.where(gated, self.gated_run + 1, 0)
        lost = self.gated_run > cfg.gate_max_consecutive  # the model lost the track: believe y
        gated &= ~lost
        K = np.where(gated[..., None], 0.0, P_pred[..., :, 0] / S[..., None])  # (N, 3, 3)
        new_x = x_pred + K * innov[..., None]
        new_P = P_pred - K[..., :, None] * P_pred[..., None, 0, :]
        new_P = 0.5 * (new_P + np.swapaxes(new_P, -1, -2))
        if lost.any():
            new_x[..., 0] = np.where(lost, y, new_x[..., 0])
            new_P[lost] = self._P0
            self.gated_run[lost] = 0
            self.counters.track_resets += int(lost.sum())
        keep = restart[:, None]
        self.kf_x = np.where(keep[..., None], self.kf_x, new_x)
        self.kf_P = np.where(keep[..., None, None], self.kf_P, new_P)
        gated &= ~keep
        self.counters.gated += int(gated.sum())
        return np.where(keep, 0.0, innov), gated, x_pred[..., 0]
