"""Stiffness of a closed loop: the Jacobian of its vector field by jax.jacfwd, its eigenvalues, the fastest time
constant, the largest stable steps of forward Euler and of classical RK4 on the linearisation, and the spectral
radius of ROS2's step there (L-stable: no step bound, but its W-matrix holds only the stiff states' columns)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jaxquad.sim.continuous import closed_loop_field
from jaxquad.sim.integrators import GAMMA, stiff_indices
from jaxquad.sim.rollout import with_drawn_gusts
from jaxquad.sim.settings import LoopParams

NEUTRAL_FRACTION = 1e-6
"""Eigenvalues with Re > -NEUTRAL_FRACTION max|lambda| count as neutral (the directions off SO(3) of the 9-entry
rotation matrices, and slow modes): they limit no explicit step and are left out of the step bounds."""


@eqx.filter_jit
def closed_loop_jacobian(controller, params: LoopParams, t, x, c) -> jax.Array:
    """d(field)/d(state) at (t, x, c), on the flattened state (plant leaves first, then the controller's)."""
    field = closed_loop_field(controller, params)
    flat, unravel = ravel_pytree((x, c))
    return jax.jacfwd(lambda v: ravel_pytree(field(t, unravel(v)))[0])(flat)


def _rk4_amplification(z: np.ndarray) -> np.ndarray:
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


def rk4_step_bound(lam: complex, iters: int = 200) -> float:
    """The largest h with |R(h lam)| <= 1 for RK4's stability function R, by bisection along the ray h lam."""
    lo, hi = 0.0, 4.0 / abs(lam)  # RK4's region lies inside |z| < 2.8
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _rk4_amplification(np.asarray(mid * lam)) <= 1.0 else (lo, mid)
    return lo


def ros2_amplification(A: np.ndarray, h: float, S: np.ndarray) -> np.ndarray:
    """The matrix of one ROS2 step (jaxquad.sim.integrators.ros2_step) of y' = A y over h, its W-matrix A's columns
    S."""
    eye = np.eye(A.shape[0])
    W = np.zeros_like(A)
    W[:, S] = A[:, S]
    M = np.linalg.inv(eye - GAMMA * h * W)
    k1 = M @ A
    k2 = M @ (A @ (eye + h * k1) - 2.0 * k1)
    return eye + h * (1.5 * k1 + 0.5 * k2)


def stiffness(
    controller, params: LoopParams, t, x, c, ros2_dt: float = 0.005, stiff_states=("omega", "omega_hat")
) -> dict:
    """Eigen-analysis of the closed-loop Jacobian at one instant (plain values, JSON-ready).

    forward_euler_step_bound_s = min 2 |Re lam| / |lam|^2 over the non-neutral eigenvalues (|1 + h lam| <= 1);
    rk4_step_bound_s the same for RK4's stability polynomial; fastest_time_constant_s = 1 / max(-Re lam);
    ros2_spectral_radius that of ros2_amplification at ros2_dt with the stiff_states' columns (<= 1: stable).
    """
    A = np.asarray(closed_loop_jacobian(controller, params, jnp.asarray(t, dtype=x.rho.dtype), x, c), dtype=np.float64)
    S = stiff_indices((x, c), stiff_states)
    lam = np.linalg.eigvals(A)
    order = np.argsort(-np.abs(lam))
    lam = lam[order]
    scale = float(np.max(np.abs(lam)))
    damped = lam[lam.real < -NEUTRAL_FRACTION * scale]
    return {
        "t": float(t),
        "state_dimension": int(A.shape[0]),
        "eigenvalues_top6": [[float(v.real), float(v.imag)] for v in lam[:6]],
        "fastest_abs": scale,
        "fastest_time_constant_s": float(1.0 / np.max(-damped.real)),
        "max_real_part": float(np.max(lam.real)),
        "neutral_modes": int(lam.size - damped.size),
        "forward_euler_step_bound_s": float(np.min(2.0 * np.abs(damped.real) / np.abs(damped) ** 2)),
        "rk4_step_bound_s": float(min(rk4_step_bound(complex(v)) for v in damped)),
        "ros2_dt_s": float(ros2_dt),
        "ros2_stiff_states": stiff_states if stiff_states == "all" else list(stiff_states),
        "ros2_spectral_radius": float(np.max(np.abs(np.linalg.eigvals(ros2_amplification(A, ros2_dt, S))))),
    }


def stiffness_table(reports: list[dict]) -> str:
    """A plain-text table of stiffness() reports side by side (one column per instant)."""
    rows = [("t [s]", [f"{r['t']:g}" for r in reports])]
    for i in range(6):
        rows.append(
            (
                f"eigenvalue {i + 1} (by |lambda|)",
                [f"{re:.6g} {'+-'[im < 0]} {abs(im):.6g}i" for re, im in (r["eigenvalues_top6"][i] for r in reports)],
            )
        )
    rows += [
        ("fastest |lambda| [1/s]", [f"{r['fastest_abs']:.6g}" for r in reports]),
        ("fastest time constant [s]", [f"{r['fastest_time_constant_s']:.4g}" for r in reports]),
        ("largest Re lambda [1/s]", [f"{r['max_real_part']:.3g}" for r in reports]),
        ("forward Euler step bound [s]", [f"{r['forward_euler_step_bound_s']:.4g}" for r in reports]),
        ("RK4 step bound [s]", [f"{r['rk4_step_bound_s']:.4g}" for r in reports]),
        (
            f"ROS2 spectral radius at {reports[0]['ros2_dt_s']:g} s",
            [f"{r['ros2_spectral_radius']:.10g}" for r in reports],
        ),
        ("neutral modes (left out)", [str(r["neutral_modes"]) for r in reports]),
    ]
    w = max(len(k) for k, _ in rows)
    cw = max(len(v) for _, vs in rows for v in vs)
    return "\n".join(f"{k:<{w}}  " + "  ".join(f"{v:>{cw}}" for v in vs) for k, vs in rows)


def rollout_stiffness(controller, params: LoopParams, sim, rollout, member: int = 0) -> list[dict]:
    """stiffness() of one member of a batched rollout (states kept) at its first and its last output time (under the
    gusts the rollout flew)."""
    params = with_drawn_gusts(params, sim.duration)
    at = lambda tree, i: jax.tree.map(lambda a: a[member, i], tree)  # noqa: E731
    no_state = jnp.zeros((0,))  # a controller without state keeps none
    c = lambda i: no_state if rollout.controller_state is None else at(rollout.controller_state, i)  # noqa: E731
    return [
        stiffness(
            controller,
            params,
            rollout.ts[member, i],
            at(rollout.x, i),
            c(i),
            ros2_dt=sim.dt,
            stiff_states=sim.stiff_states,
        )
        for i in (0, -1)
    ]
