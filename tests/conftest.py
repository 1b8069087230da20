"""Shared fixtures: paths to the repository and to the read-only real data in ../shared, Python's SIGINT handler."""

import os
import signal
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One compute thread per xdist worker (OpenMP, BLAS; read when torch and numpy load, after this): the
    # workers already fill the cores, and two workers of two threads each spend about half their CPU spinning.
    for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(variable, "1")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_REAL = REPO_ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def shared_real() -> Path:
    """The real sample data folder; tests that need it skip when it is absent."""
    if not SHARED_REAL.is_dir():
        pytest.skip(f"real sample data not found at {SHARED_REAL}")
    return SHARED_REAL


@pytest.fixture
def default_sigint():
    """Python's own SIGINT handler, whatever the test runner was started with (a background job ignores SIGINT)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


SLOW_TIMEOUT_S = 1200  # a `slow` test renders or runs models end to end; every other test has pyproject's 120 s


@pytest.hookimpl(trylast=True)  # after the folders' conftests have marked their tests
def pytest_collection_modifyitems(items):
    for item in items:
        if item.get_closest_marker("slow") and not item.get_closest_marker("timeout"):
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))
