"""The state-feedback law: Table 4.1, the thesis' t = 0 values, the saturation bound, hover, and (4.27)/(4.29)."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from jaxquad.control.base import ControlArgs
from jaxquad.control.saturation import pd_terms, virtual_control
from jaxquad.control.state_feedback import StateFeedback, thesis_gains
from jaxquad.core import so3
from jaxquad.model.dynamics import PlantState
from jaxquad.model.params import mambo
from jaxquad.model.reference import circle, hover, make_reference
from jaxquad.model.sensors import Measurement
from jaxquad.sim.batch import simulate
from jaxquad.sim.continuous import closed_loop_field
from jaxquad.sim.settings import LoopParams, Simulation

MODEL = mambo()
AT_REST = Measurement(t=jnp.zeros(()), rho=jnp.zeros(3), nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))


def test_table_4_1_with_z_flipped():
    """Table 4.1 is reproduced by the z_sign = +1 member of the circle family (docs/model.md section 9.2)."""
    ref = make_reference(circle(z_sign=1.0), MODEL, 30.0)
    t = StateFeedback().law(ControlArgs(thesis_gains(), MODEL, ref), AT_REST)
    np.testing.assert_allclose(np.asarray(t.rho_e), [0.8427, 0.0, 1.5937], atol=5e-5)
    np.testing.assert_allclose(np.asarray(t.nu_e), [-0.1014, 1.0000, 0.9948], atol=5e-5)
    # As printed to two decimals; the printed nu_e,y = 0 is a misprint (any y_r = sin t gives nu_e,y = 1).
    np.testing.assert_allclose(np.asarray(t.rho_e), [0.84, 0.0, 1.59], atol=5e-3)
    np.testing.assert_allclose(np.asarray(t.nu_e)[[0, 2]], [-0.10, 0.99], atol=5e-3)


@pytest.mark.parametrize("conv,z_sign", [("convention_thesis_3_8", -1.0), ("convention_table_4_1", 1.0)])
@pytest.mark.parametrize("k0", [10, 1])
def test_initial_values_match_reference(thesis_reference, conv, z_sign, k0):
    c = thesis_reference["initial_errors"][conv][f"state_feedback_k0_{k0}"]
    ref = make_reference(circle(z_sign=z_sign), MODEL, 30.0)
    t = StateFeedback().law(ControlArgs(thesis_gains(k0=float(k0)), MODEL, ref), AT_REST)
    for key, mine in [
        ("u0", t.u),
        ("f0", t.f),
        ("f_d0", t.f_d),
        ("R_d0", t.R_d),
        ("omega_d0", t.omega_d),
        ("R_e0", t.R_e),
        ("omega_e0", t.omega_e),
        ("tau0", t.tau),
    ]:
        np.testing.assert_allclose(np.asarray(mine), c[key], rtol=1e-12, atol=1e-15, err_msg=key)
    np.testing.assert_allclose(float(so3.rotation_angle(t.R_e)), c["angle_R_e0"], rtol=1e-12)


vec3 = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3).map(np.array)
positive = st.floats(1e-3, 1e3)


@settings(deadline=None, max_examples=50, derandomize=True)
@given(vec3, vec3, positive, positive, positive, st.floats(0.1, 20.0))
def test_virtual_control_is_bounded_by_k_inf(rho_e, nu_e, k_rho, k_nu, k0, kinf):
    pd = (k_rho * jnp.asarray(rho_e), k_nu * jnp.asarray(nu_e), k0, kinf)
    u = np.asarray(virtual_control("joint", *pd))
    assert np.linalg.norm(u) <= kinf * (1 + 1e-12)
    u = np.asarray(virtual_control("separate", *pd))
    assert np.linalg.norm(u) <= 2 * kinf * (1 + 1e-12)  # (4.15): two terms of k_inf,sep each


def test_joint_and_separate_saturation_are_4_11_and_4_12():
    """Each form against (4.13) written out in numpy, at random errors; far out along one direction the joint form
    tends to k_inf, the separate one to 2 k_inf (a bound alone cannot tell them apart)."""
    rng = np.random.default_rng(5)
    k_rho, k_nu, k0, kinf = 1.8, 1.0, 10.0, 4.0
    sig = lambda e: k0 * kinf * e / np.sqrt(kinf**2 + k0**2 * e @ e)  # noqa: E731
    for _ in range(10):
        rho_e, nu_e = rng.normal(size=3), rng.normal(size=3)
        args = (*pd_terms(SimpleNamespace(k_rho=k_rho, k_nu=k_nu), jnp.asarray(rho_e), jnp.asarray(nu_e)), k0, kinf)
        np.testing.assert_allclose(
            np.asarray(virtual_control("joint", *args)), -sig(k_rho * rho_e + k_nu * nu_e), rtol=1e-14
        )
        np.testing.assert_allclose(
            np.asarray(virtual_control("separate", *args)), -sig(k_rho * rho_e) - sig(k_nu * nu_e), rtol=1e-14
        )
    far = jnp.array([1e6, 0.0, 0.0])
    pd = (k_rho * far, k_nu * far, k0, kinf)
    assert np.linalg.norm(virtual_control("joint", *pd)) == pytest.approx(kinf, rel=1e-9)
    assert np.linalg.norm(virtual_control("separate", *pd)) == pytest.approx(2 * kinf, rel=1e-9)


@pytest.mark.parametrize("saturation", ["joint", "separate"])
def test_thrust_stays_positive_under_saturation(saturation):
    """With k_inf = 0.9 f_min / m (joint, (4.14)) or 0.45 f_min / m per term (separate, (4.15)), f_r e3 + m u keeps a
    third entry >= 0.1 f_r for any error, at any attitude and rate."""
    ref = make_reference(circle(), MODEL, 30.0)
    ctrl = StateFeedback(saturation=saturation)
    gains = thesis_gains(saturation=saturation)
    rng = np.random.default_rng(0)
    for _ in range(20):
        y = Measurement(
            t=jnp.asarray(rng.uniform(0, 30)),
            rho=jnp.asarray(100 * rng.normal(size=3)),
            nu=jnp.asarray(100 * rng.normal(size=3)),
            R=so3.exp(jnp.asarray(rng.normal(size=3))),
            omega=jnp.asarray(3.0 * rng.normal(size=3)),
        )
        t = ctrl.law(ControlArgs(gains, MODEL, ref), y)
        assert float(t.f * t.f_d[2]) >= 0.1 * float(t.ref.f_r) - 1e-12


def test_hover_is_a_fixed_point():
    point = jnp.array([0.5, -0.3, -1.2])
    ref = make_reference(hover(point), MODEL, 5.0)
    y = Measurement(t=jnp.asarray(0.7), rho=point, nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    t = StateFeedback().law(ControlArgs(thesis_gains(), MODEL, ref), y)
    np.testing.assert_allclose(float(t.f), 0.063 * 9.81, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(t.tau), 0.0, atol=1e-20)
    x0 = PlantState(rho=point, nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    r = simulate(
        StateFeedback(),
        Simulation(duration=5.0, output_dt=0.05, solver="rk4", dt=0.01),
        LoopParams(thesis_gains(), MODEL, MODEL, ref),
        x0,
    )
    assert float(jnp.max(r.series.position_error)) < 1e-14
    assert float(jnp.max(r.series.error_measure)) < 1e-14


def test_attitude_error_follows_4_27_and_4_29():
    """Integrating (4.27)/(4.29) alone (scipy, RK45) from the rollout's R_e(0), omega_e(0) gives its R_e(t),
    omega_e(t)."""
    gains = thesis_gains(k0=1.0)
    ref = make_reference(circle(), MODEL, 30.0)
    ctrl = StateFeedback()
    x0 = PlantState(rho=jnp.zeros(3), nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    sim = Simulation(duration=3.0, output_dt=0.01, rtol=1e-10, atol=1e-12)
    r = simulate(ctrl, sim, LoopParams(gains, MODEL, MODEL, ref), x0)
    args = ControlArgs(gains, MODEL, ref)
    terms = jax.vmap(lambda t, x: ctrl.law(args, Measurement(t, x.rho, x.nu, x.R, x.omega)))(r.ts, r.x)
    R_e, w_e = np.asarray(terms.R_e), np.asarray(terms.omega_e)
    J, k, K_w, K_R = (np.asarray(a) for a in (MODEL.J, gains.k, gains.K_omega, gains.K_R))

    def rhs(_, s):
        Re, w = s[:9].reshape(3, 3), s[9:]
        S = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        restoring = sum(k[i] * np.cross(np.eye(3)[i], Re[i]) for i in range(3))
        return np.concatenate([(Re @ S).ravel(), np.linalg.solve(J, -K_w * w + K_R * restoring)])

    sol = solve_ivp(
        rhs, (0, 3.0), np.concatenate([R_e[0].ravel(), w_e[0]]), t_eval=np.asarray(r.ts), rtol=1e-11, atol=1e-13
    )
    np.testing.assert_allclose(sol.y[:9].T.reshape(-1, 3, 3), R_e, atol=1e-8)
    np.testing.assert_allclose(sol.y[9:].T, w_e, atol=1e-8)
    assert float(r.series.angle_R_e[-1]) < 1e-4 * float(r.series.angle_R_e[0])  # and it converges


def test_torque_makes_J_omega_e_dot_equal_4_29():
    """Central differences of omega_e along the closed-loop vector field equal J^-1 (4.29)."""
    gains = thesis_gains(k0=10.0)
    ref = make_reference(circle(), MODEL, 30.0)
    ctrl = StateFeedback()
    field = closed_loop_field(ctrl, LoopParams(gains, MODEL, MODEL, ref))
    rng = np.random.default_rng(3)
    for _ in range(5):
        t = rng.uniform(0, 10)
        x = PlantState(
            rho=jnp.asarray(rng.normal(size=3)),
            nu=jnp.asarray(rng.normal(size=3)),
            R=so3.exp(jnp.asarray(0.3 * rng.normal(size=3))),
            omega=jnp.asarray(0.3 * rng.normal(size=3)),
        )
        c = jnp.zeros((0,))
        dx, _ = field(t, (x, c))

        def omega_e(h, t=t, x=x, dx=dx):
            y = Measurement(
                jnp.asarray(t + h), x.rho + h * dx.rho, x.nu + h * dx.nu, x.R + h * dx.R, x.omega + h * dx.omega
            )
            return ctrl.law(ControlArgs(gains, MODEL, ref), y).omega_e

        h = 1e-5
        fd = (np.asarray(omega_e(h)) - np.asarray(omega_e(-h))) / (2 * h)
        terms = ctrl.law(ControlArgs(gains, MODEL, ref), Measurement(jnp.asarray(t), x.rho, x.nu, x.R, x.omega))
        restoring = sum(float(gains.k[i]) * np.cross(np.eye(3)[i], np.asarray(terms.R_e)[i]) for i in range(3))
        rhs = np.linalg.solve(
            np.asarray(MODEL.J), -np.asarray(gains.K_omega * terms.omega_e) + np.asarray(gains.K_R) * restoring
        )
        np.testing.assert_allclose(fd, rhs, rtol=1e-6, atol=1e-6)
