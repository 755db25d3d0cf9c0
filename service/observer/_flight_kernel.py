"""The flight observer's per-step arithmetic, compiled with numba (the math of flight.py, sections
1-3 of docs/observer.md). Plain functions over numpy arrays; state is updated in place.

One sample of run i: (1) Kalman predict with the learned model and gate the position,
(2) filter bank with first-order hold, (3) regression and the robust least-squares update.
Compiled once per machine (``cache=True`` keeps the machine code in __pycache__).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Indices into the float parameter vector ``prm`` (built by FlightObserver from FlightConfig).
(GAP, WARMUP, DEADZONE, R_NOISE, GATE, GATE_MAX, GRAVITY, FORGET, TRACE_MAX, DIST_VAR, DIST_TAU, V0_VAR, MIN_THRUST,
 DRAG_SPEED) = range(14)
N_PRM = 14


@njit(cache=True)
def modal(lam, V, Vinv, c, dt):
    """Exact discretisation of the companion filter over dt: Ad, ZOH column G0, FOH column G1."""
    n = lam.shape[0]
    E = np.exp(lam * dt)
    f0 = (E - 1.0) / lam
    f1 = (E - 1.0 - lam * dt) / (lam * lam * dt)
    Ad = np.zeros((n, n))
    G0 = np.zeros(n)
    G1 = np.zeros(n)
    for i in range(n):
        for k in range(n):
            s = 0j
            for j in range(n):
                s += V[i, j] * E[j] * Vinv[j, k]
            Ad[i, k] = s.real
        s0 = 0j
        s1 = 0j
        for j in range(n):
            s0 += V[i, j] * f0[j] * c[j]
            s1 += V[i, j] * f1[j] * c[j]
        G0[i] = s0.real
        G1[i] = s1.real
    return Ad, G0, G1


@njit(cache=True)
def project_one(W, P, lo, hi):
    """Projection of W onto the box [lo, hi] in the metric of P^-1, one violated face at a time."""
    W = W.copy()
    for i in range(W.shape[0]):
        over = 0.0
        if W[i] > hi[i]:
            over = W[i] - hi[i]
        elif W[i] < lo[i]:
            over = W[i] - lo[i]
        if over != 0.0 and P[i, i] > 0.0:
            W -= P[:, i] * (over / P[i, i])
    for i in range(W.shape[0]):
        W[i] = min(max(W[i], lo[i]), hi[i])
    return W


@njit(cache=True)
def _start(i, y, inputs, chi, last_in, kf_x, kf_P, started, since_start, gated_run, l0, prm):
    """(Re)start run i: filters at rest for the current inputs (chi = c/l0 e1), velocity unknown."""
    chi[i, :, :] = 0.0
    for c in range(inputs.shape[0]):
        chi[i, c, 0] = inputs[c] / l0
        last_in[i, c] = inputs[c]
    kf_x[i, :, :] = 0.0
    kf_P[i, :, :, :] = 0.0
    for a in range(3):
        kf_x[i, a, 0] = y[a]
        kf_P[i, a, 0, 0] = prm[R_NOISE]
        kf_P[i, a, 1, 1] = prm[V0_VAR]
        kf_P[i, a, 2, 2] = prm[DIST_VAR] + 1e-12
        gated_run[i, a] = 0
    started[i] = True
    since_start[i] = 0.0


@njit(cache=True)
def validate(buf):
    """0 if one step's packed inputs (N, 9: dt, pos, quat, thrust) are usable, else an error code:
    1 non-finite, 2 dt <= 0, 3 absurd position, 4 non-unit quaternion, 5 absurd thrust."""
    for i in range(buf.shape[0]):
        for j in range(9):
            if not np.isfinite(buf[i, j]):
                return 1
    for i in range(buf.shape[0]):
        if buf[i, 0] <= 0.0:
            return 2
        for j in range(1, 4):
            if abs(buf[i, j]) > 1e7:
                return 3
        qn = np.sqrt(buf[i, 4] ** 2 + buf[i, 5] ** 2 + buf[i, 6] ** 2 + buf[i, 7] ** 2)
        if qn < 0.5 or qn > 2.0:
            return 4
        if abs(buf[i, 8]) > 10.0:
            return 5
    return 0


@njit(cache=True)
def _step_row(i, row, adapt, prm, lam, V, Vinv, cvec, lcoef, lo, hi, q_proc,
              chi, last_in, kf_x, kf_P, started, since_start, gated_run, W, P, orow, frow, counts,
              inputs, y, old, Phi, zeta, Ad, G0, G1, cache_h):
    """One sample of run i: ``row`` = dt, pos (3), quat (4), thrust; writes ``orow`` (vel, model
    position, residual, innovation) and ``frow`` (rejected (3), adapting); returns whether the run
    (re)started on this sample."""
    n = lam.shape[0]
    R = prm[R_NOISE]
    h = row[0]
    y[0], y[1], y[2] = row[1], row[2], row[3]
    # thrust direction u = -T b_z in NED, from the (validated) quaternion
    qw, qx, qy, qz = row[4], row[5], row[6], row[7]
    qn = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
    T = row[8]
    inputs[0], inputs[1], inputs[2] = y[0], y[1], y[2]
    inputs[3] = -T * 2.0 * (qx * qz + qw * qy)
    inputs[4] = -T * 2.0 * (qy * qz - qw * qx)
    inputs[5] = -T * (1.0 - 2.0 * (qx * qx + qy * qy))
    inputs[6] = 1.0
    restart = (not started[i]) or h > prm[GAP]
    if restart:
        if started[i]:
            counts[0] += 1
        _start(i, y, inputs, chi, last_in, kf_x, kf_P, started, since_start, gated_run, lcoef[0], prm)
    any_gated = False
    # On the ground (thrust below the flight minimum) the ground carries the weight: the model's
    # acceleration is not known, so it predicts none and the weights do not adapt.
    landed = T < prm[MIN_THRUST]
    # 1. Kalman predict with the learned model p' = v, v' = k u + d v + b + dist; gate; update.
    for a in range(3):
        frow[a] = False
        orow[9 + a] = 0.0
    if not restart:
        ed = np.exp(-h / prm[DIST_TAU])
        q = q_proc[i]
        dvar = prm[DIST_VAR] * (1.0 - ed * ed)
        for a in range(3):
            drag = W[i, 1 + a]
            bias = W[i, 4 + a] if a < 2 else prm[GRAVITY]
            ad = drag * h
            ea = np.exp(ad)
            if abs(ad) < 1e-6:
                f1 = h * (1.0 + ad / 2.0)
                f2 = h * h / 2.0 * (1.0 + ad / 3.0)
            else:
                f1 = (ea - 1.0) / drag
                f2 = (ea - 1.0 - ad) / (drag * drag)
            cacc = 0.0 if landed else W[i, 0] * 0.5 * (last_in[i, 3 + a] + inputs[3 + a]) + bias
            x0, x1, x2 = kf_x[i, a, 0], kf_x[i, a, 1], kf_x[i, a, 2]
            xp0 = x0 + f1 * x1 + f2 * x2 + f2 * cacc
            xp1 = ea * x1 + f1 * x2 + f1 * cacc
            xp2 = ed * x2
            Pm = kf_P[i, a]
            p00, p01, p02, p11, p12, p22 = Pm[0, 0], Pm[0, 1], Pm[0, 2], Pm[1, 1], Pm[1, 2], Pm[2, 2]
            r00 = p00 + f1 * p01 + f2 * p02
            r01 = p01 + f1 * p11 + f2 * p12
            r02 = p02 + f1 * p12 + f2 * p22
            r11 = ea * p11 + f1 * p12
            r12 = ea * p12 + f1 * p22
            a00 = r00 + f1 * r01 + f2 * r02 + q * h ** 3 / 3.0
            a01 = ea * r01 + f1 * r02 + q * h * h / 2.0
            a02 = ed * r02
            a11 = ea * r11 + f1 * r12 + q * h
            a12 = ed * r12
            a22 = ed * ed * p22 + dvar
            S = a00 + R
            innov = y[a] - xp0
            gated = abs(innov) > prm[GATE] * np.sqrt(S)
            gated_run[i, a] = gated_run[i, a] + 1 if gated else 0
            lost = gated_run[i, a] > prm[GATE_MAX]
            if lost:
                gated = False
            if gated:
                k0 = k1 = k2 = 0.0
                counts[1] += 1
                any_gated = True
                inputs[a] = xp0  # the filters see the prediction, not the spike
            else:
                k0, k1, k2 = a00 / S, a01 / S, a02 / S
            kf_x[i, a, 0] = xp0 + k0 * innov
            kf_x[i, a, 1] = xp1 + k1 * innov
            kf_x[i, a, 2] = xp2 + k2 * innov
            n00, n01, n02 = a00 - k0 * a00, a01 - k0 * a01, a02 - k0 * a02
            n11, n12, n22 = a11 - k1 * a01, a12 - k1 * a02, a22 - k2 * a02
            if lost:  # the model lost the track (a jump, an origin reset): start this axis afresh
                kf_x[i, a, 0] = y[a]
                kf_x[i, a, 1] = 0.0
                kf_x[i, a, 2] = 0.0
                n00, n01, n02, n11, n12, n22 = R, 0.0, 0.0, prm[V0_VAR], 0.0, prm[DIST_VAR] + 1e-12
                gated_run[i, a] = 0
                counts[2] += 1
            Pm[0, 0], Pm[1, 1], Pm[2, 2] = n00, n11, n22
            Pm[0, 1] = Pm[1, 0] = n01
            Pm[0, 2] = Pm[2, 0] = n02
            Pm[1, 2] = Pm[2, 1] = n12
            orow[9 + a] = innov
            frow[a] = gated
        # 2. The filter bank (9) on every channel, first-order hold between samples.
        if h != cache_h[0]:
            Ad_, G0_, G1_ = modal(lam, V, Vinv, cvec, h)
            Ad[:, :] = Ad_
            G0[:] = G0_
            G1[:] = G1_
            cache_h[0] = h
        for c in range(7):
            for r in range(n):
                old[r] = chi[i, c, r]
            d_in = inputs[c] - last_in[i, c]
            for r in range(n):
                s = 0.0
                for k in range(n):
                    s += Ad[r, k] * old[k]
                chi[i, c, r] = s + last_in[i, c] * G0[r] + d_in * G1[r]
        since_start[i] += h
    # 3. Regression zeta = Phi W and the robust least-squares update.
    chi1 = chi[i, 6, n - 2]
    for a in range(3):
        s = 0.0
        for j in range(n):
            s += chi[i, a, j] * lcoef[j]
        zeta[a] = inputs[a] - s
        Phi[a, 0] = chi[i, 3 + a, n - 2]
        Phi[a, 1 + a] = chi[i, a, n - 1]
        if a < 2:
            Phi[a, 4 + a] = chi1
    zeta[2] -= prm[GRAVITY] * chi1
    delta = prm[DEADZONE]
    big = False
    resid = zeta - Phi @ W[i]
    for a in range(3):
        orow[6 + a] = resid[a]
        if abs(resid[a]) > delta:
            big = True
    active = adapt and big and (not restart) and (not landed) and since_start[i] >= prm[WARMUP] and not any_gated
    frow[3] = active
    if active:
        f = prm[FORGET]
        Pw = P[i]
        # Drag learns only from an axis moving faster than DRAG_SPEED: below it the drag force is
        # smaller than the gusts and the closed loop makes v collinear with the control (the
        # residual above still uses the current drag; this sample just carries no drag information).
        Phi_u = Phi.copy()
        for a in range(3):
            if abs(Phi[a, 1 + a]) < prm[DRAG_SPEED]:
                Phi_u[a, 1 + a] = 0.0
        PPhiT = Pw @ Phi_u.T
        S3 = f * np.eye(3) + Phi_u @ PPhiT
        K = PPhiT @ np.linalg.inv(S3)
        e_dz = np.zeros(3)
        for a in range(3):
            if resid[a] > delta:
                e_dz[a] = resid[a] - delta
            elif resid[a] < -delta:
                e_dz[a] = resid[a] + delta
        Wn = project_one(W[i] + K @ e_dz, Pw, lo, hi)
        Pn = (Pw - K @ PPhiT.T) / f
        Pn = 0.5 * (Pn + Pn.T)
        tr = np.trace(Pn)
        if tr > prm[TRACE_MAX]:
            Pn *= prm[TRACE_MAX] / tr
        W[i] = Wn
        P[i] = Pn
    for c in range(7):
        last_in[i, c] = inputs[c]
    for a in range(3):
        orow[a] = kf_x[i, a, 1]
        orow[3 + a] = kf_x[i, a, 0]
    return restart



@njit(cache=True)
def step_kernel(buf, adapt, prm, lam, V, Vinv, cvec, lcoef, lo, hi, q_proc,
                chi, last_in, kf_x, kf_P, started, since_start, gated_run, W, P, out, flags, counts):
    """Advance every run by one sample. ``buf`` (N, 9): dt, pos (3), quat (4), thrust. ``out``
    (N, 12): vel, model position, residual, innovation; ``flags`` (N, 4): rejected (3), adapting.
    Event counts are added to ``counts`` (restarts, gated, track_resets)."""
    n = lam.shape[0]
    inputs, y, old, Phi, zeta = np.empty(7), np.empty(3), np.empty(n), np.zeros((3, 6)), np.empty(3)
    Ad, G0, G1 = np.zeros((n, n)), np.zeros(n), np.zeros(n)
    cache_h = np.full(1, -1.0)
    for i in range(buf.shape[0]):
        _step_row(i, buf[i], adapt, prm, lam, V, Vinv, cvec, lcoef, lo, hi, q_proc,
                  chi, last_in, kf_x, kf_P, started, since_start, gated_run, W, P, out[i], flags[i], counts,
                  inputs, y, old, Phi, zeta, Ad, G0, G1, cache_h)


@njit(cache=True)
def run_kernel(buf, force, adapt, prm, lam, V, Vinv, cvec, lcoef, lo, hi, q_proc,
               chi, last_in, kf_x, kf_P, started, since_start, gated_run, W, P, out, flags, restarted, W_hist, counts):
    """Run 0 through K samples in one call (the same arithmetic as K step_kernel calls). ``force``
    (K,) restarts the run before a sample (the estimation loop's reset policy); ``restarted`` (K,)
    and ``W_hist`` (K, 6) record each sample's restart flag and weights."""
    n = lam.shape[0]
    inputs, y, old, Phi, zeta = np.empty(7), np.empty(3), np.empty(n), np.zeros((3, 6)), np.empty(3)
    Ad, G0, G1 = np.zeros((n, n)), np.zeros(n), np.zeros(n)
    cache_h = np.full(1, -1.0)
    for k in range(buf.shape[0]):
        if force[k]:
            started[0] = False
        restarted[k] = _step_row(0, buf[k], adapt, prm, lam, V, Vinv, cvec, lcoef, lo, hi, q_proc,
                                 chi, last_in, kf_x, kf_P, started, since_start, gated_run, W, P, out[k], flags[k],
                                 counts, inputs, y, old, Phi, zeta, Ad, G0, G1, cache_h)
        W_hist[k] = W[0]
