"""Air on the plant (the controller does not know it): rotor drag, body drag and wind.

Rotor drag is the lumped linear model of Faessler, Franchi and Scaramuzza (2018), F = -D v_air in body axes with
D = diag(d_x, d_y, d_z) [N s/m]: a blade moving through the air drags in proportion to the air speed, and at a
given rotor speed the sum over the rotors is linear. RotorPy writes it per rotor, -omega_i diag(k_d, k_d, k_z) v_air;
at hover rotor speeds the two agree with D = (sum_i omega_i) diag(k_d, k_d, k_z). Body (parasitic) drag is
quadratic, -||v_air|| diag(c_Dx, c_Dy, c_Dz) v_air [N s^2/m^2], as RotorPy's. v_air = nu - R^T w is the body-axes
velocity relative to the air, w the wind in the inertial NED frame [m/s].
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

Array = jax.Array


class Aerodynamics(eqx.Module):
    """The plant's air: rotor drag D, body drag c_D (both body-axes diagonals) and a constant wind."""

    rotor_drag: Array
    """diag(D), (3,) [N s/m] ([plant] rotor_drag)."""
    body_drag: Array
    """diag(c_D), (3,) [N s^2/m^2] ([plant] body_drag)."""
    wind: Array
    """Wind velocity in the inertial NED frame, (3,) [m/s] ([wind] velocity)."""


def _norm(v: Array) -> Array:
    """||v|| with a zero (not NaN) derivative at v = 0, where a hovering drone in still air sits."""
    vv = jnp.dot(v, v)
    safe = jnp.where(vv > 0, vv, 1.0)
    return jnp.where(vv > 0, jnp.sqrt(safe), 0.0)


def aerodynamic_force(aero: Aerodynamics, nu: Array, R: Array) -> Array:
    """The drag force on the plant in body axes [N]: -D v_air - ||v_air|| c_D v_air, v_air = nu - R^T w."""
    v_air = nu - R.T @ aero.wind
    return -aero.rotor_drag * v_air - _norm(v_air) * aero.body_drag * v_air
