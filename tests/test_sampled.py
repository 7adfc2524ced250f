"""The 5 ms sampled-data loop: convergence to continuous time, the forward-Euler bound, the Mambo flight, bad input,
and the sample-time study's contract."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxquad.analysis.sample_time import one_sample_jacobians, spectral_radii
from jaxquad.app.cli import main
from jaxquad.app.report import run_scenario, to_json
from jaxquad.app.scenario import ScenarioError, load
from jaxquad.control.base import ControlArgs
from jaxquad.core.so3 import exp, skew
from jaxquad.sim.batch import simulate
from jaxquad.sim.integrators import exact_step
from jaxquad.sim.rollout import make_loop, rollout
from jaxquad.sim.settings import Sampling, Simulation, mambo_hardware, plant_steps


@eqx.filter_jit
def _sampled_rollout(controller, sim, sampling, params, hardware, x0, c0, key):
    return rollout(make_loop(controller, sim, sampling, hardware), params, x0, c0=c0, key=key)


def sampled(scenario, sampling, sim, key=0):
    """One sampled-data rollout of the scenario (one compiled program per controller, settings and shapes, kept for
    every test that flies the same)."""
    return _sampled_rollout(
        scenario.controller,
        sim,
        sampling,
        scenario.params,
        mambo_hardware(sampling),
        scenario.initial,
        scenario.controller_initial,
        jax.random.key(key),
    )


def observed_orders(errors, steps):
    return [
        np.log(e0 / e1) / np.log(h0 / h1) for e0, e1, h0, h1 in zip(errors, errors[1:], steps, steps[1:], strict=False)
    ]


def test_state_feedback_converges_to_continuous_time_at_first_order():
    """thesis-6.1 with ideal sensors: the zero-order hold makes the loop first order in Ts."""
    sc = load("thesis-6.1", ["simulation.duration=2.0", "simulation.rtol=1e-11", "simulation.atol=1e-12"])
    sim = Simulation(duration=2.0, output_dt=0.02)
    reference = simulate(sc.controller, dataclasses.replace(sc.simulation, output_dt=0.02), sc.params, sc.initial)
    steps = [4e-3, 2e-3, 1e-3]
    errors = [float(jnp.max(jnp.abs(sampled(sc, Sampling(Ts=h), sim).x.rho - reference.x.rho))) for h in steps]
    orders = observed_orders(errors, steps)
    assert all(0.9 < p < 1.1 for p in orders), (errors, orders)


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["euler", "rk4", "exact"])
def test_output_feedback_converges_to_continuous_time(integrator):
    """thesis-6.2 with ideal sensors over 20 ms, below the forward-Euler bound: first order for every integrator. The
    continuous-time reference is dopri5 at rtol 1e-11: over 20 ms the stiff modes (-1.7e4 +- 2.4e4i s^-1) cost it a
    few hundred steps, and it compiles in a fraction of an implicit solver's time."""
    sc = load(
        "thesis-6.2",
        [
            "simulation.duration=0.02",
            "simulation.output_dt=0.01",
            "simulation.solver='dopri5'",
            "simulation.rtol=1e-11",
            "simulation.atol=1e-13",
        ],
    )
    reference = simulate(sc.controller, sc.simulation, sc.params, sc.initial, c0=sc.controller_initial)
    sim = Simulation(duration=0.02, output_dt=0.01)
    steps = [1e-5, 5e-6]
    errors = []
    for h in steps:
        r = sampled(sc, Sampling(Ts=h, plant_substeps=1, controller_integrator=integrator), sim)
        errors.append(float(jnp.max(jnp.abs(r.x.omega - reference.x.omega))))
    (order,) = observed_orders(errors, steps)
    assert 0.9 < order < 1.1, (errors, order)
    assert int(reference.num_steps) < 5000


def test_forward_euler_bound_of_the_thesis_gains():
    """Ideal sensors, Euler: the thesis' output-feedback gains are stable at Ts = 3.5e-5 s and not at 4.2e-5 s, by the
    eigenvalues of the one-sample map and by simulation over 0.1 s."""
    sc = load("thesis-6.2")
    smp = Sampling(controller_integrator="euler")
    radii, _ = spectral_radii(
        one_sample_jacobians(sc.controller, smp, sc.params, mambo_hardware(smp), [3.5e-5, 4.2e-5])
    )
    assert radii[0] <= 1.0 + 1e-7 < radii[1]
    sim = Simulation(duration=0.1, output_dt=0.1 / 4)
    stable = sampled(sc, Sampling(Ts=0.1 / 4 / 714, plant_substeps=1), sim)  # 3.50e-5 s
    unstable = sampled(sc, Sampling(Ts=0.1 / 4 / 595, plant_substeps=1), sim)  # 4.20e-5 s
    assert not bool(stable.metrics.diverged) and float(jnp.linalg.norm(stable.x.omega[-1])) < 1.0
    assert bool(unstable.metrics.diverged)


def test_scaled_attitude_gains_fly_at_5ms_where_the_thesis_gains_diverge():
    thesis, scaled = run_scenario(load("mambo-6.2")), run_scenario(load("mambo-6.2-scaled"))
    assert bool(thesis.rollout.metrics.diverged[0])
    assert not bool(scaled.rollout.metrics.diverged[0]) and bool(scaled.rollout.metrics.settled[0])
    assert float(scaled.rollout.metrics.final_position_error[0]) < 0.05
    doc = to_json(scaled)  # the 5 ms loop reports V_5_9 and V_5_27 with the claimed B.1, B.2, but no dV/dt
    assert set(doc["lyapunov"]) == {"V_5_9", "V_5_27"} and "B_2" in doc["diagnostics"]
    assert (
        not any(k.startswith("dV") for k in doc["diagnostics"])
        and "max_abs_dV_minus_B_2" not in doc["lyapunov"]["V_5_27"]
    )


def test_state_feedback_flies_at_5ms_with_the_mambo_sensors():
    """mambo-6.1 (Fig. 6.1's Simulink run), two noise streams: z converges; x, y stay within a 1.5 m band (the
    position filter has no measurement and integrates the flow velocity, so x, y drift)."""
    run = run_scenario(load("mambo-6.1", ["batch.size=2"]))
    r = run.rollout
    late = np.asarray(r.ts[0]) >= 10.0
    err = np.asarray(r.x.rho - r.rho_r)[:, late]
    assert not np.any(np.asarray(r.metrics.diverged))
    assert np.max(np.abs(err[..., 2])) < 0.05
    assert np.max(np.linalg.norm(err[..., :2], axis=-1)) < 1.5
    assert np.all(np.asarray(r.rotor_saturation) < 0.05)


def test_noise_streams_are_per_member_and_reproducible():
    sc = load("mambo-6.1", ["simulation.duration=1.0"])
    sim = Simulation(duration=1.0, output_dt=0.01)
    smp = sc.sampling
    a, b, c = (sampled(sc, smp, sim, key=k).x.rho for k in (3, 3, 4))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.max(jnp.abs(a - c))) > 1e-6


def test_exact_integrator_is_exact_for_linear_states_and_constant_rates():
    A = jnp.array([[-3.0, 40.0], [-40.0, -2.0]])
    b = jnp.array([1.0, -0.5])
    w = jnp.array([0.3, -1.2, 2.0])

    def rate(t, c):
        v, R = c
        return A @ v + b, R @ skew(w)

    c = (jnp.array([0.2, -0.1]), exp(jnp.array([0.1, 0.2, -0.3])))
    Ts = 0.05
    v1, R1 = exact_step(rate, jnp.zeros(()), c, rate(0.0, c), Ts)
    E = scipy.linalg.expm(np.asarray(A) * Ts)
    v_exact = E @ np.asarray(c[0]) + np.linalg.solve(np.asarray(A), (E - np.eye(2)) @ np.asarray(b))
    np.testing.assert_allclose(np.asarray(v1), v_exact, rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(R1), np.asarray(c[1]) @ scipy.linalg.expm(np.asarray(skew(w)) * Ts), atol=1e-14
    )


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["sampling.plant_dt=0.0015"], "not a whole number of plant steps"),
        (["sampling.plant_substeps=2.5"], "whole number"),
        (["sampling.controller_integrator='heun'"], "unknown controller_integrator 'heun'"),
        (["sampling.sensors='perfect'"], "unknown sensors 'perfect'"),
        (["sampling.Ts=0.003"], "output_dt = 0.01 s is not a whole number of samples"),
        (["sampling.noise_scale=-1.0"], "noise_scale must be >= 0"),
        (["sampling.Ts=-0.005"], "Ts must be a positive"),
        (["sampling.sample_time=0.005"], "unknown key"),
    ],
)
def test_bad_sampling_input(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        load("mambo-6.1", overrides)


def test_plant_dt_resolves_to_substeps():
    assert plant_steps(0.005, 0.00125) == 4
    assert load("mambo-6.1", ["sampling.plant_dt=0.001"]).sampling.plant_substeps == 5


def test_study_sample_time_cli_contract(tmp_path, capsys):
    out = tmp_path / "st.json"
    assert (
        main(
            [
                "study",
                "sample-time",
                "thesis-6.2",
                "--integrators",
                "euler",
                "--sensors",
                "ideal",
                "--json",
                str(out),
                "--plot",
                str(tmp_path / "st.png"),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    assert doc["timing"]["compile_s"] > 0 and doc["timing"]["run_s"] > 0
    (row,) = doc["results"]
    assert {"controller_integrator", "sensors", "max_stable_Ts"} <= set(row)
    assert row["controller_integrator"] == "euler" and row["sensors"] == "ideal"
    lo, hi = row["stability_bound_Ts"]
    assert 3.5e-5 <= lo < hi <= 4.2e-5
    assert (tmp_path / "st.png").stat().st_size > 0
    assert "3.87e-05" in capsys.readouterr().out


def test_the_mambo_sensors_reach_the_controller_exactly_one_sample_late():
    """An impulse in the true state at sample k (the drone moved 10 cm down between samples): what the estimator
    gives the controller at sample k is unchanged, and at sample k + 1 it has moved (Sensors.sensorDelay = 1)."""
    from jaxquad.sim.sampled import initial_carry, sample_step

    sc = load("mambo-6.1", ["sampling.noise_scale=0.0"])
    loop, params = sc.loop, sc.params
    Ts = jnp.asarray(loop.sampling.Ts)
    step = jax.jit(sample_step(sc.controller, loop.sampling, params, loop.hardware, Ts))
    carry = initial_carry(sc.controller, loop.sampling, params, loop.hardware, sc.initial, jax.random.key(0))
    for k in range(3):
        carry = step(carry, k)
    kicked = eqx.tree_at(lambda c: c.x.rho, carry, carry.x.rho + jnp.array([0.0, 0.0, 0.1]))
    same, moved = step(carry, 3), step(kicked, 3)
    np.testing.assert_array_equal(np.asarray(moved.y.rho), np.asarray(same.y.rho))  # sample k: not yet seen
    later, seen = step(same, 4), step(moved, 4)
    assert abs(float(seen.y.rho[2] - later.y.rho[2])) > 1e-4  # sample k + 1: the altitude filters have it


def test_controller_integrators_against_the_held_measurement_flow():
    """Over one sample with the measurement held, the controller state follows c' = rate(t, c) (controller_rate).
    scipy's solve_ivp of that flow (rtol 1e-12) is the reference: RK4 (then projected) is within 1e-3 of Euler's
    error of it, and so is the exact integrator, for thesis-6.2's output feedback at Ts = 1e-5."""
    from jax.flatten_util import ravel_pytree
    from scipy.integrate import solve_ivp

    from jaxquad.model.sensors import exact_measurement
    from jaxquad.sim.sampled import advance_controller, controller_rate

    sc = load("thesis-6.2")
    ctrl, p, Ts = sc.controller, sc.params, 1e-5
    y = exact_measurement(jnp.asarray(0.3), sc.initial)
    c = sc.controller_initial
    flat, unravel = ravel_pytree(c)
    rate = jax.jit(lambda t, v: ravel_pytree(controller_rate(ctrl, p, y)(t, unravel(v)))[0])
    ref = solve_ivp(
        lambda t, v: np.asarray(rate(t, jnp.asarray(v))),
        (0.3, 0.3 + Ts),
        np.asarray(flat),
        method="DOP853",
        rtol=1e-12,
        atol=1e-14,
    ).y[:, -1]
    dc = ctrl(ControlArgs(p.gains, p.model, p.reference), y, c)[2]
    step = jax.jit(lambda c, dc, integrator: advance_controller(ctrl, integrator, p, y, c, dc, Ts), static_argnums=2)
    error = {k: np.abs(np.asarray(ravel_pytree(step(c, dc, k))[0]) - ref).max() for k in ("euler", "rk4", "exact")}
    assert error["rk4"] < 1e-3 * error["euler"] and error["exact"] < 1e-3 * error["euler"], error
