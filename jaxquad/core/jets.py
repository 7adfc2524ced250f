"""Time derivatives along a flow by nested forward-mode autodiff (jax.jvp): what Appendix A derives by hand."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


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
