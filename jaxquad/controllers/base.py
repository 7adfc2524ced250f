"""What every controller is given and returns, and the attitude pieces the controllers share."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

Array = jax.Array


class Measurement(eqx.Module):
    """What a controller measures at time t: the rigid-body state as its sensors (or estimators) report it."""

    t: Array
    """Time stamp [s]."""
    rho: Array
    """Position, NED (3,) [m]."""
    nu: Array
    """Body velocity (3,) [m/s] (the output-feedback controller never reads it)."""
    R: Array
    """Body-to-inertial rotation (3, 3)."""
    omega: Array
    """Body rate (3,) [rad/s]."""


def attitude_restoring_term(k: Array, R_e: Array) -> Array:
    """sum_i k_i (e_i x R_e^T e_i), the potential-gradient term of (4.29); R_e^T e_i is row i of R_e."""
    eye = jnp.eye(3, dtype=R_e.dtype)
    return k @ jnp.cross(eye, R_e)
