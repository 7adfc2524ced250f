"""Gradient-free tuning: CMA-ES, Bayesian optimisation and random search on the same theta, batches and budget as adam.

Each method proposes candidates theta in the box [-box, box] (each gain within exp(+-box) of its start; the gain map
keeps every condition for any theta), and ranks them on one fixed training batch by the surrogate or the true
objective ([tuning] objective). A generation of P candidates is flown as one batched rollout of P x B members, split
over the devices (Objective.population). The tuned gains are the best candidate flown; validation, the JSON and the
budget are those of adam's run. A checkpoint holds every candidate and its value: resume replays the proposer on them
(same seed, same proposals, checked) without flying them again, then goes on.

- cmaes: pycma's CMA-ES (Hansen), mean 0 (the starting gains, also flown as one candidate of the first generation),
  step sigma, population P, the box as its bounds, its normal draws from the seed;
- sep-cmaes: the same with a diagonal covariance (pycma's CMA_diagonal; Ros and Hansen 2008): d numbers to learn
  rather than d (d + 1) / 2, the fair gradient-free baseline when theta has hundreds of entries;
- bo: bayesian-optimization's Gaussian process (Matern 5/2) with its default acquisition (upper confidence bound,
  kappa = 2.576): an initial design of P points (the start and P - 1 uniform draws), then one suggestion per step;
- random: P uniform draws in the box per step (the start among the first).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jaxquad.core.errors import JaxquadError
from jaxquad.core.parallel import replicated
from jaxquad.core.programs import Compiled, compile_program
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.method import Method, Outcome
from jaxquad.studies.tuning.objective import MEMBER_METRICS, Objective, TuningBatch, risk_measure
from jaxquad.studies.tuning.result import batch_figures


class RandomSearch:
    """P uniform draws in the box per step; the start is the first candidate of the first step."""

    def __init__(self, d: int, cfg: TuningConfig):
        self.d, self.P, self.box = d, cfg.population, cfg.box
        self.rng = np.random.default_rng(cfg.seed)
        self.asked = 0

    def size(self) -> int:
        return self.P

    def ask(self) -> np.ndarray:
        X = self.rng.uniform(-self.box, self.box, (self.P, self.d))
        if self.asked == 0:
            X[0] = 0.0
        self.asked += 1
        return X

    def tell(self, X: np.ndarray, f: np.ndarray) -> None:
        pass

    def stopped(self) -> str | None:
        return None


class CMAES:
    """pycma's CMAEvolutionStrategy: mean 0, step sigma, popsize P, bounds [-box, box], normal draws from the seed;
    a diagonal covariance throughout for method sep-cmaes."""

    def __init__(self, d: int, cfg: TuningConfig):
        import cma

        rng = np.random.default_rng(cfg.seed)
        options = {
            "popsize": cfg.population,
            "bounds": [-cfg.box, cfg.box],
            "seed": np.nan,
            "verbose": -9,
            "randn": lambda *shape: rng.standard_normal(shape),
            "tolflatfitness": 10**9,
            "CMA_diagonal": cfg.method == "sep-cmaes",
        }
        self.es = cma.CMAEvolutionStrategy(np.zeros(d), cfg.sigma, options)
        self.es.inject([np.zeros(d)], force=True)

    def size(self) -> int:
        return self.es.popsize

    def ask(self) -> np.ndarray:
        return np.asarray(self.es.ask(), dtype=np.float64)

    def tell(self, X: np.ndarray, f: np.ndarray) -> None:
        self.es.tell(list(X), list(f))

    def stopped(self) -> str | None:
        """pycma's own termination (e.g. tolx: the step size has shrunk below its tolerance), if any."""
        stop = self.es.stop()
        return ", ".join(sorted(stop)) if stop else None


class BayesOpt:
    """bayesian-optimization's GP: an initial design of P points (the start first), then one suggestion per step."""

    def __init__(self, d: int, cfg: TuningConfig):
        from bayes_opt import BayesianOptimization

        self.names = [f"theta{i:03d}" for i in range(d)]
        self.bo = BayesianOptimization(
            f=None,
            pbounds={n: (-cfg.box, cfg.box) for n in self.names},
            random_state=cfg.seed,
            verbose=0,
            allow_duplicate_points=True,
        )
        rng = np.random.default_rng(cfg.seed)
        self.design = rng.uniform(-cfg.box, cfg.box, (cfg.population, d))
        self.design[0] = 0.0
        self.asked = 0

    def size(self) -> int:
        return len(self.design) if self.asked == 0 else 1

    def ask(self) -> np.ndarray:
        self.asked += 1
        if self.asked == 1:
            return self.design.copy()
        suggestion = self.bo.suggest()
        return np.asarray([[suggestion[n] for n in self.names]], dtype=np.float64)

    def tell(self, X: np.ndarray, f: np.ndarray) -> None:
        for x, fx in zip(X, f, strict=True):
            self.bo.register(params=dict(zip(self.names, x.tolist(), strict=True)), target=-float(fx))  # it maximises

    def stopped(self) -> str | None:
        return None


PROPOSERS: dict[str, Callable[[int, TuningConfig], RandomSearch | CMAES | BayesOpt]] = {
    "cmaes": CMAES,
    "sep-cmaes": CMAES,
    "bo": BayesOpt,
    "random": RandomSearch,
}
"""[tuning] method -> its proposer (ask: candidates as rows of flat theta; tell: their values; size: rows next)."""


def population_metrics(objective: Objective, thetas: dict, batch: TuningBatch):
    """Objective.population, as one program: (feasible (P,), per-member metrics (P, B))."""
    return objective.population(thetas, batch)


@dataclasses.dataclass(frozen=True)
class Trail:
    """Everything a search has flown, by whole steps: rows X of flat theta, their values f, the rows per step and the
    best candidate's per-member training metrics."""

    X: tuple = ()
    f: tuple = ()
    sizes: tuple = ()
    best: dict | None = None

    def extended(self, X, f, best: dict) -> Trail:
        return Trail(self.X + tuple(X), self.f + tuple(float(v) for v in f), self.sizes + (len(X),), best)


class Search(Method):
    """A proposer's candidates, flown as batched populations on the fixed training batch; the state is the Trail (the
    proposer itself is replayed from it on resume)."""

    def __init__(self, objective, cfg, batches):
        super().__init__(objective, cfg, batches)
        self.label = f" ({cfg.method})"
        self.theta0 = objective.gain_map.theta0()
        self.flat0, self.unravel = ravel_pytree(self.theta0)
        self.proposer = PROPOSERS[cfg.method](int(self.flat0.size), cfg)
        # rows per program call: a generation, or one suggestion
        self.width = cfg.population if cfg.method != "bo" else 1
        self.key = "objective" if cfg.objective == "surrogate" else "true_objective"

    def _rows(self, X) -> dict:
        return replicated(jax.vmap(self.unravel)(jnp.asarray(X, self.flat0.dtype)))

    def compile(self, program_folder: str | os.PathLike | None, start: int) -> dict[str, Compiled]:
        args = (self.objective, self._rows(np.zeros((self.width, self.flat0.size))), self.batches.train(start))
        self.program = compile_program(population_metrics, args, folder=program_folder, dtype=self.objective.dtype)
        return {"population": self.program}

    def init(self) -> Trail:
        return Trail()

    def rollouts(self, state: Trail) -> int:
        return self.proposer.size() * self.cfg.batch

    def stopped(self, state: Trail) -> str | None:
        stop = self.proposer.stopped()
        return None if stop is None else f"{self.cfg.method}: {stop}"

    def update(self, state: Trail, step: int):
        X = self.proposer.ask()
        oks, parts = [], []
        for i in range(0, len(X), self.width):
            ok, m = self.program.run((self.objective, self._rows(X[i : i + self.width]), self.batches.train(step)))
            oks.append(np.asarray(ok))
            parts.append(jax.device_get(m))
        feasible = np.concatenate(oks)
        metrics = {k: np.concatenate([m[k] for m in parts]) for k in MEMBER_METRICS}
        means = {k: np.mean(metrics[k], axis=1) for k in ("objective", "true_objective")}
        ranked = risk_measure(np.asarray(metrics[self.key]), self.cfg.risk, self.cfg.risk_alpha)
        f = np.where(np.isnan(ranked), self.cfg.divergence_penalty, ranked)
        self.proposer.tell(X, f)
        j = int(np.argmin(f))
        best = state.best if state.f and min(state.f) <= f[j] else {k: v[j] for k, v in metrics.items()}
        assert best is not None  # a trail that has flown a step holds its best candidate's metrics
        state = state.extended(X, f, best)
        flown = [
            {
                "objective": float(means["objective"][i]),
                "true_objective": float(means["true_objective"][i]),
                "diverged": int(np.sum(metrics["diverged"][i])),
                "theta": X[i].tolist(),
            }
            for i in range(len(X))
        ]
        train = batch_figures(best, self.cfg.risk_alpha)
        return state, Outcome(
            train=train,
            feasible=feasible,
            objectives=ranked,
            flown=flown,
            rollouts=len(X) * self.cfg.batch,
            postfix={"best": f"{min(state.f):.4g}", "err": train["mean_position_error"]},
        )

    def theta(self, state: Trail) -> dict:
        if not state.f:
            return replicated(self.theta0)
        return replicated(self.unravel(jnp.asarray(state.X[int(np.argmin(state.f))])))

    def arrays(self, state: Trail) -> dict[str, np.ndarray]:
        arrays = {f"best/{k}": np.asarray(v) for k, v in (state.best or {}).items()}
        return arrays | {
            "X": np.asarray(state.X, np.float64).reshape(len(state.X), -1),
            "f": np.asarray(state.f, np.float64),
            "sizes": np.asarray(state.sizes, np.int64),
        }

    def restore(self, arrays, where) -> Trail:
        state = self.trail_of(arrays)
        self.replay(state, where)
        return state

    @staticmethod
    def trail_of(arrays) -> Trail:
        """The Trail that a checkpoint's arrays hold."""
        best = {k: arrays[f"best/{k}"] for k in MEMBER_METRICS} if "best/objective" in arrays else None
        return Trail(
            tuple(arrays["X"]), tuple(float(v) for v in arrays["f"]), tuple(int(n) for n in arrays["sizes"]), best
        )

    def replay(self, state: Trail, where, before_ask: Callable[[int], None] = lambda step: None) -> None:
        """Bring the fresh proposer to the checkpoint's state: for each step (before_ask(its index) first), ask,
        check the rows are the saved ones, tell their values."""
        done = 0
        for i, n in enumerate(state.sizes):
            before_ask(i)
            asked = self.proposer.ask()
            if asked.shape != (n, len(state.X[0])) or not np.array_equal(asked, np.asarray(state.X[done : done + n])):
                raise JaxquadError(
                    f"the checkpoint {where} does not replay: the method proposes other candidates than "
                    "it saved (another library version?); start afresh without --resume"
                )
            self.proposer.tell(asked, np.asarray(state.f[done : done + n]))
            done += n
