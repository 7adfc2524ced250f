"""The plant's rotors (jaxquad.model.propulsion) and the Dryden gusts (jaxquad.model.turbulence): the rotor block
against an independent transcription of the Simulink block, the motor lag's exact response and its first-order
convergence to the rigid body, the gusts' autocovariance against the Dryden formulas, each effect alone, and finite
gradients through all of them."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxquad.app.report import run_scenario
from jaxquad.app.scenario import ScenarioError, load
from jaxquad.core import so3
from jaxquad.model.dynamics import PlantState, plant_vector_field, with_rotor_state
from jaxquad.model.params import mambo
from jaxquad.model.propulsion import (
    CHORD,
    LIFT_SLOPE,
    ROTOR_HEIGHT,
    THETA_0,
    THETA_1,
    propulsion,
    rotor_wrench,
    speed_command,
)
from jaxquad.model.rotors import ARM, COMMAND_TO_W2, CQ, CT, RADIUS
from jaxquad.model.turbulence import GUST_STEP, Turbulence, draw_gusts, dryden_filters, gust_at

from .gradients import gradient_and_central_difference

RHO_AIR = 1.184
HOVER = [
    "trajectory.kind='hover'",
    "trajectory.position=[0.5, -0.5, -1.2]",
    "initial.rho=[0.0, 0.0, 0.0]",
    "simulation.duration=3.0",
    "simulation.output_dt=0.05",
    "simulation.solver='rk4'",
    "simulation.dt=0.0005",
]


def simulink_rotor_block(w, D, Vb, pqr):
    """asbQuadcopter's Rotor Dynamics block for one rotor, transcribed block by block in NumPy (signed w, the
    realmin switch at mu = 0, atan2 and the rotation J): (force, moment) in body axes."""
    A, R = np.pi * RADIUS**2, RADIUS
    lock = RHO_AIR * LIFT_SLOPE * CHORD * R**4 / (3.75e-4 * R**2 / 4)
    Vr = Vb + np.cross(pqr, D)
    mu = np.hypot(Vr[0], Vr[1]) / (abs(w) * R)
    lc = Vr[2] / (abs(w) * R)
    j = np.arctan2(Vr[1], Vr[0])
    J = np.array([[np.cos(j), -np.sin(j)], [np.sin(j), np.cos(j)]])
    mu_g = mu if mu != 0 else np.finfo(float).tiny
    bl = ((8 / 3 * THETA_0 + 2 * THETA_1) - 2 * lc) / (1 / mu_g - mu / 2)
    beta = J.T @ np.array([bl, 0.0])
    a1s = beta[0] - 16 / lock / abs(w) * pqr[1]
    b1s = beta[1] - 16 / lock / abs(w) * pqr[0]
    F = CT * RHO_AIR * A * R**2 * w**2 * np.array([-np.sin(a1s) * np.cos(b1s), np.sin(b1s), -np.cos(a1s) * np.cos(b1s)])
    Q = -CQ * RHO_AIR * A * R**3 * w * abs(w)
    return F, np.cross(D, F) + np.array([0.0, 0.0, Q])


def test_the_rotor_wrench_is_the_simulink_block():
    """Four rotors at distinct speeds, a drone moving and turning: the sum of the block's four outputs, with the
    block's rotor order, positions and signed speeds (w_i = d_i |w_i|, d = [1, -1, 1, -1]), to 1e-12."""
    p = propulsion(blade_flapping=True)
    xy = ARM * np.sqrt(2) / 2
    # the block's rotors: front-left (d = +1), front-right (-1), rear-right (+1), rear-left (-1); jaxquad's order is
    # front-right, rear-right, rear-left, front-left with spin s = (1, -1, 1, -1) exerting s kappa T about z
    block_D = [
        np.array([xy, -xy, ROTOR_HEIGHT]),
        np.array([xy, xy, ROTOR_HEIGHT]),
        np.array([-xy, xy, ROTOR_HEIGHT]),
        np.array([-xy, -xy, ROTOR_HEIGHT]),
    ]
    ours = [3, 0, 1, 2]  # our index of each block rotor
    w = np.array([1750.0, 1820.0, 1905.0, 1690.0])  # ours
    Vb, pqr = np.array([1.3, -0.7, 0.4]), np.array([0.8, -1.1, 0.3])
    F_want, M_want = np.zeros(3), np.zeros(3)
    for k, i in enumerate(ours):
        F, M = simulink_rotor_block((1.0, -1.0, 1.0, -1.0)[k] * w[i], block_D[k], Vb, pqr)
        F_want, M_want = F_want + F, M_want + M
    F, M = rotor_wrench(p, jnp.asarray(w), jnp.asarray(Vb), jnp.asarray(pqr))
    np.testing.assert_allclose(np.asarray(F), F_want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(M), M_want, rtol=1e-12, atol=1e-17)
    # the block's command to w^2 is the thrust coefficient's: 500 units give jaxquad's T_max
    assert p.rotors.max_thrust == pytest.approx(CT * RHO_AIR * np.pi * RADIUS**4 * 500 * COMMAND_TO_W2, rel=1e-12)


def test_without_flapping_the_rotors_deliver_the_command_and_hover_has_finite_derivatives():
    plant = mambo()
    x = PlantState(
        rho=jnp.zeros(3),
        nu=jnp.array([0.4, -0.2, 0.1]),
        R=so3.exp(jnp.array([0.1, 0.2, -0.3])),
        omega=jnp.array([0.3, -0.5, 0.2]),
    )
    f, tau = jnp.asarray(0.7), jnp.array([2e-4, -1e-4, 3e-5])  # every rotor inside its range
    rotors = dataclasses.replace(plant, propulsion=propulsion())
    a, b = plant_vector_field(plant, x, f, tau), plant_vector_field(rotors, x, f, tau)
    for name in ("rho", "nu", "R", "omega"):
        np.testing.assert_allclose(np.asarray(getattr(b, name)), np.asarray(getattr(a, name)), rtol=1e-12, atol=1e-14)
    # flapping at hover (no hub air speed, no rate) leaves the thrust vertical; its derivatives there are finite
    flap = propulsion(blade_flapping=True)
    w = speed_command(flap, f, tau)
    F, M = rotor_wrench(flap, w, jnp.zeros(3), jnp.zeros(3))
    F0, M0 = rotor_wrench(propulsion(), w, jnp.zeros(3), jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(F), np.asarray(F0), rtol=1e-14, atol=1e-17)
    np.testing.assert_allclose(np.asarray(M), np.asarray(M0), rtol=1e-12, atol=1e-18)
    jac = jax.jacfwd(lambda v, o: rotor_wrench(flap, w, v, o), argnums=(0, 1))(jnp.zeros(3), jnp.zeros(3))
    assert all(np.all(np.isfinite(np.asarray(j))) for j in jax.tree.leaves(jac))
    # flying forward, the disc flaps back: a force against the air speed (the thrust's x component)
    Ff, _ = rotor_wrench(flap, w, jnp.array([2.0, 0.0, 0.0]), jnp.zeros(3))
    Fl, _ = rotor_wrench(flap, w, jnp.array([0.0, 2.0, 0.0]), jnp.zeros(3))
    assert float(Ff[0]) < 0 and abs(float(Ff[1])) < 1e-12 * abs(float(Ff[0]))
    assert float(Fl[1]) < 0 and float(Fl[1]) == pytest.approx(float(Ff[0]), rel=1e-12)


def test_the_rotors_own_constants_act_while_the_commands_keep_the_vehicles():
    """[plant] thrust_coefficient and torque_to_thrust: the speed command keeps the vehicle's b_c and kappa_c, the
    rotors give b w^2 and kappa b w^2, so a command (f, tau) delivers (b / b_c) (f, tau_x, tau_y) and
    (b kappa) / (b_c kappa_c) tau_z."""
    flat = ["plant.blade_flapping=false"]
    p0 = load("mambo-real-6.1", flat).params.plant.propulsion
    b, kappa = 4.0e-8, 0.003
    p = load("mambo-real-6.1", [*flat, f"plant.thrust_coefficient={b}", f"plant.torque_to_thrust={kappa}"])
    p = p.params.plant.propulsion
    f, tau = jnp.asarray(0.6), jnp.array([2e-4, -1e-4, 3e-5])  # every rotor inside its range
    w = speed_command(p, f, tau)
    np.testing.assert_array_equal(np.asarray(w), np.asarray(speed_command(p0, f, tau)))
    F, M = rotor_wrench(p, w, jnp.zeros(3), jnp.zeros(3))
    r, k = b / float(p0.b), kappa / float(p0.mixer[3, 0])
    np.testing.assert_allclose(np.asarray(F), [0.0, 0.0, -r * 0.6], rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(np.asarray(M), r * np.asarray(tau) * [1.0, 1.0, k], rtol=1e-10)


def test_the_motor_lag_is_first_order_and_starts_at_the_weight():
    """w' = (w_c - w) / tau_m, exactly, and the rotor speeds at t = 0 carry the plant's weight with no torque."""
    plant = dataclasses.replace(mambo(), propulsion=propulsion(motor_time_constant=0.02))
    x = with_rotor_state(plant, PlantState(rho=jnp.zeros(3), nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3)))
    T = plant.propulsion.b * x.w**2
    np.testing.assert_allclose(np.asarray(plant.propulsion.rotors.mixer @ T), [0.063 * 9.81, 0, 0, 0], atol=1e-15)
    f, tau = jnp.asarray(0.8), jnp.array([1e-4, 2e-4, -1e-5])
    dx = plant_vector_field(plant, x, f, tau)
    np.testing.assert_allclose(
        np.asarray(dx.w), (np.asarray(speed_command(plant.propulsion, f, tau)) - np.asarray(x.w)) / 0.02, rtol=1e-13
    )
    # at the weight the plant does not yet feel the new command: nu' is gravity minus the weight's thrust, zero
    np.testing.assert_allclose(np.asarray(dx.nu), 0.0, atol=1e-14)


def test_the_motor_lag_converges_to_the_rigid_body_at_first_order():
    """A hover flight from rest, 3 s, RK4 at 0.5 ms: max |rho_tau - rho_rigid| halves with tau_m (order 1; measured
    5.795e-3, 2.880e-3, 1.436e-3 m at tau_m = 8, 4, 2 ms)."""
    rigid = run_scenario(load("thesis-6.1", HOVER)).rollout.x.rho[0]
    errors = []
    for tau_m in (0.008, 0.004, 0.002):
        r = run_scenario(load("thesis-6.1", HOVER + [f"plant.motor_time_constant={tau_m}"])).rollout
        errors.append(float(jnp.max(jnp.abs(r.x.rho[0] - rigid))))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    np.testing.assert_allclose(orders, 1.0, atol=0.02)
    assert 1e-3 < errors[-1] < 2e-3


def test_the_dryden_filters_have_the_dryden_autocovariances():
    """C Phi^k P C^T of each filter (P from scipy's Lyapunov solver, Phi from scipy's expm) against the Dryden
    autocovariances sigma^2 exp(-tau/T) and sigma^2 (1 - tau/(2T)) exp(-tau/T), to 1e-10."""
    sigma, T = 0.7, 1.6
    lags = np.arange(0, 400) * GUST_STEP
    want = {"u": sigma**2 * np.exp(-lags / T), "v": sigma**2 * (1 - lags / (2 * T)) * np.exp(-lags / T)}
    for (A, C, q), name in zip(dryden_filters(jnp.asarray(sigma), jnp.asarray(T)), ("u", "v"), strict=True):
        A, C, q = np.asarray(A), np.asarray(C), float(q)
        B = np.zeros((A.shape[0], 1))
        B[-1] = 1.0
        P = scipy.linalg.solve_continuous_lyapunov(A, -q * B @ B.T)
        Phi = scipy.linalg.expm(A * GUST_STEP)
        got, M = [], P
        for _ in lags:
            got.append(C @ M @ C)
            M = Phi @ M
        np.testing.assert_allclose(got, want[name], rtol=1e-10, atol=1e-12)


def test_drawn_gusts_have_the_intensity_and_turn_with_the_mean_wind():
    """400 independent 30 s draws (a mean wind of 3 m/s to the east-south-east, T = L/V = 2/3 s): each component's
    sample variance is sigma^2 (to 3 %, about 3 standard errors), the lag-one autocorrelation of the longitudinal gust
    is exp(-GUST_STEP/T) (to 1e-3), the longitudinal axis is along the mean wind, and gust_at interpolates with a
    continuous slope."""
    sigma, L, wind = 0.4, 2.0, jnp.array([1.5, 2.598076211353316, 0.3])  # ||w|| = 3.015
    base = Turbulence(intensity=jnp.asarray(sigma), length_scale=jnp.asarray(L), key=jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(3), 400)
    g = jax.vmap(lambda k: draw_gusts(dataclasses.replace(base, key=k), wind, 30.0).gusts)(keys)
    e_u = np.array([1.5, 2.598076211353316, 0.0]) / 3.0
    e_v = np.cross([0.0, 0.0, 1.0], e_u)
    g = np.asarray(g)
    u, v, w = g @ e_u, g @ e_v, g[..., 2]
    for comp in (u, v, w):
        assert np.var(comp) == pytest.approx(sigma**2, rel=0.03)
    T = L / float(jnp.linalg.norm(wind))
    rho1 = np.mean(u[:, 1:] * u[:, :-1]) / np.mean(u * u)
    assert rho1 == pytest.approx(np.exp(-GUST_STEP / T), abs=1e-3)
    one = draw_gusts(base, wind, 1.0)
    np.testing.assert_allclose(np.asarray(gust_at(one, jnp.asarray(0.35))), np.asarray(one.gusts[35]), rtol=1e-12)
    mid = (-one.gusts[34] + 9 * one.gusts[35] + 9 * one.gusts[36] - one.gusts[37]) / 16  # Catmull-Rom at a = 1/2
    np.testing.assert_allclose(np.asarray(gust_at(one, jnp.asarray(0.355))), np.asarray(mid), rtol=1e-12)
    slope = jax.jacfwd(lambda t: gust_at(one, t))
    left, right = slope(jnp.asarray(0.35 - 1e-12)), slope(jnp.asarray(0.35 + 1e-12))  # no kink at a grid point
    np.testing.assert_allclose(np.asarray(left), np.asarray(right), rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(right), np.asarray(one.gusts[36] - one.gusts[34]) / (2 * GUST_STEP), rtol=1e-6
    )


def test_each_effect_switches_on_alone():
    """Lag, flapping, drag, wind and gusts each build alone; without any of them the plant is the rigid body."""
    none = load("thesis-6.1").params.plant
    assert none.propulsion is None and none.aero is None
    lag = load("thesis-6.1", ["plant.motor_time_constant=0.02"]).params.plant
    assert lag.propulsion.lag and lag.propulsion.flapping is None and lag.aero is None
    flap = load("thesis-6.1", ["plant.blade_flapping=true"]).params.plant
    assert not flap.propulsion.lag and flap.propulsion.flapping is not None and flap.aero is None
    gusts = load("thesis-6.1", ["wind.kind='turbulence'", "plant.rotor_drag=[0.01, 0.01, 0.01]"]).params.plant
    assert gusts.propulsion is None and gusts.aero.turbulence is not None
    real = load("mambo-real-6.1")
    assert real.params.model.propulsion is None and real.params.model.aero is None  # the controller does not know
    assert real.resolved["wind"] == {
        "kind": "turbulence",
        "velocity": [0.0, 0.0, 0.0],
        "intensity": 0.2,
        "length_scale": 2.0,
        "seed": 0,
    }


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["plant.motor_time_constant=-0.01"], "motor_time_constant = -0.01 must be a number >= 0"),
        (["plant.blade_flapping=1"], "blade_flapping = 1 must be true or false"),
        (["wind.intensity=0.3"], "[wind] intensity = 0.3 is given, but [wind] kind = 'none'"),
        (["wind.kind='turbulence'", "wind.intensity=-1.0"], "[wind] intensity = -1.0 must be a number >= 0"),
        (["wind.kind='turbulence'", "wind.length_scale=0.0"], "[wind] length_scale = 0.0 must be a number > 0"),
        (["wind.kind='turbulence'", "wind.seed=1.5"], "[wind] seed = 1.5 must be an integer >= 0"),
        (
            ["plant.motor_time_constant=0.004", "simulation.solver='rk4'", "simulation.dt=0.005"],
            "[simulation] dt = 0.005 s is coarser than the motor lag's time constant 0.004 s "
            "([plant] motor_time_constant): "
            'the RK4 step cannot follow it; set simulation.dt <= 0.004, fly an adaptive solver (dopri5), or add "w" to '
            "ros2's stiff_states",
        ),
        (
            ["plant.motor_time_constant=0.02", "simulation.escape_bound=2000.0"],
            "[simulation] escape_bound = 2000 would take the lagged rotor speeds (up to 2631 rad/s) for an escape",
        ),
        (["plant.motor_time_constant=inf"], "motor_time_constant = inf must be a number >= 0"),
        (
            ["plant.motor_time_constant=0.001", "sampling.rotors=true"],
            "[sampling] Ts / plant_substeps = 0.00125 s is coarser than the motor lag's time constant 0.001 s ([plant] "
            "motor_time_constant): the RK4 step cannot follow it; raise sampling.plant_substeps to at least 5",
        ),
    ],
)
def test_bad_rotor_and_turbulence_values_are_refused_by_name(overrides, message):
    with pytest.raises(ScenarioError) as err:
        load("thesis-6.1", overrides)
    assert message in str(err.value)


def test_tuning_spreads_need_their_effect():
    with pytest.raises(ScenarioError, match=r"\[tuning\] motor_time_constant = 0.2 randomises the motor lag"):
        load("tune-sf", ["tuning.motor_time_constant=0.2"]).tuning()
    with pytest.raises(ScenarioError, match=r"\[tuning\] turbulence = 0.5 randomises the gusts' intensity"):
        load("tune-sf", ["tuning.turbulence=0.5"]).tuning()
    # the least draw of the lag must be followed by the step too: tune-sf-robust's 10 ms steps and 20 ms lag allow 0.5
    load("tune-sf-robust").tuning()
    with pytest.raises(
        ScenarioError,
        match=r"0.01 s is coarser than the motor lag's time constant 0.008 s \(its least "
        r"draw under \[tuning\] motor_time_constant = 0.6\)",
    ):
        load("tune-sf-robust", ["tuning.motor_time_constant=0.6"]).tuning()


def test_gradients_pass_through_the_lag_the_flapping_and_the_gusts():
    """d(mean position error)/d k_rho on the sampled loop with every effect on (mambo-real-6.1, 2 s): finite, and
    equal to central differences (h = 1e-5) to 1e-5 relative."""
    scenario = load("mambo-real-6.1", ["simulation.duration=2.0", "simulation.output_dt=0.05"])
    run, (loop, params, x0, keys) = scenario.rollout_program(scenario.params, scenario.initial_batch())

    def J(k_rho):
        p = dataclasses.replace(params, gains=dataclasses.replace(params.gains, k_rho=k_rho))
        return jnp.mean(run(loop, p, x0, keys, keep_states=False).metrics.mean_position_error)

    grad, fd = gradient_and_central_difference(J, params.gains.k_rho)
    assert np.isfinite(grad) and grad == pytest.approx(fd, rel=1e-5)


def test_a_tuning_batch_draws_each_members_motors_and_gusts():
    from jaxquad.studies.tuning import draw_batch

    scenario = load("mambo-real-6.1", ["tuning.motor_time_constant=0.5", "tuning.turbulence=0.5"])
    batch = draw_batch(scenario, scenario.tuning(), 6, seed=1)
    tau_m = np.asarray(batch.plant.propulsion.time_constant)
    sigma = np.asarray(batch.plant.aero.turbulence.intensity)
    assert tau_m.shape == (6,) and np.all((tau_m >= 0.01) & (tau_m <= 0.03)) and np.ptp(tau_m) > 0
    assert sigma.shape == (6,) and np.all((sigma >= 0.1) & (sigma <= 0.3)) and np.ptp(sigma) > 0
    assert len({tuple(k) for k in np.asarray(batch.plant.aero.turbulence.key)}) == 6


def test_the_linearisations_take_the_gusts_as_the_rollout_flew_them_or_the_mean_wind(tmp_path):
    """`simulate --stiffness` linearises along the gusts the rollout drew; the sample-time study's one-sample
    Jacobian on the mean wind (both failed on a turbulent plant before: its gusts are drawn by the rollout)."""
    import json

    from jaxquad.analysis.sample_time import one_sample_jacobians
    from jaxquad.app.cli import main
    from jaxquad.sim.rollout import on_mean_wind, with_drawn_gusts

    gusty = ["wind.kind='turbulence'", "plant.rotor_drag=[0.01, 0.01, 0.01]", "simulation.duration=1.0"]
    out = tmp_path / "run.json"
    assert (
        main(["simulate", "thesis-6.1", "--stiffness", "--json", str(out)] + [a for g in gusty for a in ("--set", g)])
        == 0
    )
    assert len(json.loads(out.read_text())["stiffness"]) == 2
    real = load("mambo-real-6.1")
    assert with_drawn_gusts(real.params, 1.0).plant.aero.turbulence.gusts.shape == (102, 3)
    assert on_mean_wind(real.params).plant.aero.turbulence is None
    J = one_sample_jacobians(real.controller, real.sampling, real.params, real.hardware, [0.005])
    assert J.shape[0] == 1 and np.all(np.isfinite(J))
