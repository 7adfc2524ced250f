"""Whether a path can be flown over [0, horizon]: f_r > 0 (3.10) and r33 > -1 (3.11) at every t, f_r within what
the vehicle's rotors give, and f_min.

The circle, the lemniscate and hover have closed forms (their `extremes` methods, jaxquad.model.reference). Any other
path is sampled here, on a grid that cannot skip a minimum: the grid is doubled until the number of sampled minima of
f_r and of 1 + r33 stops changing and at least 16 samples separate them (so that it resolves the path's own
oscillations), and every sampled minimum is then refined by bisection on the time derivative. A feature narrower than
the grid that adds no sampled minimum could still be missed; the closed forms have no such gap. f_r's maxima are found
the same way, as the minima of -f_r. Host-side: this runs
once, before a flight is compiled.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.core.jets import time_derivatives
from jaxquad.model.dynamics import thrust_direction_and_magnitude
from jaxquad.model.params import QuadrotorModel

Array = jax.Array

FIRST_GRID = 4096
"""Samples of the first grid over the horizon."""
LARGEST_GRID = 2**21
"""The grid stops doubling here; a path whose minima still move is refused (ValueError)."""
BISECTIONS = 60
"""Bisection steps on the derivative per sampled minimum (each halves the bracket)."""
MARGIN = 1e-6
"""A path is infeasible where f_r <= MARGIN m g or 1 + r33 <= MARGIN."""


class Extremes(NamedTuple):
    """The minima over the horizon that decide feasibility, and where they are: arrays from a path's closed forms,
    floats from a sampled grid."""

    f_min: float | Array
    """min f_r [N]."""
    t_f: float | Array
    """Where f_r is smallest [s]."""
    tilt_min: float | Array
    """min (1 + r33), r33 = (R_r)_33 = e3' R_r e3: 0 is upside down."""
    t_tilt: float | Array
    """Where 1 + r33 is smallest [s]."""
    t_not_finite: float | None
    """The first sampled time at which the path or its derivatives are not finite; None if there is none."""
    f_max: float | Array
    """max f_r [N]."""
    t_f_max: float | Array
    """Where f_r is largest [s]."""


def _thrust_and_tilt(path, model: QuadrotorModel, t: Array) -> tuple[Array, Array, Array]:
    """(f_r, 1 + r33, rho_r) at t: r33 is the third entry of r = R_r e3 (3.11)."""
    p0, _, p2 = time_derivatives(path.position, t, 2)
    r, f_r = thrust_direction_and_magnitude(model, p2)
    return f_r, 1.0 + r[2], p0


@jax.jit
def _samples(path, model: QuadrotorModel, ts: Array) -> tuple[Array, Array, Array, Array, Array]:
    """(f_r, f_r', 1 + r33, r33', whether rho_r and f_r are finite) at each of ts."""

    def at(t):
        (f, tilt, p0), (df, dtilt, _) = jax.jvp(lambda s: _thrust_and_tilt(path, model, s), (t,), (jnp.ones_like(t),))
        finite = jnp.all(jnp.isfinite(p0)) & jnp.isfinite(f)
        defined = f > 0.0  # r, and so r33, is undefined where f_r = 0: taken as upside down there (0), as infeasible
        return f, df, jnp.where(defined, tilt, 0.0), jnp.where(defined, dtilt, 0.0), finite

    return jax.vmap(at)(ts)


@jax.jit
def _refine(path, model: QuadrotorModel, lo: Array, hi: Array, which: Array) -> Array:
    """The times in [lo, hi] where the derivative of f_r (which = 0), of 1 + r33 (which = 1) or of -f_r (which = 2)
    changes sign from negative to positive, by bisection: one per bracket."""

    def slope(t, k):
        tangents = jax.jvp(lambda s: _thrust_and_tilt(path, model, s)[:2], (t,), (jnp.ones_like(t),))[1]
        return jnp.where(k == 0, tangents[0], jnp.where(k == 1, tangents[1], -tangents[0]))

    def step(_, bracket):
        a, b = bracket
        mid = 0.5 * (a + b)
        rising = jax.vmap(slope)(mid, which) >= 0.0
        return jnp.where(rising, a, mid), jnp.where(rising, mid, b)

    a, b = jax.lax.fori_loop(0, BISECTIONS, step, (lo, hi))
    return 0.5 * (a + b)


def _padded(x: np.ndarray) -> tuple[np.ndarray, int]:
    """x padded with its last entry to the next power of two (so that few sizes compile), and its length."""
    n = x.shape[0]
    size = 1 << max(n - 1, 1).bit_length()
    return np.concatenate([x, np.full(size - n, x[-1])]), n


def _minima_brackets(slope: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j): the sampled slope is negative at i and positive at j, and negligible (within 1e-9 of its largest
    magnitude, e.g. rounding noise on a flat stretch) between them: a minimum lies in [t_i, t_j]."""
    tol = 1e-9 * float(np.max(np.abs(slope), initial=0.0))
    signed = np.flatnonzero(np.abs(slope) > tol)
    sign = slope[signed] > 0
    turn = np.flatnonzero(~sign[:-1] & sign[1:])
    return signed[turn], signed[turn + 1]


def _grid(path, model: QuadrotorModel, horizon: float) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """The grid over [0, horizon] that resolves the path's minima, and the samples on it."""
    n, previous = FIRST_GRID, None
    while True:
        ts = np.linspace(0.0, horizon, n)
        padded, m = _padded(ts)
        samples = tuple(np.asarray(a)[:m] for a in _samples(path, model, jnp.asarray(padded)))
        if not samples[4].all() or samples[0].min() <= MARGIN * model.m * model.g or samples[2].min() <= MARGIN:
            return ts, samples  # infeasible already: a finer grid would not change that
        counts = (_minima_brackets(samples[1])[0].size, _minima_brackets(samples[3])[0].size)
        if counts == previous and max(counts) <= n // 16:  # stable, and at least 16 samples between minima
            return ts, samples
        if 2 * n > LARGEST_GRID:
            raise JaxquadError(
                f"the path's thrust or attitude still gains minima at {n} samples over [0, {horizon:g}] s (it "
                f"oscillates faster than the grid resolves); shorten the horizon or smooth the path"
            )
        n, previous = 2 * n, counts


def sampled_extremes(path, model: QuadrotorModel, horizon: float) -> Extremes:
    """Extremes of any path with position(t), from the resolving grid and its refined minima."""
    ts, (f, df, tilt, dtilt, finite) = _grid(path, model, float(horizon))
    if not finite.all():
        i = int(np.argmin(finite))
        return Extremes(math.nan, math.nan, math.nan, math.nan, float(ts[i]), math.nan, math.nan)
    slopes = (df, dtilt, -df)
    brackets = [(i, j, k) for k, slope in enumerate(slopes) for i, j in zip(*_minima_brackets(slope), strict=True)]
    times, candidates = ts, [(f, tilt)]
    if brackets:
        first, last, which = (np.array(a) for a in zip(*brackets, strict=True))
        (lo, m), (hi, _), (kind, _) = _padded(ts[first]), _padded(ts[last]), _padded(which)
        t_star = np.asarray(_refine(path, model, jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(kind)))[:m]
        padded, n = _padded(t_star)
        f_star, _, tilt_star, _, ok = (np.asarray(a)[:n] for a in _samples(path, model, jnp.asarray(padded)))
        times = np.concatenate([ts, t_star[ok]])
        candidates.append((f_star[ok], tilt_star[ok]))
    f_all = np.concatenate([c[0] for c in candidates])
    tilt_all = np.concatenate([c[1] for c in candidates])
    i, j, k = int(np.argmin(f_all)), int(np.argmin(tilt_all)), int(np.argmax(f_all))
    return Extremes(
        float(f_all[i]), float(times[i]), float(tilt_all[j]), float(times[j]), None, float(f_all[k]), float(times[k])
    )
