"""Integral action (jaxquad.control.integral): the anti-windup gate, the bound on u and the thrust, stability of the
linearised PID loop against Routh-Hurwitz, the feed-forward chain through xi, and a drone 20 % heavier than its model
hovering with and without the integral, in continuous time and in the 5 ms loop."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxquad.app.report import run_scenario
from jaxquad.app.scenario import ScenarioError, load
from jaxquad.control.base import ControlArgs
from jaxquad.control.integral import integral_rate
from jaxquad.control.saturation import pd_terms, virtual_control
from jaxquad.control.state_feedback import StateFeedback, state_feedback_gains, thesis_gain_values
from jaxquad.core import so3
from jaxquad.model.dynamics import PlantState
from jaxquad.model.params import mambo
from jaxquad.model.reference import circle, hover, make_reference
from jaxquad.model.sensors import Measurement
from jaxquad.sim.continuous import closed_loop_field
from jaxquad.sim.settings import LoopParams

from .gradients import gradient_and_central_difference

MODEL = mambo()
POINT = np.array([0.5, -0.5, -1.2])
HEAVY = 0.0756
"""The plant 20 % heavier than the controller's model (0.063 kg)."""


def pid_gains(k_int, k0=1.0, saturation="joint"):
    values = thesis_gain_values(np.diag(np.asarray(MODEL.J))) | {"k0": k0}
    return state_feedback_gains(**values, kinf_factor={"joint": 0.9, "separate": 0.45}[saturation], k_int=k_int)


def test_the_gate_integrates_at_full_rate_inwards_and_stops_at_the_limit():
    xi = jnp.array([-4.0, 4.0, 9.0])
    rho_e = jnp.array([1.0, 1.0, -2.0])
    limit = 10.0
    # entry 0 shrinks (full rate), entry 1 grows (1 - 0.16), entry 2 shrinks (full rate)
    np.testing.assert_allclose(np.asarray(integral_rate("position", xi, rho_e, limit)), [1.0, 0.84, -2.0], rtol=1e-15)
    np.testing.assert_allclose(np.asarray(integral_rate("altitude", xi, rho_e, limit)), [0.0, 0.0, -2.0], rtol=1e-15)
    at_limit = jnp.array([limit, -limit, 0.0])
    np.testing.assert_allclose(
        np.asarray(integral_rate("position", at_limit, jnp.array([3.0, -3.0, 3.0]), limit)), [0.0, 0.0, 3.0], atol=1e-15
    )
    # continuous where xi rho_e changes sign (a Lipschitz vector field): the two sides of rho_e = 0 and of xi = 0 meet
    rate = lambda xi, e: float(integral_rate("position", jnp.array([xi]), jnp.array([e]), limit)[0])  # noqa: E731
    assert abs(rate(5.0, 1e-12) - rate(5.0, -1e-12)) < 1e-11
    assert abs(rate(1e-12, 2.0) - rate(-1e-12, 2.0)) < 1e-11


def test_xi_stays_inside_the_limit_and_unwinds_at_once():
    """xi' under a constant error, integrated in closed form: |xi| -> limit, never past it; then the error reverses
    and xi falls at the full rate."""
    limit, e = 2.0, 1.0
    xi, dt = jnp.zeros(3), 1e-3
    step = jax.jit(lambda xi, e: xi + dt * integral_rate("position", xi, e * jnp.ones(3), limit))
    for _ in range(20000):
        xi = step(xi, e)
    assert 0.999 * limit < float(xi[0]) < limit
    # xi' = 1 - (xi/L)^2 has the solution xi = L tanh(t / L): after 20 s, L tanh(10) to the Euler step's error
    assert float(xi[0]) == pytest.approx(limit * np.tanh(20.0 / limit), rel=1e-6)
    before = float(xi[0])
    xi = step(xi, -e)
    assert float(xi[0]) == pytest.approx(before - dt, rel=1e-12)


vec3 = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3).map(np.array)
positive = st.floats(1e-3, 1e3)


@settings(deadline=None, max_examples=50, derandomize=True)
@given(vec3, vec3, vec3, positive, positive, positive, st.floats(0.1, 20.0))
def test_the_bound_on_u_holds_with_the_integral_term(rho_e, nu_e, integral, k_rho, k_nu, k0, kinf):
    """(4.14)/(4.15) with k_int xi inside the position term: ||u|| < k_inf (joint), < 2 k_inf (separate)."""
    gains = SimpleNamespace(k_rho=k_rho, k_nu=k_nu)
    args = (*pd_terms(gains, jnp.asarray(rho_e), jnp.asarray(nu_e), jnp.asarray(integral)), k0, kinf)
    assert np.linalg.norm(np.asarray(virtual_control("joint", *args))) <= kinf * (1 + 1e-12)
    assert np.linalg.norm(np.asarray(virtual_control("separate", *args))) <= 2 * kinf * (1 + 1e-12)


@pytest.mark.parametrize("saturation", ["joint", "separate"])
def test_the_thrust_stays_positive_with_any_integral(saturation):
    """f_r e3 + m u keeps a third entry >= 0.1 f_r for any error and any xi (up to 1e4 m s), any attitude and rate."""
    ref = make_reference(circle(), MODEL, 30.0)
    ctrl = StateFeedback(saturation=saturation, integral="position", integral_limit=1e4)
    gains = pid_gains(0.5, k0=10.0, saturation=saturation)
    terms = jax.jit(lambda y, xi: ctrl.law(ControlArgs(gains, MODEL, ref), y, xi))
    rng = np.random.default_rng(1)
    for _ in range(20):
        y = Measurement(
            t=jnp.asarray(rng.uniform(0, 30)),
            rho=jnp.asarray(100 * rng.normal(size=3)),
            nu=jnp.asarray(100 * rng.normal(size=3)),
            R=so3.exp(jnp.asarray(rng.normal(size=3))),
            omega=jnp.asarray(3.0 * rng.normal(size=3)),
        )
        t = terms(y, jnp.asarray(1e4 * rng.uniform(-1, 1, size=3)))
        assert float(t.f * t.f_d[2]) >= 0.1 * float(t.ref.f_r) - 1e-12


def _linearised_hover(k_int, k0):
    """Eigenvalues of the closed loop (plant = model, integral on the position) linearised at hover, in the
    coordinates (d rho, nu, d theta, omega, xi) with R = exp(S(d theta))."""
    ctrl = StateFeedback(integral="position")
    params = LoopParams(pid_gains(k_int, k0), MODEL, MODEL, make_reference(hover(jnp.asarray(POINT)), MODEL, 10.0))
    field = closed_loop_field(ctrl, params)

    def f(z):
        x = PlantState(rho=POINT + z[0:3], nu=z[3:6], R=so3.exp(z[6:9]), omega=z[9:12])
        dx, dxi = field(jnp.asarray(1.0), (x, z[12:15]))
        return jnp.concatenate([dx.rho, dx.nu, so3.vee(x.R.T @ dx.R), dx.omega, dxi])

    return np.linalg.eigvals(np.asarray(jax.jit(jax.jacfwd(f))(jnp.zeros(15))))


@pytest.mark.parametrize("k_int, k0", [(0.5, 1.0), (1.0, 10.0)])
def test_the_linearised_pid_loop_has_the_routh_hurwitz_poles(k_int, k0):
    """Each axis of the translational loop linearised at hover is rho_e''' + k0 k_nu rho_e'' + k0 k_rho rho_e' +
    k0 k_int rho_e = 0 (written by hand from u = -sigma(...), sigma'(0) = k0): its three roots appear three times
    among the loop's 15 eigenvalues, and every eigenvalue is in the open left half-plane (Routh: k_int < k0 k_nu
    k_rho = 1.8 k0)."""
    eig = _linearised_hover(k_int, k0)
    roots = np.roots([1.0, k0 * 1.0, k0 * 1.8, k0 * k_int])
    for r in roots:
        assert np.sum(np.abs(eig - r) < 1e-6) == 3, (r, eig)
    assert np.all(eig.real < 0), eig


def test_past_the_routh_bound_the_loop_is_unstable():
    eig = _linearised_hover(2.0, 1.0)  # k_int = 2 > k0 k_nu k_rho = 1.8
    assert np.max(eig.real) > 0
    assert np.max(np.roots([1.0, 1.0, 1.8, 2.0]).real) == pytest.approx(np.max(eig.real), abs=1e-8)


def test_the_feed_forward_sees_the_integral():
    """omega_d and omega_d' (jvp along the controller's error flow, xi' included) against central differences of R_d
    and omega_d along the closed loop's own field, at a state off the path with xi near the gate's knee."""
    ctrl = StateFeedback(integral="position", integral_limit=3.0)
    gains = pid_gains(0.8, k0=10.0)
    params = LoopParams(gains, MODEL, MODEL, make_reference(circle(), MODEL, 30.0))
    field = closed_loop_field(ctrl, params)
    x = PlantState(
        rho=jnp.array([0.3, -0.2, -0.4]),
        nu=jnp.array([0.2, -0.1, 0.3]),
        R=so3.exp(jnp.array([0.1, -0.05, 0.2])),
        omega=jnp.array([0.3, -0.2, 0.1]),
    )
    xi, t = jnp.array([1.5, -2.0, 0.7]), jnp.asarray(2.0)
    dx, dxi = field(t, (x, xi))

    def along(h):
        moved = PlantState(
            rho=x.rho + h * dx.rho, nu=x.nu + h * dx.nu, R=x.R @ so3.exp(h * x.omega), omega=x.omega + h * dx.omega
        )
        y = Measurement(t=t + h, rho=moved.rho, nu=moved.nu, R=moved.R, omega=moved.omega)
        return ctrl.law(ControlArgs(gains, MODEL, params.reference), y, xi + h * dxi)

    here, h = along(0.0), 1e-5
    R_d_dot = (along(h).R_d - along(-h).R_d) / (2 * h)
    np.testing.assert_allclose(
        np.asarray(so3.vee(here.R_d.T @ R_d_dot)), np.asarray(here.omega_d), rtol=1e-7, atol=1e-9
    )
    omega_d_dot = (along(h).omega_d - along(-h).omega_d) / (2 * h)
    np.testing.assert_allclose(np.asarray(omega_d_dot), np.asarray(here.omega_d_dot), rtol=1e-6, atol=1e-8)
    assert float(jnp.linalg.norm(dxi)) > 0.1  # the integral moves here, so the check covers xi'


HOVER = [
    "trajectory.kind='hover'",
    f"trajectory.position={POINT.tolist()}",
    f"initial.rho={POINT.tolist()}",
    f"plant.mass={HEAVY}",
    "simulation.duration=40.0",
    "simulation.output_dt=0.05",
]
PID = ["controller.integral='position'", "gains.k_int=0.5"]


def pd_steady_error(m_model=0.063, m_plant=HEAVY, g=9.81, k_rho=1.8, k0=1.0, kinf_factor=0.9):
    """The hover equilibrium of the saturated PD law by hand: the model's thrust m (g + s) must carry the plant,
    s = g (m_plant - m_model) / m_model = |sigma(k_rho rho_e)|, with k_inf = 0.9 f_min / m = 0.9 g in hover; (4.13)
    inverted: k0 k_rho |rho_e| = s k_inf / sqrt(k_inf^2 - s^2)."""
    s = g * (m_plant - m_model) / m_model
    kinf = kinf_factor * g
    return s * kinf / np.sqrt(kinf**2 - s**2) / (k0 * k_rho)


@pytest.mark.parametrize(
    "preset, extra", [("thesis-6.1", ["simulation.solver='rk4'"]), ("mambo-6.1", ["sampling.sensors='ideal'"])]
)
def test_a_heavier_drone_sags_under_pd_and_holds_with_the_integral(preset, extra):
    """Hover at (0.5, -0.5, -1.2) with the plant 20 % heavier than the model, 40 s, in continuous time (RK4) and in
    the 5 ms loop (ideal sensors, rotors): the PD law settles 1.118 m low, the equilibrium worked out by hand; with
    integral = 'position' the final error is below 1 mm."""
    pd = run_scenario(load(preset, HOVER + extra)).rollout
    assert pd_steady_error() == pytest.approx(1.1179530, rel=1e-6)
    final = np.asarray(pd.x.rho[0, -1]) - POINT
    np.testing.assert_allclose(final, [0.0, 0.0, pd_steady_error()], rtol=1e-6, atol=1e-9)  # NED: z down, sagging
    pid = run_scenario(load(preset, HOVER + extra + PID)).rollout
    final = np.asarray(pid.x.rho[0, -1]) - POINT
    assert np.linalg.norm(final) < 1e-3, final
    xi = np.asarray(pid.controller_state[0, -1])
    # at rest the integral carries what the PD term carried: sigma(k_int xi) = sigma(k_rho rho_e) of the PD law
    assert 0.5 * abs(xi[2]) == pytest.approx(1.8 * pd_steady_error(), rel=1e-3)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (
            ["controller.integral='pid'"],
            r"integral = 'pid' is unknown; choose one of \('none', 'altitude', 'position'\)",
        ),
        (["controller.integral='position'"], r"integral = 'position' needs the integral gain: add \[gains\] k_int"),
        (["gains.k_int=0.5"], r"\[gains\] k_int = 0.5 is given, but \[controller\] integral = 'none'"),
        (["controller.integral_limit=2.0"], r"\[controller\] integral_limit = 2.0 is given, but"),
        (
            ["controller.integral='altitude'", "gains.k_int=0.5", "controller.integral_limit=0.0"],
            r"integral_limit = 0.0 must be a positive number of metre-seconds",
        ),
        (["controller.integral='altitude'", "gains.k_int=-0.5"], r"gain k_int must be positive and finite, got -0.5"),
        (["controller.integral='position'", "gains.k_int=0.5", "tuning.tune=['k_int', 'L1']"], r"unknown gain 'L1'"),
        (["tuning.tune=['k_int']"], r"gain 'k_int' needs integral action: set \[controller\] integral"),
    ],
)
def test_bad_integral_settings_are_named(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        s = load("thesis-6.1", overrides)
        s.tuning()


def test_the_reduced_altitude_loop_refuses_integral_action():
    with pytest.raises(ScenarioError, match="the reduced error system of loop = 'altitude' .* has no integral"):
        load("thesis-5.2", ["controller.integral='position'", "gains.k_int=0.5"])


def _output_feedback_hover(extra):
    """The output-feedback loop (thesis-6.2's gains) hovering at POINT with the heavier plant, as a map of
    (d rho, nu, d theta, omega, rho_e_hat, nu_e_hat, z, d theta_hat, omega_hat[, xi]) -> (its Jacobian, its rate),
    jit-compiled, and the state's length."""
    from jaxquad.control.output_feedback import EstimatorState

    sc = load("thesis-6.2", HOVER + extra)
    field = closed_loop_field(sc.controller, sc.params)
    n = 27 if sc.controller.integral == "none" else 30

    def f(z):
        x = PlantState(rho=POINT + z[0:3], nu=z[3:6], R=so3.exp(z[6:9]), omega=z[9:12])
        c = EstimatorState(
            rho_e_hat=z[12:15],
            nu_e_hat=z[15:18],
            z=z[18:21],
            R_hat=so3.exp(z[21:24]),
            omega_hat=z[24:27],
            xi=z[27:30] if n == 30 else None,
        )
        dx, dc = field(jnp.asarray(1.0), (x, c))
        rates = [
            dx.rho,
            dx.nu,
            so3.vee(x.R.T @ dx.R),
            dx.omega,
            dc.rho_e_hat,
            dc.nu_e_hat,
            dc.z,
            so3.vee(c.R_hat.T @ dc.R_hat),
            dc.omega_hat,
        ]
        rate = jnp.concatenate(rates + ([dc.xi] if n == 30 else []))
        return rate, rate

    return jax.jit(jax.jacfwd(f, has_aux=True)), n


def of_pd_steady_error(s=9.81 * (HEAVY - 0.063) / 0.063, k_rho=0.5, k_nu=1.0, k0=10.0, L1=1.0, L2=1.0):
    """The hover equilibrium of the output-feedback PD law by hand. At rest the observer (5.5) fed with u believes
    the drone accelerates by u: nu_e_hat' = u + L2 z = 0 gives |z| = s / L2, rho_e_hat' = nu_e_hat + L1 z = 0 gives
    nu_e_hat = -L1 z, z' = 0 gives rho_e = rho_e_hat + z; and |sigma(e)| = s with e = k_rho rho_e_hat + k_nu
    nu_e_hat. So k_rho |rho_e_hat| = |e| + k_nu L1 s / L2, with k0 |e| = s k_inf / sqrt(k_inf^2 - s^2)."""
    kinf = 0.9 * 9.81
    e = s * kinf / np.sqrt(kinf**2 - s**2) / k0
    return (e + k_nu * L1 * s / L2) / k_rho + s / L2


def test_output_feedback_hover_equilibria_with_and_without_the_integral():
    """Newton on the whole output-feedback loop (plant, translational and attitude observers, xi) with the heavier
    plant: the PD law rests 6.288 m low, the equilibrium worked out by hand (the u-driven observer's bias makes it
    5.6 times the state-feedback sag); with integral = 'position' (k_int = 0.5) the equilibrium has rho_e = 0 and
    xi carrying the PD term's k_rho rho_e. Both are stable: every eigenvalue of the linearisation is in the open left
    half-plane."""
    for extra in ([], PID):
        linearised, n = _output_feedback_hover(extra)
        z = np.zeros(n)
        for _ in range(20):
            A, rate = linearised(z)
            z = z - np.linalg.solve(np.asarray(A), np.asarray(rate))
        A, rate = linearised(z)
        assert np.max(np.abs(np.asarray(rate))) < 1e-12
        if not extra:
            assert of_pd_steady_error() == pytest.approx(6.2884632, rel=1e-7)
            np.testing.assert_allclose(z[0:3], [0.0, 0.0, of_pd_steady_error()], rtol=1e-10, atol=1e-12)
        else:
            np.testing.assert_allclose(z[0:3], 0.0, atol=1e-12)
            np.testing.assert_allclose(0.5 * z[27:30], [0.0, 0.0, -0.5 * of_pd_steady_error()], rtol=1e-10, atol=1e-12)
        assert np.max(np.linalg.eigvals(np.asarray(A)).real) < -0.1


def test_output_feedback_with_the_integral_holds_a_heavier_drone():
    """Flown (ROS2, 40 s from the hover point): the PID output-feedback loop ends within 1 cm of the hover point
    (its slowest pole at the equilibrium is about -0.10/s), where the PD law rests 6.29 m low."""
    pid = run_scenario(load("thesis-6.2", HOVER + PID)).rollout
    assert not bool(pid.metrics.diverged[0])
    assert np.linalg.norm(np.asarray(pid.x.rho[0, -1]) - POINT) < 1e-2


def test_k_int_is_tunable_only_with_integral_action():
    pid = load("thesis-6.1-pid")
    assert pid.tuning().tuned[-1] == "k_int" and "k_int" not in load("thesis-6.1").tuning().tuned
    assert pid.resolved["controller"] == {**pid.resolved["controller"], "integral": "position", "integral_limit": 10.0}
    assert float(pid.params.gains.k_int) == 0.5 and load("thesis-6.1").params.gains.k_int is None


def test_a_sweep_over_k_int_needs_integral_action():
    spec = load("thesis-6.1-pid", ["sweep.gains.k_int=[0.2, 0.5]"]).sweep()
    assert spec.names == ("k_int",)
    with pytest.raises(ScenarioError, match=r"unknown gain 'k_int' in \[sweep.gains\] .*needs \[controller\] integral"):
        load("thesis-6.1", ["sweep.gains.k_int=[0.2, 0.5]"]).sweep()


def test_k_int_is_tuned_through_the_gain_map_and_its_gradient_matches_central_differences():
    """The gain map moves k_int like any positive gain (k_int0 exp(theta)) and the tune JSON's table lists it; the
    derivative of the mean position error in k_int through the whole rollout (the heavier plant, 2 s, RK4) matches
    central differences."""
    import equinox as eqx

    from jaxquad.sim.batch import simulate
    from jaxquad.studies.tuning import GainMap, gain_table

    sc = load(
        "thesis-6.1-pid",
        [
            "simulation.solver='rk4'",
            "simulation.dt=0.02",
            "simulation.duration=2.0",
            "simulation.output_dt=0.04",
            f"plant.mass={HEAVY}",
        ],
    )
    gains = GainMap(initial=sc.params.gains, tuned=sc.tuning({"tune": ["k_int"]}).tuned)({"k_int": jnp.log(3.0)})
    assert float(gains.k_int) == pytest.approx(1.5, rel=1e-15) and gain_table(gains)["k_int"] == pytest.approx(1.5)

    def error(k_int):
        params = eqx.tree_at(lambda p: p.gains.k_int, sc.params, k_int)
        return simulate(sc.controller, sc.simulation, params, sc.initial).metrics.mean_position_error

    grad, fd = gradient_and_central_difference(error, jnp.asarray(0.5))
    assert grad == pytest.approx(fd, rel=1e-6)
    assert abs(grad) > 1e-4  # k_int matters over these 2 s
