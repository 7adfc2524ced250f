"""The one rollout driver, for every closed loop: from the loop's observations at the output times it computes the
tracking errors, the series and the metrics, flags escaped runs, and packs a Rollout. Which loop a setting means is
decided here, once (make_loop).

An observer (optional, off by default) adds time series computed from the same evaluation of the control law as the
errors, e.g. the Lyapunov functions of jaxquad.analysis.lyapunov.diagnostics; along a continuous loop, each entry
named V_* also gets its total time derivative, by jax.jvp, as dV_*.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.control.base import has_state
from jaxquad.model.aerodynamics import with_gusts
from jaxquad.model.dynamics import PlantState
from jaxquad.model.rotors import Rotors
from jaxquad.model.sensors import Measurement, exact_measurement
from jaxquad.model.vehicle import MAMBO
from jaxquad.sim.continuous import AdaptiveLoop, ContinuousLoop
from jaxquad.sim.fleet import ONE, Fleet
from jaxquad.sim.integrators import FIXED_STEP_SOLVERS
from jaxquad.sim.loop import Loop, VectorFieldLoop, control_args, escaped
from jaxquad.sim.metrics import FormationMetrics, Metrics, Series, formation_metrics, series_at, summarize
from jaxquad.sim.sampled import SampledLoop
from jaxquad.sim.settings import Hardware, LoopParams, Sampling, Simulation

Array = jax.Array

Observer = Callable[..., dict]
"""observer(controller, params, y, c, law) -> {name: scalar}: y the true state as a Measurement, law the control
law's evaluation there (controller.law)."""


class Rollout(eqx.Module):
    """Result of one rollout (leading batch axis B on every leaf for a batch: ts (B, T), a metric (B,))."""

    ts: Array
    """Output times (T,) [s]: 0, output_dt, ..., duration."""
    series: Series
    """The tracking series at ts, each (T,) (jaxquad.sim.metrics.Series)."""
    metrics: Metrics
    """The run's summary, each a scalar (jaxquad.sim.metrics.Metrics)."""
    diagnostics: dict
    """The observer's series at ts, each (T,) (empty without an observer): output feedback's V_5_9, B_1, V_5_27,
    B_2 and estimation errors (jaxquad.analysis.lyapunov.diagnostics), and dV_* along a continuous loop."""
    x: PlantState | None
    """Plant states at ts (leading axis T: rho (T, 3) [m], R (T, 3, 3), ...), if kept."""
    controller_state: Any
    """Controller states at ts (leading axis T), if kept (None for a controller without state)."""
    rho_r: Array | None
    """Reference positions at ts (T, 3) [m], if kept."""
    num_steps: Array
    """Solver steps taken over the run, a scalar (samples, for the sampled-data loop)."""
    measured: Measurement | None = None
    """Sampled-data loop: what the controller measured at the last sample before each of ts (leading axis T), if
    kept."""
    rotor_saturation: Array | None = None
    """Sampled-data loop: the fraction of samples at which a rotor command was out of its range, a scalar (0
    without [sampling] rotors)."""
    formation: FormationMetrics | None = None
    """A formation's own measures (jaxquad.sim.metrics.formation_metrics), None for one drone. A formation's
    series, metrics, states and reference carry a drone axis (after the time axis where there is one)."""


def with_drawn_gusts(params: LoopParams, duration: float) -> LoopParams:
    """params with the plant's gusts drawn over [0, duration] (jaxquad.model.turbulence; once per run, from the
    turbulence's key, so every call draws the same); unchanged without gusts."""
    if params.plant.aero is None or params.plant.aero.turbulence is None:
        return params
    return dataclasses.replace(
        params, plant=dataclasses.replace(params.plant, aero=with_gusts(params.plant.aero, duration))
    )


def on_mean_wind(params: LoopParams) -> LoopParams:
    """params with the plant's gusts left out (the mean wind alone): where a loop is linearised about a point."""
    if params.plant.aero is None or params.plant.aero.turbulence is None:
        return params
    return dataclasses.replace(
        params, plant=dataclasses.replace(params.plant, aero=dataclasses.replace(params.plant.aero, turbulence=None))
    )


def make_loop(
    controller,
    sim: Simulation,
    sampling: Sampling | None = None,
    hardware: Hardware | None = None,
    *,
    fleet: Fleet = ONE,
    rotors: Rotors | None = None,
) -> Loop:
    """The closed loop of these settings flying `fleet` (one drone by default; a formation's N under its
    FormationController): the sampled-data loop with `sampling` (and its hardware), else the continuous-time one
    under its fixed-step or adaptive solver. rotors: the vehicle's, for the effort metrics (default: the sampled
    loop's hardware.rotors, else the Mambo's)."""
    if rotors is None:
        rotors = MAMBO.rotors() if hardware is None else hardware.rotors
    if sampling is None:
        if sim.solver in FIXED_STEP_SOLVERS:
            return ContinuousLoop(controller=controller, sim=sim, fleet=fleet, rotors=rotors)
        return AdaptiveLoop(controller=controller, sim=sim, fleet=fleet, rotors=rotors)
    assert hardware is not None, "the sampled-data loop needs its hardware (jaxquad.sim.settings.mambo_hardware)"
    return SampledLoop(controller=controller, sim=sim, fleet=fleet, sampling=sampling, hardware=hardware, rotors=rotors)


def rollout(
    loop: Loop,
    params: LoopParams,
    x0: PlantState,
    *,
    c0: Any = None,
    key: Array | None = None,
    keep_states: bool = True,
    observer: Observer | None = None,
) -> Rollout:
    """One run of `loop` from x0 (and controller state c0, by default controller.init) over [0, sim.duration].

    Pure and traceable (jit, vmap and grad it at the edge). key draws the loop's noise (the sampled-data loop with
    Mambo sensors). A run whose state escapes sim.escape_bound is frozen there (jaxquad.sim.loop.escape_guard) and
    flagged diverged.
    """
    sim, controller = loop.sim, loop.controller
    params.reference.check_covers(sim.duration)
    params = with_drawn_gusts(params, sim.duration)
    carry0 = loop.init(params, x0, c0, key)
    obs, last, failed, steps = loop.trajectory(params, carry0)
    failed = failed | jnp.any(jax.vmap(lambda x, c: escaped((x, c), sim.escape_bound))(obs.x, obs.c))
    ts = sim.ts.astype(x0.rho.dtype)
    args = control_args(params)

    def evaluate(t, x, c):
        y = exact_measurement(t, x)
        law = controller.law(args, y, c)
        diag = {} if observer is None else observer(controller, params, y, c, law)
        return (controller.tracking_errors(law, y), diag), law

    def at(t, o):
        if observer is None or not isinstance(loop, VectorFieldLoop):
            (err, diag), _ = evaluate(t, o.x, o.c)
        else:  # the observer's V_* along the loop: evaluate once, linearised, then its tangent along the loop's rate
            ((err, diag), law), tangent = jax.linearize(evaluate, t, o.x, o.c)
            (_, rates), _ = tangent(jnp.ones_like(t), *loop.rate(params, t, o, law))
            diag |= {"d" + k: v for k, v in rates.items() if k.startswith("V_")}
        each = loop.fleet.each
        rho_r = each(lambda p: p.position(t))(args.reference.path)
        return each(series_at, (0, 0, 0, None))(err, o.x.R, o.x.rho - rho_r, loop.rotors), diag, rho_r

    series, diag, rho_r = jax.vmap(at)(ts, obs)
    formation = None
    if loop.fleet.size:  # every drone's metrics, and the formation's
        metrics = jax.vmap(summarize, (None, 1, None, None))(ts, series, failed, sim.divergence_bound)
        formation = formation_metrics(ts, obs.x.rho, rho_r)
    else:
        metrics = summarize(ts, series, failed, sim.divergence_bound)
    xs: PlantState | None
    xs, cs, ys = obs.x, (obs.c if has_state(obs.c) else None), obs.y
    if not keep_states:
        xs, cs, rho_r, ys = None, None, None, None
    return Rollout(
        ts=ts,
        series=series,
        metrics=metrics,
        diagnostics=diag,
        x=xs,
        controller_state=cs,
        rho_r=rho_r,
        num_steps=steps,
        measured=ys,
        formation=formation,
        **loop.extras(last),
    )
