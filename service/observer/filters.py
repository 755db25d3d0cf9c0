"""The paper's filter bank (9)/(17): one companion-form filter N(s)/P(s) per output channel.

Pure numpy/scipy, no I/O. The filters are linear with the input held between samples, so the
zero-order-hold discretisation at the actual sample interval is exact; intervals may vary.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from scipy.linalg import expm


def characteristic_coefficients(poles: np.ndarray | list[complex]) -> np.ndarray:
    """Coefficients [l_0, ..., l_{n-1}] of P(s) = s^n + l_{n-1} s^{n-1} + ... + l_0.

    Poles must be stable and come in complex-conjugate pairs, so that P(s) is real.
    """
    poles = np.asarray(poles, dtype=complex).ravel()
    if poles.size == 0:
        raise ValueError("at least one pole is needed")
    if np.any(poles.real >= 0):
        raise ValueError(f"poles must have negative real parts, got {poles}")
    coeffs = np.poly(poles)  # [1, c_{n-1}, ..., c_0]
    if np.max(np.abs(coeffs.imag)) > 1e-9 * max(1.0, np.max(np.abs(coeffs.real))):
        raise ValueError(f"poles must come in complex-conjugate pairs, got {poles}")
    return coeffs.real[1:][::-1].copy()


def companion(poles: np.ndarray | list[complex]) -> tuple[np.ndarray, np.ndarray]:
    """The paper's (A, B) of (9): A in companion form with det(sI - A) = P(s), B = e_n."""
    lam = characteristic_coefficients(poles)
    n = lam.size
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -lam
    B = np.zeros(n)
    B[-1] = 1.0
    return A, B


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of x' = A x + B u over dt (Van Loan's block exponential)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = expm(M * dt)
    return E[:n, :n].copy(), E[:n, n].copy()


class FilterBank:
    """p identical filters chi_i' = A chi_i + B y_i (9), stacked as a (p, n) array.

    The stacked form of the paper, chi = [chi_1; ...; chi_p] in R^{np}, is ``state.ravel()``;
    A_y = I_p (x) A and B_y = I_p (x) B act block by block. Discretisations are cached per dt
    so a steady telemetry rate costs one matrix exponential.
    """

    _CACHE_SIZE = 64

    def __init__(self, poles: np.ndarray | list[complex], p: int):
        self.A, self.B = companion(poles)
        self.n = self.A.shape[0]
        self.p = int(p)
        self.state = np.zeros((self.p, self.n))
        self._cache: OrderedDict[float, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def discrete(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(Ad, Bd) for an interval dt, from the cache when this dt was seen recently."""
        hit = self._cache.get(dt)
        if hit is not None:
            self._cache.move_to_end(dt)
            return hit
        if not (dt > 0.0 and np.isfinite(dt)):
            raise ValueError(f"sample interval must be a positive finite number of seconds, got {dt!r}")
        pair = zoh(self.A, self.B, dt)
        self._cache[dt] = pair
        if len(self._cache) > self._CACHE_SIZE:
            self._cache.popitem(last=False)
        return pair

    def derivative(self, u: np.ndarray) -> np.ndarray:
        """chi' = A chi + B u for the current state and input u (p,): the paper's phi, (p, n)."""
        d = self.state @ self.A.T
        d[:, -1] += u
        return d

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Advance by dt with the input u (p,) held constant; returns the new (p, n) state."""
        Ad, Bd = self.discrete(dt)
        self.state = self.state @ Ad.T + np.outer(u, Bd)
        return self.state

    def reset(self) -> None:
        """Back to chi = 0, the paper's chi(0) = 0."""
        self.state[:] = 0.0


def stacked_matrices(A: np.ndarray, B: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray]:
    """A_y = I_p (x) A in R^{np x np} and B_y = I_p (x) B in R^{np x p} of (12)."""
    return np.kron(np.eye(p), A), np.kron(np.eye(p), B.reshape(-1, 1))
