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



def keep_freed_memory() -> None:
    """This process's glibc heap keeps what is freed for reuse (mmap threshold 32 MiB, the most mallopt takes; 8 GiB
    trim threshold; 512 MiB top pad), instead of giving it back and faulting it in again for the next tensor:
    page faults were about 15 % of the tests' CPU, most of it system time. The `cnos` command's own settings
    (`tune_memory`: thresholds that bound a long run's peak memory, huge-page tensors) are taken first, so that
    the CLI runs inside the tests keep these. Child processes (CLI subprocesses) start with glibc's defaults."""
    from cnos_runtime.memory import M_MMAP_THRESHOLD, M_TOP_PAD, M_TRIM_THRESHOLD, mallopt, tune_memory

    tune_memory()
    mallopt(M_MMAP_THRESHOLD, 32 << 20)
    mallopt(M_TRIM_THRESHOLD, 8 << 30)
    mallopt(M_TOP_PAD, 512 << 20)


keep_freed_memory()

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


# Folders whose every test carries a mark (added by the folder's conftest).
FOLDER_MARKS = {REPO_ROOT / "tests" / "e2e": "slow", REPO_ROOT / "tests" / "addon": "blender"}


def pytest_ignore_collect(collection_path, config):
    """Do not even import a FOLDER_MARKS folder that `-m` deselects whatever other marks its tests have (the
    unit tier's `-m "not slow and not blender"`): each test process would import bpy and the e2e modules."""
    mark, expression = FOLDER_MARKS.get(collection_path), config.getoption("markexpr")
    if mark is None or not expression:
        return None
    try:
        from _pytest.mark.expression import Expression
    except ImportError:  # pytest's own -m parser moved: collect as usual
        return None
    compiled = Expression.compile(expression)
    def carries(extra: set[str]):
        return lambda name, /, **_: name == mark or name in extra

    others = set(FOLDER_MARKS.values()) - {mark}
    return None if any(compiled.evaluate(carries(extra)) for extra in (set(), others)) else True


SLOW_TIMEOUT_S = 1200  # a `slow` test renders or runs models end to end; every other test has pyproject's 120 s


@pytest.hookimpl(trylast=True)  # after the folders' conftests have marked their tests
def pytest_collection_modifyitems(items):
    for item in items:
        if item.get_closest_marker("slow") and not item.get_closest_marker("timeout"):
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))
