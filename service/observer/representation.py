"""Ground truth for the paper's representation (11): x(t) = e^{Kt} x0 - Q chi(t).

For a known plant (F, H) and chosen poles, compute the Luenberger gain K_gain that gives
K = F + K_gain H the characteristic polynomial P(s) (3), and the true Q of (10)-(11).
Used to score the literal observer (||Q_hat - Q||) and in tests; the observer never sees it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.signal import place_poles

from .filters import characteristic_coefficients


@dataclass(frozen=True)
class Representation:
    """K_gain (n x p), K = F + K_gain H (n x n), and the true Q = [Q^1 ... Q^p] (n x np)."""

    K_gain: np.ndarray
    K: np.ndarray
    Q: np.ndarray


def observer_gain(F: np.ndarray, H: np.ndarray, poles) -> np.ndarray:
    """K_gain with eig(F + K_gain H) = poles, by pole placement on the dual pair (F^T, H^T)."""
    poles = np.asarray(poles, dtype=complex)
    with warnings.catch_warnings():
        # YT warns when its *robustness* iteration stops early (near-repeated poles, as in the
        # paper's quadcopter); the placement itself is checked below.
        warnings.simplefilter("ignore", UserWarning)
        result = place_poles(F.T, H.T, poles, method="YT")
    K_gain = -np.asarray(result.gain_matrix).T
    got = np.sort_complex(np.linalg.eigvals(F + K_gain @ H))
    if np.max(np.abs(got - np.sort_complex(poles))) > 1e-6 * max(1.0, np.max(np.abs(poles))):
        raise ValueError(f"pole placement failed: wanted {np.sort_complex(poles)}, got {got}")
    return K_gain


def adjugate_coefficients(K: np.ndarray, poles) -> list[np.ndarray]:
    """M_0..M_{n-1} with adj(sI - K) = sum_j s^j M_j (backward Faddeev-LeVerrier recursion).

    From adj(sI-K)(sI-K) = P(s) I: M_{n-1} = I and M_{j-1} = M_j K + l_j I.
    """
    lam = characteristic_coefficients(poles)
    n = K.shape[0]
    M = [np.zeros((n, n)) for _ in range(n)]
    M[n - 1] = np.eye(n)
    for j in range(n - 1, 0, -1):
        M[j - 1] = M[j] @ K + lam[j] * np.eye(n)
    return M


def true_representation(F: np.ndarray, H: np.ndarray, poles, K_gain: np.ndarray | None = None) -> Representation:
    """The true (K_gain, K, Q) of (7)-(11): column j of Q^i is M_j K^i (the paper's W^i N(s))."""
    F = np.asarray(F, dtype=float)
    H = np.asarray(H, dtype=float)
    if K_gain is None:
        K_gain = observer_gain(F, H, poles)
    K = F + K_gain @ H
    M = adjugate_coefficients(K, poles)
    n, p = F.shape[0], H.shape[0]
    Q = np.zeros((n, n * p))
    for i in range(p):
        for j in range(n):
            Q[:, i * n + j] = M[j] @ K_gain[:, i]
    return Representation(K_gain=K_gain, K=K, Q=Q)
