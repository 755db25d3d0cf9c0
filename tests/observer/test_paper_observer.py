"""The literal observer: matrix form equals the Kronecker form of (13), (16), (20)."""

import numpy as np
import pytest

from service.observer.paper import (
    PaperObserver,
    basis_matrix,
    model_derivative,
    model_derivative_kron,
    weight_derivative,
    weight_derivative_kron,
)


@pytest.mark.parametrize("n,p", [(3, 2), (6, 3), (2, 1), (4, 4)])
def test_matrix_form_equals_kronecker_form_on_random_inputs(n, p):
    rng = np.random.default_rng(n * 10 + p)
    for _ in range(20):
        Q_hat = rng.normal(size=(n, n * p)) * rng.uniform(0.1, 100)
        phi = rng.normal(size=n * p)
        H = rng.normal(size=(p, n))
        e = rng.normal(size=p)
        Gamma = rng.uniform(1, 1000, size=n * n * p)
        W_hat = Q_hat.ravel()
        assert basis_matrix(phi, n).shape == (n * n * p, n)
        # (12)/(15): Psi^T W = Q phi with W = vec(Q), rows stacked.
        assert np.allclose(model_derivative(Q_hat, phi), model_derivative_kron(W_hat, phi, n), rtol=1e-12)
        # (20): W' = -Gamma Psi H^T e  <=>  Q' = -Gamma (.) H^T e phi^T.
        got = weight_derivative(H, e, phi, Gamma.reshape(n, n * p)).ravel()
        assert np.allclose(got, weight_derivative_kron(H, e, phi, Gamma), rtol=1e-12)


def _kron_reference_run(H, poles, Gamma, z0, ys, dt):
    """The same integration as PaperObserver, written with Kronecker products (slow reference)."""
    from service.observer.filters import companion, stacked_matrices, zoh

    p, n = H.shape
    A, B = companion(poles)
    Ay, By = stacked_matrices(A, B, p)
    Ad, Bd = zoh(A, B, dt)
    Ayd, Byd = stacked_matrices(Ad, Bd, p)
    W = np.zeros(n * n * p)
    z, chi_w = z0.copy(), np.zeros(n * p)
    out = []
    for y in ys:
        w = H @ z
        phi = Ay @ chi_w + By @ w
        e = y - w
        z = z + dt * model_derivative_kron(W, phi, n)
        W = W + dt * weight_derivative_kron(H, e, phi, np.full(n * n * p, Gamma))
        chi_w = Ayd @ chi_w + Byd @ w
        out.append((z.copy(), W.copy()))
    return out


def test_observer_steps_match_the_kronecker_reference():
    H = np.hstack([np.eye(2), np.zeros((2, 1))])
    rng = np.random.default_rng(3)
    ys = rng.normal(size=(300, 2))
    z0 = np.array([1.0, -1.0, 1.0])
    obs = PaperObserver(H, [-7, -6, -5], 1000.0, z0=z0)
    ref = _kron_reference_run(H, [-7, -6, -5], 1000.0, z0, ys, 1e-3)
    for y, (z_ref, W_ref) in zip(ys, ref):
        obs.step(y, 1e-3)
        assert np.allclose(obs.z, z_ref, rtol=1e-10, atol=1e-12)
        assert np.allclose(obs.W_hat, W_ref, rtol=1e-10, atol=1e-12)


def test_unmeasured_rows_never_move_fact_1():
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    poles = [-5.0184 + 0.0106j, -5.0184 - 0.0106j, -5 + 0.0212j, -5 - 0.0212j, -4.9817 + 0.0106j, -4.9817 - 0.0106j]
    obs = PaperObserver(H, poles, 500.0, z0=np.array([1.0, -1.0, 1.0, 0.5, 0.5, 0.5]))
    rng = np.random.default_rng(0)
    for _ in range(500):
        obs.step(rng.normal(size=3), 0.01)
    assert np.abs(obs.Q_hat[:3]).max() > 0  # measured rows learn something
    assert np.all(obs.Q_hat[3:] == 0.0)  # velocity rows: exactly the initial weights


def test_zero_initial_model_never_learns():
    # With z0 = 0 and Q_hat(0) = 0 the model output w stays 0, so phi = chi_w' = 0 and (20) is 0.
    obs = PaperObserver(np.hstack([np.eye(2), np.zeros((2, 1))]), [-7, -6, -5], 1000.0, z0=np.zeros(3))
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs.step(rng.normal(size=2), 1e-3)
    assert np.all(obs.Q_hat == 0.0) and np.all(obs.z == 0.0)


def test_nonpositive_interval_rejected():
    obs = PaperObserver(np.eye(1, 2), [-1, -2], 1.0, z0=np.zeros(2))
    with pytest.raises(ValueError):
        obs.step(np.array([1.0]), 0.0)
