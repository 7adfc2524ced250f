"""The closed-loop contract, in the style of diffrax's AbstractSolver: a loop is `init` (its carry at t = 0) and
`trajectory` (its observations at the output times and its last carry), continuous (jaxquad.sim.continuous) or
sampled (jaxquad.sim.sampled), run by the one rollout driver (jaxquad.sim.rollout).

The driver asks the loop for its carry at t = 0 (init), for its observations at every output time and whether its
solver failed (trajectory); it does the rest (escape detection, tracking errors, series, metrics) the same way for
every loop. A FixedIntervalLoop's trajectory is the time scan of its `step` from one output time to the next, each
carry observed; a VectorFieldLoop is one vector field, whose `rate` an observer's V' is taken along. A new plant or
controller state is a change of the loop's carry alone.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.control.base import ControlArgs, Controller
from jaxquad.core.parallel import varying_with
from jaxquad.core.so3 import newton_schulz
from jaxquad.model.dynamics import PlantState
from jaxquad.model.rotors import Rotors
from jaxquad.model.sensors import Measurement
from jaxquad.model.vehicle import MAMBO
from jaxquad.sim.fleet import ONE, Fleet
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


class Anchored(eqx.Module):
    """A loop's carry: its state and the escape guard's anchor, a valid state (the one at t = 0) that escape_guard
    evaluates an escaped state's step at. The anchor travels unchanged."""

    state: Any
    anchor: Any


class Loop(eqx.Module):
    """A closed loop of a controller and the plant (3.24) (abstract): init and trajectory."""

    controller: Controller
    sim: Simulation = eqx.field(static=True)
    fleet: Fleet = eqx.field(default=ONE, kw_only=True)
    """The drones the controller steers (one, or a formation's N on a leading axis)."""
    rotors: Rotors = eqx.field(default_factory=MAMBO.rotors, kw_only=True)
    """The vehicle's rotors, whose limits the effort metrics count against (jaxquad.sim.metrics); the sampled loop
    limits its commands by hardware.rotors."""

    @abc.abstractmethod
    def init(self, params: LoopParams, x0: PlantState, c0: Any, key: Array | None) -> Any:
        """The carry at t = 0 from the plant state x0 and the controller state c0 (by default controller.init);
        key draws the loop's noise, if it has any."""

    @abc.abstractmethod
    def trajectory(self, params: LoopParams, carry0: Any) -> tuple[Observation, Any, Array, Array]:
        """(observations at sim.ts with a leading time axis, the carry at the final time (init's structure), solver
        failed, solver steps or samples taken) from init's carry."""

    def extras(self, last: Any) -> dict[str, Array]:
        """Rollout fields beyond the common ones, from the last carry (e.g. the rotors' saturated fraction)."""
        return {}


class FixedIntervalLoop(Loop):
    """A loop advanced one output interval at a time (abstract): its trajectory is the time scan of step, each carry
    observed. Its carry is an Anchored."""

    @abc.abstractmethod
    def step(self, params: LoopParams, carry: Anchored, i: Array) -> Anchored:
        """The carry one output interval on, from output time i (its anchor as it was)."""

    @abc.abstractmethod
    def observe(self, carry: Anchored) -> Observation:
        """The observation at the carry's time."""

    @abc.abstractmethod
    def steps_taken(self, last: Any) -> Array:
        """Solver steps (or samples) of the whole run, from the last carry."""

    def trajectory(self, params, carry0):
        # The anchor reaches step in its carry but stays out of the scan's carry, which holds the state alone: carried
        # through the scan, it changes how XLA fuses the reverse pass, and the gradients' last bits with it.
        anchor = carry0.anchor

        def interval(state, i):
            carry = self.step(params, Anchored(state=state, anchor=anchor), i)
            return carry.state, self.observe(carry)

        last, obs = jax.lax.scan(interval, varying_with(carry0.state, carry0.state), jnp.arange(self.sim.n_outputs - 1))
        first = self.observe(carry0)
        obs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, obs)
        last = Anchored(state=last, anchor=anchor)
        return obs, last, jnp.asarray(False), self.steps_taken(last)


class VectorFieldLoop(Loop):
    """A loop that is one vector field d/dt (x, c) (abstract marker, as diffrax's AbstractAdaptiveSolver): an
    observer's V_* get their time derivative along its rate (jaxquad.sim.rollout)."""

    @abc.abstractmethod
    def rate(self, params: LoopParams, t: Array, obs: Observation, law: Any) -> tuple:
        """d/dt (x, c) at an observation at time t, from the control law's evaluation there (law)."""


def control_args(params: LoopParams) -> ControlArgs:
    """What the controller is given of a loop's numbers: its gains, its model and the reference (never the plant)."""
    return ControlArgs(gains=params.gains, model=params.model, reference=params.reference)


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
    """The plant state with one Newton-Schulz step R <- R (3 I - R^T R) / 2 towards SO(3) (x.R the one rotation)."""
    return PlantState(rho=x.rho, nu=x.nu, R=newton_schulz(x.R), omega=x.omega, w=x.w)
