"""Air on the plant (the controller does not know it): rotor drag, body drag and wind.

Rotor drag is the lumped linear model of Faessler, Franchi and Scaramuzza (2018), F = -D v_air in body axes with
D = diag(d_x, d_y, d_z) [N s/m]: a blade moving through the air drags in proportion to the air speed, and at a
given rotor speed the sum over the rotors is linear. RotorPy writes it per rotor, -omega_i diag(k_d, k_d, k_z) v_air;
at hover rotor speeds the two agree with D = (sum_i omega_i) diag(k_d, k_d, k_z). Body (parasitic) drag is
quadratic, -||v_air|| diag(c_Dx, c_Dy, c_Dz) v_air [N s^2/m^2], as RotorPy's. v_air = nu - R^T w is the body-axes
velocity relative to the air, w the wind in the inertial NED frame [m/s]: constant, or with Dryden gusts on top
(jaxquad.model.turbulence).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.core.errors import JaxquadError
from jaxquad.model.turbulence import Turbulence, draw_gusts, gust_at

Array = jax.Array


class Aerodynamics(eqx.Module):
    """The plant's air: rotor drag D, body drag c_D (both body-axes diagonals) and the wind, constant or gusty."""

    rotor_drag: Array
    """diag(D), (3,) [N s/m] ([plant] rotor_drag)."""
    body_drag: Array
    """diag(c_D), (3,) [N s^2/m^2] ([plant] body_drag)."""
    wind: Array
    """Wind velocity in the inertial NED frame, (3,) [m/s] ([wind] velocity; the mean wind under turbulence)."""
    turbulence: Turbulence | None = None
    """Gusts on top of the wind ([wind] kind = "turbulence"), or None."""


def with_gusts(aero: Aerodynamics, duration: float) -> Aerodynamics:
    """The air with its turbulence drawn over [0, duration] (jaxquad.model.turbulence.draw_gusts); unchanged without
    turbulence or where it is drawn already."""
    if aero.turbulence is None or aero.turbulence.gusts is not None:
        return aero
    return dataclasses.replace(aero, turbulence=draw_gusts(aero.turbulence, aero.wind, duration))


def wind_at(aero: Aerodynamics, t: Array | None) -> Array:
    """The wind at time t [m/s] (t may be None in a wind without gusts)."""
    if aero.turbulence is None:
        return aero.wind
    if t is None:
        raise JaxquadError("a turbulent wind needs the time t")
    return aero.wind + gust_at(aero.turbulence, t)


def _norm(v: Array) -> Array:
    """||v|| with a zero (not NaN) derivative at v = 0, where a hovering drone in still air sits."""
    vv = jnp.dot(v, v)
    safe = jnp.where(vv > 0, vv, 1.0)
    return jnp.where(vv > 0, jnp.sqrt(safe), 0.0)


def air_velocity(aero: Aerodynamics | None, nu: Array, R: Array, t: Array | None) -> Array:
    """v_air = nu - R^T w(t): the body-axes velocity relative to the air [m/s] (nu in still air, aero None)."""
    return nu if aero is None else nu - R.T @ wind_at(aero, t)


def aerodynamic_force(aero: Aerodynamics, v_air: Array) -> Array:
    """The drag force on the plant in body axes [N]: -D v_air - ||v_air|| c_D v_air."""
    return -aero.rotor_drag * v_air - _norm(v_air) * aero.body_drag * v_air
