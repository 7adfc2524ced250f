"""The gradient-free tuners beside adam: the batched population equals single flights, feasibility and NaN counts,
determinism, budgets, resume by replay, the true objective, the JSON and bad input."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad import load
from jaxquad.app.cli import main
from jaxquad.app.scenario import ScenarioError
from jaxquad.control.output_feedback import thesis_output_gains
from jaxquad.studies.tuning import draw_batch, evaluate, make_objective, tune
from jaxquad.studies.tuning.gain_map import gains_feasible
from jaxquad.studies.tuning.search import CMAES, population_metrics

SHORT_SF = ["simulation.solver='rk4'", "simulation.dt=0.02", "simulation.duration=2.0", "simulation.output_dt=0.04"]
"""tests/test_tuning.py's short state-feedback loop, so that the two files share compiled rollouts."""

SMALL = {"steps": 3, "batch": 2, "validation_batch": 2, "population": 3, "validate_every": 2}
"""Three steps of three candidates on two training starts."""


@pytest.fixture(scope="module")
def scenario():
    return load("thesis-4.2", SHORT_SF)


@pytest.fixture(scope="module")
def runs(scenario):
    """Each gradient-free method run twice with the same seed, and once with another."""
    return {
        m: [tune(scenario, {**SMALL, "method": m, **extra}, progress=False) for extra in ({}, {}, {"seed": 5})]
        for m in ("cmaes", "sep-cmaes", "bo", "random")
    }


def test_a_population_flies_as_its_candidates_one_by_one(scenario):
    """Objective.population (P x B members in one batch) against Objective.members of each candidate: equal to
    1e-12, with the feasibility flag of each candidate's gains."""
    cfg = scenario.tuning(SMALL)
    objective, batch = make_objective(scenario, cfg), draw_batch(scenario, cfg, 2, cfg.seed)
    flat0, unravel = jax.flatten_util.ravel_pytree(objective.gain_map.theta0())
    X = np.random.default_rng(3).uniform(-0.5, 0.5, (3, flat0.size))
    feasible, metrics = jax.jit(population_metrics)(objective, jax.vmap(unravel)(jnp.asarray(X)), batch)
    assert np.asarray(feasible).tolist() == [True, True, True]
    for p in range(3):
        one = evaluate(objective, unravel(jnp.asarray(X[p])), batch)
        for k in ("objective", "true_objective", "mean_position_error", "settling_time"):
            np.testing.assert_allclose(np.asarray(metrics[k][p]), np.asarray(one[k]), rtol=1e-12, atol=0)


def test_the_true_objective_is_position_error_plus_w_times_the_settling_time(scenario):
    cfg = scenario.tuning(SMALL)
    objective, batch = make_objective(scenario, cfg), draw_batch(scenario, cfg, 2, cfg.seed)
    m = {k: np.asarray(v) for k, v in evaluate(objective, objective.gain_map.theta0(), batch).items()}
    assert not m["diverged"].any()
    np.testing.assert_allclose(
        m["true_objective"], m["mean_position_error"] + cfg.settling_weight * m["settling_time"], rtol=1e-14
    )
    assert not np.allclose(m["true_objective"], m["objective"])  # the surrogate is a different number


def test_gains_feasible_flags_each_violated_condition():
    g = thesis_output_gains()
    assert bool(gains_feasible(g))
    for field, value in (("k_rho", -1.0), ("c_R", jnp.inf), ("kinf_factor", 1.0), ("L", jnp.array([1.0, 1.0, 1.9]))):
        bad = g.__class__(**{**{n: getattr(g, n) for n in g.__dataclass_fields__}, field: jnp.asarray(value)})
        assert not bool(gains_feasible(bad)), field


@pytest.mark.parametrize("method", ["cmaes", "sep-cmaes", "bo", "random"])
def test_a_search_is_feasible_deterministic_and_never_worse_than_its_start(runs, method):
    first, again, other = runs[method]
    assert first.method == method
    size = 3 if method != "bo" else 1
    assert first.proposals == {"candidates": 3 + 2 * size, "infeasible": 0, "nan": 0}
    assert first.budget["rollouts"] == 2 * (3 + 2 * size) and first.budget["stopped_by"] == "steps"
    assert [e["rollouts"] for e in first.evaluations][-1] == first.budget["rollouts"]
    assert first.tuned_gains == again.tuned_gains and first.evaluations[-1]["theta"] == again.evaluations[-1]["theta"]
    assert first.evaluations[1]["theta"] != other.evaluations[1]["theta"]  # the seed drives the search
    assert first.evaluations[0]["theta"] == [0.0] * len(first.evaluations[0]["theta"])  # the start is flown first
    train = [r["train"]["objective"] for r in first.history if "train" in r]
    assert train == sorted(train, reverse=True) and train[-1] == min(e["objective"] for e in first.evaluations)
    assert train[-1] <= first.evaluations[0]["objective"]


def test_sep_cmaes_learns_a_diagonal_covariance_and_proposes_apart_from_cmaes(scenario, runs):
    """sep-cmaes: pycma's CMA_diagonal (the full sampler never built), and proposals of its own under the seed that
    cmaes flew."""
    cfg = scenario.tuning({**SMALL, "method": "sep-cmaes"})
    sep, full = CMAES(12, cfg), CMAES(12, dataclasses.replace(cfg, method="cmaes"))
    assert sep.es.opts["CMA_diagonal"] is True and full.es.opts["CMA_diagonal"] is False
    assert type(full.es.sm).__name__ == "GaussFullSampler" and type(sep.es.sm).__name__ != "GaussFullSampler"
    a, b = runs["sep-cmaes"][0].evaluations, runs["cmaes"][0].evaluations
    assert a[-1]["theta"] != b[-1]["theta"]


def test_cmaes_population_is_one_program_of_population_times_batch(runs):
    programs = runs["cmaes"][0].timing["programs"]
    assert set(programs) == {"population", "validation"}


def test_budgets_stop_a_run_and_it_resumes_with_a_larger_one(scenario, tmp_path):
    ckpt = tmp_path / "c.npz"
    short = tune(
        scenario, {**SMALL, "method": "random", "steps": 10, "budget_rollouts": 13}, checkpoint=ckpt, progress=False
    )
    assert short.budget["rollouts"] == 12 and short.budget["stopped_by"] == "budget_rollouts"  # 2 steps of 3 x 2
    longer = tune(
        scenario,
        {**SMALL, "method": "random", "steps": 10, "budget_rollouts": 18},
        checkpoint=ckpt,
        resume=True,
        progress=False,
    )
    whole = tune(scenario, {**SMALL, "method": "random", "steps": 3}, progress=False)
    assert longer.budget["rollouts"] == 18 and longer.evaluations == [
        {**e, "wall_s": longer.evaluations[i]["wall_s"]} for i, e in enumerate(whole.evaluations)
    ]
    timed = tune(scenario, {**SMALL, "method": "random", "steps": 10, "budget_seconds": 1e-9}, progress=False)
    assert timed.budget["stopped_by"] == "budget_seconds" and timed.steps_done == 1
    adam = tune(scenario, {**SMALL, "steps": 10, "budget_rollouts": 5}, progress=False)
    assert adam.steps_done == 2 and adam.budget == {**adam.budget, "rollouts": 4, "stopped_by": "budget_rollouts"}


@pytest.mark.parametrize("method", ["cmaes", "bo"])
def test_an_interrupted_search_resumes_by_replay_to_the_same_result(scenario, runs, tmp_path, method, swallowed_ctrl_c):
    """Stopped by a Ctrl-C that a callback dropped during step 1 (the search stops before step 2), then resumed."""

    def stop(step, record):
        if step == 1:
            swallowed_ctrl_c()
        assert step < 2, "the search went on after the Ctrl-C"

    section = {**SMALL, "method": method, "checkpoint_every": 1}
    with pytest.raises(KeyboardInterrupt):
        tune(scenario, section, checkpoint=tmp_path / "c.npz", progress=False, on_step=stop)
    resumed = tune(scenario, section, checkpoint=tmp_path / "c.npz", resume=True, progress=False)
    whole = runs[method][0]
    assert resumed.tuned_gains == whole.tuned_gains
    assert [e["theta"] for e in resumed.evaluations] == [e["theta"] for e in whole.evaluations]
    assert resumed.validation == whole.validation


def test_a_search_on_the_true_objective_ranks_by_it(scenario):
    run = tune(scenario, {**SMALL, "method": "random", "objective": "true"}, progress=False)
    best = min(run.evaluations, key=lambda e: e["true_objective"])
    assert run.evaluations[-1]["theta"] is not None and run.history[-2]["train"]["true_objective"] == pytest.approx(
        best["true_objective"], rel=1e-12
    )


def test_cli_tune_method_writes_the_json_contract(tmp_path):
    out = tmp_path / "t.json"
    argv = [
        "tune",
        "thesis-4.2",
        "--method",
        "cmaes",
        "--steps",
        "2",
        "--batch",
        "2",
        "--json",
        str(out),
        "--set",
        "tuning.validation_batch=2",
        "--set",
        "tuning.population=3",
    ] + sum([["--set", s] for s in SHORT_SF], [])
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["method"] == "cmaes" and doc["tuning"]["method"] == "cmaes"
    assert doc["proposals"] == {"candidates": 6, "infeasible": 0, "nan": 0}
    assert {"objective", "true_objective", "rollouts", "wall_s", "theta"} <= set(doc["evaluations"][0])
    assert {"objective", "true_objective"} <= set(doc["validation"]["tuned"])
    assert doc["budget"]["rollouts"] == 12


@pytest.mark.parametrize(
    "tuning, message",
    [
        ({"method": "nelder"}, "method = 'nelder' is unknown"),
        ({"budget_rollouts": 0}, "budget_rollouts must be a positive integer"),
        ({"budget_seconds": -1.0}, "budget_seconds must be positive"),
        ({"budget_seconds": 0}, "budget_seconds must be positive"),
        ({"method": "cmaes", "population": 1}, "population must be an integer >= 2"),
        ({"objective": "true"}, "adam needs 'surrogate'"),
        ({"method": "bo", "resample": True}, "resample = true applies to adam"),
        ({"method": "random", "box": 0.0}, "box must be positive"),
        ({"method": "random", "box": 50.0}, "keep box <= 20"),
        ({"objective": "exact"}, "objective = 'exact' is unknown"),
    ],
)
def test_bad_tuner_input_is_refused_with_the_reason(tuning, message):
    with pytest.raises((ValueError, ScenarioError), match=message):
        load("thesis-4.2").tuning(tuning)


def test_cma_es_starts_at_the_start_with_the_configured_step(scenario):
    """The search's first generation: the start itself (theta = 0) injected, then sigma times the seed's own
    standard normals (pycma scales them by its initial diagonal, within 1e-4), inside the box: a step other than
    [tuning] sigma would show."""
    from jaxquad.studies.tuning.search import CMAES

    cfg = scenario.tuning({**SMALL, "population": 6})
    first = CMAES(4, cfg).ask()
    assert first.shape == (6, 4) and np.array_equal(first[0], np.zeros(4))
    z = np.random.default_rng(cfg.seed).standard_normal((5, 4))
    np.testing.assert_allclose(first[1:], cfg.sigma * z, rtol=1e-4)
    assert np.all(np.abs(first) <= cfg.box)


def test_the_objective_is_the_mean_error_plus_w_times_the_surrogate_written_out(scenario):
    """J of one member against its rollout flown by the public API and J written out here with numpy: the
    trapezoid time average of ||rho - rho_r||, plus settling_weight times the integral of
    sigmoid(ln(e / (0.02 e(0))) / width) (a mutated weight, band or width in the objective would differ)."""
    import jaxquad

    cfg = scenario.tuning({**SMALL, "settling_weight": 0.3})
    objective, batch = make_objective(scenario, cfg), draw_batch(scenario, cfg, 2, cfg.seed)
    J = np.asarray(evaluate(objective, objective.gain_map.theta0(), batch)["objective"])
    run = jaxquad.simulate_batch(scenario.controller, scenario.simulation, scenario.params, batch.x0)
    t = np.asarray(run.ts[0])  # every member's output times
    for member in range(2):
        e = np.asarray(run.series.position_error[member])
        outside = 1.0 / (1.0 + np.exp(-np.log(e / (0.02 * e[0])) / cfg.settling_width))
        written = np.trapezoid(e, t) / (t[-1] - t[0]) + 0.3 * np.trapezoid(outside, t)
        assert J[member] == pytest.approx(written, rel=1e-10)


def test_the_observer_gain_map_written_out_and_the_condition_at_its_edge():
    """observer_gains at theta != 0 in each of its three cases, against the formulas of its docstring written out
    with distinct L1, L2, L3, each keeping L3 > 2 L2 / L1; gains_feasible on either side of that edge."""
    import dataclasses

    from jaxquad.control.output_feedback import THESIS_OUTPUT_GAINS, output_feedback_gains
    from jaxquad.studies.tuning.gain_map import gains_feasible, observer_gains

    L0 = np.array([1.3, 2.1, 5.0])
    a, b, c = 0.3, -0.4, 0.7
    theta = {"L1": jnp.asarray(a), "L2": jnp.asarray(b), "L3": jnp.asarray(c)}
    L1, L2 = 1.3 * np.exp(a), 2.1 * np.exp(b)
    cases = {
        ("L1", "L2", "L3"): [L1, L2, 2 * L2 / L1 + (5.0 - 2 * 2.1 / 1.3) * np.exp(c)],
        ("L1", "L2"): [L1, 0.5 * L1 * 5.0 / (1 + np.exp(-(b + np.log(4.2 / 6.5 / (1 - 4.2 / 6.5))))), 5.0],
        ("L1",): [2 * 2.1 / 5.0 + (1.3 - 2 * 2.1 / 5.0) * np.exp(a), 2.1, 5.0],
    }
    for tuned, expected in cases.items():
        got = np.asarray(observer_gains(jnp.asarray(L0), {n: theta[n] for n in tuned}, tuned))
        np.testing.assert_allclose(got, expected, rtol=1e-14, err_msg=str(tuned))
        assert got[2] > 2 * got[1] / got[0]
    gains = output_feedback_gains(**{**THESIS_OUTPUT_GAINS, "kinf_factor": 0.9, "L": list(L0)})
    edge = 2 * 2.1 / 1.3
    for L3, ok in ((edge * (1 + 1e-9), True), (edge * (1 - 1e-9), False)):
        assert bool(gains_feasible(dataclasses.replace(gains, L=jnp.asarray([1.3, 2.1, L3])))) is ok, L3


def test_each_member_of_a_randomised_batch_flies_its_own_start_and_plant():
    """Three members with their own masses and inertias (a batch size that no other axis has): the batch's metrics
    are, member by member, those of each flown alone."""
    from jaxquad.studies.tuning.objective import per_member

    sc = load("thesis-4.2", SHORT_SF)
    cfg = sc.tuning({"mass": 0.2, "inertia": 0.2, "batch": 3})
    objective, batch = make_objective(sc, cfg), draw_batch(sc, cfg, 3, 5)
    assert batch.plant is not None and len(set(np.asarray(batch.plant.m).tolist())) == 3
    theta = objective.gain_map.theta0()
    together = jax.jit(lambda o, t, b: o.members(t, b))(objective, theta, batch)
    gains = per_member(objective.gain_map(theta), 3)
    alone = jax.jit(lambda o, g, x0, plant: o.member(g, x0, None, plant, None))
    for i in range(3):
        one = jax.tree.map(lambda a: a[i], (gains, batch.x0, batch.plant))  # noqa: B023
        got = alone(objective, *one)
        for k in ("objective", "mean_position_error", "settling_time"):
            np.testing.assert_allclose(float(together[k][i]), float(got[k]), rtol=1e-12, err_msg=f"{k} of {i}")
