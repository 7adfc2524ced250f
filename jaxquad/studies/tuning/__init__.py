"""Gain tuning over batches of initial conditions, on the thesis' two criteria: optax's adam through the rollouts, or
CMA-ES, Bayesian optimisation and random search on the same parameters, batches and budget, each a Method
(method.py) behind one driver (driver.py).

`jaxquad tune (PRESET | FILE.toml)` runs it from the command line; `tune(scenario, scenario.tuning())` from Python.
"""

from jaxquad.studies.tuning.adam import make_optimizer
from jaxquad.studies.tuning.batches import draw_batch
from jaxquad.studies.tuning.checkpoint import Checkpoint
from jaxquad.studies.tuning.config import METHODS, SCHEDULES, TUNING_DEFAULTS, TuningConfig, tuning_config
from jaxquad.studies.tuning.gain_map import GROUPS, TUNABLE, GainMap, gain_table, observer_gains
from jaxquad.studies.tuning.method import Method, Outcome
from jaxquad.studies.tuning.objective import (
    MEMBER_METRICS,
    Objective,
    TuningBatch,
    evaluate_members,
    make_objective,
    settling_surrogate,
)
from jaxquad.studies.tuning.result import TuningResult
from jaxquad.studies.tuning.run import tune

evaluate = evaluate_members
"""The former name of evaluate_members (kept for existing code)."""

__all__ = [
    "GROUPS",
    "MEMBER_METRICS",
    "METHODS",
    "SCHEDULES",
    "TUNABLE",
    "TUNING_DEFAULTS",
    "Checkpoint",
    "GainMap",
    "Method",
    "Objective",
    "Outcome",
    "TuningBatch",
    "TuningConfig",
    "TuningResult",
    "draw_batch",
    "evaluate",
    "evaluate_members",
    "gain_table",
    "make_objective",
    "make_optimizer",
    "observer_gains",
    "settling_surrogate",
    "tune",
    "tuning_config",
]
