"""Batches of initial conditions drawn around a nominal one: offsets in balls, attitudes R exp(S(theta))."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import so3
from .dynamics import PlantState


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """How many initial states, from which seed, and the spreads around the nominal one (scenario [batch])."""

    size: int
    seed: int
    position: float
    velocity: float
    attitude: float
    rate: float


def ball(key, n: int, radius: float, dtype) -> jax.Array:
    """n points uniform in the 3-D ball of the given radius."""
    k1, k2 = jax.random.split(key)
    d = jax.random.normal(k1, (n, 3), dtype)
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    r = radius * jax.random.uniform(k2, (n, 1), dtype) ** (1.0 / 3.0)
    return d * r


def sample_initial_states(nominal: PlantState, spec: BatchSpec) -> PlantState:
    """spec.size initial states around nominal: rho + ball, nu + ball, R exp(S(theta)) with ||theta|| <= attitude,
    omega + ball; reproducible from spec.seed."""
    keys = jax.random.split(jax.random.PRNGKey(spec.seed), 4)
    n, dt = spec.size, nominal.rho.dtype
    theta = ball(keys[2], n, spec.attitude, dt)
    return PlantState(
        rho=nominal.rho[None] + ball(keys[0], n, spec.position, dt),
        nu=nominal.nu[None] + ball(keys[1], n, spec.velocity, dt),
        R=nominal.R[None] @ so3.exp(theta),
        omega=nominal.omega[None] + ball(keys[3], n, spec.rate, dt),
    )
