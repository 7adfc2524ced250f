"""Small matrix inverses in plain jnp operations: no LAPACK custom call, which on the CPU costs a batched LU per
call, cannot fuse with its neighbours, and deadlocks when two CPU devices call it at once (jaxlib 0.10.2)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


@jax.custom_jvp
def inverse(W: Array) -> Array:
    """W^(-1) by Gauss-Jordan elimination with partial pivoting, in plain jnp operations.

    Not jnp.linalg.inv: its batched LAPACK LU (lapack_dgetrf_ffi) deadlocks when two CPU devices call it at once
    (tests/test_rosenbrock.py flies a sharded batch through it).
    """
    n = W.shape[-1]
    if n == 0:
        return W
    rows = jnp.arange(n)

    def eliminate(k, aug):
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(aug[:, k]), -1.0))
        is_k, is_p = (rows == k)[:, None], (rows == p)[:, None]
        aug = jnp.where(is_k, aug[p][None, :], jnp.where(is_p, aug[k][None, :], aug))  # rows k and p exchanged
        pivot_row = (aug[k] / aug[k, k])[None, :]
        return jnp.where(is_k, pivot_row, aug - aug[:, k][:, None] * pivot_row)

    aug = jax.lax.fori_loop(0, n, eliminate, jnp.concatenate([W, jnp.eye(n, dtype=W.dtype)], axis=1))
    return aug[:, n:]


@inverse.defjvp
def _inverse_jvp(primals, tangents):
    (W,), (dW,) = primals, tangents
    M = inverse(W)
    return M, -M @ dW @ M


def small_inverse(S: Array) -> Array:
    """S^-1 of a 1 x 1 or 2 x 2 matrix in closed form (the adjugate over the determinant), by inverse above. The
    Kalman filters' innovation covariances are 1 x 1 and 2 x 2, inverted at every sample of every member."""
    if S.shape == (1, 1):
        return 1.0 / S
    if S.shape == (2, 2):
        adjugate = jnp.stack([jnp.stack([S[1, 1], -S[0, 1]]), jnp.stack([-S[1, 0], S[0, 0]])])
        return adjugate / (S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0])
    return inverse(S)
