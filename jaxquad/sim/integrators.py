"""The integrators of the closed loops, together: RK4, ROS2, the adaptive diffrax solvers, the fixed-step driver
that projects onto SO(3) between steps, and the 'exact' step of a controller state under a held measurement.

Adaptive: "dopri5", the explicit Dormand-Prince pair of MATLAB's ode45; "kvaerno5" and "kvaerno3", L-stable ESDIRK
methods for stiff loops (the output-feedback gains are stiff: docs/model.md section 9.7), all diffrax with a PID
step-size controller on rtol and atol. Fixed step: "rk4", the classical Runge-Kutta method, and "ros2", the two-stage
L-stable Rosenbrock-W method of Verwer, Spee, Blom and Hundsdorfer (SIAM J. Sci. Comput. 20, 1999), at a fixed step,
for stiff loops:

    (I - gamma h A) k1 = f(t, y)
    (I - gamma h A) k2 = f(t + h, y + h k1) - 2 k1
    y(t + h) = y + h (3 k1 + k2) / 2,        gamma = 1 + 1/sqrt(2).

It is second order for any matrix A (a W-method; tests/test_rosenbrock.py freezes A for a whole run). So A need not
be the whole Jacobian, nor exact, nor fresh: jaxquad takes A = J[:, S] E_S^T, the Jacobian's columns of the stiff
coordinates S only, by one forward difference each (relative step sqrt(eps): columns to about 1e-8), refreshed every
jacobian_dt, and applies (I - gamma h A)^(-1) through the Woodbury
identity with an |S| x |S| inverse. The coordinates in S are treated implicitly, the rest explicitly. On the
output-feedback loop S is the plant's omega and the controller's omega_hat: the six fast modes (about -1.7e4
+- 2.4e4 i s^-1, docs/model.md section 9.7) live there, the next is at -15 s^-1. Time enters through autonomisation
(t' = 1, its column of A left out), which is exact for a W-method. L-stability damps the fast modes at any h, so
the step is bounded by the accuracy of the slow dynamics, not by their 58 us time constant; in the stiff limit the
error is first order in h (order reduction), as on thesis-6.2.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree

from jaxquad.core.linalg import inverse
from jaxquad.core.parallel import varying_with
from jaxquad.core.so3 import exp as so3_exp
from jaxquad.core.so3 import vee

Array = jax.Array


def _implicit(method):
    """An ESDIRK method whose stage equations are solved by a chord iteration (one Jacobian per stage) at the step
    tolerances; diffrax's default VeryChord (one Jacobian per step) rejects most steps of the output-feedback loop."""
    return lambda rtol, atol: method(root_finder=optx.Chord(rtol=rtol, atol=atol))


ADAPTIVE_SOLVERS = {
    "dopri5": lambda rtol, atol: diffrax.Dopri5(),
    "kvaerno5": _implicit(diffrax.Kvaerno5),
    "kvaerno3": _implicit(diffrax.Kvaerno3),
}
FIXED_STEP_SOLVERS = ("rk4", "ros2")
SOLVERS = (*ADAPTIVE_SOLVERS, *FIXED_STEP_SOLVERS)

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
"""ROS2's gamma: the root of 2 gamma^2 - 4 gamma + 1 = 0 that makes the method L-stable."""


def stiff_indices(y0, names) -> np.ndarray:
    """Flat indices (in ravel_pytree order) of the leaves of y0 whose attribute name or dict key is in names ('all':
    every leaf)."""
    indices: list[int] = []
    start = 0
    for path, leaf in jax.tree_util.tree_flatten_with_path(y0)[0]:
        size = int(np.size(leaf))
        name = getattr(path[-1], "name", getattr(path[-1], "key", None)) if path else None  # attribute or dict key
        if names == "all" or name in names:
            indices.extend(range(start, start + size))
        start += size
    return np.asarray(indices, dtype=np.int64)


class StageMap(NamedTuple):
    """v -> (I - gamma h A)^(-1) v for A = J[:, S] E_S^T, the Jacobian's columns of the stiff coordinates S, by the
    Woodbury identity: v + U N v[S] with U = gamma h J[:, S] and N = (I - gamma h J[S, S])^(-1)."""

    U: Array
    N: Array

    def __call__(self, v: Array, S: np.ndarray) -> Array:
        return v + self.U @ (self.N @ v[S])


def stage_map(f, t, v: Array, h, S: np.ndarray) -> StageMap:
    """The StageMap of df/dv at (t, v), its columns S by forward differences (f at v and each v + eps_i e_i, one vmap).

    Differences, not jax.jvp: the W-method needs no exact A, differences cost one field evaluation per column, and
    reverse mode through them is first order where through jvp columns it is second order (the tune-of update's
    program: 44.6k -> 25.2k StableHLO ops with f(v) in the same vmap)."""
    eps = jnp.sqrt(jnp.finfo(v.dtype).eps) * jnp.maximum(1.0, jnp.abs(v[S]))
    steps = jnp.concatenate([jnp.zeros((1, v.shape[0]), v.dtype), jnp.eye(v.shape[0], dtype=v.dtype)[S] * eps[:, None]])
    F = jax.vmap(lambda e: f(t, v + e))(steps)  # f(v) in the same vmap: one copy of the field in the program
    columns = (F[1:] - F[:1]) / eps[:, None]  # (s, n): rows are J[:, i]
    U = GAMMA * h * columns.T
    return StageMap(U=U, N=inverse(jnp.eye(S.size, dtype=v.dtype) - U[S]))


def ros2_step(f, t: Array, y: Array, h, M: StageMap, S: np.ndarray) -> Array:
    """One ROS2 step of y' = f(t, y) (flat y) from t over h with the stage map M."""
    # Stage i is k_i = M(f(t + c_i h, y + c_i h k_{i-1}) - s_i k_{i-1}) with (c, s) = (0, 0), then (1, 2): a scan over
    # the two stages keeps one copy of the vector field in the program (and in its derivative) instead of two.
    dtype = y.dtype

    def stage(k_prev, cs):
        c, sub = cs
        ch = c * h
        return (k := M(f(t + ch, y + ch * k_prev) - sub * k_prev, S)), k

    k0 = varying_with(jnp.zeros_like(y), y)
    _, (k1, k2) = jax.lax.scan(stage, k0, (jnp.array([0.0, 1.0], dtype), jnp.array([0.0, 2.0], dtype)))
    return y + h * (1.5 * k1 + 0.5 * k2)


def flat_field(field, y0):
    """(v0, f, unravel): y0 as one flat vector, the field y' = field(t, y) as f(t, v) on such vectors, and the map
    from a vector back to y0's pytree."""
    v0, unravel = ravel_pytree(y0)
    return v0, (lambda t, v: ravel_pytree(field(t, unravel(v)))[0]), unravel


def ros2_stepper(field, y0, h: float, stiff="all"):
    """(prepare, step) of ROS2 on the pytree field y' = field(t, y) shaped like y0: prepare(t, y) gives the stage map
    from the Jacobian's columns of the leaves named in `stiff` (stiff_indices) at (t, y); step(t, y, M) takes one step
    of h with it. With no stiff leaf, A = 0 and ROS2 is Heun's explicit method."""
    _, f, unravel = flat_field(field, y0)
    S = stiff_indices(y0, stiff)

    def prepare(t, y):
        return stage_map(f, t, ravel_pytree(y)[0], h, S)

    def step(t, y, M):
        return unravel(ros2_step(f, t, ravel_pytree(y)[0], h, M, S))

    return prepare, step


def _axpy(a, x, y):
    """y + a x for pytrees x, y."""
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(field, t: Array, y, dt):
    """One classical RK4 step of y' = field(t, y) from t over dt (pytree y)."""
    # Stage i evaluates at t + c_i dt, y + c_i dt k_{i-1}, and the step adds dt sum_i b_i k_i. Each stage uses only
    # the one before, so a scan over the stages keeps one copy of the vector field in the program.
    dtype = jnp.asarray(t).dtype
    c = jnp.array([0.0, 0.5, 0.5, 1.0], dtype)
    b = jnp.array([1.0, 2.0, 2.0, 1.0], dtype) / 6.0

    def stage(carry, cb):
        k_prev, acc = carry
        ci, bi = cb
        k = field(t + ci * dt, _axpy(ci * dt, k_prev, y))
        return (k, _axpy(bi, k, acc)), None

    zeros = varying_with(jax.tree.map(jnp.zeros_like, y), y)
    (_, incr), _ = jax.lax.scan(stage, (zeros, zeros), (c, b))
    return _axpy(dt, incr, y)


def fixed_step_method(solver: str, field, y0, dt: float, stiff):
    """(prepare, step) of a fixed-step solver: prepare(t, y) once per output interval (ROS2's Jacobian; nothing for
    RK4), step(t, y, prepared) one step."""
    if solver == "ros2":
        return ros2_stepper(field, y0, dt, stiff)
    return (lambda t, y: ()), (lambda t, y, _: rk4_step(field, t, y, dt))


def fixed_steps(step, y, aux, t_out: Array, substeps: int, dt: float, project):
    """y after `substeps` steps y <- project(step(t, y, aux)) of dt from t_out."""
    return jax.lax.fori_loop(0, substeps, lambda j, yj: project(step(t_out + j * dt, yj, aux)), y)


def solve_adaptive(solver: str, field, y0, ts: Array, rtol: float, atol: float, max_steps: int):
    """(states at ts, solver failed, steps) of y' = field(t, y) from y0 = y(ts[0]) by an ADAPTIVE_SOLVERS method.

    diffrax integrates the flat vector of y's leaves, as ROS2 does: its arithmetic per step (stages, error norm, step
    control, interpolation at ts) is then one array operation where it was one per leaf (thesis-6.1 under dopri5:
    7,183 -> 6,393 StableHLO ops, trace, lower and compile 5.1 -> 4.6 s; thesis-6.2 under kvaerno5: 19,513 -> 16,531
    ops, tracing 12.2 -> 10.1 s). The error norm, an RMS over every entry, is the same either way."""
    v0, f, unravel = flat_field(field, y0)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, v, args: f(t, v)),
        ADAPTIVE_SOLVERS[solver](rtol, atol),
        t0=ts[0],
        t1=ts[-1],
        dt0=None,
        y0=v0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps,
        throw=False,
    )
    return jax.vmap(unravel)(sol.ys), sol.result != diffrax.RESULTS.successful, sol.stats["num_steps"]


def exact_step(rate, t: Array, c, dc, Ts: float | Array):
    """The 'exact' step of a controller state over Ts with its measurement held: every (3, 3) leaf R moves by
    R exp(Ts vee(R^T R')); the other leaves v together by v + Ts phi1(Ts A) v', A = dv'/dv, with
    phi1(Z) = Z^-1 (e^Z - I) from one matrix exponential (exact for their linear parts)."""
    leaves, treedef = jax.tree.flatten(c)
    is_rotation = [leaf.shape == (3, 3) for leaf in leaves]  # the convention: a (3, 3) leaf of c is a rotation (R_hat)
    rates = jax.tree.leaves(dc)
    vectors, unravel = ravel_pytree([leaf for leaf, r in zip(leaves, is_rotation, strict=True) if not r])

    def vector_rate(v):
        it = iter(unravel(v))
        full = treedef.unflatten([leaf if r else next(it) for leaf, r in zip(leaves, is_rotation, strict=True)])
        return ravel_pytree([d for d, r in zip(jax.tree.leaves(rate(t, full)), is_rotation, strict=True) if not r])[0]

    n = vectors.shape[0]
    if n:
        v_dot = ravel_pytree([d for d, r in zip(rates, is_rotation, strict=True) if not r])[0]
        A = jax.jacfwd(vector_rate)(vectors)
        M = jnp.zeros((n + 1, n + 1), vectors.dtype).at[:n, :n].set(Ts * A).at[:n, n].set(Ts * v_dot)
        vectors = vectors + jax.scipy.linalg.expm(M)[:n, n]
    it = iter(unravel(vectors))
    out = [
        leaf @ so3_exp(Ts * vee(leaf.T @ d)) if r else next(it)
        for leaf, d, r in zip(leaves, rates, is_rotation, strict=True)
    ]
    return treedef.unflatten(out)  # type: ignore[attr-defined]  # jax's PyTreeDef alias is no type to mypy
