"""One gain set judged against another on held-out draws: `jaxquad evaluate`.

Both fly the validation batch of a tuning run (the [tuning] validation_batch starts drawn from validation_seed, with
its spreads and its randomised plants and sensor noise), through one compiled program, so that a tuned gain set can
be judged on any scenario, and on several plants, by the figures `jaxquad tune` validates with.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.core.programs import compile_program
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.batches import draw_batch
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.gain_map import gain_table
from jaxquad.studies.tuning.objective import make_objective, per_member_metrics
from jaxquad.studies.tuning.result import batch_figures


def held_out_seed(cfg: TuningConfig) -> int:
    """The seed of starts (and plants) the tuning neither trained nor validated on: the first after
    validation_seed that is not seed (a resampled step's seed is a random 31-bit number, jaxquad.studies.tuning
    .batches.step_seed)."""
    return next(s for s in range(cfg.validation_seed + 1, cfg.validation_seed + 3) if s != cfg.seed)


def evaluate_gains(scenarios: dict[str, Problem], cfg: TuningConfig, program_folder: str | None = None) -> dict:
    """{"gains", "validation", "per_member"} keyed like `scenarios` (the same scenario with different gains), each
    flown on the first one's validation batch under cfg, and "timing" {"compile_s", "run_s"}.

    The scenarios must differ in their gain values alone (the compiled program is shared); a ValueError names one
    that does not.
    """
    names = list(scenarios)
    base = scenarios[names[0]]
    validation = draw_batch(base, cfg, cfg.validation_batch, cfg.validation_seed)
    objectives = {n: make_objective(s, cfg) for n, s in scenarios.items()}
    first = objectives[names[0]]
    structure = jax.tree.structure(first)
    for n, o in objectives.items():
        if jax.tree.structure(o) != structure:  # type: ignore[operator]  # jax's PyTreeDef alias is no type to mypy
            raise JaxquadError(
                f"{n} is not {names[0]} with other gains (its controller or loop differs): evaluate "
                "flies one scenario with several gain sets"
            )
    program = compile_program(
        per_member_metrics, (first, first.gain_map.theta0(), validation), folder=program_folder, dtype=first.dtype
    )
    t0 = time.perf_counter()
    per_member = {n: jax.device_get(program.run((o, o.gain_map.theta0(), validation))) for n, o in objectives.items()}
    return {
        "gains": {n: gain_table(s.params.gains) for n, s in scenarios.items()},
        "validation": {n: batch_figures(m, cfg.risk_alpha) for n, m in per_member.items()},
        "per_member": {n: {k: np.asarray(v).tolist() for k, v in m.items()} for n, m in per_member.items()},
        "timing": {"compile_s": program.timing.compile_s, "run_s": time.perf_counter() - t0},
    }
