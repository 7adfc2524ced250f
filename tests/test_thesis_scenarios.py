"""The thesis' closed-loop scenarios against the independent reference (scipy RK45, rtol 1e-8, atol 1e-10)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.app.scenario import load
from jaxquad.control.state_feedback import StateFeedback
from jaxquad.sim.batch import simulate_batch

RUNS = {
    "joint": ("sf_circle_k0_1_once", "sf_circle_k0_10_once"),
    "separate": ("sf_circle_k0_1_sep", "sf_circle_k0_10_sep"),
}
ISSUE_NUMBERS = {  # the thesis' claims as the issue states them (mean position error [m], settling time [s])
    "sf_circle_k0_1_once": (0.12750, 8.44),
    "sf_circle_k0_1_sep": (0.13525, 8.59),
    "sf_circle_k0_10_once": (0.05147, 2.11),
    "sf_circle_k0_10_sep": (0.09419, 2.52),
}


def both_k0(saturation, overrides=()):
    """thesis-6.1 (k0 = 1) and thesis-4.2 (k0 = 10) as one batch of two gain sets: one compiled program."""
    suffix = "" if saturation == "joint" else "-separate"
    a, b = load("thesis-6.1" + suffix, overrides), load("thesis-4.2" + suffix, overrides)
    params = jax.tree.map(lambda u, v: jnp.stack([u, v]), a.params, b.params)
    x0 = jax.tree.map(lambda u: jnp.stack([u, u]), a.initial)
    return simulate_batch(StateFeedback(saturation), a.simulation, params, x0, params_batched=True, keep_states=True)


@pytest.fixture(scope="module", params=["joint", "separate"])
def adaptive_runs(request):
    return request.param, both_k0(request.param)


def test_metrics_match_the_thesis_numbers(adaptive_runs, thesis_reference):
    saturation, r = adaptive_runs
    for i, name in enumerate(RUNS[saturation]):
        ref = thesis_reference["runs"][name]
        mean, settle = float(r.metrics.mean_position_error[i]), float(r.metrics.settling_time[i])
        issue_mean, issue_settle = ISSUE_NUMBERS[name]
        assert abs(mean / issue_mean - 1) < 5e-3 and abs(settle / issue_settle - 1) < 5e-3, (name, mean, settle)
        # Against the reference's own unrounded values the agreement is far tighter (trapezoid on a 10 ms grid).
        assert abs(mean / ref["mean_pos_err"] - 1) < 1e-5, (name, mean, ref["mean_pos_err"])
        assert abs(settle - ref["settling_time_2pct"]) < 2e-4, (name, settle, ref["settling_time_2pct"])
        # (4.3) has a 0.08 s attitude transient: the trapezoid on the 10 ms grid is off by up to 6.3e-5 relative
        # (k0 = 10), and by 1.8e-5 / 3.6e-6 on 5 / 2.5 ms grids (second-order quadrature error, not model error).
        assert abs(float(r.metrics.mean_error_measure[i]) / ref["mean_eps"] - 1) < 1e-4
        assert float(r.metrics.max_rotation_defect[i]) < 1e-9
        assert not bool(r.metrics.diverged[i])


def test_trajectories_match_reference_samples(adaptive_runs, thesis_reference):
    saturation, r = adaptive_runs
    for i, name in enumerate(RUNS[saturation]):
        s = thesis_reference["runs"][name]["samples"]
        idx = [int(round(t / 0.01)) for t in s["t"]]
        pick = lambda a, i=i, idx=idx: np.asarray(a[i])[idx]  # noqa: E731
        # Both solvers hold rtol 1e-8 / atol 1e-10 on the state: states agree to ~1e-6 over 30 s.
        for key, mine in [("rho", r.x.rho), ("nu", r.x.nu), ("omega", r.x.omega)]:
            np.testing.assert_allclose(pick(mine), s[key], atol=2e-6, err_msg=f"{name} {key}")
        np.testing.assert_allclose(pick(r.x.R).reshape(-1, 9), s["R"], atol=2e-6, err_msg=f"{name} R")
        for key, mine in [
            ("pos_err", r.series.position_error),
            ("eps", r.series.error_measure),
            ("logRe", r.series.angle_R_e),
            ("omega_e_norm", r.series.omega_e_norm),
            ("f", r.series.f),
            ("tau_norm", r.series.tau_norm),
        ]:
            np.testing.assert_allclose(pick(mine), s[key], atol=2e-6, rtol=1e-5, err_msg=f"{name} {key}")


def test_fixed_step_rk4_matches_within_the_thesis_tolerance(thesis_reference):
    r = both_k0("joint", ["simulation.solver='rk4'", "simulation.dt=0.02", "simulation.output_dt=0.02"])
    for i, name in enumerate(RUNS["joint"]):
        ref = thesis_reference["runs"][name]
        assert abs(float(r.metrics.mean_position_error[i]) / ref["mean_pos_err"] - 1) < 1e-4
        assert abs(float(r.metrics.settling_time[i]) / ref["settling_time_2pct"] - 1) < 1e-4
        assert float(r.metrics.max_rotation_defect[i]) < 1e-9  # R projected back onto SO(3) after every step
