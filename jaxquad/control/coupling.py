"""The formation coupling of a drone's virtual control (docs/model.md section 13): its neighbours' tracking errors
beside its own, inside the saturation of (4.11)/(4.12).

Drone i with graph weights a_ij and inertial tracking errors e_j = rho_r,j - rho_j adds

    k_c R_r,i^T sum_j a_ij (e_i - e_j)  and  k_cv R_r,i^T sum_j a_ij (e_i' - e_j')

to the position and the velocity term of its virtual control; R_r,i^T e_i = rho_e,i and R_r,i^T e_i' = nu_e,i (4.4),
so with degree d_i = sum_j a_ij the terms are k_c (d_i rho_e,i - R_r,i^T n_i) and k_cv (d_i nu_e,i - R_r,i^T n_i'),
n_i = sum_j a_ij e_j. The controller's feed-forward differentiates them along its error flow (4.5); there n_i moves
with its own derivatives n_i', n_i'' and n_i''' (the last held over the instant: omega_d' needs nothing beyond it).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.core.so3 import skew

Array = jax.Array


class Coupling(eqx.Module):
    """What drone i's virtual control takes of its neighbours at one instant (inertial frame)."""

    degree: Array
    """d_i = sum_j a_ij [-]."""
    n: Array
    """n_i = sum_j a_ij e_j [m]."""
    n_dot: Array
    """n_i' = sum_j a_ij e_j' [m/s]."""
    n_ddot: Array
    """n_i'' [m/s^2]: from the neighbours' communicated thrusts, or 0 where only their states are known."""
    n_dddot: Array
    """n_i''' [m/s^3], the same way."""
    R_r: Array
    """Drone i's reference attitude R_r,i, which turns the inertial sums into its reference body frame."""


def coupling_terms(coupling: Coupling, k_c, k_cv, rho_e: Array, nu_e: Array) -> tuple[Array, Array]:
    """(k_c (d_i rho_e - R_r^T n), k_cv (d_i nu_e - R_r^T n')): what joins the position and the velocity term of the
    virtual control, in the reference body frame [m/s^2 per unit gain, as k_rho rho_e and k_nu nu_e]."""
    c = coupling
    return (k_c * (c.degree * rho_e - c.R_r.T @ c.n), k_cv * (c.degree * nu_e - c.R_r.T @ c.n_dot))


def coupling_flow(coupling: Coupling, omega_r: Array) -> Coupling:
    """The coupling's time derivative along the error flow: R_r' = R_r S(omega_r), n moves with its derivatives, n'''
    is held."""
    c = coupling
    return Coupling(
        degree=jnp.zeros_like(c.degree),
        n=c.n_dot,
        n_dot=c.n_ddot,
        n_ddot=c.n_dddot,
        n_dddot=jnp.zeros_like(c.n_dddot),
        R_r=c.R_r @ skew(omega_r),
    )
