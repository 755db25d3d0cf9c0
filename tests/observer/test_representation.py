"""Ground truth for (11): the true Q and gain satisfy Q A_y = K Q, Q B_y = K_gain, and x + Q chi = e^{Kt} x0."""

import numpy as np
import pytest
from scipy.linalg import expm

from service.observer.filters import FilterBank, companion, stacked_matrices
from service.observer.representation import true_representation
from service.studies.paper_studies import F16_F, F16_H, F16_POLES, QUAD_H, QUAD_POLES, quadcopter_closed_loop


def _random_case(seed):
    rng = np.random.default_rng(seed)
    n, p = int(rng.integers(2, 6)), 0
    p = int(rng.integers(1, n))
    F = rng.normal(size=(n, n))
    F -= (np.max(np.linalg.eigvals(F).real) + 0.5) * np.eye(n)  # Hurwitz
    H = rng.normal(size=(p, n))
    poles = -np.sort(rng.uniform(1, 8, size=n))
    return F, H, poles


CASES = [(F16_F, F16_H, F16_POLES), (quadcopter_closed_loop(1.0, 1.8), QUAD_H, QUAD_POLES)] + [
    _random_case(s) for s in range(6)
]


@pytest.mark.parametrize("F,H,poles", CASES)
def test_true_Q_identities(F, H, poles):
    rep = true_representation(F, H, poles)
    n, p = F.shape[0], H.shape[0]
    A, B = companion(poles)
    Ay, By = stacked_matrices(A, B, p)
    assert rep.Q.shape == (n, n * p)
    scale = max(1.0, np.abs(rep.Q).max())
    assert np.max(np.abs(rep.Q @ Ay - rep.K @ rep.Q)) <= 1e-9 * scale
    assert np.max(np.abs(rep.Q @ By - rep.K_gain)) <= 1e-9 * scale
    assert np.allclose(np.poly(rep.K), np.poly(poles).real, rtol=1e-8)


def test_f16_true_Q_norm_matches_fact_3():
    assert np.linalg.norm(true_representation(F16_F, F16_H, F16_POLES).Q) == pytest.approx(1.5e3, rel=0.01)


@pytest.mark.parametrize("F,H,poles", CASES[:4])
def test_noise_free_x_plus_Q_chi_decays_like_eKt_x0(F, H, poles):
    rep = true_representation(F, H, poles)
    n, p = F.shape[0], H.shape[0]
    A, B = companion(poles)
    Ay, By = stacked_matrices(A, B, p)
    x0 = np.linspace(1.0, -1.0, n)
    # Plant and filters together are one linear system: exact samples, no hold error.
    big = np.block([[F, np.zeros((n, n * p))], [By @ H, Ay]])
    for t in (0.1, 0.5, 1.0, 2.0):
        s = expm(big * t) @ np.concatenate([x0, np.zeros(n * p)])
        x, chi = s[:n], s[n:]
        assert np.allclose(x + rep.Q @ chi, expm(rep.K * t) @ x0, rtol=1e-7, atol=1e-9 * max(1, np.abs(rep.Q).max()))
    # The sampled filter bank with the input held at a small step agrees to first order in dt.
    dt, T = 1e-4, 1.0
    bank = FilterBank(poles, p)
    Phi = expm(F * dt)
    x = x0.copy()
    for _ in range(int(T / dt)):
        bank.step(H @ (x + Phi @ x) / 2, dt)  # trapezoidal hold keeps the error O(dt^2)
        x = Phi @ x
    assert np.allclose(x + rep.Q @ bank.state.ravel(), expm(rep.K * T) @ x0, atol=1e-4 * max(1, np.linalg.norm(x0)))
