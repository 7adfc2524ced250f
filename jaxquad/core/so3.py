"""SO(3) tools: the skew map S (2.10), vee, exp/log, the rotation angle, Euler angles (2.4).

Every removable singularity (exp and log at the identity, log near pi, the norm at zero) has a safe input and a
Taylor branch, so that values *and* gradients stay finite there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError

Array = jax.Array


def _small(dtype) -> float:
    """Below this squared angle the Taylor branches are used (scaled to the dtype's precision)."""
    return float(jnp.finfo(dtype).eps) ** 0.5


def skew(a: Array) -> Array:
    """S(a) of (2.10): the 3x3 matrix with S(a) b = a x b."""
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    z = jnp.zeros_like(a1)
    return jnp.stack([jnp.stack([z, -a3, a2], -1), jnp.stack([a3, z, -a1], -1), jnp.stack([-a2, a1, z], -1)], -2)


def vee(M: Array) -> Array:
    """vee = S^-1 applied to the skew-symmetric part of M: vee(S(a)) = a."""
    return 0.5 * jnp.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)


def safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm whose gradient at x = 0 is 0 instead of NaN."""
    sq = jnp.sum(x * x, axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def exp(theta: Array) -> Array:
    """exp(S(theta)) by Rodrigues' formula, with Taylor coefficients near theta = 0."""
    th2 = jnp.sum(theta * theta, axis=-1)[..., None, None]
    small = th2 < _small(theta.dtype)
    th2_safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2_safe)
    a = jnp.where(small, 1.0 - th2 / 6.0 + th2**2 / 120.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0 + th2**2 / 720.0, (1.0 - jnp.cos(th)) / th2_safe)
    K = skew(theta)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=theta.dtype), K.shape)
    return eye + a * K + b * (K @ K)


def to_quaternion(R: Array) -> Array:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's branch choice, branch-free)."""
    r = R
    t = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    # 4 * (squared component) candidates: the largest is >= 1, so its square root is far from 0.
    cand = jnp.stack([1 + t, 1 + 2 * r[..., 0, 0] - t, 1 + 2 * r[..., 1, 1] - t, 1 + 2 * r[..., 2, 2] - t], -1)
    s = 2.0 * jnp.sqrt(jnp.maximum(cand, 0.25))
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s01, s02, s12 = r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1]
    q0 = jnp.stack([s[..., 0] / 4, d21 / s[..., 0], d02 / s[..., 0], d10 / s[..., 0]], -1)
    q1 = jnp.stack([d21 / s[..., 1], s[..., 1] / 4, s01 / s[..., 1], s02 / s[..., 1]], -1)
    q2 = jnp.stack([d02 / s[..., 2], s01 / s[..., 2], s[..., 2] / 4, s12 / s[..., 2]], -1)
    q3 = jnp.stack([d10 / s[..., 3], s02 / s[..., 3], s12 / s[..., 3], s[..., 3] / 4], -1)
    best = jnp.argmax(cand, axis=-1)[..., None]
    q = jnp.where(best == 0, q0, jnp.where(best == 1, q1, jnp.where(best == 2, q2, q3)))
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def log(R: Array) -> Array:
    """theta with exp(S(theta)) = R and ||theta|| in [0, pi]; finite with finite gradients at the identity and near
    pi."""
    q = to_quaternion(R)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < _small(R.dtype)
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)
    # theta / n = 2 atan2(n, w) / n, Taylor-expanded in n at n = 0 (where w = 1).
    scale = jnp.where(small, 2.0 / w_safe - 2.0 * n2 / (3.0 * w_safe**3), 2.0 * jnp.arctan2(n, w) / n)
    return scale[..., None] * v


def rotation_angle(R: Array) -> Array:
    """||log R||: the angle theta in [0, pi] of R, atan2(||vee(R)||, (tr R - 1)/2). Equals MATLAB's norm(logm(R))."""
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return jnp.arctan2(safe_norm(vee(R)), c)


def distance(R1: Array, R2: Array) -> Array:
    """d(R1, R2) = ||log(R1 R2^T)|| (2.3)."""
    return rotation_angle(R1 @ jnp.swapaxes(R2, -1, -2))


def orthonormality_defect(R: Array) -> Array:
    """||R^T R - I||_F: zero on SO(3)."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    return jnp.linalg.norm(jnp.swapaxes(R, -1, -2) @ R - eye, axis=(-2, -1))


def newton_schulz(R: Array) -> Array:
    """One Newton-Schulz step R (3 I - R^T R) / 2 towards the polar factor of R (keeps fixed-step integrators on
    SO(3))."""
    return 0.5 * R @ (3.0 * jnp.eye(3, dtype=R.dtype) - jnp.swapaxes(R, -1, -2) @ R)


def from_euler(phi: Array, theta: Array, psi: Array) -> Array:
    """R from roll phi, pitch theta, yaw psi (2.4): R = R_z(psi) R_y(theta) R_x(phi), body to inertial (NED).

    The thesis prints the three factors in this order but labels them with the letters swapped
    (docs/model.md section 9.1); this is the aerospace z-y-x convention that its kinematics (2.5) belong to.
    """
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    return jnp.stack(
        [
            jnp.stack([ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp], -1),
            jnp.stack([ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp], -1),
            jnp.stack([-st, sf * ct, cf * ct], -1),
        ],
        -2,
    )


def to_euler(R: Array) -> Array:
    """(phi, theta, psi) with R = from_euler(phi, theta, psi), theta in [-pi/2, pi/2]."""
    phi = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    theta = -jnp.arcsin(jnp.clip(R[..., 2, 0], -1.0, 1.0))
    psi = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return jnp.stack([phi, theta, psi], -1)


def project(R) -> np.ndarray:
    """The nearest rotation matrix (polar decomposition by SVD); for cleaning up printed initial conditions."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def check_rotation(R, name: str = "R", tol: float = 1e-6) -> np.ndarray:
    """Return R as a float64 (3, 3) array, or raise ValueError naming the defect if it is not on SO(3)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise JaxquadError(f"{name} must be a 3x3 matrix, got shape {R.shape}")
    defect = float(np.linalg.norm(R.T @ R - np.eye(3)))
    det = float(np.linalg.det(R))
    if not np.isfinite(defect) or defect > tol or det < 0:
        raise JaxquadError(
            f"{name} is not a rotation matrix: ||{name}^T {name} - I||_F = {defect:.3g}, det = {det:.6g} "
            f"(need < {tol:g} and det = +1). Give an orthonormal matrix, Euler angles, or project it with "
            f"jaxquad.so3.project."
        )
    return R
