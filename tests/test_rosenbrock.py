"""ROS2 (jaxquad.sim.integrators): its pivoted inverse, its order for any Jacobian (the W-property), its L-stability,
and the stiff thesis-6.2 loop at the default 5 ms step against the independent reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxquad import load, simulate
from jaxquad.analysis.stiffness import ros2_amplification
from jaxquad.model.dynamics import PlantState
from jaxquad.sim.batch import simulate_batch
from jaxquad.sim.integrators import GAMMA, StageMap, inverse, ros2_step, ros2_stepper, stage_map, stiff_indices


def test_inverse_matches_numpy_and_its_derivative_matches_finite_differences():
    W = jax.random.normal(jax.random.key(0), (6, 7, 7))
    W = W.at[0, 0, 0].set(0.0)  # needs a row exchange
    np.testing.assert_allclose(jax.vmap(inverse)(W), np.linalg.inv(np.asarray(W)), rtol=1e-10, atol=1e-10)
    loss = lambda w: jnp.sum(jnp.sin(inverse(w)))  # noqa: E731
    g = jax.grad(loss)(W[1])
    e = jnp.zeros((7, 7)).at[2, 5].set(1.0)
    fd = (loss(W[1] + 1e-6 * e) - loss(W[1] - 1e-6 * e)) / 2e-6
    assert float(g[2, 5]) == pytest.approx(float(fd), rel=1e-7)


def test_gamma_makes_the_method_l_stable():
    """The stability function R(z) = 1 + z d (2 - d + z d / 2), d = 1 / (1 - gamma z), tends to 0 as z -> -inf for
    both roots of 2 gamma^2 - 4 gamma + 1 = 0; only the larger, 1 + 1/sqrt(2), keeps R in (0, 1] on the whole
    negative axis (the other root's R dips to -0.21: stiff modes would flip sign at every step)."""
    assert GAMMA == pytest.approx(1.0 + 1.0 / np.sqrt(2.0), rel=1e-15)
    assert 2 * GAMMA**2 - 4 * GAMMA + 1 == pytest.approx(0.0, abs=1e-14)
    z = -np.logspace(-3, 8, 2001)
    d = 1 / (1 - GAMMA * z)
    R = 1 + z * d * (2 - d + z * d / 2)
    assert abs(R[-1]) < 1e-7 and np.all((R > 0) & (R <= 1))


A_LIN = np.array([[-1.0, 2.0, 0.0], [-2.0, -1.0, 0.5], [0.0, 0.3, -0.4]])


def _solve_linear(h, stiff):
    """y' = A y + (sin t, cos 2t, 1) over [0, 1] with steps h; returns y(1)."""

    def field(t, y):
        return {
            "a": A_LIN[:2] @ jnp.concatenate([y["a"], y["b"]]) + jnp.stack([jnp.sin(t), jnp.cos(2 * t)]),
            "b": A_LIN[2:] @ jnp.concatenate([y["a"], y["b"]]) + 1.0,
        }

    y0 = {"a": jnp.array([1.0, 0.0]), "b": jnp.array([0.5])}
    prepare, step = ros2_stepper(field, y0, h, stiff)
    M = prepare(0.0, y0)  # one Jacobian for the whole run: the order must not depend on it (W-method)

    def body(i, y):
        return step(i * h, y, M)

    y = jax.lax.fori_loop(0, round(1.0 / h), body, y0)
    return np.concatenate([y["a"], y["b"]])


def _exact_linear():
    rhs = lambda t, y: A_LIN @ y + np.array([np.sin(t), np.cos(2 * t), 1.0])  # noqa: E731
    return solve_ivp(rhs, (0.0, 1.0), [1.0, 0.0, 0.5], method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]


@pytest.mark.parametrize("stiff", ["all", ("b",), ()])
def test_second_order_with_any_jacobian(stiff):
    """The whole Jacobian, one leaf's columns of it, or none (Heun's method), frozen at t = 0: order 2 each time."""
    exact = _exact_linear()
    errors = [np.max(np.abs(_solve_linear(h, stiff) - exact)) for h in (0.02, 0.01, 0.005)]
    orders = np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))
    assert np.all((orders > 1.9) & (orders < 2.1)), (errors, orders)


def test_stiff_indices_follow_the_leaf_names():
    x = PlantState(rho=jnp.zeros(3), nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    np.testing.assert_array_equal(stiff_indices((x, jnp.zeros(0)), ("omega",)), np.arange(15, 18))
    assert stiff_indices((x, jnp.zeros(0)), "all").size == 18


def _prothero_robinson(h):
    """y' = -1e6 (y - cos t) from y(0) = 2 to t = 1 in steps of h; returns the error against cos 1 (the exact solution
    is cos t + O(1e-6))."""
    field = lambda t, y: -1e6 * (y - jnp.cos(t))  # noqa: E731
    y0 = jnp.array([2.0])
    prepare, step = ros2_stepper(field, y0, h, "all")
    y = jax.lax.fori_loop(0, round(1.0 / h), lambda i, y: step(i * h, y, prepare(i * h, y)), y0)
    return abs(float(y[0]) - np.cos(1.0))


def test_stiff_mode_is_damped_at_a_step_far_beyond_the_explicit_bound():
    """At h = 0.01, 1e4 times Heun's step bound, the initial offset of 1 is damped and ROS2 follows cos t. In this stiff
    limit its error is first order in h (the order reduction of Rosenbrock methods; it is also what
    thesis-6.2 shows against the reference: README, solvers)."""
    e1, e2 = _prothero_robinson(0.01), _prothero_robinson(0.005)
    assert e1 < 1e-2
    assert np.log2(e1 / e2) == pytest.approx(1.0, abs=0.1)


@pytest.mark.slow
def test_thesis_6_2_at_the_default_step_matches_the_reference(thesis_reference):
    """The default solver of output feedback: ROS2 at 5 ms, its Jacobian's omega and omega_hat columns every 0.1 s.
    Measured: mean error 3.2e-5 and settling time 8.1e-5 relative to the reference (issue bound: 0.5 %)."""
    s = load("thesis-6.2")
    assert s.simulation.solver == "ros2" and s.simulation.dt == 0.005
    ref = thesis_reference["runs"]["of_circle"]
    run = simulate(s.controller, s.simulation, s.params, s.initial, c0=s.controller_initial)
    m = jax.block_until_ready(run).metrics
    assert not bool(m.diverged)
    assert float(m.mean_position_error) == pytest.approx(ref["mean_pos_err"], rel=1e-3)
    assert float(m.settling_time) == pytest.approx(ref["settling_time_2pct"], rel=1e-3)


def test_a_sharded_batch_runs_through_ros2():
    """64 members over every CPU device: the batched LAPACK LU that jnp.linalg.inv calls deadlocks here (jaxlib
    0.10.2, two devices); ROS2's own elimination does not."""
    s = load("thesis-6.2", ["simulation.duration=0.1"])
    x0 = jax.tree.map(lambda a: jnp.broadcast_to(a, (64, *a.shape)), s.initial)
    c0 = jax.tree.map(lambda a: jnp.broadcast_to(a, (64, *a.shape)), s.controller_initial)
    r = jax.block_until_ready(simulate_batch(s.controller, s.simulation, s.params, x0, c0=c0))
    assert not bool(jnp.any(r.metrics.diverged))
    assert np.allclose(r.metrics.mean_position_error, r.metrics.mean_position_error[0], rtol=1e-12)


def test_ros2_amplification_is_one_step_on_a_linear_field():
    """stiffness.ros2_amplification (numpy) against one ros2_step of y' = A y (jnp) with the StageMap of A itself."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(7, 7)) - 30.0 * np.eye(7)
    S = np.array([1, 4, 5])
    h = 0.02
    f = lambda t, y: jnp.asarray(A) @ y  # noqa: E731
    y = jnp.asarray(rng.normal(size=7))
    U = GAMMA * h * jnp.asarray(A[:, S])
    M = StageMap(U=U, N=inverse(jnp.eye(S.size) - U[S]))
    np.testing.assert_allclose(
        ros2_amplification(A, h, S) @ np.asarray(y), ros2_step(f, 0.0, y, h, M, S), rtol=1e-13, atol=1e-14
    )


def test_stage_map_columns_are_the_jacobians_to_forward_difference_accuracy():
    """stage_map's forward differences against jax.jacfwd on a nonlinear field with entries from 1e-2 to 1e4."""
    rng = np.random.default_rng(4)
    A = jnp.asarray(rng.normal(size=(6, 6)) * np.logspace(-2, 4, 6)[:, None])
    f = lambda t, y: A @ jnp.sin(y) + jnp.cos(t) * y**2  # noqa: E731
    y, S, h = jnp.asarray(rng.normal(size=6) * 3.0), np.array([0, 2, 3]), 0.01
    M = stage_map(f, 0.3, y, h, S)
    J = jax.jacfwd(lambda v: f(0.3, v))(y)
    np.testing.assert_allclose(M.U, GAMMA * h * J[:, S], rtol=1e-6, atol=1e-8 * GAMMA * h * float(jnp.max(jnp.abs(J))))
    np.testing.assert_allclose(M.N @ (jnp.eye(3) - M.U[S]), jnp.eye(3), atol=1e-12)
