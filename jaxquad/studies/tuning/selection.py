"""Which validated gain set a run returns, and whether its validation has stopped improving.

Every method's run validates its gains at the start, every validate_every steps and at the end (the driver). The
Selection keeps the set whose validation figure under [tuning] risk (the batch's mean J, CVaR or largest) is least,
the start's among them, so that select = "best" never returns gains worse on validation than the start's; a later
set replaces the kept one only where it is strictly better. patience stops the run once that many validations in a
row have not improved on the kept set. With [tuning] max_error, a set whose largest validation position error is
above the bound (a number, or the start's own), or with more diverged validation members than the start's, is not
kept however good its figure, so that no member strays further than the bound.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxquad.core.parallel import replicated
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.result import RISK_FIGURES


def largest_error(figures: dict) -> float:
    """A validation's largest position error over the members that did not diverge (inf where every one did)."""
    value = figures["max_position_error"]
    return math.inf if value is None else float(value)


@dataclasses.dataclass
class Selection:
    """The best validated set so far: its figure, step and theta, with the validations made and those since it."""

    figure: str
    """The batch figure compared (RISK_FIGURES of [tuning] risk)."""
    value: float
    step: int
    theta: dict
    validations: int = 1
    since: int = 0
    """Validations since the kept set's, none of them better."""
    bound: float = math.inf
    """[tuning] max_error [m]: a set whose largest validation error is above it is not kept."""
    diverged: float = math.inf
    """With a bound, a set with more diverged validation members than the start's is not kept either."""
    over: int = 0
    """Validated sets better by the figure than the kept one at the time, but over the bound."""

    @classmethod
    def start(cls, cfg: TuningConfig, theta0: dict, figures: dict) -> Selection:
        """The start as the kept set, from its validation figures (the kept set whatever the bound)."""
        figure = RISK_FIGURES[cfg.risk]
        limit = cfg.max_error
        bound = largest_error(figures) if limit == "start" else math.inf if limit is None else float(limit)
        diverged = math.inf if limit is None else figures["diverged"]
        return cls(figure=figure, value=figures[figure], step=0, theta=theta0, bound=bound, diverged=diverged)

    def offer(self, step: int, theta: dict, figures: dict) -> None:
        """Count the validation of theta after `step` steps, and keep theta where it is strictly better and within
        the bound."""
        self.validations += 1
        value = figures[self.figure]
        better = bool(np.isfinite(value) and value < self.value)
        if better and largest_error(figures) <= self.bound and figures["diverged"] <= self.diverged:
            self.value, self.step, self.theta, self.since = value, step, theta, 0
            return
        self.over += better
        self.since += 1

    def patience_out(self, cfg: TuningConfig) -> bool:
        """Whether [tuning] patience validations in a row have not improved on the kept set."""
        return cfg.patience is not None and self.since >= cfg.patience

    @classmethod
    def resumed(cls, cfg: TuningConfig, theta0: dict, initial: dict, history: list[dict], arrays: dict) -> Selection:
        """The selection a resumed run's history made (its validations after the start's replayed), the kept theta
        from the checkpoint's arrays; a checkpoint written before runs kept their best keeps the start."""
        selection = cls.start(cfg, theta0, initial)
        for record in history:
            if "validation" in record and record["step"] > 0:
                selection.offer(record["step"], theta0, record["validation"])
        if selection.step and f"select/{next(iter(theta0))}" in arrays:
            selection.theta = replicated({k: jnp.asarray(arrays[f"select/{k}"]) for k in theta0})
        elif selection.step:
            selection.value, selection.step = initial[selection.figure], 0
        return selection

    def arrays(self) -> dict[str, np.ndarray]:
        """The kept theta for the checkpoint."""
        return {f"select/{k}": np.asarray(v) for k, v in self.theta.items()}

    def as_dict(self, cfg: TuningConfig) -> dict:
        """The JSON's selection: how the returned set was chosen, the step it came from, the validations made."""
        return {
            "select": cfg.select,
            "risk": cfg.risk,
            "figure": self.figure,
            "best_step": self.step,
            "best_value": self.value,
            "validations": self.validations,
            "patience": cfg.patience,
            "max_error": None if math.isinf(self.bound) else self.bound,
            "over_max_error": self.over,
        }
