"""Gradient-based tuning: exact gradients, constraints kept by construction, divergence without NaN, resume, bad
input."""

import json
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxquad
from jaxquad import load
from jaxquad.app.cli import main
from jaxquad.app.scenario import ScenarioError
from jaxquad.control.output_feedback import thesis_output_gains
from jaxquad.sim.metrics import settling_time
from jaxquad.studies.tuning import (
    GainMap,
    draw_batch,
    evaluate,
    make_objective,
    observer_gains,
    settling_surrogate,
    tune,
)

SHORT_SF = ["simulation.solver='rk4'", "simulation.dt=0.02", "simulation.duration=2.0", "simulation.output_dt=0.04"]
"""State feedback over 2 s with RK4 at 20 ms: every test below shares this compiled loop."""


def _objective():
    """The short state-feedback loop with the default [tuning], and a batch of two."""
    s = load("thesis-4.2", SHORT_SF)
    cfg = s.tuning()
    return make_objective(s, cfg), draw_batch(s, cfg, 2, cfg.seed)


@eqx.filter_jit
def loss_and_grad(objective, theta, batch):
    return jax.value_and_grad(objective, has_aux=True)(theta, batch)


def test_gradient_equals_central_differences():
    """jax.grad of the batch objective against central differences in every tuned direction (float64)."""
    objective, batch = _objective()
    theta = {k: v + 0.05 for k, v in objective.gain_map.theta0().items()}  # away from the starting point
    _, grad = loss_and_grad(objective, theta, batch)
    g = jax.flatten_util.ravel_pytree(grad)[0]
    fd = _central_differences(objective, theta, batch)
    assert objective.settling_weight > 0  # the settling surrogate is part of what is checked
    assert np.all(np.abs(fd) > 1e-8), "every tuned gain moves the objective"
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


def _central_differences(objective, theta, batch, h=1e-5, loss=None):
    """Central differences of the batch loss (by default its forward program, evaluate) in every tuned direction."""
    loss = loss or (lambda th: float(jnp.mean(evaluate(objective, th, batch)["objective"])))
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    return np.array(
        [(loss(unravel(flat.at[i].add(h))) - loss(unravel(flat.at[i].add(-h)))) / (2 * h) for i in range(flat.size)]
    )


@pytest.mark.slow
def test_gradient_through_the_sampled_mambo_loop():
    """The same check through the 5 ms loop: Mambo sensors with noise, one sample of delay, the estimator chain,
    forward-Euler observer, rotors, each member's noise sigmas randomised; output feedback from tune-of-5ms's start
    over 0.5 s."""
    s = load(
        "tune-of-5ms",
        ["simulation.duration=0.5", "tuning.tune=['k_rho', 'k_nu', 'L1', 'K_omega', 'c_R']", "tuning.noise=0.5"],
    )
    cfg = s.tuning()
    objective, batch = make_objective(s, cfg), draw_batch(s, cfg, 2, cfg.seed)
    assert batch.keys is not None and objective.sampling.sensors == "mambo" and objective.sampling.rotors
    scales = np.asarray(batch.noise_scale)
    assert np.all((scales >= 0.5) & (scales <= 1.5)) and scales[0] != scales[1]
    theta = {k: v + 0.05 for k, v in objective.gain_map.theta0().items()}
    (_, per_member), grad = loss_and_grad(objective, theta, batch)
    assert not np.any(np.asarray(per_member["diverged"]))
    g = jax.flatten_util.ravel_pytree(grad)[0]
    loss = lambda th: float(loss_and_grad(objective, th, batch)[0][0])  # noqa: E731  (the same program's value)
    fd = _central_differences(objective, theta, batch, loss=loss)
    assert np.all(np.abs(fd) > 1e-8), "every tuned gain moves the objective"
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-4)


def test_gain_map_starts_at_the_gains_and_keeps_l3_above_2_l2_over_l1():
    gains = thesis_output_gains()
    rng = np.random.default_rng(0)
    for tuned in [("L1", "L2", "L3"), ("L1", "L2"), ("L2",), ("L1",), ("L1", "L3"), ("L3",)]:
        m = GainMap(initial=gains, tuned=tuned + ("k1", "c_R"))
        np.testing.assert_allclose(m(m.theta0()).L, gains.L, rtol=1e-15)
        for _ in range(50):
            theta = {k: jnp.asarray(rng.normal(scale=3.0, size=np.shape(v))) for k, v in m.theta0().items()}
            g = m(theta)
            L1, L2, L3 = (float(x) for x in g.L)
            assert min(L1, L2, L3) > 0 and L3 > 2 * L2 / L1, (tuned, g.L)
            frozen = {"L1", "L2", "L3"} - set(tuned)
            for name in frozen:
                assert float(g.L["L1 L2 L3".split().index(name)]) == float(gains.L["L1 L2 L3".split().index(name)])
            assert float(g.k[0]) > 0 and float(g.k[1]) == float(gains.k[1]) and float(g.c_R) > 0
    # The margin carried by L3 moves with L1, L2: 2 L2 / L1 + (3 - 2) e^theta.
    L = observer_gains(gains.L, {"L1": jnp.log(2.0), "L2": jnp.log(4.0), "L3": jnp.asarray(0.0)}, ("L1", "L2", "L3"))
    np.testing.assert_allclose(L, [2.0, 4.0, 4.0 + 1.0])


def test_settling_surrogate_approaches_the_settling_time():
    ts = jnp.linspace(0.0, 10.0, 2001)
    e = 2.0 * jnp.exp(-ts)  # leaves the 2 % band at ln 50 = 3.912 s
    t_true, settled = settling_time(ts, e)
    assert bool(settled) and float(t_true) == pytest.approx(np.log(50.0), abs=1e-4)
    # For e = e0 exp(-k t) the log-space sigmoid integrates to ln 50 / k up to exp(-ln 50 / width) terms: exact here.
    for width in (0.25, 0.05):
        assert float(settling_surrogate(ts, e, width=width)) == pytest.approx(np.log(50.0), abs=1e-4)
    # ... and differentiable, where the sampled settling time is piecewise constant: d/dk (ln 50 / k) = -ln 50 at k = 1.
    d = jax.grad(lambda k: settling_surrogate(ts, 2.0 * jnp.exp(-k * ts)))(1.0)
    assert float(d) == pytest.approx(-np.log(50.0), rel=1e-4)


def test_divergent_member_is_penalised_counted_and_keeps_gradients_finite():
    """A member that escapes the state bound freezes there: a finite penalty, no NaN in the batch's gradient."""
    objective, batch = _objective()
    far = batch.x0.rho.at[1].set(jnp.array([2e4, 0.0, 0.0]))  # member 1 starts beyond the 1e4 escape bound
    batch = eqx.tree_at(lambda b: b.x0.rho, batch, far)
    (loss, members), grad = loss_and_grad(objective, objective.gain_map.theta0(), batch)
    assert np.asarray(members["diverged"]).tolist() == [False, True]
    assert float(members["objective"][1]) == objective.divergence_penalty
    assert float(loss) == pytest.approx((float(members["objective"][0]) + objective.divergence_penalty) / 2)
    g = jax.flatten_util.ravel_pytree(grad)[0]
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.max(jnp.abs(g))) > 0


def test_resumed_run_ends_with_the_same_gains(tmp_path, swallowed_ctrl_c):
    """Stopped by a Ctrl-C that a callback dropped during step 1 (the run stops before step 2), then resumed."""
    s = load("thesis-4.2", SHORT_SF)
    section = {"steps": 4, "batch": 2, "validation_batch": 2, "checkpoint_every": 1, "validate_every": 2}
    cfg = s.tuning(section)
    whole = jaxquad.tune(s, section, checkpoint=tmp_path / "whole.npz", progress=False)  # a dict, as from a notebook

    def stop(step, record):
        if step == 1:
            swallowed_ctrl_c()
        assert step < 2, "the run went on after the Ctrl-C"

    with pytest.raises(KeyboardInterrupt):
        tune(s, cfg, checkpoint=tmp_path / "half.npz", progress=False, on_step=stop)
    resumed = tune(s, cfg, checkpoint=tmp_path / "half.npz", resume=True, progress=False)
    for k in whole.theta:
        np.testing.assert_array_equal(np.asarray(resumed.theta[k]), np.asarray(whole.theta[k]))
    assert resumed.tuned_gains == whole.tuned_gains
    assert [r["step"] for r in resumed.history] == [r["step"] for r in whole.history] == [0, 1, 2, 3, 4]
    other = load("thesis-4.2", [*SHORT_SF, "gains.k_rho=2.0"])
    with pytest.raises(ValueError, match="different scenario"):
        tune(
            other,
            other.tuning({"steps": 4, "batch": 2, "validation_batch": 2}),
            checkpoint=tmp_path / "half.npz",
            resume=True,
            progress=False,
        )
    with pytest.raises(ValueError, match="no checkpoint"):
        tune(s, cfg, checkpoint=tmp_path / "missing.npz", resume=True, progress=False)


@pytest.mark.parametrize(
    "tuning, message",
    [
        ({"tune": ["k_rho"], "freeze": ["k_rho"]}, "nothing left to tune"),
        ({"tune": ["k_rho", "K_x"]}, "unknown gain 'K_x'"),
        ({"tune": ["L1"]}, "unknown gain 'L1' for controller kind 'state'"),
        ({"learning_rate": 0.0}, "learning_rate must be positive"),
        ({"learning_rate": -1e-3}, "learning_rate must be positive"),
        ({"batch": 0}, "batch must be a positive integer"),
        ({"validation_batch": 2.5}, "validation_batch must be a positive integer"),
        ({"seed": 3, "validation_seed": 3}, "validation needs its own draws"),
        ({"position": -0.1}, "position must be >= 0"),
        ({"schedule": "warm"}, "schedule = 'warm' is unknown"),
        ({"momentum": 0.9}, "unknown key"),
        ({"noise": 0.2}, "needs \\[sampling\\] sensors = 'mambo'"),
        ({"noise": 1.5}, "noise is a relative spread and must be < 1"),
    ],
)
def test_bad_tuning_input_is_refused_with_the_reason(tuning, message):
    s = load("thesis-4.2")
    with pytest.raises(ScenarioError, match=message):
        s.tuning(tuning)


def test_noise_scaled_sensors_scale_the_sigmas_only():
    from jaxquad.model.sensors import mambo_sensors

    base = mambo_sensors(0.005)
    scaled = base.noise_scaled(0.5)
    np.testing.assert_allclose(scaled.accel_sigma, 0.5 * base.accel_sigma, rtol=1e-15)
    np.testing.assert_allclose(scaled.gyro_sigma, 0.5 * base.gyro_sigma, rtol=1e-15)
    for name in ("accel_scale", "accel_bias", "gyro_bias", "pressure_bias", "sonar_min"):
        np.testing.assert_array_equal(getattr(scaled, name), getattr(base, name))


def test_cli_tune_writes_the_json_contract_and_plots(tmp_path, capsys):
    out, plots = tmp_path / "t.json", tmp_path / "plots"
    sets = [a for kv in SHORT_SF for a in ("--set", kv)]
    same = ["tuning.validation_batch=2", "tuning.checkpoint_every=1", "tuning.validate_every=2"]  # as the resume test
    argv = [
        "tune",
        "thesis-4.2",
        *sets,
        *[a for kv in same for a in ("--set", kv)],
        "--steps",
        "4",
        "--batch",
        "2",
        "--json",
        str(out),
        "--plot",
        str(plots),
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "k_rho" in printed and "validation" in printed
    doc = json.loads(out.read_text())
    for key in ("initial_gains", "tuned_gains", "validation", "history"):
        assert key in doc
    for which in ("initial", "tuned"):
        assert {"objective", "mean_position_error", "settling_time", "diverged"} <= set(doc["validation"][which])
    assert doc["initial_gains"]["k_rho"] == 1.8 and doc["tuning"]["steps"] == 4 and len(doc["history"]) == 5
    programs = doc["timing"]["programs"]
    assert doc["timing"]["compile_s"] == programs["update"]["compile_s"] + programs["validation"]["compile_s"] > 0
    assert {p.name for p in plots.iterdir()} == {"loss.png", "trajectories.png", "errors.png"}
    assert (tmp_path / "t.checkpoint.npz").is_file()
    assert main([*argv, "--resume"]) == 0  # a finished run resumes to the same result
    assert json.loads(out.read_text())["tuned_gains"] == doc["tuned_gains"]
    assert main(["tune", "thesis-4.2", "--set", "tuning.tune=['L1']"]) == 2
    assert "unknown gain 'L1'" in capsys.readouterr().err


@pytest.mark.slow
def test_tuning_cuts_the_state_feedback_validation_objective_by_30_percent(tmp_path, default_optimization_env):
    """tune-sf (30 s, 60 steps) with a quarter of its batches (measured: -31.2 %; -31.7 % at full size), by the
    command line in a process of its own at XLA's default optimisation level: its 60 updates outweigh their compile,
    so level 0 (tests/conftest.py) would cost it more than it saves (alone: 59.3 s at level 0, 37.0 s here)."""
    out = tmp_path / "tune-sf.json"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxquad",
            "tune",
            "tune-sf",
            "--set",
            "tuning.batch=8",
            "--set",
            "tuning.validation_batch=16",
            "--json",
            str(out),
        ],
        check=True,
        capture_output=True,
        env=default_optimization_env,
    )
    doc = json.loads(out.read_text())
    v = doc["validation"]
    assert v["tuned"]["diverged"] == 0 and v["initial"]["diverged"] == 0
    assert v["tuned"]["objective"] < 0.7 * v["initial"]["objective"], v
    assert doc["skipped_updates"] == 0


@pytest.mark.slow
def test_tuning_cuts_the_output_feedback_validation_objective_by_30_percent():
    """adam on tune-of from the thesis gains (Table 5.2, (5.26)) in continuous time, through the stiff loop's ROS2, at
    a quarter of its steps and half its batches (the full preset: -76.0 %, tuning/README.md). Most of its time is the
    update step's compile (about 40 s alone)."""
    s = load("tune-of")
    cfg = s.tuning({"method": "adam", "steps": 10, "batch": 8, "validation_batch": 16})
    result = tune(s, cfg, progress=False)
    v = result.validation
    assert v["tuned"]["diverged"] == 0 and v["initial"]["diverged"] == 0
    assert v["tuned"]["objective"] < 0.7 * v["initial"]["objective"], v
    assert result.skipped_updates == 0
