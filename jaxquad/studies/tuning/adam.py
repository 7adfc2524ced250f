"""Gradient descent through the rollouts: optax.adam (constant or cosine-decayed rate) after
optax.clip_by_global_norm, inside optax.apply_if_finite, so that an update whose gradient is not finite is skipped and
counted, never applied. Deterministic for a given seed: a resumed run continues from the exact saved optimiser
state."""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
import optax

from jaxquad.core.programs import Compiled, compile_program
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.gain_map import gains_feasible
from jaxquad.studies.tuning.method import IterateMethod, Outcome
from jaxquad.studies.tuning.objective import Objective, TuningBatch
from jaxquad.studies.tuning.result import batch_figures, candidate


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """What the optimiser depends on, of a [tuning] section (and nothing else, so that one compiled update serves
    every seed and batch)."""

    learning_rate: float
    schedule: str
    steps: int
    clip_norm: float

    @classmethod
    def of(cls, cfg: TuningConfig) -> OptimizerSettings:
        return cls(cfg.learning_rate, cfg.schedule, cfg.steps, cfg.clip_norm)


def learning_rate(cfg: TuningConfig | OptimizerSettings) -> optax.Schedule:
    if cfg.schedule == "constant":
        return optax.constant_schedule(cfg.learning_rate)
    return optax.cosine_decay_schedule(cfg.learning_rate, decay_steps=cfg.steps, alpha=0.1)


def make_optimizer(cfg: TuningConfig | OptimizerSettings) -> optax.GradientTransformation:
    chain = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(learning_rate(cfg)))
    return optax.apply_if_finite(chain, max_consecutive_errors=cfg.steps + 1)


def train_step(objective: Objective, settings: OptimizerSettings, theta: dict, opt_state, batch: TuningBatch):
    """One update: value_and_grad of the objective, then the optimiser of settings. (theta, opt_state, per-member
    metrics, gradient norm, whether the gains flown met their conditions) after it."""
    (loss, per_member), grads = jax.value_and_grad(objective, has_aux=True)(theta, batch)
    updates, opt_state = make_optimizer(settings).update(grads, opt_state, theta)
    feasible = gains_feasible(objective.gain_map(theta))
    return optax.apply_updates(theta, updates), opt_state, per_member, optax.tree.norm(grads), feasible


class Adam(IterateMethod):
    """adam on theta; its state is (theta, optimiser state), placed on every device as the update returns them."""

    def __init__(self, objective, cfg, batches):
        super().__init__(objective, cfg, batches)
        self.settings = OptimizerSettings.of(cfg)
        self.optimizer = make_optimizer(self.settings)
        self.schedule = learning_rate(self.settings)

    def compile(self, program_folder: str | os.PathLike | None, start: int) -> dict[str, Compiled]:
        theta, opt_state = self.init()
        args = (self.objective, self.settings, theta, opt_state, self.batches.train(start))
        self.program = compile_program(train_step, args, folder=program_folder, dtype=self.objective.dtype)
        return {"update": self.program}

    def beside0(self):
        return self.optimizer.init(self.theta0)

    def record(self, step: int) -> dict:
        return {"learning_rate": float(self.schedule(step))}

    def update(self, state, step):
        theta, opt_state, per_member, grad_norm, feasible = self.program.run(
            (self.objective, self.settings, *state, self.batches.train(step))
        )
        train = batch_figures(per_member, self.cfg.risk_alpha)
        flown = [candidate(train)]
        postfix = {
            "loss": f"{train['objective']:.4g}",
            "err": train["mean_position_error"],
            "diverged": train["diverged"],
        }
        return (theta, opt_state), Outcome(
            train=train,
            feasible=bool(feasible),
            objectives=train["objective"],
            flown=flown,
            rollouts=self.cfg.batch,
            fields={"grad_norm": float(grad_norm) if np.isfinite(grad_norm) else None},
            postfix=postfix,
        )

    def skipped_updates(self, state) -> int:
        return int(state[1].total_notfinite)
