"""The plant side's count of vehicles: one drone, or N drones (3.24) flown together, their plant states, plant
parameters, commands and noise keys stacked on a leading drone axis. A loop flies its fleet; which controller steers
it (one drone's, or a formation's: jaxquad.control.formation) is the loop's other half.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

Array = jax.Array


class Fleet(eqx.Module):
    """size drones stacked on a leading axis, or one drone without that axis (size 0)."""

    size: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        if self.size == 1 or self.size < 0:
            raise ValueError(f"Fleet(size={self.size}): size is 0 (one drone, no drone axis) or N >= 2")

    def each(self, fn, in_axes=0):
        """fn vmapped over the drone axis (in_axes as jax.vmap's); fn itself for one drone."""
        return jax.vmap(fn, in_axes=in_axes) if self.size else fn

    def keys(self, key: Array) -> Array:
        """One noise key per drone (fold_in by drone index); the key itself for one drone."""
        return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(self.size)) if self.size else key


ONE = Fleet()
"""One drone."""
