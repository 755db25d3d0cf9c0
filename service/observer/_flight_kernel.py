"""The flight observer's arithmetic, compiled with numba (the math of flight.py; docs/observer.md
sections 1-5). Plain functions over numpy arrays; the state is one named tuple of arrays
(``FlightState``, views of three flat buffers: ``state_views``) updated in place, the scratch
space another (``Work``); row layouts are named in ``layout.py``. The kernels pass borrowed views
to their inner calls (``_unmanaged.py``: reference counting was two thirds of the time).

One position sample of run i, in the order of ``process_position``:

1. ``_take_inputs``: the models and the paper's filter bank integrated over each input sample
   since the last position (first-order hold between input samples, hold after the last);
2. ``_measure``: per axis, outlier / jump test, Kalman update of the physics model and of the
   constant-velocity model, their process noise matched on the innovations, their weighing;
3. ``_phase``: ground / air from the autopilot's land detector, confirmed by lift-off evidence;
4. ``_regress``: the filter-bank regression zeta = Phi W and the robust least-squares update of
   the physical weights (the Lyapunov-derived law);
5. ``_noise``: the position-noise estimate from the second differences of the positions.

Compiled once per machine (``cache=True`` keeps the machine code in __pycache__ or
NUMBA_CACHE_DIR).
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit, types
from numba.experimental import structref

from ._unmanaged import borrowed_view, unmanaged
from .layout import (
    C_GATED,
    C_GROUND_DENIED,
    C_JUMPS,
    C_LIFTOFFS,
    C_RESTARTS,
    C_TOUCHDOWNS,
    C_TRACK_RESETS,
    F_ADAPTING,
    F_JUMP,
    F_REJECTED,
    F_RESTARTED,
    I_KIND,
    I_T,
    I_VAL,
    IN_COLS,
    KIND_ATTITUDE,
    KIND_THRUST,
    O_INNOV,
    O_INNOV_STD,
    O_NOISE,
    O_PHASE,
    O_PHYS,
    O_POS,
    O_RESID,
    O_VEL,
    P_ARMED,
    P_LANDED,
    P_POS,
    P_RESTART,
    P_T,
    PHASE_AIR,
    PHASE_GROUND,
    POS_COLS,
    S_ARMED,
    S_DT,
    S_LANDED,
    S_POS,
    S_QUAT,
    S_THRUST,
)

# Indices into the float parameter vector ``prm`` (built by FlightConfig.params).
(GAP, TRACK_GAP, WARMUP, DEADZONE, CLIP, R0, R_FLOOR, GATE, GRAVITY, FORGET, TRACE_MAX, DIST_VAR, DIST_TAU, V0_VAR,
 MIN_THRUST, LAND_FRAC, DRAG_SPEED, Q_PHYS, Q_CV, Q_SCALE_MIN, Q_SCALE_MAX, TAU_Q, TAU_R, LF_S, SWITCH_S, LIFT_M,
 THRUST_TIMEOUT, ADAPT_NOISE, TWO_MODELS, LLR_MAX) = range(30)
N_PRM = 30

N_CH = 7  # filtered channels: y_N, y_E, y_D, u_N, u_E, u_D, 1
PHYS, CV = 0, 1  # the two models of each axis
LLR_DEAD = 2.0  # a sample's likelihood ratio counts only past this much (two decent models differ by noise)
ODDS_CAP = 20.0  # and they stay under this
# ... and over this: constant velocity never takes more than 98.9 % of an axis (an IMM's switching
# probability), or the first manoeuvre after a long hover is missed for the samples the evidence
# needs to climb back (tried -20, -5, -4.5, -4, -3 on both benchmarks: docs/observer.md sec. 4)
ODDS_FLOOR = -4.5
WEIGHT_POW = 2.0  # the log-odds relax to this times the log ratio of the models' velocity variances
LEAD_ODDS = -4.0  # the physics model's log-odds when it starts on the ground (weight 2 %)
V_PIN = 0.05  # m/s: how still a vehicle on the ground is taken to be
V_REST = 0.3  # m/s: slower than this, without thrust, the vehicle may be sitting on the ground
V_TOUCH = 1.0  # m/s: faster than this (the track's speed) the vehicle is not on the ground, whatever the
# link says: land detectors say "landed" a second or more after the touchdown, at rest; one glitched
# landed, disarmed or idle sample mid-flight otherwise pinned the track and held it down (RMSE 0.33
# m/s over the next 10 s of a figure-8, docs/observer.md sec. 7)
V_FLY_XY = 1.5  # m/s: on the ground by the phase, the detector saying airborne, and the track moving this
# fast horizontally: lift-off evidence, as a climb is (a glitch taken at a slow moment, then level flight)
NOISE_WARMUP = 25  # second differences before the noise estimate replaces its prior (and outliers are judged)
JUMP_ACC = 30.0  # m/s^2: a raw second difference over this (3 g) before then is a position jump, not flight
THR_AIR_S = 10.0  # s: memory of the thrust level in the air (the idle rule's reference besides the learned hover)
GAP_INTERVALS = 3.0  # a gap is over gap_s and over this many typical intervals (a 1 Hz link is no gap every second)
H_TYP_GAIN = 0.1  # per interval: the typical interval's update (each interval counted at most GAP_INTERVALS of it)
V_LOST = 20.0  # m/s: the most velocity a lost track can have missed (two outliers further apart are bad positions)
MAX_REJECT_S = 5.0  # a run of bad positions longer than this is believed (whatever it says)
A_MAX = 10.0  # m/s^2 of acceleration the model did not predict: more (1 g) is a bad position, not flight
LOG_PHYS_FLOOR = np.log(0.1)  # the physics model's noise scales stay above 0.1 of their priors

FlightState = namedtuple("FlightState", [
    "t",  # (N,) time of the state: the last position sample
    "started",  # (N,) bool
    "phase",  # (N,) int64: PHASE_GROUND or PHASE_AIR
    "since_start",  # (N,) s since the (re)start, a gap or the lift-off (adaptation waits WARMUP)
    "quat",  # (N, 4) latest attitude (unit)
    "thrust",  # (N,) latest thrust setpoint
    "t_thrust",  # (N,) its time (-inf: never)
    "u_last",  # (N, 3) model input u = -T b_z at t_u
    "t_u",  # (N,)
    "chi",  # (N, N_CH, n) the paper's filter states (9)
    "y_last",  # (N, 3) last position fed to the y filters
    "x",  # (N, 3, 2, 3) per axis and model: position, velocity, disturbance
    "Pm",  # (N, 3, 2, 3, 3) their covariances
    "mu",  # (N, 3, 2) weights of the two models in the estimate
    "logodds",  # (N, 3) log-odds of the physics model against constant velocity
    "logq",  # (N, 3, 2) log of each model's white-acceleration scale (matched on the innovations)
    "logd",  # (N, 3) log of the physics model's disturbance-variance scale (the slow part)
    "lf",  # (N, 3, 2, 2) each model's low-passed innovation and its predicted variance
    "R",  # (N, 3) position-noise variance per axis (estimated)
    "rstat",  # (N, 3, 2, 4) second-difference statistics (compensated, raw) x (c0, c1, c2, n)
    "zhist",  # (N, 3, 2, 2) the last two normalised second differences per statistic
    "zbuf",  # (N, 3, 2, NOISE_WARMUP) the first normalised second differences (the robust start)
    "yhist",  # (N, 3, 2) the two positions before the current one
    "thist",  # (N, 2) their times
    "jhist",  # (N, 3, 2) the model's (I, J) over the previous interval
    "acc",  # (N, 3, 2) the model's (I, J) accumulated over the current interval
    "nhist",  # (N,) positions in the second-difference history (0..2)
    "pend",  # (N, 3) bool: the previous sample was an outlier on that axis
    "pend_nu",  # (N, 3) its innovation
    "pend_y",  # (N, 3) its measurement
    "pend_h",  # (N, 3) the time from the last accepted position to it
    "out_rate",  # (N,) running fraction of positions rejected (the noise model is wrong when high)
    "W",  # (N, 6) the physical weights
    "Pw",  # (N, 6, 6) their least-squares covariance
    "res_rms",  # (N, 3) running RMS of the regression residual (bounded-influence update)
    "z_ground",  # (N,) ground level (down), tracked on the ground
    "climb",  # (N,) consecutive samples of climb evidence
    "lead",  # (N,) bool: on the ground but the detector says airborne (the physics model runs alongside)
    "thr_air",  # (N,) the thrust setpoint's level in the air, low-passed over THR_AIR_S (0: none yet)
    "h_typ",  # (N,) the typical interval between positions, s (0: none yet)
])

Work = namedtuple("Work", [
    "u", "y_used", "tentative", "old", "Phi", "zeta", "resid", "PPhiT", "S3", "Si", "K", "e", "Wn", "Pn",
    "cache_h", "cache_Ad", "cache_G0", "cache_G1", "cache_next",
])

Disc = namedtuple("Disc", ["lam", "V", "Vinv", "c", "l"])  # the filter's modal form and P(s)'s coefficients


# Inside a kernel the state and the scratch travel as one reference each (a numba StructRef with
# the fields of FlightState / Work): a call then passes one pointer, where a tuple of arrays
# passes every array's fields (hundreds of arguments: slow calls, slow compilation).
@structref.register
class _StateRefType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


@structref.register
class _WorkRefType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class StateRef(structref.StructRefProxy):
    """FlightState's fields by reference (kernel-internal)."""


class WorkRef(structref.StructRefProxy):
    """Work's fields by reference (kernel-internal)."""


structref.define_proxy(StateRef, _StateRefType, list(FlightState._fields))
structref.define_proxy(WorkRef, _WorkRefType, list(Work._fields))


@njit(cache=True)
def _take(buf, o, k, shape, borrow):
    """The next prod(shape) elements of ``buf`` (o[k]: the first free one) as an array of that
    shape (borrowed: ``_unmanaged.py``); a fresh one while sizing (``buf`` empty)."""
    size = 1
    for s in shape:
        size *= s
    start = o[k]
    o[k] = start + size
    if buf.size == 0:
        return np.zeros(shape, dtype=buf.dtype)
    if borrow:
        return borrowed_view(buf, start, shape)
    return buf[start:start + size].reshape(shape)


@njit(cache=True)
def state_views(f, b, g, N, n, borrow):
    """The FlightState of N runs (filter degree n) as views of three flat buffers: float ``f``,
    bool ``b``, int ``g`` (one argument each for a kernel instead of one per field: a call costs
    per array). With empty buffers, fresh arrays, and the sizes needed in the second result.
    ``borrow``: unmanaged views (for a kernel's inner calls, ``_unmanaged.py``)."""
    if borrow:
        f, b, g = unmanaged((f, b, g))
    o = np.zeros(3, dtype=np.int64)
    F, B, G = 0, 1, 2
    st = FlightState(
        t=_take(f, o, F, (N,), borrow), started=_take(b, o, B, (N,), borrow), phase=_take(g, o, G, (N,), borrow),
        since_start=_take(f, o, F, (N,), borrow), quat=_take(f, o, F, (N, 4), borrow),
        thrust=_take(f, o, F, (N,), borrow), t_thrust=_take(f, o, F, (N,), borrow),
        u_last=_take(f, o, F, (N, 3), borrow), t_u=_take(f, o, F, (N,), borrow),
        chi=_take(f, o, F, (N, N_CH, n), borrow), y_last=_take(f, o, F, (N, 3), borrow),
        x=_take(f, o, F, (N, 3, 2, 3), borrow), Pm=_take(f, o, F, (N, 3, 2, 3, 3), borrow),
        mu=_take(f, o, F, (N, 3, 2), borrow), logodds=_take(f, o, F, (N, 3), borrow),
        logq=_take(f, o, F, (N, 3, 2), borrow), logd=_take(f, o, F, (N, 3), borrow),
        lf=_take(f, o, F, (N, 3, 2, 2), borrow), R=_take(f, o, F, (N, 3), borrow),
        rstat=_take(f, o, F, (N, 3, 2, 4), borrow), zhist=_take(f, o, F, (N, 3, 2, 2), borrow),
        zbuf=_take(f, o, F, (N, 3, 2, NOISE_WARMUP), borrow),
        yhist=_take(f, o, F, (N, 3, 2), borrow), thist=_take(f, o, F, (N, 2), borrow),
        jhist=_take(f, o, F, (N, 3, 2), borrow), acc=_take(f, o, F, (N, 3, 2), borrow),
        nhist=_take(g, o, G, (N,), borrow), pend=_take(b, o, B, (N, 3), borrow), pend_nu=_take(f, o, F, (N, 3), borrow),
        pend_y=_take(f, o, F, (N, 3), borrow), pend_h=_take(f, o, F, (N, 3), borrow),
        out_rate=_take(f, o, F, (N,), borrow), W=_take(f, o, F, (N, 6), borrow), Pw=_take(f, o, F, (N, 6, 6), borrow),
        res_rms=_take(f, o, F, (N, 3), borrow), z_ground=_take(f, o, F, (N,), borrow),
        climb=_take(g, o, G, (N,), borrow), lead=_take(b, o, B, (N,), borrow),
        thr_air=_take(f, o, F, (N,), borrow), h_typ=_take(f, o, F, (N,), borrow),
    )
    return st, o


@njit(cache=True)
def work_views(w, n, borrow):
    """The scratch space (``Work``) as views of one float buffer, sized and borrowed like
    ``state_views``."""
    if borrow:
        w = unmanaged(w)
    o = np.zeros(1, dtype=np.int64)
    wk = Work(
        u=_take(w, o, 0, (3,), borrow), y_used=_take(w, o, 0, (3,), borrow), tentative=_take(w, o, 0, (3,), borrow),
        old=_take(w, o, 0, (n,), borrow), Phi=_take(w, o, 0, (3, 6), borrow), zeta=_take(w, o, 0, (3,), borrow),
        resid=_take(w, o, 0, (3,), borrow), PPhiT=_take(w, o, 0, (6, 3), borrow), S3=_take(w, o, 0, (3, 3), borrow),
        Si=_take(w, o, 0, (3, 3), borrow), K=_take(w, o, 0, (6, 3), borrow), e=_take(w, o, 0, (3,), borrow),
        Wn=_take(w, o, 0, (6,), borrow), Pn=_take(w, o, 0, (6, 6), borrow), cache_h=_take(w, o, 0, (2,), borrow),
        cache_Ad=_take(w, o, 0, (2, n, n), borrow), cache_G0=_take(w, o, 0, (2, n), borrow),
        cache_G1=_take(w, o, 0, (2, n), borrow), cache_next=_take(w, o, 0, (1,), borrow),
    )
    return wk, o


def new_state(N: int, n: int):
    """Zeroed state for N runs with filters of degree n: the flat buffers (what the kernels take)
    and the FlightState of views into them (what Python reads and sets; FlightObserver.reset
    fills it)."""
    _, size = state_views(np.zeros(0), np.zeros(0, dtype=np.bool_), np.zeros(0, dtype=np.int64), N, n, False)
    bufs = (np.zeros(size[0]), np.zeros(size[1], dtype=np.bool_), np.zeros(size[2], dtype=np.int64))
    st, _ = state_views(*bufs, N, n, False)
    st.t_thrust[:] = -np.inf
    return bufs, st


def new_work(n: int):
    """The scratch buffer for the kernels (one per observer, so no allocation per call; the
    two-entry cache of the filter's discretisation lives on between calls)."""
    _, size = work_views(np.zeros(0), n, False)
    w = np.zeros(size[0])
    wk, _ = work_views(w, n, False)
    wk.cache_h[:] = -1.0
    wk.tentative[:] = np.nan
    return w


# ----------------------------------------------------------------------------- small helpers
@njit(cache=True)
def modal(lam, V, Vinv, c, dt):
    """Exact discretisation of the companion filter over dt: Ad, ZOH column G0, FOH column G1."""
    n = lam.shape[0]
    Ad = np.zeros((n, n))
    G0 = np.zeros(n)
    G1 = np.zeros(n)
    _modal_into(lam, V, Vinv, c, dt, Ad, G0, G1)
    return Ad, G0, G1


@njit(cache=True)
def _modal_into(lam, V, Vinv, c, dt, Ad, G0, G1):
    n = lam.shape[0]
    for i in range(n):
        for k in range(n):
            s = 0j
            for j in range(n):
                s += V[i, j] * np.exp(lam[j] * dt) * Vinv[j, k]
            Ad[i, k] = s.real
        s0 = 0j
        s1 = 0j
        for j in range(n):
            E = np.exp(lam[j] * dt)
            s0 += V[i, j] * (E - 1.0) / lam[j] * c[j]
            s1 += V[i, j] * (E - 1.0 - lam[j] * dt) / (lam[j] * lam[j] * dt) * c[j]
        G0[i] = s0.real
        G1[i] = s1.real


@njit(cache=True, inline="always")
def _modal_slot(d, h, wk):
    """The filter's discretisation over h from a two-entry cache (steady rates repeat h)."""
    for s in range(2):
        if wk.cache_h[s] == h:
            return s
    s = int(wk.cache_next[0])
    wk.cache_next[0] = 1.0 - s
    _modal_into(d.lam, d.V, d.Vinv, d.c, h, wk.cache_Ad[s], wk.cache_G0[s], wk.cache_G1[s])
    wk.cache_h[s] = h
    return s


@njit(cache=True, inline="always")
def _filter_channel(st, i, c, s, wk, u0, du, n):
    """Advance one channel of the filter bank (9) with first-order hold from u0 by du."""
    Ad, G0, G1 = wk.cache_Ad[s], wk.cache_G0[s], wk.cache_G1[s]
    for r in range(n):
        wk.old[r] = st.chi[i, c, r]
    for r in range(n):
        acc = 0.0
        for k in range(n):
            acc += Ad[r, k] * wk.old[k]
        st.chi[i, c, r] = acc + u0 * G0[r] + du * G1[r]


@njit(cache=True)
def project_one(W, P, lo, hi):
    """Projection of W onto the box [lo, hi] in the metric of P^-1, one violated face at a time
    (in place)."""
    for i in range(W.shape[0]):
        over = 0.0
        if W[i] > hi[i]:
            over = W[i] - hi[i]
        elif W[i] < lo[i]:
            over = W[i] - lo[i]
        if over != 0.0 and P[i, i] > 0.0:
            for j in range(W.shape[0]):
                W[j] -= P[j, i] * (over / P[i, i])
    for i in range(W.shape[0]):
        W[i] = min(max(W[i], lo[i]), hi[i])
    return W


@njit(cache=True, inline="always")
def drag_integrals(a, h):
    """e^{a h}, f1 = int_0^h e^{a s} ds, f2 = int_0^h f1, f3 = int_0^h f2 (series for small |a h|)."""
    x = a * h
    if abs(x) < 1e-3:
        f1 = h * (1.0 + x / 2.0 + x * x / 6.0)
        f2 = h * h * (0.5 + x / 6.0 + x * x / 24.0)
        f3 = h * h * h * (1.0 / 6.0 + x / 24.0 + x * x / 120.0)
        return 1.0 + x + 0.5 * x * x, f1, f2, f3
    e = np.exp(x)
    return e, (e - 1.0) / a, (e - 1.0 - x) / (a * a), (e - 1.0 - x - 0.5 * x * x) / (a * a * a)


@njit(cache=True, inline="always")
def thrust_valid(st, i, t, prm):
    """A thrust setpoint arrived within THRUST_TIMEOUT s of t."""
    return t - st.t_thrust[i] <= prm[THRUST_TIMEOUT]


@njit(cache=True, inline="always")
def model_input(st, i, t, prm, out):
    """u = -T b_z (NED) from the held attitude and thrust. Without a thrust stream the thrust is
    taken to hold altitude (T = g / (gain b_z,d)): the vertical model then predicts no
    acceleration and the horizontal one the tilt (docs/observer.md, "Inputs real logs lack")."""
    qw, qx, qy, qz = st.quat[i, 0], st.quat[i, 1], st.quat[i, 2], st.quat[i, 3]
    bx = 2.0 * (qx * qz + qw * qy)
    by = 2.0 * (qy * qz - qw * qx)
    bd = 1.0 - 2.0 * (qx * qx + qy * qy)
    if thrust_valid(st, i, t, prm):
        T = st.thrust[i]
    else:
        T = prm[GRAVITY] / (st.W[i, 0] * max(bd, 0.2))
    out[0] = -T * bx
    out[1] = -T * by
    out[2] = -T * bd


@njit(cache=True, inline="always")
def _copy_model(st, i, a, src, dst):
    for r in range(3):
        st.x[i, a, dst, r] = st.x[i, a, src, r]
        for s in range(3):
            st.Pm[i, a, dst, r, s] = st.Pm[i, a, src, r, s]


@njit(cache=True, inline="always")
def _set_weighting(st, i, a, air, prm):
    """Fresh weighting of the two models: even in the air, constant velocity on the ground."""
    st.logodds[i, a] = 0.0
    if not air:
        st.mu[i, a, PHYS], st.mu[i, a, CV] = 0.0, 1.0
    elif prm[TWO_MODELS] > 0.0:
        st.mu[i, a, PHYS], st.mu[i, a, CV] = 0.5, 0.5
    else:
        st.mu[i, a, PHYS], st.mu[i, a, CV] = 1.0, 0.0


# ----------------------------------------------------------------------------- (re)start
@njit(cache=True)
def _restart_filters(st, i, t, y, lcoef, prm, wk):
    """The paper's filter bank at rest for the current inputs (chi = c/l0 e1) and the adaptation's
    warm-up restarted: at a start, after a lift-off (ground contact is not in the regression) or
    a gap (its inputs are not known)."""
    model_input(st, i, t, prm, wk.u)
    l0 = lcoef[0]
    st.chi[i, :, :] = 0.0
    for a in range(3):
        st.chi[i, a, 0] = y[a] / l0
        st.chi[i, 3 + a, 0] = wk.u[a] / l0
        st.u_last[i, a] = wk.u[a]
        st.y_last[i, a] = y[a]
    st.chi[i, 6, 0] = 1.0 / l0
    st.t_u[i] = t
    st.since_start[i] = 0.0


@njit(cache=True)
def _start(st, i, t, y, phase, lcoef, prm, wk):
    """(Re)start run i at a position: filters at rest, each axis's models at the measurement with
    the velocity unknown. Weights, noise estimates and process-noise scales are kept (the vehicle
    and its sensors did not change)."""
    _restart_filters(st, i, t, y, lcoef, prm, wk)
    for a in range(3):
        for m in range(2):
            st.x[i, a, m, :] = 0.0
            st.x[i, a, m, 0] = y[a]
            st.Pm[i, a, m, :, :] = 0.0
            st.Pm[i, a, m, 0, 0] = st.R[i, a]
            st.Pm[i, a, m, 1, 1] = prm[V0_VAR]
            st.Pm[i, a, m, 2, 2] = prm[DIST_VAR] + 1e-12
        _set_weighting(st, i, a, phase == PHASE_AIR, prm)
        st.pend[i, a] = False
        st.acc[i, a, 0] = st.acc[i, a, 1] = 0.0
    st.lf[i, :, :, :] = 0.0
    st.nhist[i] = 0
    st.started[i] = True
    st.t[i] = t
    st.phase[i] = phase
    st.z_ground[i] = y[2]
    st.climb[i] = 0
    st.lead[i] = False


# ----------------------------------------------------------------------------- 1. integration
@njit(cache=True, inline="always")
def _propagate(x, P, e, f1, f2, f1d, ed, q, h, dvar, w0, w1, f2w, f3w):
    """One model's Kalman prediction over h: p' = v (+ d), v' = drag v + w(t) + d, d' = -d/tau,
    w linear from w0 to w1 (f2w, f3w: the first-order-hold integrals); process noise q on v and
    dvar on d."""
    x0, x1, x2 = x[0], x[1], x[2]
    x[0] = x0 + f1 * x1 + f2 * x2 + w0 * f2w + (w1 - w0) * f3w / h
    x[1] = e * x1 + f1d * x2 + w0 * f1 + (w1 - w0) * f2w / h
    x[2] = ed * x2
    p00, p01, p02, p11, p12, p22 = P[0, 0], P[0, 1], P[0, 2], P[1, 1], P[1, 2], P[2, 2]
    r00 = p00 + f1 * p01 + f2 * p02
    r01 = p01 + f1 * p11 + f2 * p12
    r02 = p02 + f1 * p12 + f2 * p22
    r11 = e * p11 + f1d * p12
    r12 = e * p12 + f1d * p22
    a00 = r00 + f1 * r01 + f2 * r02 + q * h * h * h / 3.0
    a01 = e * r01 + f1d * r02 + q * h * h / 2.0
    a02 = ed * r02
    a11 = e * r11 + f1d * r12 + q * h
    a12 = ed * r12
    a22 = ed * ed * p22 + dvar
    P[0, 0], P[1, 1], P[2, 2] = a00, a11, a22
    P[0, 1] = P[1, 0] = a01
    P[0, 2] = P[2, 0] = a02
    P[1, 2] = P[2, 1] = a12


@njit(cache=True)
def _advance(st, i, h, u1, d, prm, wk):
    """Integrate run i over h with the model input going linearly from st.u_last to u1: both
    models of each axis (Kalman prediction), the input channels of the filter bank, and the
    model's own displacement (for the noise estimate)."""
    if h <= 0.0:
        return
    air = st.phase[i] == PHASE_AIR
    phys_on = air or st.lead[i]
    ed = np.exp(-h / prm[DIST_TAU])
    k = st.W[i, 0]
    for a in range(3):
        if phys_on:
            drag = st.W[i, 1 + a]
            bias = st.W[i, 4 + a] if a < 2 else prm[GRAVITY]
            e, f1, f2, f3 = drag_integrals(drag, h)
            w0 = k * st.u_last[i, a] + bias  # physics: w = gain u + bias (gravity on the vertical)
            w1 = k * u1[a] + bias
            _propagate(st.x[i, a, PHYS], st.Pm[i, a, PHYS], e, f1, f2, f1, ed,
                       prm[Q_PHYS] * np.exp(st.logq[i, a, PHYS]), h,
                       prm[DIST_VAR] * np.exp(st.logd[i, a]) * (1.0 - ed * ed), w0, w1, f2, f3)
            J = st.acc[i, a, 1]
            wv = drag * st.x[i, a, PHYS, 1]
            st.acc[i, a, 0] += J * h + (w0 + wv) * h * h / 2.0 + (w1 - w0) * h * h / 6.0
            st.acc[i, a, 1] += (w0 + w1) * h / 2.0 + wv * h
        # constant velocity: no input, no drag, no disturbance
        _propagate(st.x[i, a, CV], st.Pm[i, a, CV], 1.0, h, 0.0, 0.0, 1.0, prm[Q_CV] * np.exp(st.logq[i, a, CV]),
                   h, 0.0, 0.0, 0.0, 0.0, 0.0)
        if not phys_on:  # on the ground the physics model follows the constant-velocity one
            _copy_model(st, i, a, CV, PHYS)
    n = d.lam.shape[0]
    s = _modal_slot(d, h, wk)
    for c in range(3, 6):
        _filter_channel(st, i, c, s, wk, st.u_last[i, c - 3], u1[c - 3] - st.u_last[i, c - 3], n)
    _filter_channel(st, i, 6, s, wk, 1.0, 0.0, n)
    for a in range(3):
        st.u_last[i, a] = u1[a]


@njit(cache=True)
def _take_inputs(st, i, t_pos, rows, j0, j1, d, prm, wk):
    """Integrate over the input rows j0..j1 (time order, none after t_pos), then hold to t_pos.
    Samples of one instant act together; a sample older than the state only sets the held value."""
    u = wk.u
    for j in range(j0, j1):
        tj = rows[j, I_T]
        kind = rows[j, I_KIND]
        if kind == KIND_ATTITUDE:
            qn = np.sqrt(rows[j, I_VAL] ** 2 + rows[j, I_VAL + 1] ** 2
                         + rows[j, I_VAL + 2] ** 2 + rows[j, I_VAL + 3] ** 2)
            for r in range(4):
                st.quat[i, r] = rows[j, I_VAL + r] / qn
        elif kind == KIND_THRUST:
            st.thrust[i] = rows[j, I_VAL]
            st.t_thrust[i] = tj
        if j + 1 < j1 and rows[j + 1, I_T] == tj:
            continue
        model_input(st, i, tj, prm, u)
        if tj > st.t_u[i] and tj > st.t[i] and st.started[i]:
            # the part of [t_u, tj] not integrated yet starts at the interpolated input
            t_from = max(st.t_u[i], st.t[i])
            frac = (t_from - st.t_u[i]) / (tj - st.t_u[i])
            for a in range(3):
                st.u_last[i, a] += frac * (u[a] - st.u_last[i, a])
            _advance(st, i, tj - t_from, u, d, prm, wk)
            st.t[i] = tj
        else:
            for a in range(3):
                st.u_last[i, a] = u[a]
        st.t_u[i] = max(st.t_u[i], tj)
    if st.started[i] and t_pos > st.t[i]:
        for a in range(3):
            u[a] = st.u_last[i, a]
        _advance(st, i, t_pos - st.t[i], u, d, prm, wk)
        st.t[i] = t_pos


# ----------------------------------------------------------------------------- 2. measurement
@njit(cache=True, inline="always")
def _log_chi2(x):
    """log of a normalised squared innovation, centred (E[log chi2_1] = -1.27) and bounded: the
    score of the noise matching, symmetric in the log of the noise scale."""
    return min(max(np.log(max(x, 1e-2)) + 1.27, -3.0), 3.0)


@njit(cache=True, inline="always")
def _update_model(x, P, nu, R):
    """Kalman update of one model with position innovation nu; returns (S, log-likelihood)."""
    S = P[0, 0] + R
    k0, k1, k2 = P[0, 0] / S, P[0, 1] / S, P[0, 2] / S
    x[0] += k0 * nu
    x[1] += k1 * nu
    x[2] += k2 * nu
    p00, p01, p02, p11, p12, p22 = P[0, 0], P[0, 1], P[0, 2], P[1, 1], P[1, 2], P[2, 2]
    P[0, 0] = p00 - k0 * p00
    P[0, 1] = P[1, 0] = p01 - k0 * p01
    P[0, 2] = P[2, 0] = p02 - k0 * p02
    P[1, 1] = p11 - k1 * p01
    P[1, 2] = P[2, 1] = p12 - k1 * p02
    P[2, 2] = p22 - k2 * p02
    return S, -0.5 * (nu * nu / S + np.log(S))


@njit(cache=True, inline="always")
def _pin_velocity(x, P, std):
    """Kalman update with the pseudo-measurement v = 0 (std ``std``): the vehicle is on the ground."""
    S = P[1, 1] + std * std
    k0, k1, k2 = P[1, 0] / S, P[1, 1] / S, P[1, 2] / S
    nu = -x[1]
    x[0] += k0 * nu
    x[1] += k1 * nu
    x[2] += k2 * nu
    p00, p01, p02, p11, p12, p22 = P[0, 0], P[0, 1], P[0, 2], P[1, 1], P[1, 2], P[2, 2]
    P[0, 0] = p00 - k0 * p01
    P[0, 1] = P[1, 0] = p01 - k0 * p11
    P[0, 2] = P[2, 0] = p02 - k0 * p12
    P[1, 1] = p11 - k1 * p11
    P[1, 2] = P[2, 1] = p12 - k1 * p12
    P[2, 2] = p22 - k2 * p12


@njit(cache=True, inline="always")
def _shift(st, i, a, dy, lcoef):
    """Absorb a position jump dy on axis a: every position state and the y filter move with it."""
    for m in range(2):
        st.x[i, a, m, 0] += dy
    st.chi[i, a, 0] += dy / lcoef[0]
    st.y_last[i, a] += dy
    st.yhist[i, a, 0] += dy
    st.yhist[i, a, 1] += dy


@njit(cache=True)
def _reanchor(st, i, a, y, y_prev, h, nu, T, prm):
    """Two outliers in a row that are not one jump: the models lost the track (a manoeuvre they
    did not predict). Both restart at the measurement, with the velocity of the last two
    positions (variance 2R/h^2) weighed against the model's own (its variance grown by the miss
    nu over the T since the last accepted position): the positions' velocity when they are
    precise, the model's when they are noisy. Nothing runs free."""
    R = st.R[i, a]
    v_fd, var_fd = (y - y_prev) / h, 2.0 * R / (h * h)
    for m in range(2):
        # the model's noise was too small for what happened: raise it so that this miss would have
        # been a 3-sigma one (the matching cannot learn from positions it rejected)
        grow = np.log(max(nu * nu / (9.0 * (st.Pm[i, a, m, 0, 0] + R)), 1.0))
        st.logq[i, a, m] = min(st.logq[i, a, m] + grow, np.log(prm[Q_SCALE_MAX]))
        if m == PHYS:
            st.logd[i, a] = min(st.logd[i, a] + grow, 0.0)
        var_pr = st.Pm[i, a, m, 1, 1] + (nu / T) ** 2
        var = 1.0 / (1.0 / var_fd + 1.0 / var_pr)
        v = var * (v_fd / var_fd + st.x[i, a, m, 1] / var_pr)
        st.x[i, a, m, 0] = y
        st.x[i, a, m, 1] = v
        st.x[i, a, m, 2] = 0.0
        st.Pm[i, a, m, :, :] = 0.0
        st.Pm[i, a, m, 0, 0] = R
        st.Pm[i, a, m, 1, 1] = var
        st.Pm[i, a, m, 2, 2] = prm[DIST_VAR] + 1e-12
        st.lf[i, a, m, 0] = st.lf[i, a, m, 1] = 0.0


@njit(cache=True, inline="always")
def _match_noise(st, i, a, m, nu, S, R, lam, kq, lo_q, hi_q, prm):
    """Process-noise matching on one model's innovations, at two time scales. A white innovation
    has E[nu^2] = S (all frequencies; informative where the process noise dominates S) and
    E[A^2] = C for its low-passed sum A (the slow part: a too-smooth model leaves correlated
    innovations, a too-nervous one suppresses them; informative even where the position noise
    dominates). The physics model has a state for the slow part (the disturbance d), which may
    only shrink below its prior (a learned model keeps slight slow correlations, weights still
    converging, gusts not quite Gauss-Markov, that whitening would buy with a nervous velocity);
    the fast part sizes its white noise. Constant velocity has one q for both. (lam: the low
    pass's decay over the interval, kq the step, [lo_q, hi_q] the log bounds: per sample.)"""
    A = lam * st.lf[i, a, m, 0] + nu
    C = lam * lam * st.lf[i, a, m, 1] + S
    st.lf[i, a, m, 0], st.lf[i, a, m, 1] = A, C
    if prm[ADAPT_NOISE] == 0.0:
        return
    fast = (S - R) / S * _log_chi2(nu * nu / S)
    slow = _log_chi2(A * A / C)
    if m == PHYS:
        # (the physics model keeps at least PHYS_FLOOR of its prior noise: in a hover its
        # innovations are small because nothing happens, not because it has become exact, and
        # the next manoeuvre must not find it overconfident)
        st.logq[i, a, m] = min(max(st.logq[i, a, m] + kq * fast, LOG_PHYS_FLOOR), hi_q)
        st.logd[i, a] = min(max(st.logd[i, a] + kq * slow, LOG_PHYS_FLOOR), 0.0)
    else:
        st.logq[i, a, m] = min(max(st.logq[i, a, m] + kq * (fast + slow), lo_q), hi_q)


@njit(cache=True, inline="always")
def _weigh(st, i, a, ll_phys, ll_cv, h, prm):
    """The weighing of the two models, as log-odds L of physics over constant velocity: each
    sample adds its likelihood ratio (strong evidence when one model fails, as at the onset of a
    manoeuvre a smooth constant-velocity model missed), and L relaxes over SWITCH_S towards
    WEIGHT_POW x the log ratio of the models' own velocity variances (each model's process noise
    is matched to keep its innovations white, so the one that needs less of it explains the
    motion better: the evidence a single sample cannot give where the position noise dominates,
    as in a quiet hover)."""
    prior = WEIGHT_POW * np.log(max(st.Pm[i, a, CV, 1, 1], 1e-30) / max(st.Pm[i, a, PHYS, 1, 1], 1e-30))
    if st.lead[i]:
        prior = LEAD_ODDS  # on the ground (not yet lifted off) only strong evidence raises the physics model
    kl = min(h / prm[SWITCH_S], 1.0)
    dl = ll_phys - ll_cv
    dl = np.sign(dl) * min(max(abs(dl) - LLR_DEAD, 0.0), prm[LLR_MAX])
    L = min(max((1.0 - kl) * st.logodds[i, a] + kl * prior + dl, ODDS_FLOOR), ODDS_CAP)
    if st.lead[i] and L <= LEAD_ODDS:
        # on the ground the physics model is wrong (the ground carries the weight): it restarts
        # from the constant-velocity track each sample, to be judged on its next prediction only
        L = LEAD_ODDS
        _copy_model(st, i, a, CV, PHYS)
        st.x[i, a, PHYS, 2] = 0.0
    st.logodds[i, a] = L
    st.mu[i, a, PHYS] = 1.0 / (1.0 + np.exp(-L))
    st.mu[i, a, CV] = 1.0 - st.mu[i, a, PHYS]


@njit(cache=True)
def _outlier(st, i, a, y, h, nu_bar, Sbar, possible, lcoef, prm, wk, frow, counts):
    """An outlier y on axis a (innovation nu_bar against the weighted prediction, variance Sbar).
    Returns whether it is rejected (the state keeps the prediction), else it has been explained
    (a jump absorbed, or the track re-anchored) and is to be used."""
    R = st.R[i, a]
    if not st.pend[i, a]:
        # First outlier: the state keeps the prediction and the next sample decides (spike,
        # jump or manoeuvre). What is reported meanwhile is the update as if it were believed,
        # unless the sample is physically impossible: the first sample of a sudden manoeuvre
        # at a low rate is real, a 500 m spike or a 5 cm jump of the EKF in 0.1 s is not.
        wk.tentative[a] = np.nan
        if possible:
            # each model's velocity with its miss taken as a velocity error over the interval
            # (the model's own acceleration kept: the first sample of a manoeuvre it predicts
            # from the attitude is mostly right), weighed against the model's own, grown by the miss
            var_fd = 2.0 * R / (h * h)
            v = 0.0
            for m in range(2):
                v_m = st.x[i, a, m, 1]
                v_fd = v_m + (y - st.x[i, a, m, 0]) / h
                var_pr = st.Pm[i, a, m, 1, 1] + (nu_bar / h) ** 2
                v += st.mu[i, a, m] * (v_fd / var_fd + v_m / var_pr) / (1.0 / var_fd + 1.0 / var_pr)
            wk.tentative[a] = v
        st.pend[i, a] = True
        st.pend_nu[i, a] = nu_bar
        st.pend_y[i, a] = y
        st.pend_h[i, a] = h
        frow[F_REJECTED + a] = True
        counts[C_GATED] += 1
        return True
    # Another one: the same offset again is a jump; a miss that moved from the last one as a
    # vehicle could (under V_LOST of velocity the models did not have) means they lost the
    # track; anything else is one more bad position (a run of them is rejected as long as it
    # lasts, up to MAX_REJECT_S, after which the positions are believed).
    dy = st.pend_nu[i, a]
    T = h + st.pend_h[i, a]
    if (nu_bar - dy) ** 2 <= prm[GATE] * prm[GATE] * 2.0 * Sbar:
        _shift(st, i, a, dy, lcoef)
        frow[F_JUMP] = True
        counts[C_JUMPS] += 1
        return False
    if abs(nu_bar - dy) <= V_LOST * h + prm[GATE] * np.sqrt(2.0 * Sbar) or T > MAX_REJECT_S:
        _reanchor(st, i, a, y, st.pend_y[i, a], h, nu_bar, T, prm)
        counts[C_TRACK_RESETS] += 1
        return False
    st.pend_nu[i, a] = nu_bar
    st.pend_y[i, a] = y
    st.pend_h[i, a] = T
    frow[F_REJECTED + a] = True
    counts[C_GATED] += 1
    return True


@njit(cache=True)
def _measure(st, i, y, h, pinned, lcoef, prm, wk, orow, frow, counts):
    """Per axis: outlier and jump logic, Kalman update of both models, their noise matching and
    weighing; writes the innovation, rejection and model-weight columns and ``wk.y_used`` (what
    the filters should see). Returns whether any axis rejected its position."""
    air = st.phase[i] == PHASE_AIR
    phys_on = air or st.lead[i]
    two = phys_on and prm[TWO_MODELS] > 0.0
    any_rej = False
    lam_lf, kq = np.exp(-h / prm[LF_S]), min(h / prm[TAU_Q], 0.5)  # (the noise matching's, per sample)
    lo_q, hi_q = np.log(prm[Q_SCALE_MIN]), np.log(prm[Q_SCALE_MAX])
    # a miss no vehicle could make (more than A_MAX of unpredicted acceleration over the interval)
    # on any axis makes the whole sample a bad one
    possible = True
    for a in range(3):
        pbar = st.mu[i, a, PHYS] * st.x[i, a, PHYS, 0] + st.mu[i, a, CV] * st.x[i, a, CV, 0]
        Sbar = st.mu[i, a, PHYS] * st.Pm[i, a, PHYS, 0, 0] + st.mu[i, a, CV] * st.Pm[i, a, CV, 0, 0] + st.R[i, a]
        if abs(y[a] - pbar) > 0.5 * A_MAX * h * h + prm[GATE] * np.sqrt(Sbar):
            possible = False
    for a in range(3):
        R = st.R[i, a]
        mu0, mu1 = st.mu[i, a, PHYS], st.mu[i, a, CV]
        pbar = mu0 * st.x[i, a, PHYS, 0] + mu1 * st.x[i, a, CV, 0]
        Sbar = mu0 * (st.Pm[i, a, PHYS, 0, 0] + R) + mu1 * (st.Pm[i, a, CV, 0, 0] + R)
        nu_bar = y[a] - pbar
        out = st.rstat[i, a, 0, 3] >= NOISE_WARMUP  # an outlier for every model in use (once the noise is known)
        for m in range(2):
            if st.mu[i, a, m] > 0.0:
                nu = y[a] - st.x[i, a, m, 0]
                if nu * nu <= prm[GATE] * prm[GATE] * (st.Pm[i, a, m, 0, 0] + R):
                    out = False
        frow[F_REJECTED + a] = False
        wk.tentative[a] = np.nan
        orow[O_INNOV + a] = nu_bar
        orow[O_INNOV_STD + a] = np.sqrt(Sbar)
        wk.y_used[a] = y[a]
        if out and _outlier(st, i, a, y[a], h, nu_bar, Sbar, possible, lcoef, prm, wk, frow, counts):
            any_rej = True
            wk.y_used[a] = pbar
            continue
        st.pend[i, a] = False  # (an outlier followed by a normal sample was a spike: nothing to undo)
        ll_phys = ll_cv = 0.0
        for m in range(2):
            nu = y[a] - st.x[i, a, m, 0]
            S, ll = _update_model(st.x[i, a, m], st.Pm[i, a, m], nu, R)
            if m == PHYS:
                ll_phys = ll
            else:
                ll_cv = ll
            if air:
                _match_noise(st, i, a, m, nu, S, R, lam_lf, kq, lo_q, hi_q, prm)
        if pinned:
            # surely on the ground: the vehicle does not move, whatever the EKF's height creeps
            _pin_velocity(st.x[i, a, CV], st.Pm[i, a, CV], V_PIN)
        if not phys_on:
            _copy_model(st, i, a, CV, PHYS)
        elif two:
            _weigh(st, i, a, ll_phys, ll_cv, h, prm)
    for a in range(3):
        orow[O_PHYS + a] = st.mu[i, a, PHYS]
    return any_rej


# ----------------------------------------------------------------------------- 3. phases
@njit(cache=True)
def _phase(st, i, landed, armed, t, h, z_prev, prm, counts):
    """Ground / air. Ground while the detector says landed or the vehicle is disarmed (or the
    thrust is below MIN_THRUST), once the track is slower than V_TOUCH (a claim while it moves is
    a glitch: counted, ignored); air again only with lift-off evidence (LIFT_M above the ground
    level, or climbing at 0.3 m/s with 5 cm of height, or moving at V_FLY_XY horizontally, for 2
    samples), because the detector flips to airborne seconds before the vehicle leaves the ground.
    ``z_prev``: the height estimate at the previous sample. Returns whether it lifted off."""
    low = thrust_valid(st, i, t, prm) and st.thrust[i] < prm[MIN_THRUST]
    said_ground = landed == 1 or armed == 0 or low
    zc = st.x[i, 2, CV, 0]
    if st.phase[i] == PHASE_AIR:
        if said_ground and _track_speed(st, i, 3) > V_TOUCH:
            counts[C_GROUND_DENIED] += 1
            return False
        if said_ground:
            st.phase[i] = PHASE_GROUND
            st.z_ground[i] = zc
            st.climb[i] = 0
            counts[C_TOUCHDOWNS] += 1
            for a in range(3):
                _set_weighting(st, i, a, False, prm)
        return False
    if said_ground:
        st.z_ground[i] += 0.1 * (zc - st.z_ground[i])  # the ground level, while surely down
        st.climb[i] = 0
        if st.lead[i]:  # the detector went back to landed: no lift-off after all
            st.lead[i] = False
            for a in range(3):
                _set_weighting(st, i, a, False, prm)
        return False
    if not st.lead[i]:
        # The detector says airborne, seconds before the vehicle leaves the ground: the physics
        # model now runs beside constant velocity, weighted low, so that the real lift-off (which
        # it predicts from the thrust, and constant velocity misses) shows in the estimate before
        # the lift-off is confirmed; no noise matching, no adaptation on the ground.
        st.lead[i] = True
        for a in range(3):
            _copy_model(st, i, a, CV, PHYS)
            st.x[i, a, PHYS, 2] = 0.0
            st.Pm[i, a, PHYS, 2, 2] = prm[DIST_VAR] + 1e-12
            st.logodds[i, a] = LEAD_ODDS
            st.mu[i, a, PHYS] = 1.0 / (1.0 + np.exp(-LEAD_ODDS)) if prm[TWO_MODELS] > 0.0 else 0.0
            st.mu[i, a, CV] = 1.0 - st.mu[i, a, PHYS]
    height = st.z_ground[i] - zc
    climbing = -st.x[i, 2, CV, 1] > 0.3 and height > 0.05
    st.climb[i] = st.climb[i] + 1 if (climbing or _track_speed(st, i, 2) > V_FLY_XY) else 0
    if height > prm[LIFT_M] or st.climb[i] >= 2:
        st.phase[i] = PHASE_AIR
        st.lead[i] = False
        counts[C_LIFTOFFS] += 1
        for a in range(3):
            if prm[TWO_MODELS] == 0.0 or st.logodds[i, a] < 0.0:
                _set_weighting(st, i, a, True, prm)  # (even odds, unless the lift-off already favoured physics)
        if st.z_ground[i] - z_prev < 0.05 and h > 0.0:
            _leap(st, i, 2.0 * (zc - z_prev) / h)
        return True
    return False


@njit(cache=True, inline="always")
def _track_speed(st, i, axes):
    """The track's (constant-velocity filter's) speed over the first ``axes`` axes (2: horizontal)."""
    s = 0.0
    for a in range(axes):
        s += st.x[i, a, CV, 1] ** 2
    return np.sqrt(s)


@njit(cache=True, inline="always")
def _leap(st, i, v_leap):
    """A lift-off within one interval (a low rate, a fast take-off): the vehicle was at rest at the
    previous sample, so uniform acceleration from rest (v = 2 dz / h) bounds its vertical speed now
    better than either model, which both assumed it still sat there; a model that says less takes
    it, its variance widened by the change."""
    for m in range(2):
        v = st.x[i, 2, m, 1]
        if abs(v_leap) > abs(v) and v_leap * v >= 0.0:
            dv = v_leap - v
            st.x[i, 2, m, 1] = v_leap
            st.Pm[i, 2, m, 1, 1] += 0.25 * dv * dv


@njit(cache=True)
def _at_rest_without_thrust(st, i, t, prm):
    """At rest without thrust: every axis's velocity under V_REST with no thrust on the link (an
    ArduPilot telemetry radio). Nothing then tells a hover from a vehicle that touched down and
    sits armed before anything says "landed" (no detector on the link; ArduPilot waits seconds
    before it disarms), and the ground holds against what the model predicts from the attitude:
    so no adaptation. A hover loses only what the biases would learn at rest (no thrust: the gain
    is not learned; the drags learn from motion). With thrust, the idle-thrust gate does this."""
    if st.phase[i] != PHASE_AIR or thrust_valid(st, i, t, prm):
        return False
    for a in range(3):
        if abs(st.mu[i, a, PHYS] * st.x[i, a, PHYS, 1] + st.mu[i, a, CV] * st.x[i, a, CV, 1]) >= V_REST:
            return False
    return True


# ----------------------------------------------------------------------------- 4. regression
@njit(cache=True)
def _inv3_sym(S, inv):
    """Inverse of a symmetric positive-definite 3x3 matrix (adjugate), into ``inv``."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 1], S[1, 2], S[2, 2]
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    det = a * A + b * B + c * C
    inv[0, 0] = A / det
    inv[0, 1] = inv[1, 0] = B / det
    inv[0, 2] = inv[2, 0] = C / det
    inv[1, 1] = (a * f - c * c) / det
    inv[1, 2] = inv[2, 1] = (b * c - a * e) / det
    inv[2, 2] = (a * d - b * b) / det


@njit(cache=True)
def _regress(st, i, h, adapt_ok, d, lo, hi, prm, wk, orow):
    """The y channels of the filter bank over the last interval, the regression
    s^n/P y = Phi W (docs/observer.md sec. 1) and, when ``adapt_ok`` and a residual is past the
    dead zone, the least-squares update (``_rls_update``). Returns whether W moved."""
    n = d.lam.shape[0]
    y = wk.y_used
    if h > 0.0:
        s = _modal_slot(d, h, wk)
        for c in range(3):
            _filter_channel(st, i, c, s, wk, st.y_last[i, c], y[c] - st.y_last[i, c], n)
    for c in range(3):
        st.y_last[i, c] = y[c]
    Phi, zeta, resid = wk.Phi, wk.zeta, wk.resid
    Phi[:, :] = 0.0
    chi1 = st.chi[i, 6, n - 2]
    big = False
    for a in range(3):
        acc = 0.0
        for j in range(n):
            acc += st.chi[i, a, j] * d.l[j]
        zeta[a] = y[a] - acc
        Phi[a, 0] = st.chi[i, 3 + a, n - 2]
        Phi[a, 1 + a] = st.chi[i, a, n - 1]
        if a < 2:
            Phi[a, 4 + a] = chi1
    zeta[2] -= prm[GRAVITY] * chi1
    for a in range(3):
        acc = 0.0
        for j in range(6):
            acc += Phi[a, j] * st.W[i, j]
        resid[a] = zeta[a] - acc
        orow[O_RESID + a] = resid[a]
        if abs(resid[a]) > prm[DEADZONE] * np.sqrt(st.R[i, a]):
            big = True
    if not adapt_ok:
        return False
    for a in range(3):  # the running RMS of the residual, for the bounded-influence step below
        st.res_rms[i, a] = np.sqrt(st.res_rms[i, a] ** 2 + min(h / 10.0, 1.0) * (resid[a] ** 2 - st.res_rms[i, a] ** 2))
    if not big:
        return False
    _rls_update(st, i, lo, hi, prm, wk)
    return True


@njit(cache=True)
def _rls_update(st, i, lo, hi, prm, wk):
    """The normalised least-squares step of sec. 2 on wk.Phi / wk.resid: excitation gates, dead
    zone, bounded influence, the gain, P-metric projection onto the box, the covariance with
    forgetting and its trace bound."""
    Phi, resid = wk.Phi, wk.resid
    f = prm[FORGET]
    Pw = st.Pw[i]
    # Excitation gates: a drag learns only while its axis moves faster than DRAG_SPEED; the gain
    # only while a thrust setpoint is streamed (without one it is not identifiable).
    has_thrust = thrust_valid(st, i, st.t[i], prm)
    for a in range(3):
        if abs(Phi[a, 1 + a]) < prm[DRAG_SPEED]:
            Phi[a, 1 + a] = 0.0
        if not has_thrust:
            Phi[a, 0] = 0.0
    PPhiT, S3, Si, K, e, Wn, Pn = wk.PPhiT, wk.S3, wk.Si, wk.K, wk.e, wk.Wn, wk.Pn
    for r in range(6):
        for a in range(3):
            acc = 0.0
            for j in range(6):
                acc += Pw[r, j] * Phi[a, j]
            PPhiT[r, a] = acc
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for j in range(6):
                acc += Phi[a, j] * PPhiT[j, b]
            S3[a, b] = acc + (f if a == b else 0.0)
    _inv3_sym(S3, Si)
    # bounded influence: past the dead zone a residual counts at most CLIP running RMSs
    for a in range(3):
        delta = prm[DEADZONE] * np.sqrt(st.R[i, a])
        ra = resid[a]
        ea = ra - delta if ra > delta else (ra + delta if ra < -delta else 0.0)
        lim = prm[CLIP] * max(st.res_rms[i, a], delta)
        e[a] = min(max(ea, -lim), lim)
    for r in range(6):
        for b in range(3):
            acc = 0.0
            for a in range(3):
                acc += PPhiT[r, a] * Si[a, b]
            K[r, b] = acc
    for r in range(6):
        acc = 0.0
        for a in range(3):
            acc += K[r, a] * e[a]
        Wn[r] = st.W[i, r] + acc
    project_one(Wn, Pw, lo, hi)
    tr = 0.0
    for r in range(6):
        for c in range(6):
            acc = 0.0
            for a in range(3):
                acc += K[r, a] * PPhiT[c, a]
            Pn[r, c] = (Pw[r, c] - acc) / f
    for r in range(6):
        for c in range(r + 1, 6):
            m = 0.5 * (Pn[r, c] + Pn[c, r])
            Pn[r, c] = Pn[c, r] = m
        tr += Pn[r, r]
    scale = prm[TRACE_MAX] / tr if tr > prm[TRACE_MAX] else 1.0
    for r in range(6):
        st.W[i, r] = Wn[r]
        for c in range(6):
            Pw[r, c] = Pn[r, c] * scale


# ----------------------------------------------------------------------------- 5. noise
@njit(cache=True)
def _robust_start(rs, zb):
    """The statistics (c0, c1, c2) of the first NOISE_WARMUP normalised second differences, leaving
    out those over 5 robust stds (1.4826 x their median |z|) and every lag product with one: a
    position jump among the first samples (an EKF resetting on the ground) is no noise. A running
    mean from the first sample took one 68 m reset for 2.7 m of noise, which decayed over minutes
    (PX4 SIH, docs/observer.md sec. 4)."""
    n = zb.size
    lim = 5.0 * 1.4826 * np.median(np.abs(zb))
    s0 = s1 = s2 = 0.0
    n0 = n1 = n2 = 0
    for k in range(n):
        if abs(zb[k]) > lim:
            continue
        s0 += zb[k] * zb[k]
        n0 += 1
        if k >= 1 and abs(zb[k - 1]) <= lim:
            s1 += zb[k] * zb[k - 1]
            n1 += 1
        if k >= 2 and abs(zb[k - 2]) <= lim:
            s2 += zb[k] * zb[k - 2]
            n2 += 1
    rs[0] = s0 / max(n0, 1)
    rs[1] = s1 / max(n1, 1)
    rs[2] = s2 / max(n2, 1)


@njit(cache=True)
def _noise(st, i, y, t, accepted, h, prm):
    """Position-noise variance per axis from the second divided differences of the positions,
    raw and compensated by the model's own acceleration: white noise gives lag correlations
    (1, -2/3, 1/6), smooth motion (1, 1, 1) and white acceleration (1, 1/4, 0), so
    (6/25)(c0 - 4 c1 + 3 c2) keeps the noise and cancels both (docs/observer.md sec. 3).
    True for a jump among the first positions (before outliers are judged): raw positions whose
    second difference is over JUMP_ACC."""
    jumped = False
    if not accepted:
        st.nhist[i] = 0
        return jumped
    nh = st.nhist[i]
    if nh >= 2:
        t0, t1 = st.thist[i, 0], st.thist[i, 1]
        h1, h2 = t1 - t0, t - t1
        if h1 > 0.0 and h2 > 0.0:
            cn = 2.0 / (h1 + h2) * np.sqrt(1.0 / (h1 * h1) + (1.0 / h1 + 1.0 / h2) ** 2 + 1.0 / (h2 * h2))
            ka = h / prm[TAU_R]
            for a in range(3):
                y0, y1 = st.yhist[i, a, 0], st.yhist[i, a, 1]
                D = 2.0 * ((y[a] - y1) / h2 - (y1 - y0) / h1) / (h1 + h2)
                Dm = 2.0 * (st.jhist[i, a, 1] + st.acc[i, a, 0] / h2 - st.jhist[i, a, 0] / h1) / (h1 + h2)
                for s in range(2):
                    z = (D - Dm) / cn if s == 0 else D / cn
                    rs = st.rstat[i, a, s]
                    cnt = rs[3]
                    z1 = st.zhist[i, a, s, 0]
                    if cnt < NOISE_WARMUP:  # the first ones are kept, then judged together
                        st.zbuf[i, a, s, int(cnt)] = z
                        if cnt + 1.0 >= NOISE_WARMUP:
                            _robust_start(rs, st.zbuf[i, a, s])
                        if s == 1 and abs(D) > JUMP_ACC:
                            jumped = True
                    else:
                        lim = 5.0 * np.sqrt(max(rs[0], 1e-30))  # robust: a jump counts at most 5 running stds
                        z = min(max(z, -lim), lim)
                        alpha = max(1.0 / (cnt + 1.0), ka)
                        rs[0] += alpha * (z * z - rs[0])
                        rs[1] += alpha * (z * z1 - rs[1])
                        rs[2] += alpha * (z * st.zhist[i, a, s, 1] - rs[2])
                    rs[3] = cnt + 1.0
                    st.zhist[i, a, s, 1] = z1
                    st.zhist[i, a, s, 0] = z
                # the statistic with less motion in it (smaller c0) is the better estimate
                rs = st.rstat[i, a, 0] if st.rstat[i, a, 0, 0] <= st.rstat[i, a, 1, 0] else st.rstat[i, a, 1]
                if rs[3] >= NOISE_WARMUP and prm[ADAPT_NOISE] > 0.0:
                    Rhat = 6.0 / 25.0 * (rs[0] - 4.0 * rs[1] + 3.0 * rs[2])
                    st.R[i, a] = min(max(Rhat, prm[R_FLOOR]), max(rs[0], prm[R_FLOOR]))
    for a in range(3):
        st.yhist[i, a, 0] = st.yhist[i, a, 1]
        st.yhist[i, a, 1] = y[a]
        st.jhist[i, a, 0] = st.acc[i, a, 0]
        st.jhist[i, a, 1] = st.acc[i, a, 1]
    st.thist[i, 0] = st.thist[i, 1]
    st.thist[i, 1] = t
    st.nhist[i] = min(nh + 1, 2)
    return jumped


# ----------------------------------------------------------------------------- one position
@njit(cache=True)
def _write_output(st, i, y, restarted, wk, orow):
    for a in range(3):
        v = 0.0
        p = 0.0
        for m in range(2):
            v += st.mu[i, a, m] * st.x[i, a, m, 1]
            p += st.mu[i, a, m] * st.x[i, a, m, 0]
        if not restarted and st.pend[i, a] and not np.isnan(wk.tentative[a]):
            v = wk.tentative[a]
        orow[O_VEL + a] = v
        orow[O_POS + a] = p
        orow[O_NOISE + a] = np.sqrt(st.R[i, a])
        if restarted:
            orow[O_RESID + a] = orow[O_INNOV + a] = orow[O_INNOV_STD + a] = 0.0
            orow[O_PHYS + a] = st.mu[i, a, PHYS]
    orow[O_PHASE] = st.phase[i]


@njit(cache=True)
def process_position(st, i, prow, in_rows, j0, j1, adapt, prm, d, lo, hi, wk, orow, frow, counts):
    """One position sample of run i (layout.P_*), after its input rows j0..j1; writes one output
    row (layout.O_*) and flag row (layout.F_*)."""
    t = prow[P_T]
    y = prow[P_POS:P_POS + 3]
    landed, armed = int(prow[P_LANDED]), int(prow[P_ARMED])
    for c in range(frow.shape[0]):
        frow[c] = False
    if prow[P_RESTART] != 0.0:
        st.started[i] = False
    if (not st.started[i]) or (t - st.t[i] > prm[TRACK_GAP]):
        if st.started[i]:
            counts[C_RESTARTS] += 1
        st.started[i] = False
        _take_inputs(st, i, t, in_rows, j0, j1, d, prm, wk)  # their values only: the run starts here
        ground = landed == 1 or armed == 0 or (thrust_valid(st, i, t, prm) and st.thrust[i] < prm[MIN_THRUST])
        _start(st, i, t, y, PHASE_GROUND if ground else PHASE_AIR, d.l, prm, wk)
        frow[F_RESTARTED] = True
        _noise(st, i, y, t, True, 0.0, prm)
        _write_output(st, i, y, True, wk, orow)
        return
    h = t - st.t[i]
    gap = h > prm[GAP] and h > GAP_INTERVALS * st.h_typ[i]
    ht = st.h_typ[i]
    st.h_typ[i] = h if ht <= 0.0 else ht + H_TYP_GAIN * (min(h, GAP_INTERVALS * ht) - ht)
    if gap:
        counts[C_RESTARTS] += 1
        frow[F_RESTARTED] = True
    for a in range(3):
        st.acc[i, a, 0] = st.acc[i, a, 1] = 0.0
    _take_inputs(st, i, t, in_rows, j0, j1, d, prm, wk)
    pinned = st.phase[i] == PHASE_GROUND and (landed == 1 or armed == 0 or (
        thrust_valid(st, i, t, prm) and st.thrust[i] < prm[MIN_THRUST]))
    z_prev = st.x[i, 2, CV, 0]
    any_rej = _measure(st, i, y, h, pinned, d.l, prm, wk, orow, frow, counts)
    st.since_start[i] += h
    lifted = _phase(st, i, landed, armed, t, h, z_prev, prm, counts)
    rest = _at_rest_without_thrust(st, i, t, prm)
    if lifted or gap:
        # the filter bank restarts at rest: ground contact is not in its model, and over a gap
        # its inputs are not known; the track (the Kalman filters) goes on
        _restart_filters(st, i, t, wk.y_used, d.l, prm, wk)
    # adaptation: in the air, after the warm-up, no outlier, thrust not near idle (touching down), not
    # at rest without thrust
    # near idle: under a fraction of the hover thrust, the learned one or, where that is higher, the
    # level the thrust has held in the air (a prior far above the vehicle's hover thrust must not
    # make every sample of its flight look like a touchdown, which would never let it learn)
    has_thrust = thrust_valid(st, i, t, prm)
    if has_thrust and st.phase[i] == PHASE_AIR:
        ta = st.thr_air[i]
        st.thr_air[i] = st.thrust[i] if ta <= 0.0 else ta + min(h / THR_AIR_S, 1.0) * (st.thrust[i] - ta)
    hover_ref = prm[GRAVITY] / st.W[i, 0]
    if st.thr_air[i] > 0.0:
        hover_ref = min(hover_ref, st.thr_air[i])
    idle = has_thrust and st.thrust[i] < prm[LAND_FRAC] * hover_ref
    ok = (adapt and st.phase[i] == PHASE_AIR and st.since_start[i] >= prm[WARMUP] and not any_rej and not idle
          and not lifted and not gap and not rest)
    frow[F_ADAPTING] = _regress(st, i, 0.0 if (lifted or gap) else h, ok, d, lo, hi, prm, wk, orow)
    # the noise statistics take accepted positions; rejected ones too when many are (the noise
    # level itself has changed: a new sensor, a worse fix)
    st.out_rate[i] += min(h / 5.0, 1.0) * ((1.0 if any_rej else 0.0) - st.out_rate[i])
    if _noise(st, i, y, t, (not any_rej) or st.out_rate[i] > 0.2, h, prm):
        # a jump among the first positions (before outliers are judged) is in the filter bank's
        # transient for seconds, which the regression would learn from: it restarts at rest
        _restart_filters(st, i, t, wk.y_used, d.l, prm, wk)
    _write_output(st, i, y, False, wk, orow)


@njit(cache=True)
def run_kernel(bufs, N, pos_rows, in_rows, in_ptr, adapt, prm, disc, lo, hi, wbuf, out, flags, W_hist, counts):
    """Run 0 through K position rows (with their input rows, ``in_ptr``), one output row each;
    ``W_hist`` (K, 6) records the weights after each; the state is ``bufs`` (``state_views``),
    the scratch ``wbuf``, ``disc`` the fields of a Disc; ``counts`` (layout.C_*) are added to.
    Returns 0, or the error code of ``validate`` (2: time not going forward) before touching the
    state."""
    d = Disc(disc[0], disc[1], disc[2], disc[3], disc[4])
    n = d.lam.shape[0]
    # borrowed views (the caller holds the buffers), by reference
    st = StateRef(*state_views(bufs[0], bufs[1], bufs[2], N, n, True)[0])
    wk = WorkRef(*work_views(wbuf, n, True)[0])
    code = validate(pos_rows, in_rows)
    if code:
        return code
    prev = st.t[0] if st.started[0] else -np.inf
    for k in range(pos_rows.shape[0]):
        if pos_rows[k, P_T] <= prev and pos_rows[k, P_RESTART] == 0.0:
            return 2
        prev = pos_rows[k, P_T]
    # borrowed views for the calls below (the caller holds every argument; _unmanaged.py)
    pos_rows, in_rows, in_ptr, prm, d, lo, hi, out, flags, W_hist, counts = unmanaged(
        (pos_rows, in_rows, in_ptr, prm, d, lo, hi, out, flags, W_hist, counts))
    run = np.int64(0)  # (a variable: a literal 0 would compile process_position a second time)
    for k in range(pos_rows.shape[0]):
        process_position(st, run, pos_rows[k], in_rows, in_ptr[k], in_ptr[k + 1], adapt, prm, d, lo, hi, wk, out[k],
                         flags[k], counts)
        W_hist[k, :] = st.W[0]
    return 0


@njit(cache=True)
def batch_kernel(bufs, N, pos_rows, in_rows, in_ptr, adapt, prm, disc, lo, hi, wbuf, out, flags, counts):
    """One position row for each of N runs (row i is run i's), with their input rows; state and
    scratch as in ``run_kernel``. Returns 0, or the error code of ``validate`` (2: time not going
    forward) before touching the state."""
    d = Disc(disc[0], disc[1], disc[2], disc[3], disc[4])
    n = d.lam.shape[0]
    # borrowed views (the caller holds the buffers), by reference
    st = StateRef(*state_views(bufs[0], bufs[1], bufs[2], N, n, True)[0])
    wk = WorkRef(*work_views(wbuf, n, True)[0])
    code = validate(pos_rows, in_rows)
    if code:
        return code
    if pos_rows.shape[0] != N:
        return 7
    for i in range(pos_rows.shape[0]):
        if st.started[i] and pos_rows[i, P_T] <= st.t[i] and pos_rows[i, P_RESTART] == 0.0:
            return 2
    pos_rows, in_rows, in_ptr, prm, d, lo, hi, out, flags, counts = unmanaged(
        (pos_rows, in_rows, in_ptr, prm, d, lo, hi, out, flags, counts))
    for i in range(pos_rows.shape[0]):
        process_position(st, i, pos_rows[i], in_rows, in_ptr[i], in_ptr[i + 1], adapt, prm, d, lo, hi, wk, out[i],
                         flags[i], counts)
    return 0


@njit(cache=True)
def step_kernel(bufs, N, srows, with_thrust, adapt, prm, disc, lo, hi, wbuf, out, flags, counts):
    """FlightObserver.step: one step row (layout.S_*) per run, its time the run's last plus dt and
    its attitude (and thrust) at that instant; the rows of ``batch_kernel`` made here. Returns 0
    or an error code (1 non-finite dt, 2 dt <= 0, else ``batch_kernel``'s)."""
    st, _ = state_views(bufs[0], bufs[1], bufs[2], N, disc[0].shape[0], True)
    per = 2 if with_thrust else 1
    pos_rows = np.empty((N, POS_COLS))
    in_rows = np.zeros((N * per, IN_COLS))
    in_ptr = np.empty(N + 1, dtype=np.int64)
    for i in range(N):
        dt = srows[i, S_DT]
        if not np.isfinite(dt):
            return 1
        if dt <= 0.0:
            return 2
        t = (st.t[i] if st.started[i] else 0.0) + dt
        pos_rows[i, P_T] = t
        for c in range(3):
            pos_rows[i, P_POS + c] = srows[i, S_POS + c]
        pos_rows[i, P_LANDED] = srows[i, S_LANDED]
        pos_rows[i, P_ARMED] = srows[i, S_ARMED]
        pos_rows[i, P_RESTART] = 0.0
        j = i * per
        in_rows[j, I_T] = t
        in_rows[j, I_KIND] = KIND_ATTITUDE
        for c in range(4):
            in_rows[j, I_VAL + c] = srows[i, S_QUAT + c]
        if with_thrust:
            in_rows[j + 1, I_T] = t
            in_rows[j + 1, I_KIND] = KIND_THRUST
            in_rows[j + 1, I_VAL] = srows[i, S_THRUST]
        in_ptr[i] = j
    in_ptr[N] = N * per
    return batch_kernel(bufs, N, pos_rows, in_rows, in_ptr, adapt, prm, disc, lo, hi, wbuf, out, flags, counts)


@njit(cache=True)
def validate(pos_rows, in_rows):
    """0 if the rows are usable, else an error code: 1 non-finite, 3 absurd position,
    4 non-unit quaternion, 5 absurd thrust, 6 unknown input kind."""
    for k in range(pos_rows.shape[0]):
        for c in range(P_POS + 3):
            if not np.isfinite(pos_rows[k, c]):
                return 1
        for c in range(P_POS, P_POS + 3):
            if abs(pos_rows[k, c]) > 1e7:
                return 3
    for j in range(in_rows.shape[0]):
        if not np.isfinite(in_rows[j, I_T]):
            return 1
        kind = in_rows[j, I_KIND]
        if kind == KIND_ATTITUDE:
            qn = 0.0
            for r in range(4):
                v = in_rows[j, I_VAL + r]
                if not np.isfinite(v):
                    return 1
                qn += v * v
            qn = np.sqrt(qn)
            if qn < 0.5 or qn > 2.0:
                return 4
        elif kind == KIND_THRUST:
            v = in_rows[j, I_VAL]
            if not np.isfinite(v):
                return 1
            if abs(v) > 10.0:
                return 5
        else:
            return 6
    return 0
