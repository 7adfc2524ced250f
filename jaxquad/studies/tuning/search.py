"""Gradient-free tuning: CMA-ES, Bayesian optimisation and random search on the same theta, batches and budget as adam.

Each method proposes candidates theta in the box [-box, box] (each gain within exp(+-box) of its start; the gain map
keeps every condition for any theta), and ranks them on one fixed training batch by the surrogate or the true
objective ([tuning] objective). A generation of P candidates is flown as one batched rollout of P x B members, split
over the devices (Objective.population). The tuned gains are the best candidate flown; validation, the JSON and the
budget are those of adam's run. A checkpoint holds every candidate and its value: resume replays the proposer on them
(same seed, same proposals, checked) without flying them again, then goes on.

- cmaes: pycma's CMA-ES (Hansen), mean 0 (the starting gains, also flown as one candidate of the first generation),
  step sigma, population P, the box as its bounds, its normal draws from the seed;
- bo: bayesian-optimization's Gaussian process (Matern 5/2) with its default acquisition (upper confidence bound,
  kappa = 2.576): an initial design of P points (the start and P - 1 uniform draws), then one suggestion per step;
- random: P uniform draws in the box per step (the start among the first).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jaxquad.core.interrupts import stop_if_interrupted
from jaxquad.core.parallel import batch_mesh
from jaxquad.core.programs import compile_program
from jaxquad.studies import checkpoints
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.loop import (
    Spent,
    TuningResult,
    batch_figures,
    draw_batch,
    fingerprint,
    finish,
    make_objective,
    per_member_metrics,
)
from jaxquad.studies.tuning.objective import MEMBER_METRICS, Objective, TuningBatch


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
    """pycma's CMAEvolutionStrategy: mean 0, step sigma, popsize P, bounds [-box, box], normal draws from the seed."""

    def __init__(self, d: int, cfg: TuningConfig):
        import cma

        rng = np.random.default_rng(cfg.seed)
        options = {"popsize": cfg.population, "bounds": [-cfg.box, cfg.box], "seed": np.nan, "verbose": -9,
                   "randn": lambda *shape: rng.standard_normal(shape), "tolflatfitness": 10**9}  # fmt: skip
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
        self.bo = BayesianOptimization(f=None, pbounds={n: (-cfg.box, cfg.box) for n in self.names},
                                       random_state=cfg.seed, verbose=0, allow_duplicate_points=True)  # fmt: skip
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
        for x, fx in zip(X, f):
            self.bo.register(params=dict(zip(self.names, x.tolist())), target=-float(fx))  # it maximises

    def stopped(self) -> str | None:
        return None


PROPOSERS: dict[str, Callable[[int, TuningConfig], RandomSearch | CMAES | BayesOpt]] = {
    "cmaes": CMAES, "bo": BayesOpt, "random": RandomSearch,
}  # fmt: skip
"""[tuning] method -> its proposer (ask: candidates as rows of flat theta; tell: their values; size: rows next)."""


def population_metrics(objective: Objective, thetas: dict, batch: TuningBatch):
    """Objective.population, as one program: (feasible (P,), per-member metrics (P, B))."""
    return objective.population(thetas, batch)


@dataclasses.dataclass(frozen=True)
class Trail:
    """Everything a search has flown, by whole steps: rows X of flat theta and their values f, the rows per step, the
    best candidate's per-member training metrics, the step records and the per-evaluation records."""

    X: tuple = ()
    f: tuple = ()
    sizes: tuple = ()
    best: dict | None = None
    history: tuple = ()
    evaluations: tuple = ()

    def extended(self, X, f, best: dict, record: dict, flown: list) -> Trail:
        return Trail(self.X + tuple(X), self.f + tuple(float(v) for v in f), self.sizes + (len(X),), best,
                     self.history + (record,), self.evaluations + tuple(flown))  # fmt: skip


class SearchCheckpoint:
    """A .npz holding a search's Trail; written atomically, checked against the run's fingerprint."""

    def __init__(self, path: str | os.PathLike, fingerprint: str):
        self.path, self.fingerprint = path, fingerprint

    def save(self, step: int, trail: Trail) -> None:
        arrays = {f"best/{k}": np.asarray(v) for k, v in (trail.best or {}).items()}
        checkpoints.save(self.path, self.fingerprint, step=step, X=np.asarray(trail.X, np.float64).reshape(len(trail.X), -1),
                         f=np.asarray(trail.f, np.float64), sizes=np.asarray(trail.sizes, np.int64),
                         history=json.dumps(list(trail.history)), evaluations=json.dumps(list(trail.evaluations)),
                         **arrays)  # fmt: skip

    def load(self) -> tuple[int, Trail]:
        """(step, trail).

        Raises:
            ValueError: no checkpoint at the path, one from other settings, or an incomplete one.
        """
        z = checkpoints.load(self.path, self.fingerprint, "checkpoint", "run without --resume to start, or pass --checkpoint",
                          "was written by a different scenario or [tuning] section; resume with the same settings, or "
                          "start afresh without --resume")  # fmt: skip
        try:
            best = {k: z[f"best/{k}"] for k in MEMBER_METRICS} if "best/objective" in z else None
            trail = Trail(tuple(z["X"]), tuple(float(v) for v in z["f"]), tuple(int(n) for n in z["sizes"]), best,
                          tuple(json.loads(str(z["history"]))), tuple(json.loads(str(z["evaluations"]))))  # fmt: skip
            return int(z["step"]), trail
        except (KeyError, ValueError) as e:
            raise ValueError(f"the checkpoint {self.path} is incomplete ({e}); delete it and start afresh without "
                             "--resume") from None  # fmt: skip


def search(scenario: Problem, cfg: TuningConfig, checkpoint: str | os.PathLike | None = None, resume: bool = False,
           progress: bool = True, on_step: Callable[[int, dict], None] | None = None,
           program_folder: str | os.PathLike | None = None) -> TuningResult:  # fmt: skip
    """Tune by cfg.method (cmaes, bo or random) for cfg.steps steps or its budget (run.tune's contract; it calls this
    for those methods)."""
    from tqdm.auto import tqdm

    objective = make_objective(scenario, cfg)
    theta0 = objective.gain_map.theta0()
    flat0, unravel = ravel_pytree(theta0)
    proposer = PROPOSERS[cfg.method](int(flat0.size), cfg)
    width = cfg.population if cfg.method != "bo" else 1  # rows per program call: a generation, or one suggestion
    replicated = jax.sharding.NamedSharding(batch_mesh(), jax.sharding.PartitionSpec())
    rows = lambda X: jax.device_put(jax.vmap(unravel)(jnp.asarray(X, flat0.dtype)), replicated)  # noqa: E731
    validation = draw_batch(scenario, cfg, cfg.validation_batch, cfg.validation_seed)
    train = draw_batch(scenario, cfg, cfg.batch, cfg.seed)
    theta0 = jax.device_put(theta0, replicated)
    fly = compile_program(population_metrics, (objective, rows(np.zeros((width, flat0.size))), train), folder=program_folder)
    validate = compile_program(per_member_metrics, (objective, theta0, validation), folder=program_folder)
    key = "objective" if cfg.objective == "surrogate" else "true_objective"
    ckpt = SearchCheckpoint(checkpoint, fingerprint(scenario, cfg)) if checkpoint is not None else None
    trail, start = Trail(), 0
    if resume:
        if ckpt is None:
            raise ValueError("resume needs a checkpoint path")
        start, trail = ckpt.load()
        _replay(proposer, trail, ckpt.path)
    spent = Spent.of(trail.history)

    def incumbent() -> dict:
        return theta0 if not trail.f else jax.device_put(unravel(jnp.asarray(trail.X[int(np.argmin(trail.f))])), replicated)

    t_start = time.perf_counter()
    validation_initial = validate.run((objective, theta0, validation))
    bar = tqdm(total=cfg.steps, initial=start, desc=f"tune {scenario.name} ({cfg.method})", disable=not progress,
               unit="step")  # fmt: skip
    step = start
    try:
        for step in range(start, cfg.steps):
            stop_if_interrupted()
            stop = proposer.stopped()
            if stop is not None:
                spent.stopped_by = f"{cfg.method}: {stop}"
                break
            if spent.stop(cfg, proposer.size() * cfg.batch):
                break
            record: dict = {"step": step}
            if step % cfg.validate_every == 0:
                record["validation"] = batch_figures(validate.run((objective, incumbent(), validation)))
            t0 = time.perf_counter()
            X = proposer.ask()
            feasible, metrics = [], []
            for i in range(0, len(X), width):
                ok, m = fly.run((objective, rows(X[i:i + width]), train))
                feasible.append(np.asarray(ok))
                metrics.append(jax.device_get(m))
            feasible = np.concatenate(feasible)
            metrics = {k: np.concatenate([m[k] for m in metrics]) for k in MEMBER_METRICS}
            means = {k: np.mean(metrics[k], axis=1) for k in ("objective", "true_objective")}
            f = np.where(np.isnan(means[key]), cfg.divergence_penalty, means[key])
            proposer.tell(X, f)
            seconds = time.perf_counter() - t0
            j = int(np.argmin(f))
            best = trail.best if trail.f and min(trail.f) <= f[j] else {k: v[j] for k, v in metrics.items()}
            record["train"] = batch_figures(best)
            spent.add(record, len(X) * cfg.batch, seconds, feasible, means[key])
            flown = [{"evaluation": len(trail.f) + i, "step": step, "rollouts": record["rollouts"],
                      "wall_s": record["wall_s"], "objective": float(means["objective"][i]),
                      "true_objective": float(means["true_objective"][i]),
                      "diverged": int(np.sum(metrics["diverged"][i])), "theta": X[i].tolist()} for i in range(len(X))]  # fmt: skip
            trail = trail.extended(X, f, best, record, flown)  # one assignment: an interruption keeps whole steps
            bar.update(1)
            bar.set_postfix(best=f"{min(trail.f):.4g}", err=record["train"]["mean_position_error"])
            if ckpt is not None and (step + 1) % cfg.checkpoint_every == 0:
                ckpt.save(step + 1, trail)
            if on_step is not None:
                on_step(step, record)
        else:
            step = cfg.steps
    except KeyboardInterrupt:
        if ckpt is not None:
            ckpt.save(len(trail.sizes), trail)
        raise
    finally:
        bar.close()
    if ckpt is not None:
        ckpt.save(step, trail)
    return finish(scenario, cfg, objective, incumbent(), step, start, list(trail.history), list(trail.evaluations),
                  spent, 0, validate, validation, validation_initial, t_start, {"population": fly})


def _replay(proposer, trail: Trail, path) -> None:
    """Bring a fresh proposer to the checkpoint's state: ask, check the rows are the saved ones, tell their values."""
    done = 0
    for n in trail.sizes:
        asked = proposer.ask()
        if asked.shape != (n, len(trail.X[0])) or not np.array_equal(asked, np.asarray(trail.X[done:done + n])):
            raise ValueError(f"the checkpoint {path} does not replay: the method proposes other candidates than it "
                             "saved (another library version?); start afresh without --resume")  # fmt: skip
        proposer.tell(asked, np.asarray(trail.f[done:done + n]))
        done += n
