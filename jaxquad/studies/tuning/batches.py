"""The batches a tuning run flies: initial conditions around the scenario's start and, for domain randomisation,
each member's own plant, air and sensor noise, all reproducible from a seed.

The fold-in salts keep the draws apart: 7 for the initial offsets' key split (estimator attitude and rate, mass,
inertia), 11 for the sampled loop's noise streams, 13 for the noise factors, and within the plant's key 17 (drag), 19
(wind), 23 (gust intensity), 29 (motor lag), 31 (each member's gust key) and 37 (an identified plant's draws).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxquad.control.formation import sample_formation_states
from jaxquad.model.aerodynamics import Aerodynamics
from jaxquad.model.initial_conditions import BatchSpec, sample_initial_states
from jaxquad.model.params import QuadrotorModel
from jaxquad.model.propulsion import Propulsion
from jaxquad.model.turbulence import Turbulence
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.objective import TuningBatch

Array = jax.Array


def _spread(value: Array, spread: float, key: Array, size: int) -> Array:
    """size draws of value (1 + u), u uniform in [-spread, spread] (one u per member)."""
    u = jax.random.uniform(key, (size,), value.dtype, -spread, spread)
    return value[None] * (1.0 + u).reshape((size,) + (1,) * value.ndim)


def _members(tree, size: int):
    """Every leaf of tree repeated for size members (a leading axis)."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (size, *a.shape)), tree)


def random_propulsion(p: Propulsion, cfg: TuningConfig, key: Array, size: int) -> Propulsion:
    """size draws of the plant's rotors: the motor time constant times (1 + u), u uniform in
    [-motor_time_constant, motor_time_constant] (key folded from `key`, apart from the other draws)."""
    tau_m = _spread(p.time_constant, cfg.motor_time_constant, jax.random.fold_in(key, 29), size)
    return dataclasses.replace(_members(p, size), time_constant=tau_m)


def random_air(aero: Aerodynamics, cfg: TuningConfig, key: Array, size: int) -> Aerodynamics:
    """size draws of the plant's air: both drags times (1 + u), u uniform in [-drag, drag], the wind plus a
    horizontal wind uniform in a disc of radius `wind`, and under turbulence the intensity times (1 + u), u uniform in
    [-turbulence, turbulence], with each member's own gusts (keys folded from `key`, apart from the other draws)."""
    k_drag, k_wind = jax.random.fold_in(key, 17), jax.random.fold_in(key, 19)
    k_angle, k_radius = jax.random.split(k_wind)
    angle = jax.random.uniform(k_angle, (size,), aero.wind.dtype, 0.0, 2.0 * jnp.pi)
    radius = cfg.wind * jnp.sqrt(jax.random.uniform(k_radius, (size,), aero.wind.dtype))  # uniform in the disc
    gust = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle), jnp.zeros_like(angle)], axis=1)
    turbulence = None
    if aero.turbulence is not None:
        tb = aero.turbulence
        turbulence = Turbulence(
            intensity=_spread(tb.intensity, cfg.turbulence, jax.random.fold_in(key, 23), size),
            length_scale=jnp.broadcast_to(tb.length_scale, (size,)),
            key=jax.random.split(jax.random.fold_in(key, 31), size),
        )
    return Aerodynamics(
        rotor_drag=_spread(aero.rotor_drag, cfg.drag, k_drag, size),
        body_drag=_spread(aero.body_drag, cfg.drag, k_drag, size),  # the same u: one factor on both
        wind=aero.wind[None] + gust,
        turbulence=turbulence,
    )


def _random_plant(p: QuadrotorModel, cfg: TuningConfig, key: Array, k_m: Array, k_J: Array, size: int):
    """size draws of the plant: m (1 + u), each J_ii (1 + u) (J scaled as D^(1/2) J D^(1/2)), the air and rotors."""
    m = _spread(p.m, cfg.mass, k_m, size)
    scale = 1.0 + jax.random.uniform(k_J, (size, 3), p.J.dtype, -cfg.inertia, cfg.inertia)
    J = p.J[None] * scale[:, :, None] ** 0.5 * scale[:, None, :] ** 0.5
    return QuadrotorModel(
        m=m,
        J=J,
        g=jnp.broadcast_to(p.g, (size,)),
        J_inv=jnp.linalg.inv(J),
        aero=None if p.aero is None else random_air(p.aero, cfg, key, size),
        propulsion=None if p.propulsion is None else random_propulsion(p.propulsion, cfg, key, size),
    )


def draw_batch(scenario: Problem, cfg: TuningConfig, size: int, seed: int) -> TuningBatch:
    """size initial conditions around the scenario's [initial] (and estimator start), with per-member plants if the
    configuration randomises the plant (mass, inertia, drag, wind, motor lag, gust intensity, an identified plant's
    spread: plant_from) or the plant has gusts (each member its own), per-member noise keys for the sampled-data
    loop and noise factors if it randomises the sensor noise; reproducible from seed."""
    spec = BatchSpec(
        size=size, seed=seed, position=cfg.position, velocity=cfg.velocity, attitude=cfg.attitude, rate=cfg.rate
    )
    x0 = (sample_formation_states if scenario.fleet.size else sample_initial_states)(scenario.initial, spec)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 7)
    k_att, k_rate, k_m, k_J = jax.random.split(key, 4)
    c0 = scenario.controller.batch_start(
        scenario.controller_initial, size, k_att, k_rate, cfg.estimator_attitude, cfg.estimator_rate
    )
    p = scenario.params.plant
    turbulent = p.aero is not None and p.aero.turbulence is not None
    prior = scenario.plant_prior if cfg.plant_sigmas > 0 else None
    randomised = cfg.mass > 0 or cfg.inertia > 0 or cfg.drag > 0 or cfg.wind > 0 or cfg.motor_time_constant > 0
    plant = _random_plant(p, cfg, key, k_m, k_J, size) if randomised or turbulent or prior else None
    if prior is not None and plant is not None:
        plant = prior.draw(plant, jax.random.fold_in(key, 37), size, cfg.plant_sigmas)
    keys = noise_scale = None
    if scenario.sampling is not None:
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 11), size)
    if cfg.noise > 0:
        k_noise = jax.random.fold_in(jax.random.PRNGKey(seed), 13)
        noise_scale = 1.0 + jax.random.uniform(k_noise, (size,), x0.rho.dtype, -cfg.noise, cfg.noise)
    return TuningBatch(x0=x0, c0=c0, plant=plant, keys=keys, noise_scale=noise_scale)


def step_seed(cfg: TuningConfig, step: int) -> int:
    """The seed of step's training batch with resample (a function of seed and step only, so resume redraws it)."""
    return int(jax.random.randint(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), step), (), 0, 2**31 - 1))


@dataclasses.dataclass(frozen=True)
class Batches:
    """A run's validation batch and its training batches: one for the whole run, or a fresh one per step
    (resample)."""

    scenario: Problem
    cfg: TuningConfig
    validation: TuningBatch
    fixed: TuningBatch | None

    @classmethod
    def of(cls, scenario: Problem, cfg: TuningConfig) -> Batches:
        validation = draw_batch(scenario, cfg, cfg.validation_batch, cfg.validation_seed)
        fixed = None if cfg.resample else draw_batch(scenario, cfg, cfg.batch, cfg.seed)
        return cls(scenario, cfg, validation, fixed)

    def train(self, step: int) -> TuningBatch:
        """The training batch of a step."""
        if self.fixed is not None:
            return self.fixed
        return draw_batch(self.scenario, self.cfg, self.cfg.batch, step_seed(self.cfg, step))
