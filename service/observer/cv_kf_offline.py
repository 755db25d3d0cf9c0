"""The constant-velocity Kalman filter baseline (``baselines.ConstantVelocityKF``, one run) over a
whole array of positions in one compiled loop, restarted where asked: the same equations, in the
same order, as stepping ``ConstantVelocityKF`` sample by sample."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _cv_kf(t, y, restart, q, R, v0sq, out):
    """Velocities into ``out`` (K, 3); returns -1, or the index of a bad sample (dt <= 0 or a
    non-finite input) where ConstantVelocityKF.step would have raised."""
    K = t.shape[0]
    p = np.zeros(3)
    v = np.zeros(3)
    P00 = np.zeros(3)
    P01 = np.zeros(3)
    P11 = np.zeros(3)
    last_t = 0.0
    for k in range(K):
        fresh = restart[k] or k == 0
        d = 1.0 if fresh else t[k] - last_t
        for a in range(3):
            if not np.isfinite(y[k, a]):
                return k
        if not np.isfinite(d) or d <= 0.0:
            return k
        if fresh:
            for a in range(3):
                p[a] = y[k, a]
                v[a] = 0.0
                P00[a] = R
                P01[a] = 0.0
                P11[a] = v0sq
                out[k, a] = 0.0
        else:
            for a in range(3):
                pp = p[a] + d * v[a]
                vv = v[a]
                p00 = P00[a] + 2 * d * P01[a] + d ** 2 * P11[a] + q * d ** 3.0 / 3
                p01 = P01[a] + d * P11[a] + q * d ** 2 / 2
                p11 = P11[a] + q * d
                S = p00 + R
                k0 = p00 / S
                k1 = p01 / S
                innov = y[k, a] - pp
                p[a] = pp + k0 * innov
                v[a] = vv + k1 * innov
                P00[a] = p00 - k0 * p00
                P01[a] = p01 - k0 * p01
                P11[a] = p11 - k1 * p01
                out[k, a] = v[a]
        last_t = t[k]
    return -1


def cv_kf_velocities(t_s, pos_ned, restarted, q: float, r_m: float, initial_velocity_std: float = 2.0) -> np.ndarray:
    """(K, 3) velocities of ``ConstantVelocityKF(q, r_m)`` fed (t_s, pos_ned) in order, a fresh
    filter (first step dt = 1 s, velocity 0) at the first sample and wherever ``restarted``."""
    t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
    y = np.ascontiguousarray(pos_ned, dtype=np.float64).reshape(len(t), 3)
    rs = np.ascontiguousarray(restarted, dtype=np.bool_).reshape(len(t))
    out = np.zeros((len(t), 3))
    if len(t) == 0:
        return out
    bad = _cv_kf(t, y, rs, float(q), float(r_m) ** 2, float(initial_velocity_std) ** 2, out)
    if bad >= 0:
        if not np.isfinite(y[bad]).all() or not np.isfinite(t[bad]):
            raise ValueError("non-finite input rejected; state unchanged")
        raise ValueError("sample interval must be > 0 s; state unchanged")
    return out
