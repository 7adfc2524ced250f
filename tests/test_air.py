"""Air on the plant (jaxquad.model.aerodynamics): the drag force against its formula, the accelerometer sees it,
still air leaves the plant as it was, a downdraft sinks the PD law by the depth worked out by hand, and the PID law
holds the hover point in a side wind."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.app.report import run_scenario
from jaxquad.app.scenario import ScenarioError, load
from jaxquad.core import so3
from jaxquad.model.aerodynamics import Aerodynamics, aerodynamic_force, air_velocity
from jaxquad.model.dynamics import PlantState, plant_vector_field
from jaxquad.model.params import mambo
from jaxquad.model.sensors import specific_force

from .gradients import gradient_and_central_difference

POINT = [0.5, -0.5, -1.2]
D = 0.0154
"""An isotropic rotor drag [N s/m] (the Mambo-like value of docs/model.md)."""
WIND = [3.0, 0.0, 0.0]
AIR = ["wind.kind='constant'", f"wind.velocity={WIND}", f"plant.rotor_drag={[D, D, D]}"]


def test_the_drag_force_is_the_lumped_rotor_drag_plus_the_quadratic_body_drag():
    aero = Aerodynamics(
        rotor_drag=jnp.array([0.01, 0.02, 0.03]),
        body_drag=jnp.array([0.004, 0.005, 0.006]),
        wind=jnp.array([2.0, -1.0, 0.5]),
    )
    nu, R = jnp.array([0.3, 0.4, -0.2]), so3.exp(jnp.array([0.2, -0.1, 0.4]))
    v = np.asarray(nu) - np.asarray(R).T @ np.array([2.0, -1.0, 0.5])
    want = -np.array([0.01, 0.02, 0.03]) * v - np.linalg.norm(v) * np.array([0.004, 0.005, 0.006]) * v
    np.testing.assert_allclose(np.asarray(aerodynamic_force(aero, air_velocity(aero, nu, R, None))), want, rtol=1e-14)
    # nu' gains F / m, and the accelerometer (specific force, (3.20)) reads it
    model = mambo()
    x = PlantState(rho=jnp.zeros(3), nu=nu, R=R, omega=jnp.array([0.1, 0.2, -0.3]))
    f, tau = jnp.asarray(0.6), jnp.array([1e-4, -2e-4, 3e-5])
    windy = dataclasses.replace(model, aero=aero)
    dnu = np.asarray(plant_vector_field(windy, x, f, tau).nu - plant_vector_field(model, x, f, tau).nu)
    np.testing.assert_allclose(dnu, want / 0.063, rtol=1e-13)
    np.testing.assert_allclose(
        np.asarray(specific_force(windy, x, f, tau) - specific_force(model, x, f, tau)), want / 0.063, rtol=1e-13
    )


def test_still_air_has_a_finite_derivative():
    """Hovering in still air v_air = 0, where ||v_air|| has no derivative: the body drag's is taken as 0, not NaN."""
    aero = Aerodynamics(rotor_drag=jnp.full(3, 0.01), body_drag=jnp.full(3, 0.005), wind=jnp.zeros(3))
    jac = jax.jacfwd(lambda nu: aerodynamic_force(aero, air_velocity(aero, nu, jnp.eye(3), None)))(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(jac), -0.01 * np.eye(3), rtol=1e-15)
    g = jax.grad(lambda c: jnp.sum(aerodynamic_force(dataclasses.replace(aero, body_drag=c), jnp.zeros(3))))(
        jnp.full(3, 0.005)
    )
    assert np.all(np.isfinite(np.asarray(g)))


def test_still_air_leaves_the_plant_a_rigid_body():
    assert load("thesis-6.1").params.plant.aero is None
    assert load("thesis-6.1", ["plant.rotor_drag=[0.0, 0.0, 0.0]"]).params.plant.aero is None
    windy = load("thesis-6.1", AIR)
    assert windy.params.plant.aero is not None and windy.params.model.aero is None  # the controller does not know


def sag_in_a_downdraft(d=D, wind=3.0, m=0.063, g=9.81, k_rho=1.8, k0=1.0):
    """The PD law's rest point in a constant downdraft by hand. At rest the drone's air speed is -R^T w and the
    isotropic rotor drag pushes it down with d w whatever its tilt; the thrust f R e3 = f_r e3 + m u must carry it:
    m |u| = d |w| = m s, and (4.13) with k_inf = 0.9 g in hover gives k0 k_rho |rho_e| = s k_inf / sqrt(k_inf^2 - s^2).
    The thrust stays vertical, so the desired attitude does not move and the feed-forward stays zero."""
    s, kinf = d * wind / m, 0.9 * g
    return s * kinf / np.sqrt(kinf**2 - s**2) / (k0 * k_rho)


HOVER = [
    "trajectory.kind='hover'",
    f"trajectory.position={POINT}",
    f"initial.rho={POINT}",
    "simulation.duration=40.0",
    "simulation.output_dt=0.05",
]
DOWNDRAFT = ["wind.kind='constant'", "wind.velocity=[0.0, 0.0, 3.0]", f"plant.rotor_drag={[D, D, D]}"]


def test_a_downdraft_sinks_the_pd_law_by_the_hand_value():
    """Hover at (0.5, -0.5, -1.2) in a 3 m/s downdraft with isotropic rotor drag, 40 s, RK4: the PD law rests
    0.4088 m low (the hand value)."""
    pd = run_scenario(load("thesis-6.1", HOVER + DOWNDRAFT + ["simulation.solver='rk4'"])).rollout
    assert sag_in_a_downdraft() == pytest.approx(0.40882005, rel=1e-7)
    np.testing.assert_allclose(
        np.asarray(pd.x.rho[0, -1]) - POINT, [0.0, 0.0, sag_in_a_downdraft()], rtol=1e-6, atol=1e-9
    )


def test_the_integral_holds_the_hover_point_in_a_side_wind():
    """The same drag in a 3 m/s north wind: the drone must lean into it, and the controller's feed-forward, built on
    its drag-free model, reads the leaning drone as accelerating (the PD law rests 0.5006 m downwind, docs/model.md,
    Air). With integral = 'position', k_int = 0.5, the final error is below 1 mm in continuous time (RK4) and in the
    5 ms loop (ideal sensors, rotors)."""
    pid = ["controller.integral='position'", "gains.k_int=0.5"]
    for preset, extra in (("thesis-6.1", ["simulation.solver='rk4'"]), ("mambo-6.1", ["sampling.sensors='ideal'"])):
        r = run_scenario(load(preset, HOVER + AIR + pid + extra)).rollout
        assert np.linalg.norm(np.asarray(r.x.rho[0, -1]) - POINT) < 1e-3, preset


@pytest.mark.parametrize(
    "overrides, match",
    [
        (
            ["wind.kind='gusty'"],
            r"\[wind\] kind = 'gusty' is unknown; choose one of \('none', 'constant', 'turbulence'\)",
        ),
        (
            ["wind.velocity=[1.0, 0.0, 0.0]"],
            r"\[wind\] velocity = \[1.0, 0.0, 0.0\] is given, but \[wind\] kind = 'none'",
        ),
        (
            ["wind.kind='constant'", "wind.velocity=[1.0, 0.0]"],
            r"\[wind\] velocity must have shape \(3,\), got \(2,\) \(\[1.0, 0.0\]\)",
        ),
        (["plant.rotor_drag=[0.01, -0.01, 0.01]"], r"\[plant\] rotor_drag = \[0.01, -0.01, 0.01\] must be >= 0"),
        (["plant.body_drag=0.01"], r"\[plant\] body_drag must have shape \(3,\), got \(\) \(0.01\)"),
        (["model.rotor_drag=[0.01, 0.01, 0.01]"], r"unknown key\(s\) \['rotor_drag'\] in \[model\]"),
        (["wind.speed=3.0"], r"unknown key\(s\) \['speed'\] in \[wind\]"),
    ],
)
def test_bad_air_is_named(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        load("thesis-6.1", overrides)


def test_tuning_draws_each_member_its_own_drag_and_wind():
    """[tuning] drag and wind: each member's drags scaled by one factor in [1 - drag, 1 + drag], its wind the
    scenario's plus a horizontal wind inside the disc, the same draws from the same seed, other draws from another."""
    from jaxquad.studies.tuning import draw_batch

    sc = load(
        "tune-sf",
        [
            "plant.rotor_drag=[0.0154, 0.0154, 0.0113]",
            "plant.body_drag=[0.001, 0.002, 0.003]",
            "wind.kind='constant'",
            "wind.velocity=[1.0, 0.0, 0.5]",
        ],
    )
    cfg = sc.tuning({"drag": 0.5, "wind": 2.0, "mass": 0.1})
    air = draw_batch(sc, cfg, 512, 3).plant.aero
    factor = np.asarray(air.rotor_drag) / np.array([0.0154, 0.0154, 0.0113])
    np.testing.assert_allclose(factor, factor[:, :1] * np.ones(3), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(air.body_drag) / np.array([0.001, 0.002, 0.003]), factor, rtol=1e-14)
    assert 0.5 <= factor.min() < 0.55 and 1.45 < factor.max() <= 1.5
    gust = np.asarray(air.wind) - np.array([1.0, 0.0, 0.5])
    assert np.all(gust[:, 2] == 0.0) and np.linalg.norm(gust, axis=1).max() <= 2.0
    assert np.mean(np.linalg.norm(gust, axis=1) < 2.0 / np.sqrt(2)) == pytest.approx(0.5, abs=0.07)  # uniform area
    again = draw_batch(sc, cfg, 512, 3).plant.aero
    assert np.array_equal(np.asarray(again.wind), np.asarray(air.wind))
    assert not np.allclose(np.asarray(draw_batch(sc, cfg, 512, 4).plant.aero.wind), np.asarray(air.wind))
    with pytest.raises(
        ScenarioError, match=r"\[tuning\] wind = 2.0 randomises the plant's air, .* give \[plant\] rotor_drag"
    ):
        load("tune-sf").tuning({"wind": 2.0})


def test_the_gradient_through_drag_matches_central_differences():
    """d(mean position error)/d k_rho through 2 s of flight with rotor and body drag, from rest in still air (where
    the body drag's ||v_air|| starts at 0), RK4: finite, and equal to central differences."""
    from jaxquad.sim.batch import simulate

    sc = load(
        "thesis-6.1",
        [
            "simulation.solver='rk4'",
            "simulation.dt=0.02",
            "simulation.duration=2.0",
            "simulation.output_dt=0.04",
            f"plant.rotor_drag={[D, D, D]}",
            "plant.body_drag=[0.002, 0.002, 0.004]",
        ],
    )

    def error(k_rho):
        params = sc.params.with_gains(dataclasses.replace(sc.params.gains, k_rho=k_rho))
        return simulate(sc.controller, sc.simulation, params, sc.initial).metrics.mean_position_error

    grad, fd = gradient_and_central_difference(error, jnp.asarray(1.8))
    assert np.isfinite(grad) and abs(grad) > 1e-4
    assert grad == pytest.approx(fd, rel=1e-6)
