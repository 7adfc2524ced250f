"""(5.9) and (B.1) on the reduced altitude system of Sec. 5.2, the B.1 coefficients, the k0^2 slip in (5.11), and the
stiffness of the output-feedback loop, against the independent reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad import load
from jaxquad.analysis.error_systems import (
    AltitudeErrorState,
    altitude_error_field,
    lyapunov_5_9,
    simulate_altitude_error,
)
from jaxquad.analysis.lyapunov import b1_coefficients, v_sigma, v_sigma_printed, vdot_b1
from jaxquad.analysis.stiffness import stiffness
from jaxquad.control.output_feedback import thesis_output_gains
from jaxquad.control.saturation import k_inf

TABLE_5_1 = AltitudeErrorState(
    rho_e=jnp.array([0.84, 0.0, 1.59]),
    nu_e=jnp.array([-0.10, 0.0, 0.99]),
    rho_e_hat=jnp.zeros(3),
    nu_e_hat=jnp.zeros(3),
    z=jnp.zeros(3),
)


@pytest.fixture(scope="module")
def loop():
    s = load("thesis-6.2")
    return s.params.gains, s.params.model, s.params.reference


def test_b1_coefficients(thesis_reference):
    """Table 5.2: beta = 2/3, gamma = 11/9, delta = 1/3 and alpha = 2.25 / ((5 - sqrt 17)/6) = 15.39524."""
    g = thesis_output_gains()
    got = [float(v) for v in b1_coefficients(g.k_rho, g.k_nu, g.L)]
    np.testing.assert_allclose(
        got, thesis_reference["error_systems"]["err_of_table_5_1"]["alpha_beta_gamma_delta"], rtol=1e-14
    )
    assert got[0] == pytest.approx(2.25 / ((5.0 - np.sqrt(17.0)) / 6.0), rel=1e-15)


def _random_states(n, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 5)
    return [AltitudeErrorState(*(jax.random.normal(k[j], (3,)) * (1.0 + i) for j in range(5))) for i in range(n)]


def test_b1_is_the_derivative_of_5_9_on_the_reduced_system(loop):
    gains, model, reference = loop
    field = altitude_error_field(gains, model, reference)
    kinf = k_inf(gains.kinf_factor, reference.f_min, model.m)
    for i, s in enumerate(_random_states(20)):
        t = jnp.asarray(0.37 * i)
        _, dV = jax.jvp(lambda s_: lyapunov_5_9(gains, model, reference, s_), (s,), (field(t, s),))
        B1 = vdot_b1(gains, kinf, s.rho_e, s.nu_e, s.rho_e_hat, s.nu_e_hat, s.z)
        assert float(dV) == pytest.approx(float(B1), rel=1e-10)
        assert float(B1) < 0.0  # negative definite


def test_printed_5_11_is_k0_squared_times_the_integral(loop):
    """grad V_sigma must be sigma for (B.1) to follow: true of the corrected (5.11), off by k0^2 for the printed one."""
    gains, model, reference = loop
    kinf = k_inf(gains.kinf_factor, reference.f_min, model.m)
    from jaxquad.control.saturation import sigma

    e = jnp.array([0.3, -1.2, 0.7])
    np.testing.assert_allclose(jax.grad(v_sigma)(e, gains.k0, kinf), sigma(e, gains.k0, kinf), rtol=1e-13)
    np.testing.assert_allclose(
        jax.grad(v_sigma_printed)(e, gains.k0, kinf), gains.k0**2 * sigma(e, gains.k0, kinf), rtol=1e-13
    )


def test_reduced_system_from_table_5_1_matches_the_reference(loop, thesis_reference):
    gains, model, reference = loop
    ref = thesis_reference["error_systems"]["err_of_table_5_1"]
    ts = jnp.linspace(0.0, 30.0, 6001)
    run = simulate_altitude_error(gains, model, reference, TABLE_5_1, ts)
    assert float(run.mean_rho_e_norm) == pytest.approx(ref["mean_rho_e_norm_0_30"], rel=1e-5)
    assert float(run.mean_nu_e_norm) == pytest.approx(ref["mean_nu_e_norm_0_30"], rel=1e-5)
    assert float(run.settling_time) == pytest.approx(ref["settling_time_2pct"], abs=2e-3)
    s = ref["samples"]
    for i, t in enumerate(s["t"]):
        j = int(round(t / 0.005))
        assert float(jnp.linalg.norm(run.states.rho_e[j])) == pytest.approx(s["rho_e_norm"][i], rel=1e-5, abs=1e-9)
    assert float(run.V[0]) == pytest.approx(ref["lyapunov_5_9"]["V0"], rel=1e-12)
    assert bool(jnp.all(jnp.diff(run.V) <= 1e-7 * run.V[:-1]))  # monotone, as in Fig. 5.2
    np.testing.assert_allclose(run.dV, run.B1, rtol=1e-9, atol=1e-14)


def test_stiffness_of_the_output_feedback_loop(thesis_reference):
    s = load("thesis-6.2")
    rep = stiffness(s.controller, s.params, 0.0, s.initial, s.controller_initial)
    ref = thesis_reference["stiffness_output_feedback"]["t=0"]
    np.testing.assert_allclose(rep["eigenvalues_top6"], ref["eig_top6"], rtol=1e-6)
    assert rep["forward_euler_step_bound_s"] == pytest.approx(ref["forward_euler_stable_step_bound_s"], rel=1e-6)
    assert rep["fastest_time_constant_s"] == pytest.approx(ref["fastest_time_constant_s"], rel=1e-6)
    # Each axis: lambda = (1/J_ii)(-1 +- i sqrt 2) (docs/model.md section 9.7).
    J = np.diag(np.asarray(s.params.model.J))
    np.testing.assert_allclose(sorted(-np.asarray(rep["eigenvalues_top6"])[::2, 0]), sorted(1.0 / J), rtol=1e-3)
    # RK4's region reaches further along that ray than forward Euler's disc.
    assert 2.0 * rep["forward_euler_step_bound_s"] < rep["rk4_step_bound_s"] < 4.0 * rep["forward_euler_step_bound_s"]
    # ROS2 at its default 5 ms with the omega, omega_hat columns is stable (a neutral mode: radius 1 to round-off);
    # with no column (Heun's method) it is not, 130 times past forward Euler's bound.
    assert rep["ros2_dt_s"] == 0.005 and rep["ros2_spectral_radius"] < 1.0 + 1e-8
    heun = stiffness(s.controller, s.params, 0.0, s.initial, s.controller_initial, stiff_states=())
    assert heun["ros2_spectral_radius"] > 10.0
