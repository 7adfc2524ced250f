"""The gradient tuners beside adam (lm, lbfgs) and the safeguards of every method: the residual form of J, the risk
measures, the best validated set, patience, determinism, resume and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad import load
from jaxquad.app.scenario import ScenarioError
from jaxquad.studies.tuning import draw_batch, make_objective, tune
from jaxquad.studies.tuning.objective import cvar, risk_measure

SHORT_SF = ["simulation.solver='rk4'", "simulation.dt=0.02", "simulation.duration=2.0", "simulation.output_dt=0.04"]
"""tests/test_tuning.py's short state-feedback loop, so that the files share compiled rollouts."""

SMALL = {"steps": 3, "batch": 2, "validation_batch": 2, "validate_every": 1}


@pytest.fixture(scope="module")
def scenario():
    return load("thesis-4.2", SHORT_SF)


@pytest.fixture(scope="module")
def runs(scenario):
    """lm and lbfgs, each twice with the same seed."""
    return {m: [tune(scenario, {**SMALL, "method": m}, progress=False) for _ in range(2)] for m in ("lm", "lbfgs")}


def test_the_residuals_square_up_to_the_objective_and_their_jacobian_is_the_difference_quotient(scenario):
    """sum r^2 = the batch mean of J (residual_form); jax.jacfwd of r against central differences in float64."""
    cfg = scenario.tuning({**SMALL, "method": "lm"})
    objective, batch = make_objective(scenario, cfg), draw_batch(scenario, cfg, 2, cfg.seed)
    flat, unravel = jax.flatten_util.ravel_pytree(objective.gain_map.theta0())
    flat = flat + jnp.asarray(np.random.default_rng(0).uniform(-0.2, 0.2, flat.size))
    r_of = jax.jit(lambda f: objective.residuals(unravel(f), batch))
    r, per_member = r_of(flat)
    np.testing.assert_allclose(float(r @ r), float(np.mean(per_member["objective"])), rtol=1e-12)
    A = jax.jit(jax.jacfwd(lambda f: objective.residuals(unravel(f), batch)[0]))(flat)
    h = 1e-6
    noise = 10 * np.finfo(np.float64).eps * float(jnp.max(jnp.abs(r))) / h  # the difference quotient's round-off
    for i in (0, flat.size // 2, flat.size - 1):
        e = jnp.zeros_like(flat).at[i].set(h)
        fd = (r_of(flat + e)[0] - r_of(flat - e)[0]) / (2 * h)
        np.testing.assert_allclose(np.asarray(A[:, i]), np.asarray(fd), rtol=1e-5, atol=noise)


def test_cvar_is_the_mean_of_the_worst_share_in_numpy_and_in_jax():
    J = np.array([[0.3, 5.0, 1.0, 2.0, 0.1, 4.0, 3.0, 0.2, 0.5, 0.4]])
    assert cvar(J, 0.2)[0] == pytest.approx((5.0 + 4.0) / 2)
    assert cvar(J, 0.25)[0] == pytest.approx((5.0 + 4.0 + 3.0) / 3)  # ceil(2.5) = 3 members
    assert cvar(J, 1.0)[0] == pytest.approx(np.mean(J))
    assert cvar(J, 1e-6)[0] == 5.0
    for risk in ("mean", "cvar", "worst"):
        np.testing.assert_allclose(np.asarray(risk_measure(jnp.asarray(J), risk, 0.3)), risk_measure(J, risk, 0.3))
    g = jax.grad(lambda x: risk_measure(x, "cvar", 0.2)[0])(jnp.asarray(J))
    np.testing.assert_array_equal(np.asarray(g[0]), np.where(J[0] >= 4.0, 0.5, 0.0))


@pytest.mark.parametrize("method", ["lm", "lbfgs"])
def test_a_gradient_tuner_is_deterministic_and_never_worse_than_its_start(runs, method):
    first, again = runs[method]
    assert first.method == method
    for k in first.theta:
        np.testing.assert_array_equal(np.asarray(first.theta[k]), np.asarray(again.theta[k]))
    v = first.validation
    assert v["tuned"]["objective"] <= v["initial"]["objective"]
    assert first.selection["validations"] == 4  # the start, after steps 1 and 2, and at the end
    best = first.selection["best_step"]
    if best:
        assert first.selection["best_value"] == pytest.approx(v["tuned"]["objective"], rel=1e-12)
    assert first.history[-1]["step"] == 3 and "validation" in first.history[-1]


def test_lm_lowers_the_training_objective_at_every_accepted_step(runs):
    history = runs["lm"][0].history[:-1]
    assert all("damping" in r and len(r["trials"]) == 4 for r in history)
    train = [r["train"]["objective"] for r in history]
    for r, nxt in zip(history, train[1:], strict=False):
        assert (nxt < r["train"]["objective"]) if r["accepted"] >= 0 else nxt == r["train"]["objective"]
    assert any(r["accepted"] >= 0 for r in history)


def test_select_best_returns_the_start_where_every_step_made_it_worse(scenario):
    """adam with a learning rate far too large: each validated set is worse than the start, so the start is
    returned (best_step 0); select = 'last' returns the last iterate."""
    wild = {**SMALL, "steps": 2, "learning_rate": 3.0, "schedule": "constant", "clip_norm": 100.0}
    best = tune(scenario, wild, progress=False)
    last = tune(scenario, {**wild, "select": "last"}, progress=False)
    assert last.history[-1]["validation"]["objective"] > last.validation["initial"]["objective"]
    assert best.selection["best_step"] == 0 and last.selection["select"] == "last"
    assert best.validation["tuned"] == best.validation["initial"]
    assert best.tuned_gains == best.initial_gains
    assert last.tuned_gains != last.initial_gains


def test_patience_stops_a_run_whose_validation_stops_improving(scenario):
    wild = {**SMALL, "steps": 6, "learning_rate": 3.0, "schedule": "constant", "clip_norm": 100.0, "patience": 1}
    r = tune(scenario, wild, progress=False)
    assert r.budget["stopped_by"] == "patience"
    assert r.steps_done == 1 and r.selection["best_step"] == 0


def test_an_interrupted_lm_run_resumes_to_the_same_gains(scenario, runs, tmp_path, swallowed_ctrl_c):
    def stop(step, record):
        if step == 1:
            swallowed_ctrl_c()

    cfg = {**SMALL, "method": "lm", "checkpoint_every": 1}
    with pytest.raises(KeyboardInterrupt):
        tune(scenario, cfg, checkpoint=tmp_path / "lm.npz", progress=False, on_step=stop)
    resumed = tune(scenario, cfg, checkpoint=tmp_path / "lm.npz", resume=True, progress=False)
    whole = runs["lm"][0]
    for k in whole.theta:
        np.testing.assert_array_equal(np.asarray(resumed.theta[k]), np.asarray(whole.theta[k]))
    assert resumed.selection == whole.selection


@pytest.mark.parametrize(
    "preset, tuning, message",
    [
        ("thesis-4.2", {"risk": "median"}, r"risk = 'median' is unknown; choose one of \('mean', 'cvar', 'worst'\)"),
        ("thesis-4.2", {"risk_alpha": 0.0}, r"risk_alpha = 0.0 must be in \(0, 1\]"),
        ("thesis-4.2", {"risk_alpha": 1.5}, r"risk_alpha = 1.5 must be in \(0, 1\]"),
        ("thesis-4.2", {"patience": 0}, "patience = 0 must be an integer >= 1"),
        ("thesis-4.2", {"select": "first"}, "select = 'first' is unknown"),
        ("thesis-4.2", {"method": "lm", "risk": "cvar"}, "lm.* needs the objective as a sum of squares"),
        ("formation-3", {"method": "lm"}, "a formation's J is not"),
        ("thesis-4.2", {"method": "lbfgs", "objective": "true"}, "lbfgs needs 'surrogate'"),
        ("thesis-4.2", {"method": "lbfgs", "resample": True}, "resample = true applies to adam and lm"),
    ],
)
def test_bad_safeguard_and_method_input_is_refused_with_the_reason(preset, tuning, message):
    with pytest.raises(ScenarioError, match=message):
        load(preset).tuning(tuning)
