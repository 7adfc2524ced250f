"""[simulation] dtype = "float32": every float a rollout returns is float32 (nothing widens to float64 inside the
program), the metrics of the thesis scenarios lie within the stated tolerance of float64's, a search tunes in it, and
its refusals."""

import jax
import numpy as np
import pytest

from jaxquad.app.report import run_scenario
from jaxquad.app.scenario import load
from jaxquad.core.errors import JaxquadError
from jaxquad.sim.batch import simulate_batch
from jaxquad.studies.tuning import tune

from .test_simulate import OVERRIDES
from .test_tuners import SHORT_SF, SMALL

RTOL = 1e-4
"""The stated tolerance (docs/simulation.md, float32): relative, on the mean and largest position error and the
settling time."""
ATOL = 1e-5
"""[m] on the final position error, which float32 resolves to about 1e-6 m where float64 gives 1e-11 m."""
FLOAT32 = ["simulation.dtype='float32'"]
ADAPTIVE = ["simulation.rtol=1e-5", "simulation.atol=1e-7"]
"""The adaptive solvers' least tolerances in float32 (RTOL_MIN_FLOAT32)."""


def floats(tree) -> set:
    """The dtypes of tree's floating leaves."""
    return {str(a.dtype) for a in jax.tree.leaves(tree) if np.issubdtype(np.asarray(a).dtype, np.floating)}


def close(m64, m32) -> None:
    for k in ("mean_position_error", "max_position_error", "settling_time"):
        np.testing.assert_allclose(np.asarray(m32[k], float), np.asarray(m64[k]), rtol=RTOL, atol=0, err_msg=k)
    np.testing.assert_allclose(
        np.asarray(m32["final_position_error"], float), np.asarray(m64["final_position_error"]), rtol=0, atol=ATOL
    )


def metrics(rollout) -> dict:
    return {
        k: np.asarray(getattr(rollout.metrics, k))
        for k in ("mean_position_error", "max_position_error", "settling_time", "final_position_error")
    }


def test_a_float32_batch_is_float32_throughout_and_within_tolerance_of_float64():
    """thesis-6.1's batch of five as tests/test_simulate.py flies it (RK4 at 10 ms, 2 s), in both types: every float
    of the float32 rollout (states, observations, metrics) is float32, the states stay within 1e-5 relative, and
    the metrics within RTOL."""
    wide, narrow = load("thesis-6.1", OVERRIDES), load("thesis-6.1", OVERRIDES + FLOAT32)
    x0 = wide.initial_batch()
    r64 = simulate_batch(wide.controller, wide.simulation, wide.params, x0, keep_states=True)
    r32 = simulate_batch(narrow.controller, narrow.simulation, narrow.params, x0, keep_states=True)
    assert floats(r64) == {"float64"} and floats(r32) == {"float32"}
    for a, b in zip(jax.tree.leaves(r64.x), jax.tree.leaves(r32.x), strict=True):
        scale = max(float(np.max(np.abs(a))), 1.0)
        np.testing.assert_allclose(np.asarray(b, float), np.asarray(a), rtol=0, atol=1e-5 * scale)
    close(metrics(r64), metrics(r32))


@pytest.mark.parametrize("preset", ["thesis-4.2", "thesis-6.2"])
def test_the_thesis_scenarios_in_float32_are_within_tolerance(preset):
    """The whole 30-s flights, state feedback (dopri5) and output feedback with its observers: float64 at its
    default tolerances against float32 at the least it meets (rtol 1e-5)."""
    r64 = run_scenario(load(preset), keep_states=False)
    r32 = run_scenario(load(preset, FLOAT32 + ADAPTIVE), keep_states=False)
    assert floats(r32.rollout.metrics) == {"float32"}
    assert not np.any(np.asarray(r32.rollout.metrics.diverged))
    close(metrics(r64.rollout), metrics(r32.rollout))


def test_a_search_tunes_in_float32():
    """CMA-ES populations in float32: the start's validation objective within RTOL of float64's, and the tuned gains
    no worse than the start on validation."""
    section = {**SMALL, "method": "cmaes"}
    r64 = tune(load("thesis-4.2", SHORT_SF), section, progress=False)
    r32 = tune(load("thesis-4.2", SHORT_SF + FLOAT32), section, progress=False)
    a, b = r64.validation["initial"]["objective"], r32.validation["initial"]["objective"]
    assert b == pytest.approx(a, rel=RTOL)
    assert r32.validation["tuned"]["objective"] <= b


@pytest.mark.parametrize(
    "over, match",
    [
        (["simulation.dtype='float16'"], r"dtype = 'float16' is unknown; choose one of \('float64', 'float32'\)"),
        (FLOAT32, r"rtol = 1e-08 with dtype = 'float32'.*set rtol >= 1e-05"),
    ],
)
def test_bad_dtypes_are_refused(over, match):
    with pytest.raises(JaxquadError, match=match):
        load("thesis-4.2", over)
