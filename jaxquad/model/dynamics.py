"""The rigid-body plant (3.24) as a vector field: forces and torques in, state derivative out. No stepping here."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.so3 import skew
from jaxquad.model.aerodynamics import aerodynamic_force, air_velocity
from jaxquad.model.params import QuadrotorModel
from jaxquad.model.propulsion import hover_speeds, motor_rate, rotor_wrench, speed_command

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
    w: Array | None = None
    """Rotor speeds, (4,) [rad/s], where the plant's motors lag their command (jaxquad.model.propulsion); else None."""


def plant_vector_field(
    model: QuadrotorModel, x: PlantState, f: Array, tau: Array, t: Array | None = None, w_c: Array | None = None
) -> PlantState:
    """(3.24): rho' = R nu, nu' = -S(omega) nu + g R^T e3 - (f/m) e3, R' = R S(omega),
    J omega' = S(J omega) omega + tau.

    Args:
        model: mass, inertia, gravity of the plant, its air (model.aero: drag and wind add aerodynamic_force / m to
            nu') and its rotors (model.propulsion: the thrust and torque they deliver replace (f e3, tau), and with a
            motor lag w' is the motor_rate).
        x: the state.
        f: total thrust [N], acting along -e3 in body axes (commanded, where the plant has propulsion).
        tau: torque in body axes, (3,) [N m].
        t: the time [s]; needed only in a turbulent wind.
        w_c: the rotor speed command (4,) [rad/s] in place of (f, tau) (a plant with propulsion only; a flight
            log's motor commands, jaxquad.identification).
    """
    e3 = E3.astype(x.nu.dtype)
    Jw = model.J @ x.omega
    rho_dot = x.R @ x.nu  # before nu': the order of the operations fixes the order reverse mode adds cotangents in
    w_dot = None
    v_air = None if model.aero is None and model.propulsion is None else air_velocity(model.aero, x.nu, x.R, t)
    if model.propulsion is None:
        nu_dot = -jnp.cross(x.omega, x.nu) + model.g * (x.R.T @ e3) - (f / model.m) * e3
    else:
        p = model.propulsion
        assert v_air is not None  # computed above for a plant with propulsion
        w_c = speed_command(p, f, tau) if w_c is None else w_c
        if p.lag:
            assert x.w is not None  # a plant whose motors lag carries its rotor speeds
            w, w_dot = x.w, motor_rate(p, x.w, w_c)
        else:
            w = w_c
        F, tau = rotor_wrench(p, w, v_air, x.omega)
        nu_dot = -jnp.cross(x.omega, x.nu) + model.g * (x.R.T @ e3) + F / model.m
    if model.aero is not None:
        assert v_air is not None  # computed above for a plant with aerodynamics
        nu_dot = nu_dot + aerodynamic_force(model.aero, v_air) / model.m
    return PlantState(
        rho=rho_dot,
        nu=nu_dot,
        R=x.R @ skew(x.omega),
        omega=model.J_inv @ (jnp.cross(Jw, x.omega) + tau),
        w=w_dot,
    )


def with_rotor_state(model: QuadrotorModel, x: PlantState) -> PlantState:
    """x with the rotor speeds its plant needs: where the motors lag and x has none, those that carry the plant's
    weight (the drone at rest on the ground); x unchanged otherwise."""
    if model.propulsion is None or not model.propulsion.lag or x.w is not None:
        return x
    return PlantState(rho=x.rho, nu=x.nu, R=x.R, omega=x.omega, w=hover_speeds(model.propulsion, model.m * model.g))


def thrust_direction_and_magnitude(model: QuadrotorModel, rho_ddot: Array) -> tuple[Array, Array]:
    """(3.10), (3.12): the thrust that gives the acceleration rho'', f = m ||g e3 - rho''||, along
    r = R e3 = (g e3 - rho'') / ||g e3 - rho''||."""
    B = model.g * E3.astype(rho_ddot.dtype) - rho_ddot
    nB = jnp.linalg.norm(B)
    return B / nB, model.m * nB
