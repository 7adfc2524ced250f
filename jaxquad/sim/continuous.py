"""The continuous-time closed loop: the controller measures the plant state exactly at every instant, and plant
(3.24) and controller state form one vector field, integrated by a fixed-step or an adaptive solver
(jaxquad.sim.integrators)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.model.dynamics import plant_vector_field, with_rotor_state
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.fleet import ONE, Fleet
from jaxquad.sim.integrators import fixed_step_method, fixed_steps, solve_adaptive
from jaxquad.sim.loop import (
    Anchored,
    FixedIntervalLoop,
    Observation,
    VectorFieldLoop,
    control_args,
    escape_guard,
    project_plant,
)
from jaxquad.sim.settings import LoopParams

Array = jax.Array


def closed_loop_field(controller, params: LoopParams, fleet: Fleet = ONE):
    """The closed-loop vector field (t, (x, c)) -> (x', c') of plant (3.24) and controller (every drone's plant, for
    a formation), as one jitted function: a solver that transforms it again and again (the implicit methods linearise
    it at every stage) then reuses its traced jaxpr and JAX's cached jvp of it instead of re-interpreting the field
    each time (kvaerno5 on thesis-6.2: tracing 21.5 -> 10.0 s)."""
    plant = fleet.each(plant_vector_field, (0, 0, 0, 0, None))
    args = control_args(params)

    def field(t, state, _=None):
        x, c = state
        f, tau, dc = controller(args, exact_measurement(t, x), c)
        return plant(params.plant, x, f, tau, t), dc

    return jax.jit(field)


class ContinuousTime(VectorFieldLoop):
    """Plant and controller as one ODE (abstract: the solver's loop below gives its trajectory). A state that escapes
    sim.escape_bound freezes: its field is zero there (and a fixed-step solver does not project it)."""

    def _field(self, params: LoopParams, anchor):
        field = closed_loop_field(self.controller, params, self.fleet)
        at_rest = lambda z: jax.tree.map(jnp.zeros_like, z)  # noqa: E731
        return lambda t, y, _=None: escape_guard(lambda z: field(t, z), anchor, self.sim.escape_bound, at_rest)(y)

    def _start(self, params: LoopParams, x0, c0):
        """(x0 with its rotor state, c0 or controller.init at t = 0)."""
        x0 = self.fleet.each(with_rotor_state)(params.plant, x0)
        if c0 is None:
            c0 = self.controller.init(control_args(params), exact_measurement(jnp.zeros((), x0.rho.dtype), x0))
        return x0, c0

    def rate(self, params, t, obs, law):
        f, tau = self.controller.outputs(law)
        dx = self.fleet.each(plant_vector_field, (0, 0, 0, 0, None))(params.plant, obs.x, f, tau, t)
        return dx, self.controller.state_rate(law, obs.c)


class ContinuousLoop(ContinuousTime, FixedIntervalLoop):
    """The ODE under a fixed-step solver (RK4, ROS2). Carry: Anchored(((x, c), prepared), (x0, c0)), `prepared` what
    the solver refreshes once per output interval (ROS2's Jacobian; nothing for RK4)."""

    def _method(self, params: LoopParams, y0):
        field = self._field(params, y0)
        if self.sim.checkpoint_steps:  # reverse mode recomputes each evaluation of the field instead of storing it
            field = jax.checkpoint(field, prevent_cse=False)  # inside the time loop CSE cannot undo the recompute
        return fixed_step_method(self.sim.solver, field, y0, self.sim.dt, self.sim.stiff_states)

    def init(self, params, x0, c0, key):
        y0 = self._start(params, x0, c0)
        # step refreshes what the solver prepares at the first output interval (i % jacobian_every == 0 at i = 0), so
        # the start holds zeros of its shape: preparing here too would put a second copy of it in the program.
        prepare, _ = self._method(params, y0)
        shapes = jax.eval_shape(prepare, jnp.zeros((), y0[0].rho.dtype), y0)
        return Anchored(state=(y0, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)), anchor=y0)

    def step(self, params, carry, i):
        sim, y0 = self.sim, carry.anchor
        y, prepared = carry.state
        prepare, step = self._method(params, y0)
        t_out = jnp.asarray(i, y0[0].rho.dtype) * sim.output_dt
        prepared = jax.lax.cond(i % sim.jacobian_every == 0, lambda: prepare(t_out, y), lambda: prepared)
        projected = lambda z: (self.fleet.each(project_plant)(z[0]), self.controller.project(z[1]))  # noqa: E731
        project = escape_guard(projected, y0, sim.escape_bound, lambda z: z)
        return Anchored(
            state=(fixed_steps(step, y, prepared, t_out, sim.steps_per_output, sim.dt, project), prepared), anchor=y0
        )

    def observe(self, carry):
        (x, c), _ = carry.state
        return Observation(x=x, c=c)

    def steps_taken(self, last):
        return jnp.asarray(self.sim.steps_per_output * (self.sim.n_outputs - 1))


class AdaptiveLoop(ContinuousTime):
    """The ODE under an adaptive diffrax solver over the whole horizon, saved at the output times. Carry:
    Anchored((x, c), (x0, c0))."""

    def init(self, params, x0, c0, key):
        y0 = self._start(params, x0, c0)
        return Anchored(state=y0, anchor=y0)

    def trajectory(self, params, carry0):
        sim, y0 = self.sim, carry0.anchor
        ts = sim.ts.astype(y0[0].rho.dtype)
        (xs, cs), failed, steps = solve_adaptive(
            sim.solver, self._field(params, y0), carry0.state, ts, sim.rtol, sim.atol, sim.max_steps
        )
        last = Anchored(state=jax.tree.map(lambda a: a[-1], (xs, cs)), anchor=y0)
        return Observation(x=xs, c=cs), last, failed, steps
