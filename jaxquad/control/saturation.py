"""The saturated PD virtual control of the translational loop: sigma (4.13), saturated at once (4.11) or per term
(4.12)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.core.errors import JaxquadError

Array = jax.Array

SATURATIONS = ("joint", "separate")
"""'joint': u = -sigma(k_rho rho_e + k_nu nu_e) (4.11)/(4.16); 'separate': u = -sigma(k_rho rho_e) - sigma(k_nu nu_e)
(4.12)."""

DEFAULT_KINF_FACTOR = {"joint": 0.9, "separate": 0.45}
"""epsilon / f_min of (4.14) and (4.15)."""


def sigma(e: Array, k0: Array, k_inf: Array) -> Array:
    """(4.13): sigma(e) = k0 k_inf e / sqrt(k_inf^2 + k0^2 e^T e); slope k0 at 0, ||sigma|| < k_inf."""
    return k0 * k_inf * e / jnp.sqrt(k_inf**2 + k0**2 * jnp.dot(e, e))


def pd_terms(gains, rho_e: Array, nu_e: Array, integral=None, coupling=None) -> tuple[Array, Array]:
    """(k_rho rho_e, k_nu nu_e), the position and velocity terms of (4.11)/(4.12) in the reference body frame;
    `integral`, the term k_int xi of integral action (jaxquad.control.integral), joins the position term, and
    `coupling`, a formation's (position, velocity) terms (jaxquad.control.coupling), join theirs."""
    position = gains.k_rho * rho_e if integral is None else gains.k_rho * rho_e + integral
    velocity = gains.k_nu * nu_e
    if coupling is not None:
        position, velocity = position + coupling[0], velocity + coupling[1]
    return position, velocity


def virtual_control(saturation: str, position: Array, velocity: Array, k0, k_inf) -> Array:
    """u of (4.11)/(4.16) ('joint', -sigma(position + velocity)) or (4.12) ('separate', -sigma(position) -
    sigma(velocity)) from the terms of pd_terms, in the reference body frame [m/s^2]."""
    if saturation == "joint":
        return -sigma(position + velocity, k0, k_inf)
    if saturation == "separate":
        return -sigma(position, k0, k_inf) - sigma(velocity, k0, k_inf)
    raise JaxquadError(f"unknown saturation {saturation!r}; choose one of {SATURATIONS}")


def k_inf(kinf_factor, f_min, m):
    """(4.14)/(4.15): k_inf = kinf_factor f_min / m [m/s^2], so that f_r e3 + m u keeps a positive third entry."""
    return kinf_factor * f_min / m
