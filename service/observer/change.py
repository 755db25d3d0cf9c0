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
new gain afresh (``FlightObserver.relearn_gain``). Pure: numpy and floats, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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
        self.sxx = self.sxy = self.syy = self.n = 0.0
        self.air_s = 0.0
        self.armed = False
        self.onset: float | None = None
        self.last: tuple[float, float] | None = None  # (t, v_up) of the previous usable sample
        self.thrust = math.nan
        self.t_thrust = -math.inf
        self.cos_tilt = 1.0
        self.k_fast = math.nan
        self.k_ref = math.nan  # the learned gain when the fast fit last agreed with it
        self.thr_level = 0.0  # the thrust's recent level in the air (0: none yet)

    def feed(self, rows: np.ndarray, ins: np.ndarray, ptr: np.ndarray, out: np.ndarray, flags: np.ndarray,
             W: np.ndarray, thrust_timeout_s: float = 1.0, first: bool = False) -> list[ChangeEvent]:
        """One call of the observer: its position rows, input rows and pointers (layout.py), output rows,
        flags and weights (K, 6). Returns the changes decided in it (also kept in ``events``); ``first``:
        stop at the first one (the caller then lets the observer relearn there and goes on)."""
        found: list[ChangeEvent] = []
        c = self.cfg
        for k in range(len(rows)):
            if first and found:
                break
            for j in range(int(ptr[k]), int(ptr[k + 1])):
                if ins[j, L.I_KIND] == L.KIND_THRUST:
                    self.thrust, self.t_thrust = float(ins[j, L.I_VAL]), float(ins[j, L.I_T])
                else:
                    qx, qy = float(ins[j, L.I_VAL + 1]), float(ins[j, L.I_VAL + 2])
                    self.cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
            t = float(rows[k, L.P_T])
            v_up = -float(out[k, L.O_VEL + 2])
            usable = (out[k, L.O_PHASE] == L.PHASE_AIR and t - self.t_thrust <= thrust_timeout_s and not
                      flags[k, L.F_RESTARTED] and self.cos_tilt >= self.cos_max and self.thrust > 0.0
                      and math.isfinite(v_up) and abs(v_up) < c.max_climb_mps)
            if usable and self.last is not None:
                h = t - self.last[0]
                lvl = self.thr_level
                gain = min(h / c.thrust_level_s, 1.0)
                self.thr_level = self.thrust if lvl <= 0.0 else lvl + gain * (self.thrust - lvl)
                usable = abs(self.thrust / self.thr_level - 1.0) < c.thrust_band and (
                    not math.isfinite(self.k_ref) or abs(self.thrust * self.k_ref / c.gravity - 1.0) < c.hover_band)
            elif usable and self.thr_level <= 0.0:
                self.thr_level = self.thrust
            if not usable:
                self.last = None
                continue
            if self.last is not None:
                h = t - self.last[0]
                if 0.0 < h <= 1.0:
                    drag_d = float(W[k, 3])
                    self._fit(h, v_up - self.last[1] + (c.gravity - drag_d * v_up) * h, self.thrust * self.cos_tilt * h)
                    self.air_s += h
                    e = self._judge(t, float(W[k, 0]), k)
                    if e is not None:
                        found.append(e)
            self.last = (t, v_up)
        self.events.extend(found)
        return found

    def state(self) -> dict:
        """A copy of the detector's state (``set_state`` goes back to it; the events are kept apart)."""
        return {k: v for k, v in vars(self).items() if k not in ("cfg", "events", "cos_max")}

    def set_state(self, state: dict) -> None:
        vars(self).update(state)

    def _fit(self, h: float, y: float, x: float) -> None:
        lam = math.exp(-h / self.cfg.memory_s)
        self.sxx = lam * self.sxx + x * x
        self.sxy = lam * self.sxy + x * y
        self.syy = lam * self.syy + y * y
        self.n = lam * self.n + 1.0
        self.k_fast = self.sxy / self.sxx if self.sxx > 0.0 else math.nan

    def _stderr(self) -> float:
        """Standard error of the fast fit (residual spread over the regressor's sum of squares)."""
        if self.n < 3.0 or self.sxx <= 0.0:
            return math.inf
        rss = max(self.syy - self.sxy * self.sxy / self.sxx, 0.0)
        return math.sqrt(rss / (self.n - 1.0) / self.sxx)

    def _judge(self, t: float, k_slow: float, row: int) -> ChangeEvent | None:
        c = self.cfg
        kf = self.k_fast
        if not (math.isfinite(kf) and kf > 0.0 and k_slow > 0.0):
            return None
        if abs(k_slow / kf - 1.0) < c.agree:  # they agree: the reference follows the learned gain
            if self.air_s >= c.settle_s:
                self.armed = True
            self.k_ref = k_slow
        if not self.armed:
            return None
        # the learned gain itself moves towards a new vehicle (fast in a steady hover): the departure is
        # measured from the reference, the learned gain when the two last agreed
        dev = self.k_ref / kf - 1.0  # relative change of the hover thrust (gravity / gain)
        if abs(dev) <= c.threshold:
            self.onset = None
            return None
        if self.onset is None:
            self.onset = t
        z = abs(kf - self.k_ref) / self._stderr()
        if t - self.onset < c.hold_s or z < c.min_z:
            return None
        e = ChangeEvent(t, "gain", self.k_ref, kf, c.gravity / self.k_ref, c.gravity / kf, z, self.onset, row)
        self.armed, self.onset, self.air_s = False, None, 0.0  # re-arms once the new gain has settled
        return e
