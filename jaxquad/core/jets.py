"""Time derivatives along a flow, what Appendix A derives by hand: by nested forward-mode autodiff (jax.jvp), which
the model (the path's derivatives) and the controllers (state feedback's f_d chain in a formation, output feedback's
with integral action; elsewhere they take Appendix A in closed form, jaxquad.control.chain) use, and by Taylor mode
(jax.experimental.jet), its independent oracle.

Nested jvp gives the smaller programs here: on the output-feedback law with integral action (the path to 4th order,
the f_d chain to 2nd), Taylor mode lowers to 20-63 % more StableHLO, compiles in about the same time or longer, and
runs between 23 % faster and 24 % slower over two runs, forward and under reverse mode (benchmarks/jets.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.experimental.jet import jet as _jet


def flow_derivatives(fn: Callable[[Any], Any], x: Any, flow: Callable[[Any], Any], order: int) -> tuple:
    """(fn(x), d/dt fn, ..., d^order/dt^order fn) along the flow x' = flow(x).

    The k-th derivative is the jvp of the (k-1)-th along flow(x); because flow is differentiated too, this is the total
    time derivative, e.g. d^2/dt^2 fn = D^2fn[flow, flow] + Dfn[Dflow flow].

    Args:
        fn: a function of the state pytree x.
        x: the point (a pytree; include the time as one of its leaves for time-varying fn).
        flow: the vector field, returning a pytree of x's structure (the time leaf's rate is 1).
        order: how many derivatives.
    """

    def jet(k: int) -> Callable[[Any], tuple]:
        if k == 0:
            return lambda y: (fn(y),)
        lower = jet(k - 1)

        def with_next(y):
            primals, tangents = jax.jvp(lower, (y,), (flow(y),))
            return primals + (tangents[-1],)

        return with_next

    return jet(order)(x)


def time_derivatives(fn: Callable[[jax.Array], Any], t: jax.Array, order: int) -> tuple:
    """(fn(t), fn'(t), ..., fn^(order)(t)) of a function of time alone."""
    return flow_derivatives(fn, t, jnp.ones_like, order)


def _taylor(fn: Callable[[Any], Any], x: Any, series: list[list[jax.Array]]) -> tuple:
    """(fn(x), its derivatives 1..k) along the curve through x whose leaves have the derivatives `series` (one list
    of k per leaf), by jax.experimental.jet (which takes arrays, not pytrees: the leaves go in one by one)."""
    leaves, treedef = jax.tree.flatten(x)
    out_tree = []

    def flat(*args):
        out, tree = jax.tree.flatten(fn(jax.tree.unflatten(treedef, list(args))))
        out_tree.append(tree)
        return out

    primals, terms = _jet(flat, leaves, series)
    k = len(series[0]) if series else 0
    return (
        jax.tree.unflatten(out_tree[0], primals),
        *(jax.tree.unflatten(out_tree[0], [t[j] for t in terms]) for j in range(k)),
    )


def taylor_flow_derivatives(fn: Callable[[Any], Any], x: Any, flow: Callable[[Any], Any], order: int) -> tuple:
    """flow_derivatives by Taylor mode: x's derivatives x^(k) = d^(k-1)/dt^(k-1) flow(x(t)) one order at a time
    (jet of flow on the k - 1 known ones), then fn's by one jet of order `order`."""
    leaves = jax.tree.leaves(x)
    series: list[list[jax.Array]] = [[] for _ in leaves]
    for k in range(order):
        rate = jax.tree.leaves(flow(x)) if k == 0 else jax.tree.leaves(_taylor(flow, x, series)[k])
        for s, leaf, r in zip(series, leaves, rate, strict=True):
            s.append(jnp.broadcast_to(r, jnp.shape(leaf)).astype(jnp.result_type(leaf)))
    return _taylor(fn, x, series)


def taylor_time_derivatives(fn: Callable[[jax.Array], Any], t: jax.Array, order: int) -> tuple:
    """time_derivatives by Taylor mode: t's own series is (1, 0, ..., 0)."""
    return _taylor(fn, t, [[jnp.ones_like(t)] + [jnp.zeros_like(t)] * (order - 1)])
