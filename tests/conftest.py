"""Suite-wide set-up: load (on a fresh checkout, compile) the observer's numba kernels once,
before any test that measures time runs."""

import pytest


@pytest.fixture(scope="session", autouse=True)
def _observer_kernels_ready():
    from service.observer.flight import warm_up

    warm_up()
