"""Strict defaults for every test: float64 and no silent rank promotion."""

import os

import jax
import pytest

import jaxquad  # noqa: F401  (turns on x64 and the CPU devices before any computation)

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.dirname(__file__), "..", ".cache", "xla"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

REFERENCE = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "reference", "thesis_scenarios.json")


@pytest.fixture(scope="session")
def thesis_reference():
    """The independent reference values (numpy/sympy/scipy, no JAX) for the thesis scenarios."""
    import json

    with open(REFERENCE) as fh:
        return json.load(fh)
