"""SO(3) tools: the skew identities (2.11a-d), exp/log round trips at the edges, finite gradients, Euler angles
(2.4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxquad.core import so3

vec = st.lists(st.floats(-3, 3, allow_nan=False, allow_subnormal=False), min_size=3, max_size=3).map(np.array)
settings.register_profile("jaxquad", deadline=None, max_examples=25, derandomize=True)
settings.load_profile("jaxquad")


def rotation(v):
    return np.asarray(so3.exp(jnp.asarray(v)))


@given(vec, vec, vec, vec)
def test_skew_identities_2_11(a, b, c, v):
    S, R = (lambda x: np.asarray(so3.skew(jnp.asarray(x)))), rotation(v)
    np.testing.assert_allclose(S(a) @ b, np.cross(a, b), atol=1e-12)
    np.testing.assert_allclose(S(a) @ b, -S(b) @ a, atol=1e-12)  # (2.11a)
    np.testing.assert_allclose(R @ S(a), S(R @ a) @ R, atol=1e-12)  # (2.11b)
    np.testing.assert_allclose(a @ S(b) @ c, c @ S(a) @ b, atol=1e-11)  # (2.11c)
    np.testing.assert_allclose(a @ S(b) @ c, b @ S(c) @ a, atol=1e-11)
    np.testing.assert_allclose((R @ S(a)).T, -S(a) @ R.T, atol=1e-12)  # (2.11d)
    np.testing.assert_allclose(np.asarray(so3.vee(jnp.asarray(S(a)))), a, atol=0)


# Edge samplers: random, near the identity, near pi.
def edge_vectors(rng, n=50):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [
            rng.uniform(0, np.pi - 1e-3, n // 2),
            10.0 ** rng.uniform(-9, -4, n // 4),
            np.pi - 10.0 ** rng.uniform(-9, -4, n - n // 2 - n // 4),
        ]
    )
    return axes * angles[:, None]


def test_exp_matches_scipy_and_log_inverts_it():
    theta = edge_vectors(np.random.default_rng(0))
    R = np.asarray(jax.vmap(so3.exp)(jnp.asarray(theta)))
    np.testing.assert_allclose(R, Rotation.from_rotvec(theta).as_matrix(), atol=1e-13)
    back = np.asarray(jax.vmap(so3.log)(jnp.asarray(R)))
    # log is unique for angles < pi; at pi - 1e-9 the axis is still determined to about 1e-7 (sqrt of round-off).
    np.testing.assert_allclose(back, theta, atol=1e-6)
    near = np.linalg.norm(theta, axis=1) < np.pi - 1e-3
    np.testing.assert_allclose(back[near], theta[near], atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.vmap(so3.exp)(jnp.asarray(back))), R, atol=1e-13)


def test_rotation_angle_is_norm_of_log():
    theta = edge_vectors(np.random.default_rng(1))
    R = jax.vmap(so3.exp)(jnp.asarray(theta))
    np.testing.assert_allclose(np.asarray(jax.vmap(so3.rotation_angle)(R)), np.linalg.norm(theta, axis=1), atol=1e-12)
    # MATLAB's norm(logm(R)) is the spectral norm of the skew matrix log R, i.e. the angle (docs/model.md section 1).
    L = np.asarray(so3.skew(jnp.asarray(theta[0])))
    np.testing.assert_allclose(np.linalg.norm(L, 2), np.linalg.norm(theta[0]), rtol=1e-12)


@pytest.mark.parametrize("theta", [np.zeros(3), np.array([1e-9, 0.0, 0.0]), np.array([0.0, np.pi - 1e-7, 0.0])])
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_gradients_finite_at_identity_and_near_pi(theta, dtype):
    th = jnp.asarray(theta, dtype)
    g_exp = jax.jit(jax.jacfwd(so3.exp))(th)
    g_log = jax.jit(jax.jacrev(lambda t: so3.log(so3.exp(t))))(th)
    g_angle = jax.jit(jax.grad(lambda t: so3.rotation_angle(so3.exp(t))))(th)
    for g in (g_exp, g_log, g_angle):
        assert bool(jnp.all(jnp.isfinite(g))), g
    if dtype == jnp.float64 and np.linalg.norm(theta) < 1:
        np.testing.assert_allclose(np.asarray(g_log), np.eye(3), atol=1e-8)  # d log(exp(t))/dt = I


def test_exp_jacobian_matches_finite_differences():
    th = jnp.array([0.3, -0.2, 0.5])
    J = np.asarray(jax.jacfwd(so3.exp)(th))
    h = 1e-6
    fd = np.stack(
        [(np.asarray(so3.exp(th + h * e)) - np.asarray(so3.exp(th - h * e))) / (2 * h) for e in jnp.eye(3)], -1
    )
    np.testing.assert_allclose(J, fd, atol=1e-9)


def test_euler_angles_2_4_match_scipy_zyx():
    rng = np.random.default_rng(2)
    for _ in range(20):
        phi, theta, psi = rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)
        R = np.asarray(so3.from_euler(jnp.asarray(phi), jnp.asarray(theta), jnp.asarray(psi)))
        np.testing.assert_allclose(R, Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix(), atol=1e-13)
        np.testing.assert_allclose(np.asarray(so3.to_euler(jnp.asarray(R))), [phi, theta, psi], atol=1e-12)


def test_check_rotation_refuses_non_orthonormal_matrices():
    with pytest.raises(ValueError, match="not a rotation matrix"):
        so3.check_rotation([[0.995, 0, 0.101], [0, 1, 0], [-0.101, 0, 0.995]], tol=1e-6)  # (5.25c) as printed
    with pytest.raises(ValueError, match="det"):
        so3.check_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="3x3"):
        so3.check_rotation(np.eye(2))
    R = so3.project([[0.995, 0, 0.101], [0, 1, 0], [-0.101, 0, 0.995]])
    np.testing.assert_allclose(np.arctan2(R[0, 2], R[0, 0]), np.arctan2(0.101, 0.995), atol=1e-15)


def test_orthonormality_defect_is_zero_on_so3_and_the_frobenius_norm_off_it():
    """||R^T R - I||_F: 0 for a rotation, 3 sqrt(3) for 2 I (4 I - I), 3 for diag(2, 1, 1)."""
    R = so3.exp(jnp.array([0.3, -1.2, 2.0]))
    assert float(so3.orthonormality_defect(R)) < 1e-15
    assert float(so3.orthonormality_defect(2.0 * jnp.eye(3))) == pytest.approx(3.0 * np.sqrt(3.0), rel=1e-15)
    assert float(so3.orthonormality_defect(jnp.diag(jnp.array([2.0, 1.0, 1.0])))) == pytest.approx(3.0, rel=1e-15)


def test_distance_2_3_is_the_angle_between_rotations():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=3), rng.normal(size=3)
    R1, R2 = so3.exp(jnp.asarray(a)), so3.exp(jnp.asarray(b))
    expected = (Rotation.from_rotvec(a) * Rotation.from_rotvec(b).inv()).magnitude()
    np.testing.assert_allclose(float(so3.distance(R1, R2)), expected, rtol=1e-12)
    np.testing.assert_allclose(float(so3.distance(R1, R1)), 0.0, atol=1e-14)


@pytest.mark.parametrize("side", [1.0 - 1e-6, 1.0 + 1e-6])
def test_taylor_branches_equal_the_closed_forms_at_their_threshold(side):
    """exp and log switch to Taylor coefficients below a squared angle of sqrt(eps) (1.5e-8). Just inside and just
    outside that threshold both agree with scipy's closed forms to rounding: a wrong coefficient of the first Taylor
    term would move exp by ~6e-14 and log by ~2e-12 there."""
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(16, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    small = float(np.finfo(np.float64).eps) ** 0.5
    theta = axes * np.sqrt(side * small)  # exp's threshold: ||theta||^2 = small
    R = np.asarray(jax.vmap(so3.exp)(jnp.asarray(theta)))
    np.testing.assert_allclose(R, Rotation.from_rotvec(theta).as_matrix(), rtol=0, atol=4e-16)
    phi = axes * 2.0 * np.arcsin(np.sqrt(side * small))  # log's threshold: ||q_v||^2 = sin^2(angle / 2) = small
    back = np.asarray(jax.vmap(so3.log)(jnp.asarray(Rotation.from_rotvec(phi).as_matrix())))
    np.testing.assert_allclose(back, phi, rtol=0, atol=1e-18 + 1e-12 * float(np.linalg.norm(phi[0])))
