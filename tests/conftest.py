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


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test module. Each XLA:CPU executable holds memory mappings, and a whole
    suite in one process otherwise passes the kernel's vm.max_map_count (65530; test_sampled alone leaves ~11,000),
    after which a compile segfaults or aborts."""
    yield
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
