"""The tuning objective: the thesis' two criteria, time-averaged tracking error and settling time, over a batch.

Per member: J = mean ||rho - rho_r|| + w S, with S a smooth surrogate of the 2 % settling time (settling_surrogate);
the true objective, with the true settling time in place of S, is reported beside it (and is what a gradient-free
method minimises with [tuning] objective = "true"). A member that diverged scores the finite divergence_penalty
instead, with zero gradient (its rollout is frozen at finite values: jaxquad.sim.loop.escape_guard), so it never turns
the batch's gradient into NaN. The loss is the batch mean of J, or its CVaR or its largest ([tuning] risk).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.schedule import GainSchedule, schedule_span
from jaxquad.core.parallel import per_member, sharded_vmap
from jaxquad.model.dynamics import PlantState
from jaxquad.model.estimators import EstimatorConstants
from jaxquad.model.params import QuadrotorModel
from jaxquad.sim.loop import Loop
from jaxquad.sim.metrics import pooled, time_average
from jaxquad.sim.rollout import rollout
from jaxquad.sim.sampled import SampledLoop
from jaxquad.sim.settings import LoopParams, Sampling
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.gain_map import ESTIMATOR_NAMES, GainMap, gains_feasible

Array = jax.Array

MEMBER_METRICS = (
    "objective",
    "true_objective",
    "mean_position_error",
    "settling_time",
    "settling_surrogate",
    "max_position_error",
    "diverged",
)
"""What the objective reports per member (and, averaged, per batch)."""
EFFORT_METRICS = (
    "overshoot",
    "rms_thrust",
    "peak_thrust",
    "rms_torque",
    "peak_torque",
    "peak_rotor_thrust",
    "time_at_rotor_limits",
    "xy_drift",
)
"""The engineer's metrics it reports beside them (jaxquad.sim.metrics.Metrics; rms_torque and peak_torque per axis):
the efforts and, last, the horizontal drift at the end; the validation's tables show them."""
FORMATION_FIGURES = ("mean_formation_error",)
"""A formation's own figures beside them (jaxquad.sim.metrics.FormationMetrics): its time-averaged formation error,
the objective's formation term without its weight. Not the sweep's min_distance (jaxquad.studies.sweep
.FORMATION_METRICS), whose batch mean would mean nothing."""
REPORTED_METRICS = (*EFFORT_METRICS, *FORMATION_FIGURES)
"""What a validation reports beside MEMBER_METRICS, those of them that its run has."""


def cvar(J, alpha: float):
    """The conditional value at risk of the member objectives J (last axis: member): the mean of the worst
    ceil(alpha B) of the B members (alpha = 1: the mean; alpha -> 0: the largest). numpy in, numpy out; a JAX
    array in, a differentiable JAX array out."""
    xp = np if isinstance(J, np.ndarray) else jnp
    k = max(1, math.ceil(alpha * J.shape[-1] - 1e-9))  # the guard: 0.1 * 30 is 3.0000000000000004
    return xp.mean(-xp.sort(-J, axis=-1)[..., :k], axis=-1)


def risk_measure(J, risk: str, alpha: float):
    """What a batch's member objectives J (last axis: member) sum up to under [tuning] risk: their mean, their CVaR
    at alpha, or their largest (numpy or JAX, as cvar)."""
    xp = np if isinstance(J, np.ndarray) else jnp
    if risk == "mean":
        return xp.mean(J, axis=-1)
    if risk == "cvar":
        return cvar(J, alpha)
    return xp.max(J, axis=-1)


def settling_surrogate(ts: Array, e: Array, fraction: float = 0.02, width: float = 0.25) -> Array:
    """The time the error spends outside the 2 % band, smoothed: integral of sigmoid(ln(e / (fraction e(0))) / width).

    For an error that leaves the band once, as a settling error does, the unsmoothed integral (width -> 0) is the
    settling time of metrics.settling_time; width spreads the step over e within about exp(+-width) of the band edge,
    so the surrogate has a gradient wherever the error crosses it. Differentiable in e; e(0) sets the band only.
    """
    band = fraction * jax.lax.stop_gradient(e[0])
    tiny = jnp.finfo(e.dtype).tiny
    outside = jax.nn.sigmoid(jnp.log((e + tiny) / (band + tiny)) / width)
    return time_average(ts, outside) * (ts[-1] - ts[0])


def residual_form(ts: Array, e: Array, settling: Array) -> Array:
    """J = time_average(ts, e) + settling as a sum of squares: r_k = sqrt(c_k e_k) with c_k the trapezoid weights of
    the time average, and r_S = sqrt(settling) (w S, the weighted surrogate). sum r^2 is J exactly, but for the
    floor RESIDUAL_FLOOR under each square, which keeps the square roots' derivatives finite where e is 0."""
    c = jnp.diff(ts, prepend=ts[0]) / 2 + jnp.diff(ts, append=ts[-1]) / 2
    return jnp.sqrt(jnp.concatenate([c * e / (ts[-1] - ts[0]), settling[None]]) + RESIDUAL_FLOOR)


RESIDUAL_FLOOR = 1e-24
"""[m] under each residual's square (residual_form): sum r^2 is J within (T + 1) 1e-24."""


class TuningBatch(eqx.Module):
    """The initial conditions of one batch (leading axis: member), and the plant each member flies."""

    x0: PlantState
    """Initial plant states."""
    c0: Any
    """Initial controller states (the output-feedback estimator), or None for the controller's own init."""
    plant: QuadrotorModel | None
    """Per-member plants (domain randomisation), or None for the scenario's plant."""
    keys: Array | None = None
    """Per-member sensor-noise keys of the sampled-data loop, or None in continuous time."""
    noise_scale: Array | None = None
    """Per-member factors on the sensor noise sigmas (domain randomisation), or None for the nominal noise."""

    @property
    def size(self) -> int:
        return int(self.x0.rho.shape[0])


class Objective(eqx.Module):
    """theta -> (loss, per-member metrics) on a batch; pure, so jit, grad and vmap apply."""

    loop: Loop
    """The closed loop flown (continuous or sampled-data)."""
    params: LoopParams
    """The nominal loop: its gains are replaced by gain_map(theta), its plant by the batch's plants if given."""
    gain_map: GainMap
    settling_weight: float = eqx.field(static=True)
    """w [m/s]: the weight of the settling-time surrogate [s] beside the mean position error [m]."""
    settling_width: float = eqx.field(static=True)
    """Width of the surrogate's smoothing, in ln(e / band) (settling_surrogate)."""
    divergence_penalty: float = eqx.field(static=True)
    """J of a member that diverged [m]."""
    formation_weight: float = eqx.field(static=True, default=0.0)
    """A formation's weight on its time-averaged formation error beside its drones' mean J [-]."""
    risk: str = eqx.field(static=True, default="mean")
    """How the members' J sum up into the loss (risk_measure)."""
    risk_alpha: float = eqx.field(static=True, default=0.1)
    """The CVaR's share of the worst members."""

    @property
    def sampling(self) -> Sampling | None:
        """The sampled-data loop's settings, or None for the continuous-time loop."""
        return getattr(self.loop, "sampling", None)

    @property
    def dtype(self) -> str:
        """The floating type its programs compute in ([simulation] dtype; compile_program)."""
        return self.loop.sim.dtype

    def member(
        self,
        gains,
        x0: PlantState,
        c0,
        plant: QuadrotorModel | None,
        key: Array | None,
        noise_scale: Array | None = None,
        estimator: EstimatorConstants | None = None,
        residuals: bool = False,
    ) -> dict[str, Array]:
        """The metrics of one member's rollout (MEMBER_METRICS); key draws its sensor noise in the sampled loop, with
        the sigmas times noise_scale if given, and estimator replaces its estimator's constants if given. With
        residuals, also its "residuals" (residual_form)."""
        params = LoopParams(
            gains=gains,
            plant=self.params.plant if plant is None else plant,
            model=self.params.model,
            reference=self.params.reference,
        )
        loop = self.loop
        if noise_scale is not None:
            assert isinstance(loop, SampledLoop)  # [tuning] noise needs the sampled-data loop's Mambo sensors
            loop = eqx.tree_at(lambda lp: lp.hardware.sensors, loop, loop.hardware.sensors.noise_scaled(noise_scale))
        if estimator is not None:
            assert isinstance(loop, SampledLoop)  # the estimator's constants are tunable with the Mambo's sensors only
            loop = eqx.tree_at(lambda lp: lp.hardware.estimator, loop, estimator)
        run = rollout(loop, params, x0, c0=c0, key=key, keep_states=False)
        m, extra = run.metrics, {}
        if run.formation is None:
            surrogate = settling_surrogate(run.ts, run.series.position_error, width=self.settling_width)
            raw = m.mean_position_error + self.settling_weight * surrogate
            true = m.mean_position_error + self.settling_weight * m.settling_time
        else:  # the mean over the drones of their J, and the weighted formation error
            surrogate = jax.vmap(lambda e: settling_surrogate(run.ts, e, width=self.settling_width), 1)(
                run.series.position_error
            )
            shape = self.formation_weight * run.formation.mean_formation_error
            extra = {k: getattr(run.formation, k) for k in FORMATION_FIGURES}
            raw = jnp.mean(m.mean_position_error + self.settling_weight * surrogate) + shape
            true = jnp.mean(m.mean_position_error + self.settling_weight * m.settling_time) + shape
            m, surrogate = pooled(m), jnp.max(surrogate)
        penalty = jnp.asarray(self.divergence_penalty, raw.dtype)
        if residuals:
            assert run.formation is None  # lm refuses formations (jaxquad.studies.tuning.config)
            r = residual_form(run.ts, run.series.position_error, self.settling_weight * surrogate)
            diverged = jnp.zeros_like(r).at[0].set(jnp.sqrt(penalty))
            extra["residuals"] = jnp.where(m.diverged, diverged, r)
        return (
            extra
            | {
                "objective": jnp.where(m.diverged, penalty, raw),
                "true_objective": jnp.where(m.diverged, penalty, jax.lax.stop_gradient(true)),
                "mean_position_error": m.mean_position_error,
                "settling_time": m.settling_time,
                "settling_surrogate": surrogate,
                "max_position_error": m.max_position_error,
                "diverged": m.diverged,
            }
            | {k: getattr(m, k) for k in EFFORT_METRICS}
        )

    def members(self, theta: dict[str, Array], batch: TuningBatch) -> dict[str, Array]:
        """Per-member metrics, the batch split over all devices (parallel.sharded_vmap).

        Every member gets its own copy of the gains: their cotangents then add up once, after the rollouts, instead
        of across the devices at every solver step (which made value_and_grad ten times slower on 2 devices).
        """
        return self._fly(per_member(self.gain_map(theta), batch.size), batch, self.gain_map.estimator_constants(theta))

    def residuals(self, theta: dict[str, Array], batch: TuningBatch) -> tuple[Array, dict[str, Array]]:
        """(r, per-member metrics): the batch's residuals, flat, whose sum of squares is the batch mean of J
        (residual_form of each member, over sqrt(B)); lm's."""
        estimator = self.gain_map.estimator_constants(theta)
        metrics = self._fly(per_member(self.gain_map(theta), batch.size), batch, estimator, residuals=True)
        r = metrics.pop("residuals")
        return r.reshape(-1) / jnp.sqrt(jnp.asarray(batch.size, r.dtype)), metrics

    def population(self, thetas: dict[str, Array], batch: TuningBatch) -> tuple[Array, dict[str, Array]]:
        """(whether each candidate's gains meet their conditions (P,), per-member metrics (P, B)) of P candidates
        (thetas: leading axis P) on the same batch: P x B members in one batched rollout, split over all devices."""
        gains = jax.vmap(self.gain_map)(thetas)
        P, B = jax.tree.leaves(thetas)[0].shape[0], batch.size
        tile = lambda tree: jax.tree.map(lambda a: jnp.tile(a, (P,) + (1,) * (a.ndim - 1)), tree)  # noqa: E731
        flat = TuningBatch(
            x0=tile(batch.x0),
            c0=tile(batch.c0),
            plant=tile(batch.plant),
            keys=tile(batch.keys),
            noise_scale=tile(batch.noise_scale),
        )
        repeat = lambda tree: jax.tree.map(lambda a: jnp.repeat(a, B, axis=0), tree)  # noqa: E731
        estimator = jax.vmap(self.gain_map.estimator_constants)(thetas) if self.gain_map.estimator is not None else None
        metrics = self._fly(repeat(gains), flat, None if estimator is None else repeat(estimator), shared=False)
        return jax.vmap(gains_feasible)(gains), jax.tree.map(lambda a: a.reshape(P, B, *a.shape[1:]), metrics)

    def _fly(
        self,
        gains,
        batch: TuningBatch,
        estimator: EstimatorConstants | None = None,
        residuals: bool = False,
        shared: bool = True,
    ) -> dict[str, Array]:
        """Per-member metrics with per-member gains (leading axis: member), with their residuals if asked; estimator
        the constants every member's estimator runs with (shared), or each member's (not shared: a leading axis)."""
        optional = lambda leaf: None if leaf is None else 0  # noqa: E731
        return sharded_vmap(
            functools.partial(self.member, residuals=residuals) if residuals else self.member,
            (gains, batch.x0, batch.c0, batch.plant, batch.keys, batch.noise_scale, estimator),
            (
                0,
                0,
                optional(batch.c0),
                optional(batch.plant),
                optional(batch.keys),
                optional(batch.noise_scale),
                None if shared else optional(estimator),
            ),
        )

    def __call__(self, theta: dict[str, Array], batch: TuningBatch) -> tuple[Array, dict[str, Array]]:
        """(the batch's J summed up by risk (by default their mean), per-member metrics)."""
        per_member = self.members(theta, batch)
        return risk_measure(per_member["objective"], self.risk, self.risk_alpha), per_member


def make_objective(scenario: Problem, cfg: TuningConfig) -> Objective:
    """The objective of a scenario's loop under a [tuning] section: its tuned gains (and estimator constants),
    weights and penalty."""
    loop = scenario.loop
    return Objective(
        loop=loop,
        params=scenario.params,
        gain_map=GainMap(
            initial=scenario.params.gains,
            tuned=cfg.tuned,
            drones=scenario.fleet.size,
            per_drone=cfg.per_drone,
            estimator=loop.hardware.estimator
            if isinstance(loop, SampledLoop) and set(cfg.tuned) & set(ESTIMATOR_NAMES)
            else None,
            schedule=None if cfg.gain_schedule is None else schedule_template(cfg.gain_schedule, scenario.params),
        ),
        settling_weight=cfg.settling_weight,
        settling_width=cfg.settling_width,
        divergence_penalty=cfg.divergence_penalty,
        formation_weight=cfg.formation_weight,
        risk=cfg.risk,
        risk_alpha=cfg.risk_alpha,
    )


def schedule_template(spec: dict, params: LoopParams) -> GainSchedule:
    """The GainSchedule of a [tuning] gain_schedule at theta = 0: K zero knots per scheduled gain, over the path's
    period or the horizon (jaxquad.control.schedule)."""
    over = spec.get("over", "phase")
    span = schedule_span(over, params.reference.path, params.reference.horizon)
    dtype = params.model.m.dtype
    return GainSchedule(
        knots={n: jnp.zeros(spec["knots"], dtype) for n in spec["gains"]},
        span=jnp.asarray(span, dtype),
        periodic=over == "phase",
    )


def per_member_metrics(objective: Objective, theta: dict, batch: TuningBatch) -> dict:
    """Per-member metrics at theta (no gradient)."""
    return objective.members(theta, batch)


evaluate_members = eqx.filter_jit(per_member_metrics)
"""per_member_metrics, jit-compiled (exported as jaxquad.studies.tuning.evaluate too)."""
