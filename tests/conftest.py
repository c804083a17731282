"""Shared fixtures. float64 everywhere; batch sizes are fixed so compiled solves are reused."""

import ctypes
import gc
import json
import os

import jax

jax.config.update("jax_enable_x64", True)
# Strict dtype promotion: an implicit mix of dtypes inside rpsjax (int with float, float32 with
# float64) raises here instead of silently promoting.
jax.config.update("jax_numpy_dtype_promotion", "strict")
# The suite is bound by XLA compiles (the same solver shapes in several test files and workers):
# JAX's persistent compilation cache lets a worker or a later run load what another compiled.
# RPSJAX_TEST_CACHE=0 turns it off; a folder name moves it.
_cache = os.environ.get("RPSJAX_TEST_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "rpsjax", "test-xla-cache"))
if _cache != "0":
    jax.config.update("jax_compilation_cache_dir", _cache)
    # Every program, also the small ones of eager operations: a fresh process (the docs pages,
    # the commands, the multi-process runs) loads each in milliseconds instead of compiling it.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # the tests' subprocesses (multi-device, kill-and-resume) inherit it
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import rpsjax  # noqa: E402
from rpsjax.testing import random_errors, random_tasks  # noqa: E402,F401  (the tests' sampling box)

#: A test worker that holds more memory than this after a file drops its compiled programs.
RELEASE_AT_BYTES = 3 << 30


def _resident_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return RELEASE_AT_BYTES  # unknown: release


@pytest.fixture(scope="module", autouse=True)
def _release_programs_after_each_file():
    """After a test file, if the worker holds more than RELEASE_AT_BYTES, drop JAX's compiled
    programs and give the freed memory back to the system: a worker runs many files, each
    compiling its own programs, and kept they grew two workers past this machine's memory. Below
    that the next file reuses the programs (and traces) it shares with the last; after a release
    it loads them from the persistent compilation cache. Below it nothing is collected: a full
    collection of a worker's heap after every file adds up over the suite."""
    yield
    if _resident_bytes() >= RELEASE_AT_BYTES:
        _return_freed_memory()  # what the file freed, given back first: it may be enough
        if _resident_bytes() >= RELEASE_AT_BYTES:
            jax.clear_caches()
            _return_freed_memory()


def _return_freed_memory():
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)  # glibc keeps freed memory unless asked
    except (OSError, AttributeError):
        pass


@pytest.fixture(scope="module")
def page_outcomes(request, tmp_path_factory):
    """The documentation pages of the test file's ``PAGES`` run in one fresh process
    (docs_examples.run_pages_in_process): ``{page: None if it ran as shown, else the error}``."""
    from docs_examples import run_pages_in_process

    return run_pages_in_process(request.module.PAGES, tmp_path_factory.mktemp("pages"))


#: The test files that take longest, started first (pyproject.toml's addopts keep xdist from
#: reordering the files by their number of tests) so that the two workers end together; the
#: others follow in name order.
LONGEST_FIRST = (
    "test_multihost.py",
    "test_docs_howto_calibration.py",
    "test_calibration_study.py",
    "test_docs_howto.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(os.path.basename(str(item.path)), len(rank)))  # (stable: each file's order kept)


def take(geometry, i):
    """Problem i of a batched Geometry."""
    return jax.tree_util.tree_map(lambda x: x[i], geometry)


@pytest.fixture(scope="session")
def nominal():
    return rpsjax.Geometry.nominal()


@pytest.fixture(scope="session")
def batch():
    """64 random poses with random error sets, solved by IDS (shared by several tests)."""
    rng = np.random.default_rng(42)
    task = random_tasks(rng, 64)
    geom = random_errors(rng, 64)
    return task, geom, rpsjax.ids(task, geom)


# A leg-length set with random errors whose working-mode FDS solution has folded away
# (found by sampling q uniform in [1.75, 2.15] m with errors inside the paper's box).
# The benchmarks use the same file.
with open(os.path.join(os.path.dirname(__file__), "straggler.json")) as _f:
    _straggler = json.load(_f)
STRAGGLER_Q = _straggler["q"]
STRAGGLER_GEOMETRY = _straggler["geometry"]


def kill_at_first_checkpoint(cmd, env, state, timeout=300):
    """Start ``cmd`` and SIGKILL it as soon as its checkpoint file ``state`` appears; returns the
    number of chunks the checkpoint holds (the run was interrupted part way)."""
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + timeout
    while not state.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    with np.load(state) as st:
        return int(st["done"])
