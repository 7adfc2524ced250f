"""The closed-loop contract: a loop is an (init, step, observe) triple of pure functions on its carry, continuous
(jaxquad.sim.continuous) or sampled (jaxquad.sim.sampled), run by the one rollout driver (jaxquad.sim.rollout).

The driver asks the loop for its carry at t = 0 (init), for its observations at every output time (trajectory: by
default a time scan of `step` from one output time to the next, each observed) and whether its solver failed; it
does the rest (escape detection, tracking errors, series, metrics) the same way for every loop. A new plant or
controller state is a change of the loop's carry alone.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.control.base import Controller
from jaxquad.core.parallel import varying_with
from jaxquad.core.so3 import newton_schulz
from jaxquad.model.dynamics import PlantState
from jaxquad.model.sensors import Measurement
from jaxquad.sim.settings import LoopParams, Simulation

Array = jax.Array


class Observation(eqx.Module):
    """What a rollout keeps of a loop at one output time."""

    x: PlantState
    """The true plant state."""
    c: Any
    """The controller's state."""
    y: Measurement | None = None
    """What the controller last measured (the sampled-data loop), or None where it measures x exactly."""


class Loop(eqx.Module):
    """A closed loop of a controller and the plant (3.24) (abstract)."""

    controller: Controller
    sim: Simulation = eqx.field(static=True)

    @abc.abstractmethod
    def init(self, params: LoopParams, x0: PlantState, c0: Any, key: Array | None) -> Any:
        """The carry at t = 0 from the plant state x0 and the controller state c0 (by default controller.init);
        key draws the loop's noise, if it has any."""

    @abc.abstractmethod
    def step(self, params: LoopParams, start: Any, carry: Any, i: Array) -> Any:
        """The carry one output interval on, from output time i; `start` (the carry at t = 0) is the valid state that
        escape_guard evaluates an escaped carry's step at."""

    @abc.abstractmethod
    def observe(self, carry: Any) -> Observation:
        """The observation at the carry's time."""

    @abc.abstractmethod
    def steps_taken(self, last: Any) -> Array:
        """Solver steps (or samples) of the whole run, from the last carry of the time scan."""

    def extras(self, last: Any) -> dict[str, Array]:
        """Rollout fields beyond the common ones, from the last carry (e.g. the rotors' saturated fraction)."""
        return {}

    @property
    def drones(self) -> int:
        """The formation's size (the plant state and the commands carry a leading drone axis), 0 for one drone."""
        return self.controller.drones

    def each(self, fn, in_axes=0):
        """per_drone for this loop's controller."""
        return per_drone(self.drones, fn, in_axes)

    @property
    def is_vector_field(self) -> bool:
        """Whether the loop is one vector field, so that rate gives d/dt (x, c) (not the sampled-data loop)."""
        return False

    def rate(self, params: LoopParams, t: Array, obs: Observation, terms: Any) -> tuple:
        """d/dt (x, c) at an observation at time t, from the control law's evaluation there (terms): the direction along which
        an observer's V' is taken. Only where is_vector_field."""
        raise NotImplementedError(f"{type(self).__name__} is not one vector field: it has no rate")

    def trajectory(self, params: LoopParams, start: Any) -> tuple[Observation, Any, Array, Array]:
        """(observations at sim.ts with a leading time axis, the last carry, solver failed, steps taken): the time
        scan of step."""

        def interval(carry, i):
            carry = self.step(params, start, carry, i)
            return carry, self.observe(carry)

        last, obs = jax.lax.scan(interval, varying_with(start, start), jnp.arange(self.sim.n_outputs - 1))
        first = self.observe(start)
        obs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, obs)
        return obs, last, jnp.asarray(False), self.steps_taken(last)


def per_drone(drones: int, fn, in_axes=0):
    """fn vmapped over the drone axis of a formation of `drones` (in_axes as jax.vmap's); fn itself for one drone
    (drones = 0)."""
    return jax.vmap(fn, in_axes=in_axes) if drones else fn


def escaped(state, bound: float) -> Array:
    """Whether any entry of the state pytree is non-finite or larger than bound in magnitude."""
    return ~jnp.all(jnp.stack([jnp.all(jnp.abs(leaf) <= bound) for leaf in jax.tree.leaves(state)]))


def escape_guard(fn, anchor, bound: float, otherwise, watched=lambda y: y):
    """y -> fn(y), or otherwise(y) where watched(y) has escaped (escaped(., bound)). There fn is evaluated at
    `anchor` (a valid y) and discarded, never at the escaped y, so no NaN of the unused branch reaches a gradient
    (the double-where). fn(y) and otherwise(y) share one pytree structure; so do y and anchor.

    Every loop freezes an escaped run with it: its state stops where it is, the run stays finite, an adaptive solver
    finishes instead of shrinking its step to the budget, and the run is reported as diverged."""

    def guarded(y):
        out = escaped(watched(y), bound)
        value = fn(jax.tree.map(lambda a, b: jnp.where(out, b, a), y, anchor))
        return jax.tree.map(lambda v, w: jnp.where(out, w, v), value, otherwise(y))

    return guarded


def project_plant(x: PlantState) -> PlantState:
    """The plant state with one Newton-Schulz step R <- R (3 I - R^T R) / 2 towards SO(3)."""
    return PlantState(rho=x.rho, nu=x.nu, R=newton_schulz(x.R), omega=x.omega, w=x.w)
