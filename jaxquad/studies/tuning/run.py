"""`tune`: a run of the [tuning] section's method (adam, lm, lbfgs, hybrid, cmaes, sep-cmaes, cmaes-grad, bo or
random) by the one driver."""

from __future__ import annotations

import os
from collections.abc import Callable

from jaxquad.core.errors import JaxquadError
from jaxquad.studies.problem import Problem, check_problem
from jaxquad.studies.tuning import driver
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.result import TuningResult


def tune(
    scenario: Problem,
    cfg: TuningConfig | dict | None = None,
    *,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    on_step: Callable[[int, dict], None] | None = None,
    program_folder: str | os.PathLike | None = None,
) -> TuningResult:
    """Tune the scenario's gains by cfg; checkpoint every cfg.checkpoint_every steps (and when interrupted).

    cfg: a TuningConfig, or a dict of [tuning] keys laid over the scenario's own [tuning] (None: that section as it
    is), checked as in a scenario file. Its method picks the run; every method stops at cfg.steps or at its budget.
    on_step(step, record) runs after every step (a KeyboardInterrupt raised there, or by the user, saves a checkpoint
    and propagates: resume=True continues from it and ends where an uninterrupted run ends). program_folder: where
    the compiled programs are kept across processes (jaxquad.core.programs; None: compiled in this process only).
    """
    check_problem(scenario, "tune")
    if not isinstance(cfg, TuningConfig | dict | None):
        raise JaxquadError(f"tune: cfg is a [tuning] dict or a TuningConfig, got {type(cfg).__name__}")
    if not isinstance(cfg, TuningConfig):
        cfg = scenario.tuning(cfg)
    return driver.run(
        scenario,
        cfg,
        checkpoint=checkpoint,
        resume=resume,
        progress=progress,
        on_step=on_step,
        program_folder=program_folder,
    )
