"""The gradient tuners beside adam (lm, lbfgs, hybrid, cmaes-grad) and the safeguards of every method: the residual
form of J, the risk measures, the best validated set, patience, determinism, resume and bad input."""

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
HYBRID = {**SMALL, "method": "hybrid", "steps": 4, "population": 3, "search_share": 0.5}
"""Two CMA-ES generations (as tests/test_tuners.py flies them: population 3, batch 2), then two lm steps of the best
two candidates."""
INJECTED = {**SMALL, "method": "cmaes-grad", "population": 3}
"""Three CMA-ES generations of hybrid's shape, each with a gradient step injected."""
SETTINGS = {
    "lm": {**SMALL, "method": "lm"},
    "lbfgs": {**SMALL, "method": "lbfgs"},
    "hybrid": HYBRID,
    "cmaes-grad": INJECTED,
}
"""The runs of each gradient tuner that the tests share."""


def flown(run) -> list:
    """What each step of a run flew and validated (its records without their timings)."""
    return [(h.get("phase"), h.get("train"), h.get("validation"), h.get("accepted")) for h in run.history]


@pytest.fixture(scope="module")
def scenario():
    return load("thesis-4.2", SHORT_SF)


@pytest.fixture(scope="module")
def runs(scenario):
    """lm, lbfgs, hybrid and cmaes-grad, each twice with the same seed."""
    return {m: [tune(scenario, cfg, progress=False) for _ in range(2)] for m, cfg in SETTINGS.items()}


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


@pytest.mark.parametrize("method", ["lm", "lbfgs", "hybrid", "cmaes-grad"])
def test_a_gradient_tuner_is_deterministic_and_never_worse_than_its_start(runs, method):
    first, again = runs[method]
    assert first.method == method
    for k in first.theta:
        np.testing.assert_array_equal(np.asarray(first.theta[k]), np.asarray(again.theta[k]))
    v = first.validation
    assert v["tuned"]["objective"] <= v["initial"]["objective"]
    steps = first.steps_done
    assert first.selection["validations"] == steps + 1  # the start, after each step but the last, and at the end
    best = first.selection["best_step"]
    if best:
        assert first.selection["best_value"] == pytest.approx(v["tuned"]["objective"], rel=1e-12)
    assert first.history[-1]["step"] == steps and "validation" in first.history[-1]


def test_lm_lowers_the_training_objective_at_every_accepted_step(runs):
    history = runs["lm"][0].history[:-1]
    assert all("damping" in r and len(r["trials"]) == 4 for r in history)
    train = [r["train"]["objective"] for r in history]
    for r, nxt in zip(history, train[1:], strict=False):
        assert (nxt < r["train"]["objective"]) if r["accepted"] >= 0 else nxt == r["train"]["objective"]
    assert any(r["accepted"] >= 0 for r in history)


def test_hybrid_searches_its_share_of_the_budget_then_polishes_the_best_candidates_by_lm(runs):
    """Steps 0 and 1 (share 0, 1/4) are CMA-ES generations; from share 1/2 on, lm steps of the two best candidates
    flown, whose training J never rises (lm accepts only a trial that lowers it) and starts from the search's best."""
    r = runs["hybrid"][0]
    steps = r.history[:-1]
    assert [s["phase"] for s in steps] == ["search", "search", "polish", "polish"]
    assert all(len(s["accepted"]) == 2 and len(s["trials"]) == 2 and len(s["trials"][0]) == 4 for s in steps[2:])
    searched = [e for e in r.evaluations if e["step"] < 2]
    polished = [e for e in r.evaluations if e["step"] >= 2]
    assert len(searched) == 6 and len(polished) == 4  # 2 generations of 3; 2 candidates at each lm step
    first_two = sorted(e["objective"] for e in searched)[:2]
    np.testing.assert_allclose(sorted(e["objective"] for e in polished[:2]), first_two, rtol=1e-12)
    for a, b in zip(polished[:2], polished[2:], strict=True):
        assert b["objective"] <= a["objective"]
    assert steps[2]["rollouts"] - steps[1]["rollouts"] == 2 * 5 * 2  # 2 candidates x (1 + 4 trials) x batch 2


def test_cmaes_grad_injects_a_step_against_the_gradient_into_each_generation(scenario, runs):
    """Each generation's first candidate is the injected one. From the start (CMA-ES' mean 0, covariance I) it lies
    along -g, g the training batch's gradient of J at the start: cosine above 0.999 with a central-difference g. Each
    step flies its generation and the gradient's batch."""
    r = runs["cmaes-grad"][0]
    steps = r.history[:-1]
    assert all(s["injected"] and s["grad_norm"] > 0 for s in steps)
    assert steps[1]["rollouts"] - steps[0]["rollouts"] == (3 + 1) * 2  # population 3 and the gradient, batch 2
    cfg = scenario.tuning(INJECTED)
    objective, batch = make_objective(scenario, cfg), draw_batch(scenario, cfg, cfg.batch, cfg.seed)
    flat0, unravel = jax.flatten_util.ravel_pytree(objective.gain_map.theta0())
    J = jax.jit(lambda f: objective(unravel(f), batch)[0])
    h = 1e-5
    g = np.array([float(J(flat0.at[i].add(h)) - J(flat0.at[i].add(-h))) / (2 * h) for i in range(flat0.size)])
    np.testing.assert_allclose(steps[0]["mean_objective"], float(J(flat0)), rtol=1e-12)
    np.testing.assert_allclose(steps[0]["grad_norm"], np.linalg.norm(g), rtol=1e-5)
    injected = np.asarray([e for e in r.evaluations if e["step"] == 0][0]["theta"])
    assert injected @ -g / (np.linalg.norm(injected) * np.linalg.norm(g)) > 0.999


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


def test_max_error_keeps_no_set_whose_largest_validation_error_is_over_the_bound():
    """Selection with max_error = "start": a set better by the mean J but straying further than the start, or with
    a member diverged where the start had none, is counted and passed over; a better set within the bound is
    kept."""
    from jaxquad.studies.tuning.selection import Selection

    cfg = load("thesis-4.2").tuning({"max_error": "start"})
    sel = Selection.start(cfg, {"k0": 0.0}, {"objective": 1.0, "max_position_error": 2.0, "diverged": 0})
    sel.offer(1, {"k0": 1.0}, {"objective": 0.5, "max_position_error": 2.5, "diverged": 0})
    assert (sel.step, sel.value, sel.over, sel.since) == (0, 1.0, 1, 1)
    sel.offer(2, {"k0": 1.5}, {"objective": 0.6, "max_position_error": 1.0, "diverged": 1})  # a member diverged
    sel.offer(3, {"k0": 1.7}, {"objective": 0.4, "max_position_error": None, "diverged": 2})  # every member did
    assert (sel.step, sel.over, sel.since) == (0, 3, 3)
    sel.offer(4, {"k0": 2.0}, {"objective": 0.8, "max_position_error": 2.0, "diverged": 0})
    assert (sel.step, sel.value, sel.theta, sel.since) == (4, 0.8, {"k0": 2.0}, 0)
    sel.offer(5, {"k0": 3.0}, {"objective": 0.9, "max_position_error": 0.1, "diverged": 0})  # within, not better
    d = sel.as_dict(cfg)
    assert (d["best_step"], d["validations"], d["max_error"], d["over_max_error"]) == (4, 6, 2.0, 3)


def test_a_bound_no_validated_set_meets_returns_the_start(scenario, runs):
    """lm as in `runs`, with a bound of 1 nm: every validated set is passed over, and the start is returned."""
    r = tune(scenario, {**SMALL, "method": "lm", "max_error": 1e-9}, progress=False)
    assert r.selection["best_step"] == 0 and r.selection["max_error"] == 1e-9
    start = r.validation["initial"]["objective"]
    better = [h for h in r.history if h["step"] > 0 and h.get("validation", {}).get("objective", start) < start]
    assert better and r.selection["over_max_error"] == len(better)
    assert r.validation["tuned"] == r.validation["initial"]
    assert flown(r) == flown(runs["lm"][0])  # the bound chooses among the validated sets, it changes no step


def test_patience_stops_a_run_whose_validation_stops_improving(scenario):
    wild = {**SMALL, "steps": 6, "learning_rate": 3.0, "schedule": "constant", "clip_norm": 100.0, "patience": 1}
    r = tune(scenario, wild, progress=False)
    assert r.budget["stopped_by"] == "patience"
    assert r.steps_done == 1 and r.selection["best_step"] == 0


@pytest.mark.parametrize("method, after", [("lm", 1), ("hybrid", 2), ("cmaes-grad", 1)])
def test_an_interrupted_run_resumes_to_the_same_gains(scenario, runs, tmp_path, swallowed_ctrl_c, method, after):
    """Stopped after step `after` (hybrid: its first lm step, so that the checkpoint holds the polished candidates),
    then resumed: the same gains, selection and steps as the whole run."""

    def stop(step, record):
        if step == after:
            swallowed_ctrl_c()

    cfg = {**SETTINGS[method], "checkpoint_every": 1}
    with pytest.raises(KeyboardInterrupt):
        tune(scenario, cfg, checkpoint=tmp_path / f"{method}.npz", progress=False, on_step=stop)
    resumed = tune(scenario, cfg, checkpoint=tmp_path / f"{method}.npz", resume=True, progress=False)
    whole = runs[method][0]
    for k in whole.theta:
        np.testing.assert_array_equal(np.asarray(resumed.theta[k]), np.asarray(whole.theta[k]))
    assert resumed.selection == whole.selection and flown(resumed) == flown(whole)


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
        ("thesis-4.2", {"method": "hybrid", "risk": "worst"}, "hybrid.* needs the objective as a sum of squares"),
        ("formation-3", {"method": "hybrid"}, "a formation's J is not"),
        ("thesis-4.2", {"method": "hybrid", "polish": 5, "population": 4}, "polish = 5 is more than population = 4"),
        ("thesis-4.2", {"search_share": 1.0}, r"search_share = 1.0 must be in \(0, 1\)"),
        ("thesis-4.2", {"polish": 0}, "polish must be a positive integer"),
        ("thesis-4.2", {"method": "hybrid", "resample": True}, "resample = true applies to adam and lm"),
        ("thesis-4.2", {"method": "cmaes-grad", "objective": "true"}, "cmaes-grad needs 'surrogate'"),
        ("thesis-4.2", {"method": "cmaes-grad", "resample": True}, "resample = true applies to adam and lm"),
        ("thesis-4.2", {"max_error": -1.0}, 'max_error = -1.0 must be a positive number of metres or "start"'),
        ("thesis-4.2", {"max_error": "begin"}, "max_error = 'begin' must be a positive number"),
        ("thesis-4.2", {"max_error": "start", "select": "last"}, "select = 'last' returns the last iterate"),
        ("thesis-4.2", {"method": "lbfgs", "objective": "true"}, "lbfgs needs 'surrogate'"),
        ("thesis-4.2", {"method": "lbfgs", "resample": True}, "resample = true applies to adam and lm"),
    ],
)
def test_bad_safeguard_and_method_input_is_refused_with_the_reason(preset, tuning, message):
    with pytest.raises(ScenarioError, match=message):
        load(preset).tuning(tuning)


def test_lm_s_first_step_is_the_damped_gauss_newton_step_written_out(scenario, runs):
    """Step 0 of the lm run, redone in numpy from the residuals' Jacobian at the start: H = A^T A, g = A^T r,
    D = max(diag H, 1e-2 mean diag H), trial dampings mu0 x (0.1, 1, 10, 100) with mu0 = 1e-2, each step
    -(H + m D)^-1 g cut to length 1, and the trials' batch-mean J are those the run recorded."""
    cfg = scenario.tuning(SETTINGS["lm"])
    objective, batch = make_objective(scenario, cfg), draw_batch(scenario, cfg, cfg.batch, cfg.seed)
    flat, unravel = jax.flatten_util.ravel_pytree(objective.gain_map.theta0())
    A = np.asarray(jax.jit(jax.jacfwd(lambda f: objective.residuals(unravel(f), batch)[0]))(flat))
    r = np.asarray(objective.residuals(unravel(flat), batch)[0])
    H, g = A.T @ A, A.T @ r
    D = np.diag(np.maximum(np.diag(H), 1e-2 * np.mean(np.diag(H))))
    J = jax.jit(lambda f: objective(unravel(f), batch)[0])
    first = runs["lm"][0].history[0]
    assert first["damping"] == pytest.approx(1e-2, rel=1e-15) and first["grad_norm"] == pytest.approx(
        2 * np.linalg.norm(g), rel=1e-10
    )
    for m, recorded in zip(1e-2 * np.array([0.1, 1.0, 10.0, 100.0]), first["trials"], strict=True):
        delta = -np.linalg.solve(H + m * D, g)
        step = flat + min(1.0, 1.0 / np.linalg.norm(delta)) * delta
        assert recorded == pytest.approx(float(J(step)), rel=1e-9), m
    # mu so large that every trial is the start to rounding: none lowers J, so none is accepted (-1), theta stays
    # and mu grows tenfold past the largest trial's; the program is the run's own (jit's cache)
    from jaxquad.core.programs import compile_program
    from jaxquad.studies.tuning.lm import lm_step

    theta0, big = objective.gain_map.theta0(), jnp.asarray(1e30)
    out = compile_program(lm_step, (objective, theta0, big, batch)).run((objective, theta0, big, batch))
    theta, mu, _, _, accepted, _, _ = out
    assert int(accepted) == -1 and float(mu) == pytest.approx(1e30 * 100.0 * 10.0, rel=1e-15)
    assert all(np.array_equal(np.asarray(theta[k]), np.asarray(theta0[k])) for k in theta0)


def test_the_kept_set_changes_only_for_a_strictly_better_validation_within_the_bound():
    """Selection by hand: a tie keeps the earlier set, a worse one counts towards patience, and with max_error =
    "start" a better set whose largest error exceeds the start's is counted over the bound and not kept."""
    from jaxquad.studies.tuning.selection import Selection

    def figures(value, largest=1.0, diverged=0):
        return {"objective": value, "max_position_error": largest, "diverged": diverged}

    cfg = load("thesis-4.2").tuning({"patience": 2})
    s = Selection.start(cfg, {"k_rho": 0.0}, figures(1.0))
    for step, value in ((1, 0.5), (2, 0.5), (3, 0.6)):
        s.offer(step, {"k_rho": float(step)}, figures(value))
    assert (s.step, s.value, s.theta, s.since, s.validations) == (1, 0.5, {"k_rho": 1.0}, 2, 4)
    assert s.patience_out(cfg) and not Selection.start(cfg, {}, figures(1.0)).patience_out(cfg)
    bounded = Selection.start(load("thesis-4.2").tuning({"max_error": "start"}), {"k_rho": 0.0}, figures(1.0, 2.0))
    bounded.offer(1, {"k_rho": 1.0}, figures(0.4, largest=2.5))
    bounded.offer(2, {"k_rho": 2.0}, figures(0.7, largest=1.5))
    bounded.offer(3, {"k_rho": 3.0}, figures(0.3, largest=1.0, diverged=1))
    assert (bounded.step, bounded.value, bounded.over) == (2, 0.7, 2)


def test_theta_entries_counts_the_columns_of_lm_s_jacobian():
    """The tuned entries, counted by hand: thesis-4.2's default names (3 scalars, k1-k3, two diagonals: 12),
    k_rho and K_R (4), and thesis-6.2's (3 scalars, L1-L3, k1-k3, K_omega, C_omega, c_R, c_omega: 17)."""
    from jaxquad.studies.tuning.lm import theta_entries

    sc, of = load("thesis-4.2"), load("thesis-6.2")
    assert theta_entries(sc, sc.tuning({"method": "lm"})) == 3 + 3 + 3 + 3
    assert theta_entries(sc, sc.tuning({"method": "lm", "tune": ["k_rho", "K_R"]})) == 1 + 3
    assert theta_entries(of, of.tuning({"method": "lm"})) == 3 + 3 + 3 + 3 + 3 + 1 + 1
