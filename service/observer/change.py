"""A changed airframe, detected: the thrust gain measured fast against the one the observer learned.

The observer's gain (W_gain: specific thrust per unit thrust setpoint, gravity / hover thrust) is
learned with a memory of minutes, which is what makes it precise; a payload picked up, a weak motor
or a swapped battery changes it in a moment. This detector fits the same gain over the last few
seconds from the vertical balance the observer's model declares (docs/observer.md, section 1):

    v_up(t2) - v_up(t1) + (g - drag_d v_up) (t2 - t1) = k * integral of T cos(tilt) dt,

least squares with exponential forgetting over ``memory_s``, on airborne samples with a thrust
setpoint, the tilt under ``max_tilt_deg`` and the thrust within ``thrust_band`` of its own level over
the last ``thrust_level_s`` and within ``hover_band`` of the hover thrust (where the model's linear
thrust holds best), climbing or sinking slower than ``max_climb_mps`` (drag_d is the observer's,
learned). Once the learned gain has settled (``settle_s`` of such
flight, the fast fit agreeing with it within ``agree``), a departure of the hover thrust from the
learned gain of the last agreement by more than ``threshold``, held for ``hold_s`` and over ``min_z``
standard errors, is a change: it is reported once
(``ChangeEvent``: the weight, old and new value, how sure) and the caller lets the observer learn the
new gain afresh (``FlightObserver.relearn_gain``). Pure: numpy and a numba kernel over the
rows (one pass, as the observer's), no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from . import layout as L


@dataclass(frozen=True)
class ChangeConfig:
    """Settings of the detector (not tuned to a vehicle: relative figures and times)."""

    memory_s: float = 4.0  # memory of the fast fit
    threshold: float = 0.10  # relative departure of the hover thrust that is a change
    hold_s: float = 2.0  # ... held this long
    min_z: float = 6.0  # ... and this many standard errors of the fast fit
    settle_s: float = 20.0  # airborne seconds with thrust before the detector arms (and again after a change)
    agree: float = 0.05  # arming also needs the fast fit within this of the learned gain
    max_tilt_deg: float = 35.0  # steeper samples are left out of the fit
    thrust_band: float = 0.25  # ... and those whose thrust is this far from its own recent level (a
    thrust_level_s: float = 5.0  # touchdown's ramp-down, a climb's burst, a saturated dash): its memory
    max_climb_mps: float = 0.3  # ... and those climbing or sinking faster (vertical drag; a climbing rotor
    # makes less thrust: a real PX4 climbing at 0.3-0.8 m/s read 12 % weaker for seconds)
    hover_band: float = 0.4  # ... and those this far from the hover thrust (motors near their limit are
    # not linear: ArduCopter at 0.82 on a 12 m/s dash read 16 % weaker), so changes up to 40 % are seen
    gravity: float = 9.81


@dataclass(frozen=True)
class ChangeEvent:
    """A detected change of the airframe's thrust gain."""

    t_s: float  # autopilot time of the decision
    weight: str  # the weight that changed (``gain``)
    old: float  # its learned value before (m/s^2 per unit thrust)
    new: float  # the fast fit's value
    hover_old: float  # the hover thrust they mean (gravity / gain)
    hover_new: float
    z: float  # the departure in standard errors of the fast fit (how sure)
    onset_s: float  # autopilot time the departure began (over the threshold since)
    row: int = -1  # the row of the ``feed`` call it was decided at

    @property
    def change(self) -> float:
        """Relative change of the hover thrust."""
        return self.hover_new / self.hover_old - 1.0

    def text(self) -> str:
        return (f"airframe changed: hover thrust {self.hover_old:.3f} -> {self.hover_new:.3f} "
                f"({100 * self.change:+.1f} %), weight {self.weight} {self.old:.2f} -> {self.new:.2f}, "
                f"{self.z:.0f} standard errors, over the threshold for {self.t_s - self.onset_s:.1f} s")


class ChangeDetector:
    """Feed it the observer's rows and outputs (``feed``); it returns the changes it decided."""

    def __init__(self, cfg: ChangeConfig | None = None) -> None:
        self.cfg = cfg or ChangeConfig()
        self.cos_max = math.cos(math.radians(self.cfg.max_tilt_deg))
        self.events: list[ChangeEvent] = []
        self.reset()

    def reset(self) -> None:
        """Forget the fit and the arming (a restart of the observer's track)."""
        self.S = _new_state()

    def feed(self, rows: np.ndarray, ins: np.ndarray, ptr: np.ndarray, out: np.ndarray, flags: np.ndarray,
             W: np.ndarray, thrust_timeout_s: float = 1.0, first: bool = False) -> list[ChangeEvent]:
        """One call of the observer: its position rows, input rows and pointers (layout.py), output rows,
        flags and weights (K, 6). Returns the changes decided in it (also kept in ``events``); ``first``:
        stop at the first one (the caller then lets the observer relearn there and goes on)."""
        c = self.cfg
        ev = np.empty((max(len(rows), 1), 6))
        n = _feed(self.S, self._C, rows, ins, np.ascontiguousarray(ptr, dtype=np.int64), out, flags, W,
                  float(thrust_timeout_s), bool(first), ev)
        found = [ChangeEvent(float(t), "gain", float(old), float(new), c.gravity / float(old), c.gravity / float(new),
                             float(z), float(onset), int(row)) for t, old, new, z, onset, row in ev[:n]]
        self.events.extend(found)
        return found

    def state(self) -> np.ndarray:
        """A copy of the detector's state (``set_state`` goes back to it; the events are kept apart)."""
        return self.S.copy()

    def set_state(self, state: np.ndarray) -> None:
        self.S[:] = state

    @property
    def _C(self) -> np.ndarray:
        c = self.cfg
        return np.array([c.memory_s, c.threshold, c.hold_s, c.min_z, c.settle_s, c.agree, self.cos_max,
                         c.thrust_band, c.thrust_level_s, c.max_climb_mps, c.hover_band, c.gravity])

    @property
    def armed(self) -> bool:
        return bool(self.S[_ARMED])

    @property
    def k_ref(self) -> float:
        """The learned gain when the fast fit last agreed with it (NaN: not yet)."""
        return float(self.S[_K_REF])

    @property
    def k_fast(self) -> float:
        return float(self.S[_K_FAST])


# The detector's state, one float array (compiled kernel): the fit's sums, the arming, the last sample.
(_SXX, _SXY, _SYY, _N, _AIR_S, _ARMED, _ONSET, _LAST_T, _LAST_V, _THRUST, _T_THRUST, _COS_TILT, _K_FAST, _K_REF,
 _THR_LEVEL) = range(15)
# The settings (ChangeDetector._C), in this order.
(_MEMORY, _THRESHOLD, _HOLD, _MIN_Z, _SETTLE, _AGREE, _COS_MAX, _THRUST_BAND, _LEVEL_S, _MAX_CLIMB, _HOVER_BAND,
 _G) = range(12)


def _new_state() -> np.ndarray:
    S = np.zeros(15)
    S[_ONSET] = S[_LAST_T] = S[_LAST_V] = S[_THRUST] = S[_K_FAST] = S[_K_REF] = math.nan
    S[_T_THRUST] = -math.inf
    S[_COS_TILT] = 1.0
    return S


@njit(cache=True)
def _stderr(S) -> float:
    """Standard error of the fast fit (residual spread over the regressor's sum of squares)."""
    if S[_N] < 3.0 or S[_SXX] <= 0.0:
        return math.inf
    rss = max(S[_SYY] - S[_SXY] * S[_SXY] / S[_SXX], 0.0)
    return math.sqrt(rss / (S[_N] - 1.0) / S[_SXX])


@njit(cache=True)
def _feed(S, C, rows, ins, ptr, out, flags, W, thrust_timeout_s, first, ev) -> int:
    """The detector over one observer call (see the module docstring); the decided changes into ``ev``
    as rows (t, old, new, z, onset, row); returns how many."""
    n = 0
    for k in range(rows.shape[0]):
        if first and n:
            break
        for j in range(ptr[k], ptr[k + 1]):
            if ins[j, L.I_KIND] == L.KIND_THRUST:
                S[_THRUST], S[_T_THRUST] = ins[j, L.I_VAL], ins[j, L.I_T]
            else:
                qx, qy = ins[j, L.I_VAL + 1], ins[j, L.I_VAL + 2]
                S[_COS_TILT] = 1.0 - 2.0 * (qx * qx + qy * qy)
        t = rows[k, L.P_T]
        v_up = -out[k, L.O_VEL + 2]
        usable = (out[k, L.O_PHASE] == L.PHASE_AIR and t - S[_T_THRUST] <= thrust_timeout_s
                  and not flags[k, L.F_RESTARTED] and S[_COS_TILT] >= C[_COS_MAX] and S[_THRUST] > 0.0
                  and math.isfinite(v_up) and abs(v_up) < C[_MAX_CLIMB])
        has_last = not math.isnan(S[_LAST_T])
        if usable and has_last:
            h = t - S[_LAST_T]
            lvl = S[_THR_LEVEL]
            gain = min(h / C[_LEVEL_S], 1.0)
            S[_THR_LEVEL] = S[_THRUST] if lvl <= 0.0 else lvl + gain * (S[_THRUST] - lvl)
            usable = abs(S[_THRUST] / S[_THR_LEVEL] - 1.0) < C[_THRUST_BAND] and (
                not math.isfinite(S[_K_REF]) or abs(S[_THRUST] * S[_K_REF] / C[_G] - 1.0) < C[_HOVER_BAND])
        elif usable and S[_THR_LEVEL] <= 0.0:
            S[_THR_LEVEL] = S[_THRUST]
        if not usable:
            S[_LAST_T] = S[_LAST_V] = math.nan
            continue
        if has_last:
            h = t - S[_LAST_T]
            if 0.0 < h <= 1.0:
                drag_d = W[k, 3]
                y = v_up - S[_LAST_V] + (C[_G] - drag_d * v_up) * h
                x = S[_THRUST] * S[_COS_TILT] * h
                lam = math.exp(-h / C[_MEMORY])  # the fit, with exponential forgetting
                S[_SXX] = lam * S[_SXX] + x * x
                S[_SXY] = lam * S[_SXY] + x * y
                S[_SYY] = lam * S[_SYY] + y * y
                S[_N] = lam * S[_N] + 1.0
                S[_K_FAST] = S[_SXY] / S[_SXX] if S[_SXX] > 0.0 else math.nan
                S[_AIR_S] += h
                if _judge(S, C, t, W[k, 0]):
                    ev[n, 0], ev[n, 1], ev[n, 2] = t, S[_K_REF], S[_K_FAST]
                    ev[n, 3], ev[n, 4], ev[n, 5] = abs(S[_K_FAST] - S[_K_REF]) / _stderr(S), S[_ONSET], k
                    n += 1
                    S[_ARMED], S[_ONSET], S[_AIR_S] = 0.0, math.nan, 0.0  # re-arms once the new gain has settled
        S[_LAST_T], S[_LAST_V] = t, v_up
    return n


@njit(cache=True)
def _judge(S, C, t, k_slow) -> bool:
    """A change decided now (the state's onset and arming move; the caller resets them on True)."""
    kf = S[_K_FAST]
    if not (math.isfinite(kf) and kf > 0.0 and k_slow > 0.0):
        return False
    if abs(k_slow / kf - 1.0) < C[_AGREE]:  # they agree: the reference follows the learned gain
        if S[_AIR_S] >= C[_SETTLE]:
            S[_ARMED] = 1.0
        S[_K_REF] = k_slow
    if S[_ARMED] == 0.0:
        return False
    # the learned gain itself moves towards a new vehicle (fast in a steady hover): the departure is
    # measured from the reference, the learned gain when the two last agreed
    dev = S[_K_REF] / kf - 1.0  # relative change of the hover thrust (gravity / gain)
    if abs(dev) <= C[_THRESHOLD]:
        S[_ONSET] = math.nan
        return False
    if math.isnan(S[_ONSET]):
        S[_ONSET] = t
    z = abs(kf - S[_K_REF]) / _stderr(S)
    return not (t - S[_ONSET] < C[_HOLD] or z < C[_MIN_Z])
