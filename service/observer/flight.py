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
WEIGHT_NAMES = ("gain", "drag", "bias")
N_CHANNELS = 7  # y_N, y_E, y_D, u_N, u_E, u_D, 1


@dataclass(frozen=True)
class FlightConfig:
    """Poles, gains and bounds of the flight observer; defaults documented in config/observer.toml."""

    poles: tuple[float, ...] = (-1.0, -1.01)
    forgetting: float = 0.9995  # RLS forgetting per accepted sample (memory ~ 1/(1-f) samples)
    initial_covariance: float = 100.0  # P(0) = this * I for each axis's 3 weights
    max_covariance_trace: float = 1.0e4  # covariance bound: no wind-up without excitation
    dead_zone_sigma: float = 1.0  # no adaptation while |residual| < this * position noise
    position_noise_m: float = 0.05  # std of the position measurement (R of the correction)
    process_noise: float = 0.03  # q (m^2/s^3): white acceleration the learned model misses
    innovation_gate_sigma: float = 6.0  # reject a position whose innovation exceeds this * sqrt(S)
    gap_s: float = 1.0  # a longer interval restarts filters and velocity (weights are kept)
    warmup_s: float = 3.0  # adaptation waits this long after a (re)start for filter transients
    hover_thrust: float = 0.5  # prior: normalised thrust that holds hover (PX4's MPC_THR_HOVER)
    gravity: float = 9.81  # the declared physics of the vertical axis: its bias weight is fixed to g
    gate_max_consecutive: int = 10  # after this many rejections in a row, believe y and restart v
    weight_min: tuple[float, float, float] = (0.0, -5.0, -30.0)
    weight_max: tuple[float, float, float] = (100.0, 0.0, 30.0)
    initial_velocity_std: float = 2.0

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
                     "gap_s", "innovation_gate_sigma", "initial_velocity_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        for name in ("dead_zone_sigma", "warmup_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        lo, hi = np.asarray(self.weight_min), np.asarray(self.weight_max)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError("weight_min/weight_max: three bounds each, min < max")
        if not 0.05 <= self.hover_thrust <= 1.0:
            raise ValueError(f"hover_thrust: must be in [0.05, 1], got {self.hover_thrust}")
        W0 = self.initial_weights()
        if np.any(W0 < lo) or np.any(W0 > hi):
            raise ValueError("weight bounds must contain the prior weights (gain g/hover_thrust, drag 0, bias 0 / g)")

    def initial_weights(self) -> np.ndarray:
        """The prior W (3 axes x [gain, drag, bias]): hover thrust balances gravity, no drag, no bias."""
        W0 = np.zeros((3, 3))
        W0[:, 0] = self.gravity / self.hover_thrust
        W0[2, 2] = self.gravity
        return W0

    def adapted(self) -> np.ndarray:
        """Which weights adapt (3 x 3 bool): all but the vertical bias, which is gravity."""
        mask = np.ones((3, 3), dtype=bool)
        mask[2, 2] = False
        return mask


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


@dataclass
class FlightEstimate:
    """One step's output for N runs: velocity and position estimates, weights, diagnostics."""

    vel_ned: np.ndarray  # (N, 3)
    pos_ned: np.ndarray  # (N, 3) the model's position
    weights: np.ndarray  # (N, 3, 3) axis x [gain, drag, bias]
    residual: np.ndarray  # (N, 3) regression residual (the output error of the filter model)
    innovation: np.ndarray  # (N, 3) y - predicted position
    rejected: np.ndarray  # (N, 3) bool: position rejected by the innovation gate
    adapting: np.ndarray  # (N, 3) bool: weights moved this step


@dataclass
class FlightCounters:
    """What the observer did, for logs and reports."""

    steps: int = 0
    restarts: int = 0
    gated: int = 0
    track_resets: int = 0


class FlightObserver:
    """Batched flight observer. ``step(dt, pos, quat, thrust)`` per position sample; see module doc."""

    def __init__(self, config: FlightConfig | None = None, batch: int = 1):
        self.cfg = config or FlightConfig()
        self.N = int(batch)
        self.disc = ModalDiscretisation(self.cfg.poles)
        self.n = self.disc.lam.size
        self.counters = FlightCounters()
        self._lo = np.asarray(self.cfg.weight_min, dtype=float)
        self._hi = np.asarray(self.cfg.weight_max, dtype=float)
        self._mask = self.cfg.adapted().astype(float)
        self._thrust_default = self.cfg.hover_thrust
        self.reset(weights=True)

    # --- state management -------------------------------------------------------------------
    def reset(self, weights: bool = False) -> None:
        """Forget the filters and the velocity (next sample starts afresh); ``weights`` too if asked."""
        N, n = self.N, self.n
        self.chi = np.zeros((N, N_CHANNELS, n))
        self.last_in = np.zeros((N, N_CHANNELS))
        self.kf_x = np.zeros((N, 3, 2))
        self.kf_P = np.zeros((N, 3, 2, 2))
        self.started = np.zeros(N, dtype=bool)
        self.since_start = np.zeros(N)
        self.gated_run = np.zeros((N, 3), dtype=np.int64)
        if weights:
            self.W = np.broadcast_to(self.cfg.initial_weights(), (N, 3, 3)).copy()
            P0 = np.eye(3)[None] * self.cfg.adapted()[:, :, None] * self.cfg.initial_covariance  # (3 axes, 3, 3)
            self.P = np.broadcast_to(P0, (N, 3, 3, 3)).copy()

    def _start(self, mask: np.ndarray, y: np.ndarray, inputs: np.ndarray) -> None:
        """(Re)start runs in ``mask``: filters at rest for the current inputs, velocity unknown."""
        rest = np.zeros((mask.sum(), N_CHANNELS, self.n))
        rest[:, :, 0] = inputs[mask] / self.disc.l[0]  # equilibrium of chi' = A chi + B c: chi = c/l0 e1
        self.chi[mask] = rest
        self.last_in[mask] = inputs[mask]
        self.kf_x[mask, :, 0] = y[mask]
        self.kf_x[mask, :, 1] = 0.0
        P0 = np.diag([self.cfg.position_noise_m ** 2, self.cfg.initial_velocity_std ** 2])
        self.kf_P[mask] = P0
        self.started[mask] = True
        self.since_start[mask] = 0.0

    # --- the step ---------------------------------------------------------------------------
    def step(self, dt, pos_ned, quat_wxyz, thrust=None) -> FlightEstimate:
        """Advance by dt (s) to a new position sample, with the latest attitude and thrust setpoint.

        Shapes: dt scalar or (N,); pos (N,3) or (3,); quat (N,4) or (4,); thrust None, scalar or (N,).
        Non-finite inputs or dt <= 0 raise ValueError before any state changes.
        """
        N = self.N
        dt = np.broadcast_to(np.asarray(dt, dtype=float), (N,))
        y = np.broadcast_to(np.asarray(pos_ned, dtype=float), (N, 3))
        q = np.broadcast_to(np.asarray(quat_wxyz, dtype=float), (N, 4))
        T = np.broadcast_to(np.asarray(self._thrust_default if thrust is None else thrust, dtype=float), (N,))
        if not (np.all(np.isfinite(dt)) and np.all(np.isfinite(y)) and np.all(np.isfinite(q)) and np.all(np.isfinite(T))):
            raise ValueError("flight observer: non-finite input (NaN or inf) rejected; state unchanged")
        if np.any(dt <= 0.0):
            raise ValueError(f"flight observer: sample interval must be > 0 s, got {dt[dt <= 0.0][0]!r}; state unchanged")
        qn = np.linalg.norm(q, axis=1, keepdims=True)
        if np.any(qn < 0.5) or np.any(qn > 2.0):
            raise ValueError("flight observer: attitude quaternion is far from unit norm; state unchanged")
        q = q / qn
        u = thrust_vector_ned(q, T)
        inputs = np.concatenate([y, u, np.ones((N, 1))], axis=1)

        restart = ~self.started | (dt > self.cfg.gap_s)
        if restart.any():
            self.counters.restarts += int((restart & self.started).sum())
            self._start(restart, y, inputs)
        run = ~restart
        cfg = self.cfg
        # 1. the filter bank (9) for all channels, first-order hold between samples.
        Ad, G0, G1 = self.disc(dt)
        prev = self.last_in
        chi = np.einsum("Nij,Ncj->Nci", Ad, self.chi) + prev[:, :, None] * G0[:, None, :] + (inputs - prev)[:, :, None] * G1[:, None, :]
        chi[restart] = self.chi[restart]
        self.chi = chi
        self.since_start[run] += dt[run]

        # 2. the regression per axis: zeta = s^n/P y, phi = [s^{n-2}/P u, s^{n-1}/P y, s^{n-2}/P 1].
        n, lcoef = self.n, self.disc.l
        chi_y, chi_u, chi_1 = chi[:, 0:3, :], chi[:, 3:6, :], chi[:, 6, :]
        zeta = y - np.einsum("Naj,j->Na", chi_y, lcoef)
        phi = np.stack([chi_u[:, :, n - 2], chi_y[:, :, n - 1], np.broadcast_to(chi_1[:, None, n - 2], (N, 3))], axis=2)
        resid = zeta - np.einsum("Naw,Naw->Na", self.W, phi)
        # Normalised least squares with forgetting, dead zone, covariance bound, projection.
        delta = cfg.dead_zone_sigma * cfg.position_noise_m
        active = (np.abs(resid) > delta) & (run & (self.since_start >= cfg.warmup_s))[:, None]
        if active.any():
            f = cfg.forgetting
            phi_a = phi * self._mask  # frozen weights take no part in the update
            Pphi = np.einsum("Naij,Naj->Nai", self.P, phi_a)
            m2 = f + np.einsum("Nai,Nai->Na", phi_a, Pphi)
            gain = Pphi / m2[..., None]
            e_dz = np.sign(resid) * np.maximum(np.abs(resid) - delta, 0.0)
            act = active[..., None]
            self.W = np.where(act, self.W + gain * e_dz[..., None], self.W)
            newP = (self.P - gain[..., :, None] * Pphi[..., None, :]) / f
            newP = 0.5 * (newP + np.swapaxes(newP, -1, -2))
            tr = np.trace(newP, axis1=-2, axis2=-1)
            scale = np.minimum(1.0, cfg.max_covariance_trace / np.maximum(tr, 1e-300))
            newP = newP * scale[..., None, None]
            self.P = np.where(act[..., None], newP, self.P)
            np.clip(self.W, self._lo, self._hi, out=self.W)

        # 3. the physics-informed model p' = v, v' = gain*u + drag*v + bias, Kalman-corrected by y.
        u_mean = 0.5 * (prev[:, 3:6] + u)
        a = self.W[:, :, 1]
        dtt = dt[:, None]
        small = np.abs(a * dtt) < 1e-6
        ea = np.exp(a * dtt)
        a_safe = np.where(small, 1.0, a)
        f1 = np.where(small, dtt * (1 + a * dtt / 2), (ea - 1.0) / a_safe)
        f2 = np.where(small, dtt ** 2 / 2 * (1 + a * dtt / 3), (ea - 1.0 - a * dtt) / a_safe ** 2)
        c = self.W[:, :, 0] * u_mean + self.W[:, :, 2]
        x = self.kf_x
        p_pred = x[..., 0] + f1 * x[..., 1] + f2 * c
        v_pred = ea * x[..., 1] + f1 * c
        P = self.kf_P
        # Phi P Phi^T + Qd with Phi = [[1, f1], [0, ea]].
        P00 = P[..., 0, 0] + 2 * f1 * P[..., 0, 1] + f1 ** 2 * P[..., 1, 1]
        P01 = ea * (P[..., 0, 1] + f1 * P[..., 1, 1])
        P11 = ea ** 2 * P[..., 1, 1]
        qd = cfg.process_noise
        P00 = P00 + qd * dtt ** 3 / 3
        P01 = P01 + qd * dtt ** 2 / 2
        P11 = P11 + qd * dtt
        R = cfg.position_noise_m ** 2
        S = P00 + R
        innov = y - p_pred
        gated = np.abs(innov) > cfg.innovation_gate_sigma * np.sqrt(S)
        self.gated_run = np.where(gated, self.gated_run + 1, 0)
        lost = self.gated_run > cfg.gate_max_consecutive  # the model lost the track: believe y
        gated &= ~lost
        use = ~gated
        k0, k1 = P00 / S * use, P01 / S * use
        new_x = np.stack([p_pred + k0 * innov, v_pred + k1 * innov], axis=-1)
        newP = np.empty_like(P)
        newP[..., 0, 0] = P00 - k0 * P00
        newP[..., 0, 1] = newP[..., 1, 0] = P01 - k0 * P01
        newP[..., 1, 1] = P11 - k1 * P01
        if lost.any():
            new_x[..., 0] = np.where(lost, y, new_x[..., 0])
            newP[..., 0, 0] = np.where(lost, R, newP[..., 0, 0])
            newP[..., 0, 1] = newP[..., 1, 0] = np.where(lost, 0.0, newP[..., 0, 1])
            newP[..., 1, 1] = np.where(lost, cfg.initial_velocity_std ** 2, newP[..., 1, 1])
            self.gated_run[lost] = 0
            self.counters.track_resets += int(lost.sum())
        keep = restart[:, None, None]
        self.kf_x = np.where(keep, self.kf_x, new_x)
        self.kf_P = np.where(keep[..., None], self.kf_P, newP)
        gated &= run[:, None]
        self.last_in = inputs
        self.counters.steps += 1
        self.counters.gated += int(gated.sum())
        return FlightEstimate(
            vel_ned=self.kf_x[..., 1].copy(), pos_ned=self.kf_x[..., 0].copy(), weights=self.W.copy(),
            residual=resid, innovation=np.where(run[:, None], innov, 0.0), rejected=gated, adapting=active,
        )
