"""Strict defaults for every test: float64 and no silent rank promotion."""

import gc
import os
import shutil
import tempfile

import jax
import pytest

TEST_OPTIMIZATION = "--xla_backend_optimization_level=0"
"""The suite compiles a few hundred programs and runs most of them for well under a second, so XLA:CPU's LLVM
optimisation costs it more than it gains: at level 0 the compiles take about half as long and the runs about twice
as long (the whole suite: 791 -> 638 s on 2 cores). The tests' processes, and the commands they start, inherit it
(XLA reads XLA_FLAGS once, when the backend starts); users' programs keep XLA's default. A level already named in
XLA_FLAGS is left as it is. A test whose runs outweigh its compiles starts its command with default_optimization_env."""
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_OPTIMIZATION}".strip()

import jaxquad  # noqa: E402,F401  (turns on x64 and the CPU devices before any computation)

jax.config.update("jax_numpy_rank_promotion", "raise")
# The CLI's caches are off in the tests (nothing is written to ~/.cache; tests/test_programs.py turns them on in a
# folder of its own). The suite's processes share one persistent compilation cache instead, in a temporary folder
# that lives as long as the run: a program that one process compiled, another loads (pytest_configure makes it).
os.environ["JAXQUAD_CACHE_DIR"] = "off"
SHARED_CACHE = "JAXQUAD_TEST_XLA_CACHE"


def pytest_configure(config):
    if not hasattr(config, "workerinput") and SHARED_CACHE not in os.environ:  # the first process of the run
        folder = tempfile.mkdtemp(prefix="jaxquad-test-xla-")
        os.environ[SHARED_CACHE] = folder  # the worker processes, started after this, inherit it
        config.add_cleanup(lambda: shutil.rmtree(folder, ignore_errors=True))
    jax.config.update("jax_compilation_cache_dir", os.environ[SHARED_CACHE])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _mappings() -> tuple[int, int]:
    """(memory mappings this process holds, the kernel's limit vm.max_map_count); (0, 1) where /proc has neither."""
    try:
        with open("/proc/self/maps") as fh:
            held = sum(1 for _ in fh)
        with open("/proc/sys/vm/max_map_count") as fh:
            return held, int(fh.read())
    except OSError:
        return 0, 1


SLOWEST_FIRST = (
    "test_tuning",
    "test_sampled",
    "test_benchmarks",
    "test_output_feedback",
    "test_formation",
    "test_examples",
)
"""Modules that take the longest (pytest's durations list), run first: the suite runs in two processes (pytest-xdist,
one module to a process at a time), and a long module started last would leave the other process idle."""


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    # stable: order kept within
    items.sort(key=lambda item: rank.get(item.module.__name__.rsplit(".", 1)[-1], len(rank)))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Keep compiled programs across test modules (many fly the same loops), but drop them all once the process
    holds more than half the kernel's memory mappings. Each XLA:CPU executable holds mappings (test_sampled alone
    leaves ~11,000), and a whole suite past vm.max_map_count (65530 here) segfaults or aborts in a compile."""
    yield
    held, limit = _mappings()
    if held > limit // 2:
        jax.clear_caches()
        gc.collect()


REFERENCE = os.path.join(os.path.dirname(__file__), "data", "thesis_reference.json")
"""Independent reference values (numpy, sympy, scipy; no JAX): how they were computed is in its "about" entry."""


@pytest.fixture(scope="session")
def thesis_reference():
    """The independent reference values (numpy/sympy/scipy, no JAX) for the thesis scenarios."""
    import json

    with open(REFERENCE) as fh:
        return json.load(fh)


@pytest.fixture
def default_optimization_env() -> dict:
    """The environment for a command started at XLA's default optimisation level instead of TEST_OPTIMIZATION: for
    a test whose runs outweigh its compiles."""
    return {**os.environ, "XLA_FLAGS": os.environ["XLA_FLAGS"].replace(TEST_OPTIMIZATION, "").strip()}


@pytest.fixture
def swallowed_ctrl_c():
    """Ctrl-C as the command line has it (catching_ctrl_c, even where the run was started with SIGINT ignored or
    blocked), and a function that sends one inside a garbage-collector callback: Python raises the KeyboardInterrupt
    there and drops it ("Exception ignored in"), as it does when JAX's own callback is running. The function
    asserts that it was dropped."""
    import signal
    import sys

    from jaxquad.core.interrupts import catching_ctrl_c

    def callback(phase, info):
        if phase == "start":
            signal.raise_signal(signal.SIGINT)  # the handler runs before raise_signal returns

    def send():
        dropped, hook = [], sys.unraisablehook
        sys.unraisablehook = dropped.append
        gc.callbacks.append(callback)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(callback)
            sys.unraisablehook = hook
        assert [type(d.exc_value) for d in dropped] == [KeyboardInterrupt], dropped

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    try:
        with catching_ctrl_c():
            yield send
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        signal.signal(signal.SIGINT, previous)
