"""The filter bank (9)/(17): exact ZOH discretisation, checked against scipy.signal."""

import numpy as np
import pytest
from scipy import signal

from service.observer.filters import FilterBank, characteristic_coefficients, companion, stacked_matrices, zoh

QUAD_POLES = [-5.0184 + 0.0106j, -5.0184 - 0.0106j, -5 + 0.0212j, -5 - 0.0212j, -4.9817 + 0.0106j, -4.9817 - 0.0106j]


def test_companion_has_the_chosen_characteristic_polynomial():
    A, B = companion([-7, -6, -5])
    assert np.allclose(np.sort(np.linalg.eigvals(A).real), [-7, -6, -5])
    assert np.allclose(characteristic_coefficients([-7, -6, -5]), [210, 107, 18])
    assert np.array_equal(B, [0, 0, 1])
    # The quadcopter's clustered poles make a companion matrix's eigenvalues ill-conditioned
    # (errors ~1e-3), so compare characteristic polynomials instead.
    Aq = companion(QUAD_POLES)[0]
    assert np.allclose(np.poly(Aq), np.poly(QUAD_POLES).real, rtol=1e-10)


@pytest.mark.parametrize("poles", [[-1, -1.01], [-7, -6, -5], QUAD_POLES])
def test_zoh_matches_scipy_cont2discrete(poles):
    A, B = companion(poles)
    for dt in (1e-3, 0.02, 0.137):
        Ad, Bd = zoh(A, B, dt)
        ref = signal.cont2discrete((A, B.reshape(-1, 1), np.eye(len(B)), np.zeros((len(B), 1))), dt, method="zoh")
        assert np.allclose(Ad, ref[0], rtol=1e-12, atol=1e-14)
        assert np.allclose(Bd, ref[1].ravel(), rtol=1e-12, atol=1e-14)


def test_filter_bank_matches_scipy_dlsim_on_the_same_input():
    rng = np.random.default_rng(1)
    poles, p, dt, steps = QUAD_POLES, 3, 0.02, 400
    u = rng.normal(size=(steps, p))
    bank = FilterBank(poles, p)
    ours = np.array([bank.step(u[k], dt).copy() for k in range(steps)])
    A, B = companion(poles)
    sysd = signal.cont2discrete((A, B.reshape(-1, 1), np.eye(6), np.zeros((6, 1))), dt, method="zoh")
    for i in range(p):
        _, _, xs = signal.dlsim((sysd[0], sysd[1], sysd[2], sysd[3], dt), u[:, i:i + 1])
        # dlsim's xs[k] is the state *before* input k; ours is after it.
        assert np.allclose(ours[:-1, i], xs[1:], rtol=1e-10, atol=1e-13)


def test_variable_intervals_equal_one_step_of_the_sum_for_constant_input():
    bank_a, bank_b = FilterBank([-7, -6, -5], 2), FilterBank([-7, -6, -5], 2)
    u = np.array([0.3, -1.2])
    for dt in (0.01, 0.023, 0.004, 0.0131):
        bank_a.step(u, dt)
    bank_b.step(u, 0.01 + 0.023 + 0.004 + 0.0131)
    assert np.allclose(bank_a.state, bank_b.state, rtol=1e-12, atol=1e-15)


def test_filter_step_against_continuous_lsim_with_held_input():
    A, B = companion([-2, -3])
    bank = FilterBank([-2, -3], 1)
    t = np.linspace(0, 2, 2001)
    u = np.where(t < 1.0, 1.0, -0.5)
    _, _, x = signal.lsim((A, B.reshape(-1, 1), np.eye(2), np.zeros((2, 1))), u, t, interp=False)
    for dt, target in ((1.0, 1000), (1.0, 2000)):
        bank.step(np.array([u[target - 1]]), dt)
        assert np.allclose(bank.state[0], x[target], atol=1e-6)


def test_stacked_matrices_and_derivative_agree():
    A, B = companion([-7, -6, -5])
    Ay, By = stacked_matrices(A, B, 2)
    assert Ay.shape == (6, 6) and By.shape == (6, 2)  # B_y is np x p (the paper's np x n is a typo)
    bank = FilterBank([-7, -6, -5], 2)
    bank.state = np.random.default_rng(0).normal(size=(2, 3))
    u = np.array([0.4, -0.7])
    assert np.allclose(bank.derivative(u).ravel(), Ay @ bank.state.ravel() + By @ u)


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan"), float("inf")])
def test_bad_interval_is_rejected(dt):
    with pytest.raises(ValueError, match="sample interval"):
        FilterBank([-1, -2], 1).step(np.array([1.0]), dt)


def test_unstable_or_unpaired_poles_are_rejected():
    with pytest.raises(ValueError, match="negative real"):
        companion([-1, 0.5])
    with pytest.raises(ValueError, match="conjugate"):
        companion([-1 + 1j, -2])
