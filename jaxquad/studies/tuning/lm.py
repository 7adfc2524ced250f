"""Levenberg-Marquardt on the objective's residuals (Objective.residuals: sum r^2 is the batch mean of J).

A step linearises r at theta, r(theta + delta) ~ r + A delta with the Jacobian A by forward mode (jax.jacfwd: one
tangent per entry of theta, so it costs what the forward pass costs times about the number of gains; reverse mode
would need one pass per residual, thousands), and solves the damped normal equations

    (A^T A + mu D) delta = -A^T r,    D = diag(A^T A) (Marquardt's scaling, floored),

for TRIALS damping values mu_j = mu * DAMPINGS[j] at once; the trial points fly as one batched population on the same
batch, and the best is accepted where it lowers J (mu then shrinks to a third of its mu_j), else theta stays and mu
grows tenfold past the largest trial. A step is capped at MAX_STEP in theta = ln(gain / starting gain). The state is
(theta, mu), so a checkpoint holds theta and mu and resumes exactly.

Written here rather than taken from optimistix.LevenbergMarquardt: the driver steps a method one update at a time,
checkpoints its state as plain arrays and flies every trial of a step as one batched population; optimistix's solver
state carries its linear operators, and its trust-region update tries one damping per step.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jaxquad.core.programs import Compiled, compile_program
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.gain_map import gains_feasible
from jaxquad.studies.tuning.method import IterateMethod, Outcome
from jaxquad.studies.tuning.objective import Objective, TuningBatch, make_objective
from jaxquad.studies.tuning.result import batch_figures, candidate

DAMPINGS = (0.1, 1.0, 10.0, 100.0)
"""The trial dampings of a step, as multiples of mu."""
MU0 = 1e-2
"""The first step's mu."""
DIAGONAL_FLOOR = 1e-2
"""D's entries are at least this times their mean: a gain the residuals hardly feel is not sent far."""
MAX_STEP = 1.0
"""The longest step in theta (2-norm): a factor e on a gain."""


def lm_step(objective: Objective, theta: dict, mu, batch: TuningBatch):
    """One step from (theta, mu): (theta', mu', per-member metrics at theta, the trials' batch means of J (inf where
    their gains break their conditions), which trial was accepted (-1: none), the gradient norm ||2 A^T r||, whether
    theta's gains met their conditions)."""
    flat, unravel = ravel_pytree(theta)

    def residuals(f):
        r, per_member = objective.residuals(unravel(f), batch)
        return r, (r, per_member)

    A, (r, per_member) = jax.jacfwd(residuals, has_aux=True)(flat)
    J = jnp.mean(per_member["objective"])
    g = A.T @ r
    H = A.T @ A
    D = jnp.maximum(jnp.diag(H), DIAGONAL_FLOOR * jnp.mean(jnp.diag(H)) + jnp.finfo(H.dtype).tiny)
    mus = mu * jnp.asarray(DAMPINGS, flat.dtype)

    def trial(m):
        delta = -jnp.linalg.solve(H + m * jnp.diag(D), g)
        n = jnp.linalg.norm(delta)
        return flat + jnp.where(n > MAX_STEP, MAX_STEP / n, 1.0) * delta

    trials = jax.vmap(trial)(mus)
    feasible, metrics = objective.population(jax.vmap(unravel)(trials), batch)
    J_trials = jnp.where(feasible, jnp.mean(metrics["objective"], axis=1), jnp.inf)
    j = jnp.argmin(J_trials)
    accepted = J_trials[j] < J
    new = jnp.where(accepted, trials[j], flat)
    mu = jnp.where(accepted, mus[j] / 3.0, mus[-1] * 10.0)
    ok = gains_feasible(objective.gain_map(theta))
    return unravel(new), mu, per_member, J_trials, jnp.where(accepted, j, -1), 2.0 * jnp.linalg.norm(g), ok


def theta_entries(scenario: Problem, cfg: TuningConfig) -> int:
    """The entries of theta that a [tuning] section tunes (the Jacobian's columns)."""
    return int(ravel_pytree(make_objective(scenario, cfg).gain_map.theta0())[0].size)


class LevenbergMarquardt(IterateMethod):
    """lm (module docstring); beside theta its state holds mu."""

    label = " (lm)"

    def compile(self, program_folder: str | os.PathLike | None, start: int) -> dict[str, Compiled]:
        args = (self.objective, *self.init(), self.batches.train(start))
        self.program = compile_program(lm_step, args, folder=program_folder, dtype=self.objective.dtype)
        return {"update": self.program}

    def beside0(self):
        return jnp.asarray(MU0, ravel_pytree(self.theta0)[0].dtype)

    def rollouts(self, state) -> int:
        return (1 + len(DAMPINGS)) * self.cfg.batch

    def update(self, state, step):
        theta, mu, per_member, J_trials, accepted, grad_norm, feasible = self.program.run(
            (self.objective, *state, self.batches.train(step))
        )
        train = batch_figures(per_member, self.cfg.risk_alpha)
        trials = np.asarray(J_trials)
        return (theta, mu), Outcome(
            train=train,
            feasible=np.concatenate([[bool(feasible)], np.isfinite(trials)]),
            objectives=np.concatenate([[train["objective"]], trials]),
            flown=[candidate(train)],
            rollouts=self.rollouts(state),
            fields={
                "grad_norm": float(grad_norm) if np.isfinite(grad_norm) else None,
                "damping": float(state[1]),
                "accepted": int(accepted),
                "trials": [float(v) if np.isfinite(v) else None for v in trials],
            },
            postfix={
                "loss": f"{train['objective']:.4g}",
                "mu": f"{float(mu):.2g}",
                "err": train["mean_position_error"],
            },
        )
