"""L-BFGS on the fixed training batch: optax.lbfgs (memory LBFGS_MEMORY) with its zoom line search (strong Wolfe
conditions), on the batch's J as adam's gradient gives it. The line search's value and gradient at the accepted point
start the next step (optax.value_and_grad_from_state); the iterate's per-member metrics come from a forward pass of
their own. The state is (theta, optimiser state), as adam's."""

from __future__ import annotations

import os

import numpy as np
import optax

from jaxquad.core.programs import Compiled, compile_program
from jaxquad.studies.tuning.gain_map import gains_feasible
from jaxquad.studies.tuning.method import IterateMethod, Outcome
from jaxquad.studies.tuning.objective import Objective, TuningBatch
from jaxquad.studies.tuning.result import batch_figures, candidate

LBFGS_MEMORY = 10
"""Curvature pairs kept (optax's default)."""


def make_lbfgs() -> optax.GradientTransformationExtraArgs:
    return optax.lbfgs(memory_size=LBFGS_MEMORY)


def lbfgs_step(objective: Objective, theta: dict, opt_state, batch: TuningBatch):
    """One L-BFGS step: (theta', opt_state', per-member metrics at theta, the gradient norm, whether theta's gains met
    their conditions)."""
    value_fn = lambda th: objective(th, batch)[0]  # noqa: E731
    value, grad = optax.value_and_grad_from_state(value_fn)(theta, state=opt_state)
    updates, opt_state = make_lbfgs().update(grad, opt_state, theta, value=value, grad=grad, value_fn=value_fn)
    per_member = objective.members(theta, batch)
    feasible = gains_feasible(objective.gain_map(theta))
    return optax.apply_updates(theta, updates), opt_state, per_member, optax.tree.norm(grad), feasible


class Lbfgs(IterateMethod):
    """lbfgs (module docstring)."""

    label = " (lbfgs)"

    def __init__(self, objective, cfg, batches):
        super().__init__(objective, cfg, batches)
        self.optimizer = make_lbfgs()

    def compile(self, program_folder: str | os.PathLike | None, start: int) -> dict[str, Compiled]:
        args = (self.objective, *self.init(), self.batches.train(start))
        self.program = compile_program(lbfgs_step, args, folder=program_folder, dtype=self.objective.dtype)
        return {"update": self.program}

    def beside0(self):
        return self.optimizer.init(self.theta0)

    def update(self, state, step):
        theta, opt_state, per_member, grad_norm, feasible = self.program.run(
            (self.objective, *state, self.batches.train(step))
        )
        train = batch_figures(per_member, self.cfg.risk_alpha)
        evaluations = int(optax.tree.get(opt_state, "info").num_linesearch_steps)
        return (theta, opt_state), Outcome(
            train=train,
            feasible=bool(feasible),
            objectives=train["objective"],
            flown=[candidate(train)],
            rollouts=(1 + evaluations) * self.cfg.batch,
            fields={
                "grad_norm": float(grad_norm) if np.isfinite(grad_norm) else None,
                "linesearch_steps": evaluations,
            },
            postfix={"loss": f"{train['objective']:.4g}", "err": train["mean_position_error"]},
        )
