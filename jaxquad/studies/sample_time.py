"""The sample-time study (`jaxquad study sample-time`): the stability over the grid of Ts
(jaxquad.analysis.sample_time.stability) of each pair of controller integrator and sensor model."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from jaxquad.analysis.sample_time import GRID, STABILITY_TOL, stability
from jaxquad.core.interrupts import stop_if_interrupted
from jaxquad.sim.settings import INTEGRATORS, SENSOR_KINDS, LoopParams, Sampling


def study(
    controller,
    params: LoopParams,
    base: Sampling,
    *,
    grid=GRID,
    integrators=INTEGRATORS,
    sensors=SENSOR_KINDS,
    refine: bool = True,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """For each (controller_integrator, sensors), base's loop with them: its row of `stability` (progress, if given,
    gets each row as it is done). The 'exact' integrator needs a controller state; state feedback has none, so all
    three integrators coincide there. Returns {grid, stability_tol, results: the rows, timing}."""
    grid = np.asarray(grid, dtype=np.float64)
    results, timing = [], {"compile_s": 0.0, "run_s": 0.0}
    for integrator in integrators:
        for kind in sensors:
            stop_if_interrupted()
            sampling = dataclasses.replace(base, controller_integrator=integrator, sensors=kind)
            row = stability(controller, params, sampling, grid=grid, refine=refine, timing=timing)
            results.append(row)
            if progress is not None:
                progress(row)
    return {"grid": grid.tolist(), "stability_tol": STABILITY_TOL, "results": results, "timing": timing}
