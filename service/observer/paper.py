"""The paper's physics-informed observer, exactly as written: PI model (14)-(17), update law (20).

This is the faithful reference every later variant is measured against; it is not what the
service flies with (see ``docs/paper-reproduction.md`` for why). Pure numpy, no I/O.

Notation: n states, p outputs, H (p x n), chi_w (p filters of order n driven by the model
output w), Q_hat (n x np), W_hat = vec(Q_hat) with rows stacked, r = n*n*p weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .filters import FilterBank


def basis_matrix(phi: np.ndarray, n: int) -> np.ndarray:
    """Psi = I_n (x) phi of (13)/(16), (r x n), for phi = A_y chi + B_y y in R^{np}."""
    return np.kron(np.eye(n), phi.reshape(-1, 1))


def model_derivative(Q_hat: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """z' = -Q_hat phi (15), matrix form of -Psi_z^T W_hat."""
    return -(Q_hat @ phi)


def model_derivative_kron(W_hat: np.ndarray, phi: np.ndarray, n: int) -> np.ndarray:
    """z' = -Psi_z^T W_hat (15), the Kronecker form (slow; for tests)."""
    return -(basis_matrix(phi, n).T @ W_hat)


def weight_derivative(H: np.ndarray, e: np.ndarray, phi: np.ndarray, Gamma: np.ndarray | float) -> np.ndarray:
    """Q_hat' = -Gamma (.) H^T e phi^T, matrix form of the update law (20); Gamma diagonal."""
    return -Gamma * np.outer(H.T @ e, phi)


def weight_derivative_kron(H: np.ndarray, e: np.ndarray, phi: np.ndarray, Gamma_diag: np.ndarray) -> np.ndarray:
    """W_hat' = -Gamma Psi_z H^T e (20), the Kronecker form (slow; for tests)."""
    n = H.shape[1]
    return -(np.diag(Gamma_diag) @ basis_matrix(phi, n) @ (H.T @ e))


@dataclass(frozen=True, slots=True)
class PaperStep:
    """One step's outputs: model state z, model output w and output error e = y - w (at step start)."""

    z: np.ndarray
    w: np.ndarray
    e: np.ndarray


class PaperObserver:
    """The literal PI observer: z' = -Q_hat(A_y chi_w + B_y w), w = H z, Q_hat' = -Gamma H^T e phi^T.

    Time integration: filters exactly (zero-order hold on w); z and Q_hat by explicit Euler at the
    sample interval, as a literal implementation of the continuous-time laws. ``initial_term``
    optionally adds the decaying e^{Kt} z0 of (11) that the paper's F-16 study keeps
    (z = e^{Kt} z0 + integral of (15)); ``drive="measurement"`` is the series-parallel variant
    (filters driven by y), kept to test fact 2 of the notes.
    """

    def __init__(
        self,
        H: np.ndarray,
        poles,
        Gamma: float | np.ndarray,
        z0: np.ndarray,
        Q_hat0: np.ndarray | None = None,
        initial_term: Callable[[float], np.ndarray] | None = None,
        drive: str = "model",
    ):
        self.H = np.asarray(H, dtype=float)
        self.p, self.n = self.H.shape
        self.filters = FilterBank(poles, self.p)
        if self.filters.n != self.n:
            raise ValueError(f"P(s) must have degree n = {self.n}, got {self.filters.n} poles")
        r_shape = (self.n, self.n * self.p)
        Gamma = np.asarray(Gamma, dtype=float)
        self.Gamma = Gamma.reshape(r_shape) if Gamma.size == self.n * self.n * self.p else float(Gamma)
        self.Q_hat = np.zeros(r_shape) if Q_hat0 is None else np.array(Q_hat0, dtype=float).reshape(r_shape)
        if drive not in ("model", "measurement"):
            raise ValueError(f"drive must be 'model' or 'measurement', got {drive!r}")
        self.drive = drive
        self.initial_term = initial_term
        self.z0 = np.asarray(z0, dtype=float).copy()
        self.t = 0.0
        # z = initial_term(t) + zeta, with zeta' = -Q_hat phi; without the term zeta(0) = z0.
        self.zeta = np.zeros(self.n) if initial_term is not None else self.z0.copy()
        self.z = self._z()
        self.w = self.H @ self.z

    @property
    def W_hat(self) -> np.ndarray:
        """The weight vector vec(Q_hat) of (16), rows stacked (r,)."""
        return self.Q_hat.ravel()

    def _z(self) -> np.ndarray:
        return self.zeta + self.initial_term(self.t) if self.initial_term is not None else self.zeta.copy()

    def step(self, y: np.ndarray, dt: float) -> PaperStep:
        """Take the measurement y at the current time and advance the observer by dt."""
        if not dt > 0.0:
            raise ValueError(f"sample interval must be positive, got {dt!r}")
        y = np.asarray(y, dtype=float)
        w = self.w
        e = y - w
        u = w if self.drive == "model" else y
        phi = self.filters.derivative(u).ravel()
        out = PaperStep(z=self.z, w=w, e=e)
        self.zeta = self.zeta + dt * model_derivative(self.Q_hat, phi)
        self.Q_hat = self.Q_hat + dt * weight_derivative(self.H, e, phi, self.Gamma)
        self.filters.step(u, dt)
        self.t += dt
        self.z = self._z()
        self.w = self.H @ self.z
        return out
