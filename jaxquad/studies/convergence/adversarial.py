"""The convergence study's adversarial search: gradient ascent on a start's final error with respect to the initial
state, by jax.grad through the whole flight, from the study's worst starts that did not diverge.

The search moves the initial plant state: R to R exp(S(phi)), so that it stays on SO(3), and the position, the
inertial velocity and the body rate by offsets, projected back so that the position and velocity errors stay in
their [convergence] balls and the rate within `rate` of where it began. It climbs J, the log of the error measure
(4.3) averaged over the last `window` of the horizon (large where a start converges late or not at all), along the
normalised gradient with backtracking (search): only steps that raise J are kept, so its final error is never below
its starting one. A gradient that is not finite counts as zero (and is counted). Each end is placed against the
undesired equilibria (its attitude error's distance to the rotation by pi about e1, e2, e3) and classed
(FAILURE_CLASSES).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core import so3
from jaxquad.core.interrupts import stop_if_interrupted
from jaxquad.model.dynamics import PlantState
from jaxquad.model.reference import reference_state
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.loop import control_args
from jaxquad.studies.convergence.study import (
    EQUILIBRIA,
    OUTCOMES,
    RESULTS,
    ConvergenceBase,
    ConvergenceSpec,
    fly_from,
    outcome,
    plant_start,
)

STEPS = 30
STEP = 0.05
"""The first step's length (in rad, m, m/s and rad/s together)."""
GROW = 1.5
"""A kept step's next one is this much longer."""
NEAR = 0.1
"""An end within this distance [rad] of an undesired equilibrium is "near" it."""
FAILURE_CLASSES = {
    "near an undesired equilibrium": f"the end's R_e lies within {NEAR} rad of a rotation by pi about e1, e2 or e3",
    "inverted, position runs off": "not converged, more than pi/2 from R_e = I at the start: the thrust points down "
    "for a while and the position error grows past what the horizon brings back",
    "slow translational recovery": "not converged, attitude error below pi/2: the position error is still in its "
    "saturated recovery at the horizon",
    "slowest converging": "still converged: the search raised its late error but found no failure",
}
"""How the end of a search is classed, in this order."""
FLIPS = np.stack([np.diag(d) for d in ((1.0, -1.0, -1.0), (-1.0, 1.0, -1.0), (-1.0, -1.0, 1.0))])


class Start(eqx.Module):
    """A search's start: the plant state it began from and the reference's position and velocity at t = 0."""

    x0: PlantState
    rho_r: jax.Array
    v_r: jax.Array


def _moved(start: Start, radii, theta: dict) -> PlantState:
    """The initial state moved by theta, its errors projected into the balls."""

    def clip(v, r):
        n = so3.safe_norm(v)  # finite gradient at v = 0, where a search starts its rate offset
        return jnp.where(n > r, v * (r / jnp.where(n > 0, n, 1.0)), v)

    x0 = start.x0
    R = x0.R @ so3.exp(theta["phi"])
    rho = start.rho_r + clip(x0.rho - start.rho_r + theta["d_rho"], radii[0])
    velocity = start.v_r + clip(x0.R @ x0.nu - start.v_r + theta["d_v"], radii[1])
    return PlantState(rho=rho, nu=R.T @ velocity, R=R, omega=x0.omega + clip(theta["d_omega"], radii[2]))


def final_error(base: ConvergenceBase, start: Start, radii, theta: dict, key):
    """(J, the moved start's RESULTS)."""
    r, results = fly_from(base, _moved(start, radii, theta), key)
    ts = r.ts
    late = ts >= ts[-1] - base.window * (ts[-1] - ts[0])
    J = jnp.log(jnp.sum(jnp.where(late, r.series.error_measure, 0.0)) / jnp.sum(late) + 1e-12)
    return J, results


@eqx.filter_jit
def starts_of(base: ConvergenceBase, R_e, d_rho, d_v, omega_e) -> Start:
    """The searches' starts (vmapped over the error tuples of error_starts)."""
    ref = reference_state(base.params.reference.path, base.params.model, jnp.zeros((), R_e.dtype))
    x0 = jax.vmap(lambda *a: plant_start(base.loop.controller, base.params, *a))(R_e, d_rho, d_v, omega_e)
    n = R_e.shape[0]
    return Start(x0=x0, rho_r=jnp.broadcast_to(ref.rho_r, (n, 3)), v_r=jnp.broadcast_to(ref.rho_r_dot, (n, 3)))


@eqx.filter_jit
def initial_attitude_error(base: ConvergenceBase, start: Start, radii, theta: dict) -> jax.Array:
    """The controller's R_e at t = 0 of each moved start."""
    ctrl, p = base.loop.controller, base.params

    def one(start, theta):
        y = exact_measurement(jnp.zeros(()), _moved(start, radii, theta))
        return ctrl.errors(control_args(p), y, ctrl.init(control_args(p), y)).R_e

    return jax.vmap(one)(start, theta)


@eqx.filter_jit
def start_outcome(base: ConvergenceBase, start: Start, radii, theta: dict, keys):
    """J, RESULTS and the gradient of J at theta for every search (a gradient that is not finite: zero, flagged)."""

    def one(start, th, key):
        (J, results), g = jax.value_and_grad(lambda t: final_error(base, start, radii, t, key), has_aux=True)(th)
        bad = ~jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(g)]))
        return J, results, jax.tree.map(lambda v: jnp.where(bad, 0.0, v), g), bad

    return jax.vmap(one, in_axes=(0, 0, None if keys is None else 0))(start, theta, keys)


def gradient_search(
    base: ConvergenceBase, spec: ConvergenceSpec, starts: tuple, keys, steps: int = STEPS
) -> list[dict]:
    """Gradient ascent with backtracking from K starts (error tuples (K, ...) as error_starts gives them; keys (K,)
    or None): each search steps STEP along its normalised gradient, keeps a step that raises J (and lengthens the
    next by GROW), and otherwise stays and halves it. One report per search: its start and its end."""
    start = starts_of(base, *(jnp.asarray(a) for a in starts))
    K, dtype = start.rho_r.shape[0], start.rho_r.dtype
    radii = jnp.asarray([spec.position, spec.velocity, spec.rate], dtype)
    theta = {k: np.zeros((K, 3)) for k in ("phi", "d_rho", "d_v", "d_omega")}
    here = jax.tree.map(np.asarray, start_outcome(base, start, radii, theta, keys))
    first, eta, nonfinite, history = (theta, *here), np.full(K, STEP), np.asarray(here[3], int), [here[0]]
    for _ in range(steps):
        stop_if_interrupted()
        J, results, g, bad = here
        norm = np.sqrt(sum(np.sum(v**2, axis=1) for v in g.values()))
        direction = {k: v / np.where(norm > 0, norm, 1.0)[:, None] for k, v in g.items()}
        proposal = {k: theta[k] + eta[:, None] * direction[k] for k in theta}
        there = jax.tree.map(np.asarray, start_outcome(base, start, radii, proposal, keys))
        nonfinite += there[3]
        up = there[0] > J
        pick = lambda new, old, up=up: np.where(up.reshape((-1,) + (1,) * (np.ndim(new) - 1)), new, old)  # noqa: E731
        theta, here = jax.tree.map(pick, proposal, theta), jax.tree.map(pick, there, here)
        eta = np.where(up, GROW * eta, 0.5 * eta)
        history.append(here[0])
    R_e = {
        name: np.asarray(initial_attitude_error(base, start, radii, th))
        for name, th in (("start", first[0]), ("end", theta))
    }
    ends = {"theta": theta, "J": here[0], "results": here[1]}
    starts_ = {"theta": first[0], "J": first[1], "results": first[2]}
    stacked = np.stack(history, axis=1)
    return [_report(k, starts_, ends, R_e, stacked[k], int(nonfinite[k])) for k in range(K)]


def _state(s: dict, R_e: np.ndarray, k: int) -> dict:
    res = {name: v[k] for name, v in s["results"].items()}
    return {
        "J": float(s["J"][k]),
        "outcome": OUTCOMES[int(outcome(res))],
        **{n: (bool(res[n]) if n in ("converged", "diverged") else float(res[n])) for n in RESULTS},
        "move": {n: v[k].tolist() for n, v in s["theta"].items()},
        "R_e_rotation_vector": np.asarray(so3.log(jnp.asarray(R_e[k]))).tolist(),
        "distance_to_equilibria": {
            e: float(np.asarray(so3.rotation_angle(jnp.asarray(F.T @ R_e[k]))))
            for e, F in zip(EQUILIBRIA, FLIPS, strict=True)
        },
    }


def _report(k: int, first: dict, best: dict, R_e: dict, history: np.ndarray, nonfinite: int) -> dict:
    start, end = _state(first, R_e["start"], k), _state(best, R_e["end"], k)
    nearest = min(end["distance_to_equilibria"], key=end["distance_to_equilibria"].get)
    if end["distance_to_equilibria"][nearest] <= NEAR:
        kind = "near an undesired equilibrium"
    elif end["outcome"] != "converged":
        kind = "inverted, position runs off" if end["initial_angle"] > np.pi / 2 else "slow translational recovery"
    else:
        kind = "slowest converging"
    return {
        "start": start,
        "end": end,
        "J_history": history.tolist(),
        "nonfinite_gradients": nonfinite,
        "nearest_equilibrium": nearest,
        "distance_to_nearest": end["distance_to_equilibria"][nearest],
        "failure_class": kind,
    }


def worst_starts(doc: dict, K: int) -> np.ndarray:
    """The indices of the K worst starts that did not diverge and are not an undesired equilibrium itself:
    undecided ones by their final position error, then converged ones by their time to converge."""
    s = doc["per_start"]
    ok = ~s["diverged"] & (s["class"] >= len(EQUILIBRIA))
    key = np.where(s["converged"], s["time_to_converge"], 1e6 + s["final_position_error"])
    order = np.argsort(-np.where(ok, key, -np.inf), kind="stable")
    return order[: min(K, int(ok.sum()))]
