"""Strict defaults for every test: float64 and no silent rank promotion."""

import os

import jax
import pytest

import jaxquad  # noqa: F401  (turns on x64 and the CPU devices before any computation)

jax.config.update("jax_numpy_rank_promotion", "raise")
# No persistent compilation cache in the tests (the CLI's included): a suite run compiles each program once in
# memory anyway, and twice the cache's write path crashed the test process (a segfault and an abort inside jaxlib's
# compile-and-write-cache, in test_tuning, not reproduced in isolation).
os.environ["JAXQUAD_CACHE_DIR"] = "off"

REFERENCE = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "reference", "thesis_scenarios.json")


@pytest.fixture(scope="session")
def thesis_reference():
    """The independent reference values (numpy/sympy/scipy, no JAX) for the thesis scenarios."""
    import json

    with open(REFERENCE) as fh:
        return json.load(fh)
