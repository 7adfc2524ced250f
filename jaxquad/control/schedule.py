"""Gain schedules: a gain that changes along the flight, g(t) = g0 exp(s(t)), s a cubic spline through K knot values
([tuning] schedule; docs/tuning.md, Schedules).

Over the path's phase the spline is periodic with the path's period 2 pi / w, K knots equally spaced over it; over
time it is a natural spline on K knots spread evenly over [0, horizon]. Both are C^2, so the feed-forward of (4.21),
(4.30), whose f_d'' differentiates the gains twice along the flight, stays continuous. A schedule whose knots are all
equal is that constant factor exactly: s is written as y_1 + S(y - y_1), and a spline of zeros is zero.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError

Array = jax.Array

OVER = ("phase", "time")
"""'phase': periodic over the path's period; 'time': over the flight's horizon."""


@functools.cache
def _curvature(knots: int, periodic: bool) -> np.ndarray:
    """(K, K) A with m = A y: m_i = h^2 M_i / 6 for the spline's second derivatives M through y at knots h apart
    ((m_(i-1) + 4 m_i + m_(i+1)) = y_(i-1) - 2 y_i + y_(i+1); periodic indices wrap, a natural spline has m = 0 at
    its ends)."""
    K = knots
    if K == 1 or (not periodic and K == 2):
        return np.zeros((K, K))
    if periodic:
        C, D = np.zeros((K, K)), np.zeros((K, K))
        for i in range(K):
            for j, (c, d) in ((i - 1, (1.0, 1.0)), (i, (4.0, -2.0)), (i + 1, (1.0, 1.0))):
                C[i, j % K] += c
                D[i, j % K] += d
        return np.linalg.solve(C, D)
    n = K - 2  # interior knots
    C = 4.0 * np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)
    D = np.zeros((n, K))
    for i in range(n):
        D[i, i : i + 3] = (1.0, -2.0, 1.0)
    A = np.zeros((K, K))
    A[1:-1] = np.linalg.solve(C, D)
    return A


def spline(y: Array, x: Array, span: Array, periodic: bool) -> Array:
    """The cubic spline through y (K,) at x: periodic with knots span / K apart (x taken modulo span), or natural on
    [0, span] with knots span / (K - 1) apart (x clamped to it)."""
    K = y.shape[-1]
    if K == 1:
        return jnp.zeros_like(x)
    A = jnp.asarray(_curvature(K, periodic), y.dtype)
    if periodic:
        h = span / K
        s = jnp.mod(x, span) / h
        i = jnp.clip(jnp.floor(s), 0, K - 1)
        j = jnp.mod(i + 1, K)
    else:
        h = span / (K - 1)
        s = jnp.clip(x, 0.0, span) / h
        i = jnp.clip(jnp.floor(s), 0, K - 2)
        j = i + 1
    u = s - i
    i, j = i.astype(jnp.int32), j.astype(jnp.int32)
    v = 1.0 - u
    m_i, m_j = A[i] @ y, A[j] @ y  # the two curvatures the segment uses: O(K) per evaluation, not A @ y's O(K^2)
    return v * y[i] + u * y[j] + (v**3 - v) * m_i + (u**3 - u) * m_j


class GainSchedule(eqx.Module):
    """Scheduled gains: each named gain times exp(s_name(t)), s the spline through its knots (log factors)."""

    knots: dict[str, Array]
    """{gain name: (K,) the spline's values at the knots} (theta of jaxquad.studies.tuning.gain_map)."""
    span: Array
    """The path's period 2 pi / w ('phase') or the horizon ('time') [s]."""
    periodic: bool = eqx.field(static=True)
    """True over the phase, False over time."""

    def factors(self, t: Array) -> dict[str, Array]:
        """{name: exp(y_1 + S(y - y_1))(t)}: exactly exp(y_1) when every knot equals y_1."""
        return {n: jnp.exp(y[0] + spline(y - y[0], t, self.span, self.periodic)) for n, y in self.knots.items()}


def schedule_span(over: str, path, horizon: float) -> float:
    """GainSchedule.span of a path: its period 2 pi / w over the phase (circle and lemniscate), the horizon over time.

    Raises:
        JaxquadError: an unknown `over`, or 'phase' on a path without a period (hover, a user path).
    """
    if over not in OVER:
        raise JaxquadError(f"[tuning] schedule over = {over!r} is unknown; choose one of {OVER}")
    if over == "time":
        return float(horizon)
    rate = getattr(path, "rate", None)
    if rate is None:
        raise JaxquadError(
            f"[tuning] schedule over = 'phase' needs a periodic path (a circle or a lemniscate), not a "
            f"{type(path).__name__}: schedule over 'time'"
        )
    return float(2.0 * np.pi / float(rate))
