"""CMA-ES with a gradient step injected into each generation: [tuning] method = "cmaes-grad".

Each step first takes the gradient g of the training batch's J (as the run ranks its candidates: the risk measure
of the batch) at CMA-ES' mean m, by one value_and_grad program on the training batch, as adam's step does. The
solution m - delta C g, a step along the natural gradient (C: CMA-ES' covariance), is then injected into the
generation the step asks for (pycma's inject, as pycma's own documentation advises for gradient information;
Hansen 2011, "Injecting external solutions into CMA-ES"). pycma uses it as a direction and rescales its length
(Mahalanobis norm) to that of a random sample, so only the direction counts: delta is set so that the step is
INJECTION_LENGTH times the typical sample length, well beyond pycma's threshold. Everything else is cmaes's
(search.py): the proposer, seed, population, sigma and box, on the fixed training batch, and the gains returned are
the best candidate flown. A gradient that is not finite (a diverging member) injects nothing in that generation.

The gradient is taken at the mean's phenotype (the point pycma's bounds map it to, where it would be flown); inside
the box the bounds' map is the identity. The state is the search's trail and the injected solutions, one row per
step (NaN where none was injected); resume replays the proposer with the saved rows injected again.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
from jax.flatten_util import ravel_pytree

from jaxquad.core.parallel import replicated
from jaxquad.core.programs import Compiled, compile_program
from jaxquad.studies.tuning.method import Method
from jaxquad.studies.tuning.objective import Objective, TuningBatch
from jaxquad.studies.tuning.search import Search, Trail

INJECTION_LENGTH = 10.0
"""The injected step's Mahalanobis length in units of sqrt(d), the typical length of a CMA-ES sample: beyond pycma's
threshold (1), so that pycma rescales it to a random sample's length."""


def value_and_gradient(objective: Objective, theta: dict, batch: TuningBatch):
    """(J of the batch by the run's risk measure, its gradient with respect to theta)."""
    return jax.value_and_grad(lambda th: objective(th, batch)[0])(theta)


@dataclasses.dataclass(frozen=True)
class InjectedState:
    """The search's trail and the solution injected at each step (rows of flat theta; NaN where none was)."""

    trail: Trail
    injected: tuple = ()


class InjectedSearch(Method):
    """cmaes-grad (module docstring)."""

    label = " (cmaes-grad)"

    def __init__(self, objective, cfg, batches):
        super().__init__(objective, cfg, batches)
        self.search = Search(objective, dataclasses.replace(cfg, method="cmaes"), batches)
        self.es = self.search.proposer.es  # type: ignore[union-attr]  # the cmaes proposer (search.CMAES)

    def compile(self, program_folder: str | os.PathLike | None, start: int) -> dict[str, Compiled]:
        programs = self.search.compile(program_folder, start)
        args = (self.objective, replicated(self.search.theta0), self.batches.train(start))
        self.program = compile_program(value_and_gradient, args, folder=program_folder, dtype=self.objective.dtype)
        return programs | {"gradient": self.program}

    def init(self) -> InjectedState:
        return InjectedState(self.search.init())

    def rollouts(self, state: InjectedState) -> int:
        return self.search.rollouts(state.trail) + self.cfg.batch

    def stopped(self, state: InjectedState) -> str | None:
        return self.search.stopped(state.trail)

    def injection(self, g: np.ndarray) -> np.ndarray:
        """The solution m - delta C g (INJECTION_LENGTH), or a row of NaN where g is not finite or zero."""
        y = -(np.asarray(self.es.C) @ g)
        length = float(self.es.mahalanobis_norm(y)) if np.all(np.isfinite(y)) else 0.0
        if not np.isfinite(length) or length == 0.0:
            return np.full(g.shape, np.nan)
        return np.asarray(self.es.mean) + y * (INJECTION_LENGTH * np.sqrt(g.size) / length)

    def inject(self, row: np.ndarray) -> None:
        if np.all(np.isfinite(row)):
            self.es.inject([row])

    def update(self, state: InjectedState, step: int):
        mean = self.es.gp.pheno(self.es.mean, copy=True, into_bounds=self.es.boundary_handler.repair)
        theta = replicated(self.search.unravel(np.asarray(mean, self.search.flat0.dtype)))
        J, g = self.program.run((self.objective, theta, self.batches.train(step)))
        g = np.asarray(ravel_pytree(jax.device_get(g))[0], np.float64)
        row = self.injection(g)
        self.inject(row)
        trail, outcome = self.search.update(state.trail, step)
        fields = {
            "grad_norm": float(np.linalg.norm(g)) if np.all(np.isfinite(g)) else None,
            "mean_objective": float(J) if np.isfinite(J) else None,
            "injected": bool(np.all(np.isfinite(row))),
        }
        outcome = dataclasses.replace(outcome, fields=fields, rollouts=outcome.rollouts + self.cfg.batch)
        return InjectedState(trail, state.injected + (row,)), outcome

    def theta(self, state: InjectedState) -> dict:
        return self.search.theta(state.trail)

    def arrays(self, state: InjectedState) -> dict[str, np.ndarray]:
        d = int(self.search.flat0.size)
        return self.search.arrays(state.trail) | {"injected": np.asarray(state.injected, np.float64).reshape(-1, d)}

    def restore(self, arrays, where) -> InjectedState:
        trail = self.search.trail_of(arrays)
        injected = np.asarray(arrays["injected"])
        self.search.replay(trail, where, before_ask=lambda i: self.inject(injected[i]))
        return InjectedState(trail, tuple(injected))
