"""The rigid-body plant (3.24) as a vector field: forces and torques in, state derivative out. No stepping here."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.so3 import skew
from jaxquad.model.aerodynamics import aerodynamic_force
from jaxquad.model.params import QuadrotorModel

Array = jax.Array

E3 = np.array([0.0, 0.0, 1.0])
"""e3: the inertial down axis (NED) and the body axis opposite to the thrust (a NumPy constant, so that importing
jaxquad starts no JAX backend and jaxquad.configure can still set the devices)."""


class PlantState(eqx.Module):
    """State of the rigid body (3.24)."""

    rho: Array
    """Position of the centre of mass in the inertial NED frame, (3,) [m]."""
    nu: Array
    """Velocity in body axes, (3,) [m/s]."""
    R: Array
    """Rotation from body to inertial axes, (3, 3): v_inertial = R v_body."""
    omega: Array
    """Angular velocity in body axes, (3,) [rad/s]."""


def plant_vector_field(model: QuadrotorModel, x: PlantState, f: Array, tau: Array) -> PlantState:
    """(3.24): rho' = R nu, nu' = -S(omega) nu + g R^T e3 - (f/m) e3, R' = R S(omega), J omega' = S(J omega) omega + tau.

    Args:
        model: mass, inertia, gravity of the plant, and its air (model.aero: drag and wind add
            aerodynamic_force / m to nu').
        x: the state.
        f: total thrust [N], acting along -e3 in body axes.
        tau: torque in body axes, (3,) [N m].
    """
    e3 = E3.astype(x.nu.dtype)
    Jw = model.J @ x.omega
    rho_dot = x.R @ x.nu  # before nu': the order of the operations fixes the order reverse mode adds cotangents in
    nu_dot = -jnp.cross(x.omega, x.nu) + model.g * (x.R.T @ e3) - (f / model.m) * e3
    if model.aero is not None:
        nu_dot = nu_dot + aerodynamic_force(model.aero, x.nu, x.R) / model.m
    return PlantState(
        rho=rho_dot,
        nu=nu_dot,
        R=x.R @ skew(x.omega),
        omega=model.J_inv @ (jnp.cross(Jw, x.omega) + tau),
    )


def thrust_direction_and_magnitude(model: QuadrotorModel, rho_ddot: Array) -> tuple[Array, Array]:
    """(3.10), (3.12): the thrust that gives the acceleration rho'', f = m ||g e3 - rho''||, along
    r = R e3 = (g e3 - rho'') / ||g e3 - rho''||."""
    B = model.g * E3.astype(rho_ddot.dtype) - rho_ddot
    nB = jnp.linalg.norm(B)
    return B / nB, model.m * nB
