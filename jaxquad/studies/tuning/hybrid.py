"""CMA-ES for the basin, then Levenberg-Marquardt to polish: [tuning] method = "hybrid".

The run starts as cmaes does (search.py: the same proposer, seed, population, sigma and box, on the fixed training
batch). Once search_share of its budget is spent (of the steps, budget_rollouts or budget_seconds, whichever is
furthest along: Spent.share), or pycma stops by its own tolerances, the `polish` best candidates the search has flown
become the starts of lm (lm.py), and every later step is one lm step of each of them at once: one vmapped program of
polish x (the Jacobian's tangents, then 4 trial dampings) x batch members. The gains returned are the least J among
the polished candidates (validated, as every method's, by the driver). lm only accepts a trial that lowers J, so a
polished candidate never ends worse on the training batch than the search's candidate it started from.

The state is the search's Trail, and from the switch on the polished candidates (theta, mu, J, with a leading axis of
polish); a checkpoint holds both and resumes exactly (the search is replayed from its trail, as cmaes').
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jaxquad.core.parallel import replicated
from jaxquad.core.programs import Compiled, compile_program
from jaxquad.studies.tuning.lm import DAMPINGS, MU0, lm_step
from jaxquad.studies.tuning.method import Method, Outcome
from jaxquad.studies.tuning.objective import Objective, TuningBatch
from jaxquad.studies.tuning.result import batch_figures, candidate
from jaxquad.studies.tuning.search import Search, Trail


def polish_step(objective: Objective, thetas: dict, mus, batch: TuningBatch):
    """lm_step of each polished candidate (leading axis of thetas and mus: the candidate) on the same batch."""
    return jax.vmap(lm_step, in_axes=(None, 0, 0, None))(objective, thetas, mus, batch)


@dataclasses.dataclass(frozen=True)
class Polished:
    """The polished candidates: theta (leading axis: candidate), lm's mu and the training J of each."""

    thetas: dict
    mus: jax.Array
    J: np.ndarray

    @property
    def best(self) -> int:
        """The candidate of least J (one whose J is NaN never)."""
        return int(np.argmin(np.where(np.isnan(self.J), np.inf, self.J)))


@dataclasses.dataclass(frozen=True)
class HybridState:
    """The search's trail, and the polished candidates once the run has switched to lm (None before)."""

    trail: Trail
    polished: Polished | None = None


class Hybrid(Method):
    """hybrid (module docstring)."""

    label = " (hybrid)"

    def __init__(self, objective, cfg, batches):
        super().__init__(objective, cfg, batches)
        self.search = Search(objective, dataclasses.replace(cfg, method="cmaes"), batches)

    def compile(self, program_folder: str | os.PathLike | None, start: int) -> dict[str, Compiled]:
        programs = self.search.compile(program_folder, start)
        starts = self._polished(np.zeros((self.cfg.polish, self.search.flat0.size)), np.zeros(self.cfg.polish))
        args = (self.objective, starts.thetas, starts.mus, self.batches.train(start))
        self.program = compile_program(polish_step, args, folder=program_folder, dtype=self.objective.dtype)
        return programs | {"polish": self.program}

    def _polished(self, X: np.ndarray, J: np.ndarray) -> Polished:
        """lm's starts at the rows X of flat theta, of training J, each with lm's first mu."""
        flat = jnp.asarray(X, self.search.flat0.dtype)
        mus = jnp.full(len(X), MU0, flat.dtype)
        return Polished(replicated(jax.vmap(self.search.unravel)(flat)), replicated(mus), np.asarray(J, np.float64))

    def init(self) -> HybridState:
        return HybridState(self.search.init())

    def moved_on(self, state: HybridState, share: float) -> HybridState:
        """The state with the search's best candidates as lm's starts once search_share of the budget is spent or
        the search has stopped itself; else as it is."""
        trail = state.trail
        if state.polished is not None or not trail.f:
            return state
        if share < self.cfg.search_share and self.search.stopped(trail) is None:
            return state
        order = np.argsort(np.asarray(trail.f), kind="stable")[: self.cfg.polish]
        return HybridState(trail, self._polished(np.asarray(trail.X)[order], np.asarray(trail.f)[order]))

    def rollouts(self, state: HybridState) -> int:
        if state.polished is None:
            return self.search.rollouts(state.trail)
        return self.cfg.polish * (1 + len(DAMPINGS)) * self.cfg.batch

    def update(self, state: HybridState, step: int):
        if state.polished is None:
            trail, outcome = self.search.update(state.trail, step)
            return HybridState(trail), dataclasses.replace(outcome, fields={"phase": "search"})
        p = state.polished
        thetas, mus, per_member, J_trials, accepted, grad_norm, feasible = self.program.run(
            (self.objective, p.thetas, p.mus, self.batches.train(step))
        )
        per_member = jax.device_get(per_member)
        trials, accepted = np.asarray(J_trials), np.asarray(accepted)
        J_now = np.mean(per_member["objective"], axis=1)
        J_next = np.where(accepted >= 0, trials[np.arange(len(accepted)), np.maximum(accepted, 0)], J_now)
        figures = [
            batch_figures({k: v[i] for k, v in per_member.items()}, self.cfg.risk_alpha) for i in range(len(J_now))
        ]
        best = int(np.argmin(np.where(np.isnan(J_now), np.inf, J_now)))
        flat = np.asarray(jax.vmap(lambda th: ravel_pytree(th)[0])(p.thetas))
        finite = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731
        outcome = Outcome(
            train=figures[best],
            feasible=np.concatenate([np.asarray(feasible), np.isfinite(trials).ravel()]),
            objectives=np.concatenate([J_now, trials.ravel()]),
            flown=[candidate(f) | {"theta": x.tolist()} for f, x in zip(figures, flat, strict=True)],
            rollouts=self.rollouts(state),
            fields={
                "phase": "polish",
                "grad_norm": [finite(g) for g in np.asarray(grad_norm)],
                "damping": [float(m) for m in np.asarray(p.mus)],
                "accepted": accepted.tolist(),
                "trials": [[finite(v) for v in row] for row in trials],
            },
            postfix={"loss": f"{figures[best]['objective']:.4g}", "err": figures[best]["mean_position_error"]},
        )
        return HybridState(state.trail, Polished(thetas, mus, J_next)), outcome

    def theta(self, state: HybridState) -> dict:
        if state.polished is None:
            return self.search.theta(state.trail)
        p = state.polished
        return replicated(jax.tree.map(lambda a: a[p.best], p.thetas))

    def arrays(self, state: HybridState) -> dict[str, np.ndarray]:
        arrays = self.search.arrays(state.trail)
        p = state.polished
        if p is None:
            return arrays
        theta = {f"polish/theta/{k}": np.asarray(v) for k, v in p.thetas.items()}
        return arrays | theta | {"polish/mu": np.asarray(p.mus), "polish/J": p.J}

    def restore(self, arrays, where) -> HybridState:
        trail = self.search.restore(arrays, where)
        if "polish/J" not in arrays:
            return HybridState(trail)
        thetas = {k: jnp.asarray(arrays[f"polish/theta/{k}"]) for k in self.search.theta0}
        mus = jnp.asarray(arrays["polish/mu"])
        return HybridState(trail, Polished(replicated(thetas), replicated(mus), np.asarray(arrays["polish/J"])))
