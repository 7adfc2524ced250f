"""Gain tuning over batches of initial conditions, on the thesis' two criteria: optax's adam through the rollouts, or
CMA-ES, Bayesian optimisation and random search on the same parameters, batches and budget.

`jaxquad tune (PRESET | FILE.toml)` runs it from the command line; `tune(scenario, scenario.tuning())` from Python.
"""

from jaxquad.studies.tuning.config import METHODS, SCHEDULES, TUNING_DEFAULTS, TuningConfig, tuning_config
from jaxquad.studies.tuning.gain_map import GROUPS, TUNABLE, GainMap, gain_table, observer_gains
from jaxquad.studies.tuning.loop import (
    Checkpoint,
    TuningResult,
    draw_batch,
    evaluate,
    make_objective,
    make_optimizer,
)
from jaxquad.studies.tuning.objective import MEMBER_METRICS, Objective, TuningBatch, settling_surrogate
from jaxquad.studies.tuning.run import tune

__all__ = [
    "GROUPS", "MEMBER_METRICS", "METHODS", "SCHEDULES", "TUNABLE", "TUNING_DEFAULTS", "Checkpoint", "GainMap", "Objective",
    "TuningBatch", "TuningConfig", "TuningResult", "draw_batch", "evaluate", "gain_table", "make_objective",
    "make_optimizer", "observer_gains", "settling_surrogate", "tune", "tuning_config",
]  # fmt: skip
