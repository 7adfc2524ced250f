"""Dryden turbulence: a seeded gust process added to the mean wind, drawn once per run on a fixed time grid.

The Dryden spectra (MIL-F-8785C) with one intensity sigma and one length scale L on every axis, carried past the drone
at the convection speed V = max(||w_mean||, 1 m/s) (Taylor's frozen turbulence; the floor keeps a calm mean wind from
freezing the gusts), T = L / V:

    longitudinal  H_u(s) = sigma sqrt(2T/pi) / (1 + T s),
    lateral and vertical  H_v(s) = H_w(s) = sigma sqrt(T/pi) (1 + sqrt(3) T s) / (1 + T s)^2,

the longitudinal axis along the mean wind's horizontal direction (north in a calm), the lateral axis horizontal to
its right, the vertical axis down. Each filter is sampled exactly on the grid t_k = k GUST_STEP: its state is a
Gauss-Markov chain x_{k+1} = Phi x_k + n_k with Phi = exp(A GUST_STEP) and the covariance of n_k that keeps the
stationary covariance P (A P + P A^T + B q B^T = 0), Q = P - Phi P Phi^T, from a stationary start. So every gust
component has the variance sigma^2 exactly, whatever GUST_STEP is. Between grid points the gust is the Catmull-Rom
cubic through the samples. The draw is a pure function of (key, sigma, L, w_mean): batchable per member and
differentiable in sigma and L.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError

Array = jax.Array

GUST_STEP = 0.01
"""Spacing of the gust grid [s]."""
MIN_CONVECTION_SPEED = 1.0
"""Floor of the convection speed V [m/s]."""


class Turbulence(eqx.Module):
    """The gust process of a plant's air, and, once drawn for a run (draw_gusts), its samples."""

    intensity: Array
    """sigma: the standard deviation of each gust component [m/s] ([wind] intensity)."""
    length_scale: Array
    """L [m] ([wind] length_scale)."""
    key: Array
    """The raw PRNG key (uint32, (2,)) of the draw ([wind] seed, or per member in tuning)."""
    gusts: Array | None = None
    """(n, 3) gust velocities in the inertial NED frame at t_k = k GUST_STEP [m/s]; None until drawn."""


def dryden_filters(sigma: Array, T: Array) -> tuple:
    """((A, C, q) of H_u, (A, C, q) of H_v = H_w): y = C x, x' = A x + e_last n, n white of intensity q, whose
    stationary output variance is sigma^2 (module docstring), for T = L / V [s]."""
    # longitudinal: y = x, x' = -x/T + n; var(x) = q T / 2 = sigma^2 for q = 2 sigma^2 / T
    longitudinal = ((-1.0 / T).reshape(1, 1), jnp.ones((1,), T.dtype), 2.0 * sigma**2 / T)
    # lateral, vertical: x1'' + (2/T) x1' + x1/T^2 = n, y = x1/T^2 + sqrt(3) x1'/T; var(y) = q / T = sigma^2 for
    # q = sigma^2 T
    A = jnp.stack([jnp.stack([jnp.zeros_like(T), jnp.ones_like(T)]), jnp.stack([-1.0 / T**2, -2.0 / T])])
    lateral = (A, jnp.stack([1.0 / T**2, np.sqrt(3.0) / T]), sigma**2 * T)
    return longitudinal, lateral


def _stationary_chain(A: Array, variance_scale: Array, dt: float):
    """(Phi, chol Q, chol P) of the exactly sampled filter x' = A x + B n, B = e_last, white n of intensity
    variance_scale."""
    n = A.shape[0]
    B = jnp.zeros((n, 1), A.dtype).at[-1, 0].set(1.0)
    # A P + P A^T = -B q B^T, by the Kronecker form (n <= 2)
    eye = jnp.eye(n, dtype=A.dtype)
    lhs = jnp.kron(eye, A) + jnp.kron(A, eye)
    P = jnp.linalg.solve(lhs, -(variance_scale * B @ B.T).reshape(-1)).reshape(n, n)
    P = (P + P.T) / 2.0
    Phi = jax.scipy.linalg.expm(A * dt)
    Q = P - Phi @ P @ Phi.T
    Q = (Q + Q.T) / 2.0 + 1e-30 * eye
    return Phi, jnp.linalg.cholesky(Q), jnp.linalg.cholesky(P + 1e-30 * eye)


def _filtered(key: Array, A: Array, C: Array, variance_scale: Array, steps: int) -> Array:
    """(steps,) samples of y = C x of the stationary chain on the grid."""
    Phi, LQ, LP = _stationary_chain(A, variance_scale, GUST_STEP)
    k0, k1 = jax.random.split(key)
    x0 = LP @ jax.random.normal(k0, (A.shape[0],), A.dtype)
    noise = jax.random.normal(k1, (steps - 1, A.shape[0]), A.dtype) @ LQ.T

    def step(x, e):
        x = Phi @ x + e
        return x, C @ x

    _, ys = jax.lax.scan(step, x0, noise)
    return jnp.concatenate([(C @ x0)[None], ys])


def draw_gusts(turbulence: Turbulence, mean_wind: Array, duration: float) -> Turbulence:
    """The turbulence with its gust samples over [0, duration] (module docstring)."""
    dtype = mean_wind.dtype
    steps = int(np.ceil(duration / GUST_STEP)) + 2
    sigma, L = turbulence.intensity, turbulence.length_scale
    ww, horizontal = jnp.dot(mean_wind, mean_wind), mean_wind.at[2].set(0.0)
    hh = jnp.dot(horizontal, horizontal)
    V = jnp.sqrt(jnp.maximum(ww, MIN_CONVECTION_SPEED**2))  # max(||w_mean||, V_min), finite derivatives in a calm
    e_u = jnp.where(hh > 0, horizontal / jnp.sqrt(jnp.where(hh > 0, hh, 1.0)), jnp.array([1.0, 0.0, 0.0], dtype))
    e_w = jnp.array([0.0, 0.0, 1.0], dtype)
    e_v = jnp.cross(e_w, e_u)  # horizontal, to the right of the longitudinal axis (NED: down x north = east)
    (A_u, C_u, q_u), (A_v, C_v, q_v) = dryden_filters(sigma, L / V)
    k_u, k_v, k_w = jax.random.split(turbulence.key, 3)
    u = _filtered(k_u, A_u, C_u, q_u, steps)
    v = _filtered(k_v, A_v, C_v, q_v, steps)
    w = _filtered(k_w, A_v, C_v, q_v, steps)
    gusts = u[:, None] * e_u[None] + v[:, None] * e_v[None] + w[:, None] * e_w[None]
    return dataclasses.replace(turbulence, gusts=gusts)


def gust_at(turbulence: Turbulence, t: Array) -> Array:
    """The gust at time t [m/s]: the Catmull-Rom cubic through the grid samples (through every sample, with a
    continuous first derivative, so that an adaptive solver meets no kink at the grid points; held past the ends)."""
    if turbulence.gusts is None:
        raise JaxquadError("the turbulence has not been drawn for this run (jaxquad.model.turbulence.draw_gusts)")
    g = turbulence.gusts
    n = g.shape[0]
    s = jnp.clip(t / GUST_STEP, 0.0, n - 1.0)
    k = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, n - 2)
    a = s - k
    p0, p1, p2, p3 = (g[jnp.clip(k + i, 0, n - 1)] for i in (-1, 0, 1, 2))
    return p1 + 0.5 * a * ((p2 - p0) + a * ((2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) + a * (3.0 * (p1 - p2) + p3 - p0)))
