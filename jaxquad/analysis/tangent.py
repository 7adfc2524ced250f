"""Local coordinates of the loops' state pytrees, and Jacobians in them.

A (3, 3) leaf is a rotation (the plant's R, the observer's R_hat): it is perturbed on the right, R_0 exp(S(delta))
(2.10), and a nearby R is read back as vee of the skew part of R_0^T R, which is delta to first order. Every other
floating leaf is perturbed and read back by addition. So a rotation takes three coordinates, not nine, and SO(3) adds
no spurious directions to a Jacobian. `map_jacobian` differentiates a map (the sampled loop's one-sample map) in these
coordinates, `field_jacobian` a vector field (the continuous loop), both with respect to an input vector too.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.so3 import exp as so3_exp
from jaxquad.core.so3 import vee

Array = jax.Array


def is_rotation(leaf) -> bool:
    """The convention of the loops' states: a (3, 3) leaf is a rotation matrix."""
    return leaf.shape == (3, 3)


def floating(path, leaf) -> bool:
    """The default choice of leaves to perturb: every floating-point leaf (not counters or keys)."""
    return bool(jnp.issubdtype(leaf.dtype, jnp.floating))


def _name(path) -> str:
    """A leaf's path as dotted attribute names (x.rho, c.R_hat, estimator.euler); '' for a tree that is one leaf."""
    parts = []
    for k in path:
        parts.append(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))))
    return ".".join(parts)


class Chart:
    """The local coordinates of a pytree about one point of it (the module docstring): `active` picks the leaves
    that get coordinates (default: the floating ones); the others are held at the point's values."""

    def __init__(self, point: Any, active: Callable[[Any, Any], bool] = floating):
        paths, self.treedef = jax.tree_util.tree_flatten_with_path(point)
        self.leaves = [leaf for _, leaf in paths]
        self.active = [active(path, leaf) for path, leaf in paths]
        self.names = [_name(path) for (path, _), a in zip(paths, self.active, strict=True) if a]
        """The active leaves' dotted names, in coordinate order."""
        self.sizes = [
            3 if is_rotation(leaf) else leaf.size for leaf, a in zip(self.leaves, self.active, strict=True) if a
        ]
        """Their numbers of coordinates."""
        self.size = int(sum(self.sizes))
        self._splits = np.cumsum(self.sizes)[:-1].tolist()

    def perturb(self, delta: Array) -> Any:
        """The point moved by the coordinates delta (size,)."""
        parts = iter(jnp.split(delta, self._splits))
        out = []
        for leaf, a in zip(self.leaves, self.active, strict=True):
            if not a:
                out.append(leaf)
            elif is_rotation(leaf):
                out.append(leaf @ so3_exp(next(parts)))
            else:
                out.append(leaf + next(parts).reshape(leaf.shape))
        return self.treedef.unflatten(out)  # type: ignore[attr-defined]  # jax's PyTreeDef alias is no type to mypy

    def coordinates(self, new: Any, ref: Any) -> Array:
        """The coordinates (size,) of `new` about `ref`, two trees of the point's structure."""
        out = []
        for leaf, r, a in zip(jax.tree.leaves(new), jax.tree.leaves(ref), self.active, strict=True):
            if a:
                out.append(vee(0.5 * (r.T @ leaf - leaf.T @ r)) if is_rotation(leaf) else (leaf - r).ravel())
        return jnp.concatenate(out) if out else jnp.zeros((0,), self.leaves[0].dtype)

    def rows(self, name: str) -> np.ndarray:
        """The coordinate indices of the active leaf `name`."""
        start = int(sum(self.sizes[: self.names.index(name)]))
        return np.arange(start, start + self.sizes[self.names.index(name)])


def map_jacobian(fn, point, u0: Array, active: Callable[[Any, Any], bool] = floating) -> Array:
    """[d fn / d point, d fn / d u] at (point, u0), (n_out, n + m): fn(tree, u) -> tree, each tree in the local
    coordinates of its value at the point (Chart with `active` for both)."""
    chart = Chart(point, active)
    nominal = fn(point, u0)
    out = Chart(nominal, active)
    n = chart.size

    def moved(v):
        return out.coordinates(fn(chart.perturb(v[:n]), u0 + v[n:]), nominal)

    return jax.jacfwd(moved)(jnp.zeros(n + u0.shape[0], u0.dtype))


def field_jacobian(field, point, u0: Array) -> Array:
    """[A, B] (n, n + m) of a vector field field(tree, u) -> tree' (a tree of point's structure) at (point, u0): the
    variational equation delta' = A delta + B du about the solution through the point, in its local coordinates.
    A rotation's coordinates move with the nominal as well, d/dt vee(skew(R_0^T R)) with R_0' the field at the
    point, which gives delta' = delta_omega - omega_0 x delta for the plant's R."""
    chart = Chart(point)
    rate0 = field(point, u0)
    n = chart.size

    def rate(v):
        x = chart.perturb(v[:n])
        return jax.jvp(chart.coordinates, (x, point), (field(x, u0 + v[n:]), rate0))[1]

    return jax.jacfwd(rate)(jnp.zeros(n + u0.shape[0], u0.dtype))
