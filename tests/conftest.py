"""Suite-wide set-up: load (on a fresh checkout, compile) the live path's numba kernels (observer,
decoder, input policy) once, before any test that measures time or races a running plant."""

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session", autouse=True)
def _kernels_ready():
    from service.runtime import warm_kernels

    warm_kernels()


@pytest.fixture(autouse=True)
def _logging_as_it_was():
    """The handlers a test added to the root logger removed after it, and the level put back: a CLI
    called in-process (``setup_logging``, the plant's ``basicConfig``) binds a handler to that
    test's captured stderr, which later tests' daemons would write to once pytest has closed it.
    pytest's own capture handlers (added and removed per phase by pytest) are left to pytest."""
    import logging

    root = logging.getLogger()
    before, level = set(root.handlers), root.level
    yield
    for h in root.handlers[:]:
        if h not in before and not type(h).__module__.startswith("_pytest"):
            root.removeHandler(h)
    root.setLevel(level)


# The public flight logs beside the checkout (../shared/data/logs, see its README). CI always has
# them and sets PI_OBSERVER_REQUIRE_SHARED=1 (.ci/run), which turns their absence into a failure;
# on any other clone a test that needs them is skipped with the reason.
PUBLIC_LOGS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "logs"


def require_public_logs() -> Path:
    """The public logs folder; skip (or, under CI, fail) when it is absent."""
    if PUBLIC_LOGS.is_dir():
        return PUBLIC_LOGS
    why = f"{PUBLIC_LOGS} is absent: the public flight logs sit beside the checkout (../shared/data/logs)"
    if os.environ.get("PI_OBSERVER_REQUIRE_SHARED") == "1":
        pytest.fail(why + " and PI_OBSERVER_REQUIRE_SHARED=1 (CI) requires them")
    pytest.skip(why)


@pytest.fixture(scope="session")
def public_logs() -> Path:
    """Fixture form of ``require_public_logs``."""
    return require_public_logs()
