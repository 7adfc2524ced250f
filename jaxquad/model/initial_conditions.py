"""Batches of initial conditions drawn around a nominal one: offsets in balls, attitudes R exp(S(theta)).

A batch is drawn as unit-ball offsets scaled by the spreads, so a sweep over a spread flies the same directions at
every spread (common random numbers).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxquad.core import so3
from jaxquad.core.keys import check, declared, integer, key, positive_integer, spread
from jaxquad.model.dynamics import PlantState

SPREADS = ("position", "velocity", "attitude", "rate")
"""The spreads of [batch], in the order of the offsets' second axis."""


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """How many initial states, from which seed, and the spreads around the nominal one; each field declares its
    [batch] key (jaxquad.core.keys)."""

    size: int = key(type="integer", check=positive_integer, doc="Number of initial conditions (required).")
    seed: int = key(0, type="integer", check=integer, doc="Seed of the draws (jax.random).")
    position: float = key(0.0, unit="m", check=spread, doc="Radius of the ball of position offsets.")
    velocity: float = key(0.0, unit="m/s", check=spread, doc="Radius of the ball of velocity offsets.")
    attitude: float = key(0.0, unit="rad", check=spread, doc="Attitudes R exp(S(theta)) with ||theta|| up to it.")
    rate: float = key(0.0, unit="rad/s", check=spread, doc="Radius of the ball of body-rate offsets.")

    def __post_init__(self):
        check(declared(BatchSpec), "batch", vars(self))
        for name in SPREADS:
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def spreads(self) -> tuple[float, float, float, float]:
        """(position [m], velocity [m/s], attitude [rad], rate [rad/s]), the order of SPREADS."""
        return tuple(getattr(self, name) for name in SPREADS)


def ball(key, n: int, radius: float, dtype) -> jax.Array:
    """n points uniform in the 3-D ball of the given radius."""
    k1, k2 = jax.random.split(key)
    d = jax.random.normal(k1, (n, 3), dtype)
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    r = radius * jax.random.uniform(k2, (n, 1), dtype) ** (1.0 / 3.0)
    return d * r


def unit_offsets(seed: int, n: int, dtype=jnp.float64) -> jax.Array:
    """(n, 4, 3): for each member, one point of the unit ball per spread (position, velocity, attitude, rate)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), len(SPREADS))
    return jnp.stack([ball(k, n, 1.0, dtype) for k in keys], axis=1)


def perturb(nominal: PlantState, offsets: jax.Array, spreads: jax.Array) -> PlantState:
    """One initial state: rho + s_p d_p, nu + s_v d_v, R exp(S(s_a d_a)), omega + s_w d_w, for the unit offsets
    d (4, 3) and the spreads s (4,)."""
    d = offsets * jnp.asarray(spreads, offsets.dtype)[:, None]
    return PlantState(
        rho=nominal.rho + d[0], nu=nominal.nu + d[1], R=nominal.R @ so3.exp(d[2]), omega=nominal.omega + d[3]
    )


def sample_initial_states(nominal: PlantState, spec: BatchSpec) -> PlantState:
    """spec.size initial states around nominal (perturb of unit_offsets by the spec's spreads); reproducible from
    spec.seed."""
    offsets = unit_offsets(spec.seed, spec.size, nominal.rho.dtype)
    return jax.vmap(perturb, (None, 0, None))(nominal, offsets, jnp.asarray(spec.spreads, nominal.rho.dtype))
