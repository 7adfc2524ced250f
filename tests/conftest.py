"""Strict defaults for every test: float64 and no silent rank promotion."""

import gc
import os

import jax
import pytest

import jaxquad  # noqa: F401  (turns on x64 and the CPU devices before any computation)

jax.config.update("jax_numpy_rank_promotion", "raise")
# No persistent compilation cache in the tests (the CLI's included): a suite run compiles each program once in
# memory anyway, and nothing is written to ~/.cache.
os.environ["JAXQUAD_CACHE_DIR"] = "off"


def _mappings() -> tuple[int, int]:
    """(memory mappings this process holds, the kernel's limit vm.max_map_count); (0, 1) where /proc has neither."""
    try:
        with open("/proc/self/maps") as fh:
            held = sum(1 for _ in fh)
        with open("/proc/sys/vm/max_map_count") as fh:
            return held, int(fh.read())
    except OSError:
        return 0, 1


SLOWEST_FIRST = ("test_tuning", "test_sampled", "test_benchmarks", "test_output_feedback", "test_examples")
"""Modules that take the longest (pytest's durations list), run first: the suite runs in two processes (pytest-xdist,
one module to a process at a time), and a long module started last would leave the other process idle."""


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__.rsplit(".", 1)[-1], len(rank)))  # stable: order kept within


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
