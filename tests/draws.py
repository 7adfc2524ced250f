"""What the chain tests share: random plant states, and the member-wise relative gap between two batches."""

import jax.numpy as jnp
import numpy as np

from jaxquad.core import so3
from jaxquad.model.dynamics import PlantState


def random_plant_state(rng: np.random.Generator) -> PlantState:
    """A plant state around hover: position and rates standard normal, velocity half that, attitude exp of half."""
    return PlantState(
        rho=jnp.asarray(rng.normal(size=3)),
        nu=jnp.asarray(0.5 * rng.normal(size=3)),
        R=so3.exp(jnp.asarray(0.5 * rng.normal(size=3))),
        omega=jnp.asarray(rng.normal(size=3)),
    )


def relative_gap(got, want) -> float:
    """The largest over the members (leading axis) of ||got - want|| / max(||want||, 1): relative to the size of the
    quantity, with a floor of its typical magnitude (1) for entries that vanish (e.g. omega_r's third entry on a flat
    circle)."""
    got, want = np.asarray(got), np.asarray(want)
    n = want.shape[0]
    err = np.linalg.norm((got - want).reshape(n, -1), axis=1)
    return float(np.max(err / np.maximum(np.linalg.norm(want.reshape(n, -1), axis=1), 1.0)))
