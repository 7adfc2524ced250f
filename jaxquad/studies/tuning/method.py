"""The contract of a tuning method, as the one driver (jaxquad.studies.tuning.driver) runs it.

A method is a small object built on a run's objective, settings and batches. Its state is a value: `init` gives the
first, `update` one step on from it (with what the step flew), `arrays` and `restore` write it to and read it from the
run's checkpoint. The driver does everything else the same way for every method: the budget, validation, progress,
records, checkpoints, interruption and the result.

    class Method:
        def compile(self, program_folder) -> dict[str, Compiled]   # the training programs, by name
        def init(self) -> State
        def moved_on(self, state, share) -> State                   # optional: a change of phase
        def update(self, state, step) -> tuple[State, Outcome]
        def theta(self, state) -> dict                              # the gains the run would return now
        def arrays(self, state) -> dict[str, np.ndarray]
        def restore(self, arrays, where) -> State
"""

from __future__ import annotations

import abc
import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.parallel import replicated
from jaxquad.core.programs import Compiled
from jaxquad.studies.tuning.batches import Batches
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.objective import Objective


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What one step flew: its record's fields, the training figures, and per candidate its feasibility and value."""

    train: dict
    """batch_figures of the step's iterate (adam) or of the best candidate so far (a search)."""
    feasible: Any
    """Whether each candidate's gains met their conditions (one bool, or one per candidate)."""
    objectives: Any
    """Each candidate's objective as the method ranks it."""
    flown: list[dict]
    """One record per candidate: its "objective", "true_objective", "diverged" (and "theta" for a search)."""
    rollouts: int
    """Training rollouts flown."""
    fields: dict = dataclasses.field(default_factory=dict)
    """Fields of the step's record before "train" (adam: "grad_norm")."""
    postfix: dict = dataclasses.field(default_factory=dict)
    """What the progress bar shows after the step."""


class Method(abc.ABC):
    """A tuning method on one objective, [tuning] section and set of batches."""

    label = ""
    """Shown after the scenario's name in the progress bar."""

    def __init__(self, objective: Objective, cfg: TuningConfig, batches: Batches):
        self.objective, self.cfg, self.batches = objective, cfg, batches

    @abc.abstractmethod
    def compile(self, program_folder: str | os.PathLike | None, start: int) -> dict[str, Compiled]:
        """The training programs by name, compiled for the batches from step `start` on."""

    @abc.abstractmethod
    def init(self) -> Any:
        """The state at the starting gains."""

    @abc.abstractmethod
    def update(self, state: Any, step: int) -> tuple[Any, Outcome]:
        """The state after step `step`, and what that step flew."""

    @abc.abstractmethod
    def theta(self, state: Any) -> dict:
        """The parameters the run returns if it stops at this state."""

    @abc.abstractmethod
    def arrays(self, state: Any) -> dict[str, np.ndarray]:
        """The state as named arrays for the checkpoint."""

    @abc.abstractmethod
    def restore(self, arrays: dict[str, np.ndarray], where: os.PathLike) -> Any:
        """The state that a checkpoint's arrays hold (where: the checkpoint, for messages).

        Raises:
            KeyError: arrays that are not this method's (the driver calls the checkpoint incomplete).
            JaxquadError: a state that cannot be restored, naming where and the fix.
        """

    def rollouts(self, state: Any) -> int:
        """Training rollouts the next step flies (the budget's unit)."""
        return self.cfg.batch

    def moved_on(self, state: Any, share: float) -> Any:
        """The state to step from, once `share` of the run's budget is spent (Spent.share): hybrid changes phase
        here; every other method goes on as it is."""
        return state

    def stopped(self, state: Any) -> str | None:
        """The method's own reason to stop before the next step (e.g. CMA-ES' tolerances), or None."""
        return None

    def record(self, step: int) -> dict:
        """Fields of the step's record after "step", before any validation (adam: "learning_rate")."""
        return {}

    def skipped_updates(self, state: Any) -> int:
        """Updates the method skipped (adam: gradients that were not finite)."""
        return 0


class IterateMethod(Method):
    """A method that moves one iterate theta (adam, lm, lbfgs): its state is (theta, its own pytree of arrays beside
    it, e.g. an optax state), placed on every device as its update returns them; checkpointed as "theta/NAME" and
    "opt/I", the I-th leaf of that pytree."""

    def __init__(self, objective: Objective, cfg: TuningConfig, batches: Batches):
        super().__init__(objective, cfg, batches)
        self.theta0 = objective.gain_map.theta0()

    @abc.abstractmethod
    def beside0(self) -> Any:
        """The pytree beside theta at the starting gains."""

    def init(self):
        return replicated((self.theta0, self.beside0()))

    def theta(self, state) -> dict:
        return state[0]

    def arrays(self, state) -> dict[str, np.ndarray]:
        theta, beside = state
        arrays = {f"theta/{k}": np.asarray(v) for k, v in theta.items()}
        return arrays | {f"opt/{i}": np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(beside))}

    def restore(self, arrays, where):
        theta = {k: jnp.asarray(arrays[f"theta/{k}"]) for k in self.theta0}
        leaves, treedef = jax.tree.flatten(self.beside0())
        beside = jax.tree.unflatten(treedef, [jnp.asarray(arrays[f"opt/{i}"]) for i in range(len(leaves))])
        return replicated((theta, beside))
