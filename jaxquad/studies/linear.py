"""The linear study (`jaxquad study linear`): the continuous loop and, with [sampling], the sampled-data loop,
linearised at hover or at given times of the path (jaxquad.analysis.linear), as one document."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from jaxquad.analysis.linear import (
    AXES,
    CHANNELS,
    continuous_models,
    continuous_report,
    hover_params,
    sampled_model,
    sampled_report,
)
from jaxquad.core.errors import JaxquadError
from jaxquad.model.reference import Hover
from jaxquad.sim.rollout import on_mean_wind
from jaxquad.sim.settings import LoopParams, Sampling, mambo_hardware


def study(
    controller,
    params: LoopParams,
    *,
    times=None,
    sampling: Sampling | None = None,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """The loop at hover (times None: hover_params, t = 0) or on params' own path at each of `times` [s], each
    operating point a row {label, t, hover, rho, continuous: continuous_report, sampled: sampled_report with
    `sampling` (its integrator and sensors, noise off)}; progress, if given, gets each row as it is done. Returns
    {operating_points, channels, axes, timing}.

    Raises:
        JaxquadError: times on a moving path with the Mambo's sensors: its estimator starts at rest, so it has no
            state on the reference there.
    """
    params = on_mean_wind(params)
    moving = times is not None and not isinstance(params.reference.path, Hover)
    if sampling is not None and sampling.sensors == "mambo" and moving:
        raise JaxquadError(
            "--at on a moving path: the Mambo estimator of [sampling] sensors = 'mambo' starts at rest and has no "
            "state on the path's reference there; drop --at (the loop at hover), or study the sampled loop with "
            "ideal sensors (--set sampling.sensors=ideal)"
        )
    at = hover_params(params) if times is None else params
    ts = [0.0] if times is None else [float(t) for t in times]
    timing: dict = {"compile_s": 0.0, "run_s": 0.0}
    if sampling is not None:
        sampling = dataclasses.replace(sampling, noise_scale=0.0)
    rows = []
    for t, model in zip(ts, continuous_models(controller, at, ts, timing), strict=True):
        row = {
            "label": "hover" if times is None else f"t = {t:g} s",
            "t": t,
            "hover": times is None,
            "rho": model.rho.tolist(),
            "continuous": continuous_report(model),
        }
        if sampling is not None:
            sampled = sampled_model(controller, sampling, at, mambo_hardware(sampling), t, timing)
            row["sampled"] = sampled_report(sampled, sampling.controller_integrator, sampling.sensors)
        rows.append(row)
        if progress is not None:
            progress(row)
    return {"operating_points": rows, "channels": list(CHANNELS), "axes": list(AXES), "timing": timing}
