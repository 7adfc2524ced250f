"""Integral action on the position error (a PID virtual control instead of the thesis' PD, Section 7.2).

The controller carries xi, the integral of the position error rho_e (4.4) in the reference body frame: its z entry
alone ('altitude') or all three ('position'). The virtual control adds k_int xi to the position term inside the
saturation, u = -sigma(k_rho rho_e + k_nu nu_e + k_int xi) (4.11) or -sigma(k_rho rho_e + k_int xi) - sigma(k_nu nu_e)
(4.12), so ||u|| keeps the bound k_inf (or 2 k_inf,sep) of (4.14)/(4.15) and the thrust stays positive whatever xi
is. Anti-windup bounds xi itself: each entry integrates at full rate while it shrinks, and at the rate
(1 - (xi_i / xi_max)^2) while it grows, so |xi_i| < xi_max = integral_limit, and a sign change of the error unwinds
xi at once (docs/model.md, "Integral action").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.core.errors import JaxquadError

Array = jax.Array

INTEGRALS = ("none", "altitude", "position")
"""[controller] integral: no integral (the thesis' PD law), the z entry of rho_e, or all three."""

DEFAULT_INTEGRAL_LIMIT = 10.0
"""[controller] integral_limit xi_max [m s]: with k_int = 0.3 and k0 = 1, k_int xi_max = 3 m/s^2 against the 1.96 m/s^2
that a drone 20 % heavier than its model needs in hover."""


def check_integral(kind: str, limit: float) -> None:
    """Raises ValueError for an unknown kind or a limit that is not a positive finite number."""
    if kind not in INTEGRALS:
        raise JaxquadError(f"integral = {kind!r} is unknown; choose one of {INTEGRALS}")
    if not (isinstance(limit, (int, float)) and not isinstance(limit, bool) and 0 < limit < float("inf")):
        raise JaxquadError(
            f"integral_limit = {limit!r} must be a positive number of metre-seconds (e.g. {DEFAULT_INTEGRAL_LIMIT})"
        )


def integral_start(kind: str, dtype) -> Array:
    """xi at t0: zeros (3,) with integral action, an empty array without (the controller then carries nothing)."""
    return jnp.zeros((0,) if kind == "none" else (3,), dtype)


def integral_term(xi: Array | None, k_int: Array | None) -> Array | None:
    """k_int xi, the integral's share of the position term; None without integral action (xi None).

    Raises:
        JaxquadError: an integral without its gain k_int.
    """
    if xi is None:
        return None
    if k_int is None:
        raise JaxquadError("integral action needs the integral gain k_int (e.g. [gains] k_int = 0.3)")
    return k_int * xi


def _gate(xi: Array, rho_e: Array, limit: float) -> tuple[Array, Array]:
    """(grows, the anti-windup gate of the module docstring): 1 - (xi / xi_max)^2 where an entry grows, else 1."""
    grows = xi * rho_e > 0
    return grows, jnp.where(grows, 1.0 - (xi / limit) ** 2, 1.0)


def _projected(kind: str, v: Array) -> Array:
    """P v: the z entry alone ('altitude') or all."""
    return v * jnp.asarray([0.0, 0.0, 1.0], v.dtype) if kind == "altitude" else v


def integral_rate(kind: str, xi: Array, rho_e: Array, limit: float) -> Array:
    """xi' = P rho_e with the anti-windup gate of the module docstring; P keeps the z entry ('altitude') or all."""
    return _projected(kind, _gate(xi, rho_e, limit)[1] * rho_e)


def integral_rates(kind: str, xi: Array, rho_e: Array, rho_e_dot: Array, limit: float) -> tuple[Array, Array]:
    """(xi', xi''): integral_rate and its time derivative along rho_e's jet, the gate's own rate -2 xi xi' / xi_max^2
    while it grows (jaxquad.control.chain)."""
    grows, gate = _gate(xi, rho_e, limit)
    xi_dot = _projected(kind, gate * rho_e)
    gate_dot = jnp.where(grows, -2.0 * xi * xi_dot / limit**2, 0.0)
    return xi_dot, _projected(kind, gate_dot * rho_e + gate * rho_e_dot)
