"""Batches of initial conditions drawn around a nominal one: offsets in balls, attitudes R exp(S(theta)).

A batch is drawn as unit-ball offsets scaled by the spreads, so a sweep over a spread flies the same directions at
every spread (common random numbers).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxquad.core import so3
from jaxquad.model.dynamics import PlantState

SPREADS = ("position", "velocity", "attitude", "rate")
"""The spreads of [batch], in the order of the offsets' second axis."""


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """How many initial states, from which seed, and the spreads around the nominal one (scenario [batch])."""

    size: int
    seed: int = 0
    position: float = 0.0
    """Radius of the ball of position offsets [m]."""
    velocity: float = 0.0
    """Radius of the ball of velocity offsets [m/s]."""
    attitude: float = 0.0
    """Largest rotation angle of R exp(S(theta)) [rad]."""
    rate: float = 0.0
    """Radius of the ball of body-rate offsets [rad/s]."""

    def __post_init__(self):
        if isinstance(self.size, bool) or not isinstance(self.size, int) or self.size < 1:
            raise ValueError(f"batch size must be a positive integer, got {self.size!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"batch seed must be an integer, got {self.seed!r}")
        for name in SPREADS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v < float("inf"):
                raise ValueError(f"batch {name} is a spread and must be >= 0 and finite, got {v!r}")
            object.__setattr__(self, name, float(v))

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
    return PlantState(rho=nominal.rho + d[0], nu=nominal.nu + d[1], R=nominal.R @ so3.exp(d[2]), omega=nominal.omega + d[3])


def sample_initial_states(nominal: PlantState, spec: BatchSpec) -> PlantState:
    """spec.size initial states around nominal (perturb of unit_offsets by the spec's spreads); reproducible from
    spec.seed."""
    offsets = unit_offsets(spec.seed, spec.size, nominal.rho.dtype)
    return jax.vmap(perturb, (None, 0, None))(nominal, offsets, jnp.asarray(spec.spreads, nominal.rho.dtype))


def sample_formation_states(nominal: PlantState, spec: BatchSpec) -> PlantState:
    """spec.size formations around nominal (a leading drone axis N): every drone of every member perturbed on its own
    (the offsets of sample_initial_states for spec.size * N members); leading axes (member, drone)."""
    n, dtype = nominal.rho.shape[0], nominal.rho.dtype
    offsets = unit_offsets(spec.seed, spec.size * n, dtype)
    offsets = offsets.reshape(spec.size, n, *offsets.shape[1:])
    spreads = jnp.asarray(spec.spreads, dtype)
    return jax.vmap(jax.vmap(perturb, (0, 0, None)), (None, 0, None))(nominal, offsets, spreads)
