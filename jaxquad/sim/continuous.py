"""The continuous-time closed loop: the controller measures the plant state exactly at every instant, and plant
(3.24) and controller state form one vector field, integrated by a fixed-step or an adaptive solver
(jaxquad.sim.integrators)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.model.dynamics import plant_vector_field, with_rotor_state
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.integrators import FIXED_STEP_SOLVERS, fixed_step_method, fixed_steps, solve_adaptive
from jaxquad.sim.loop import Loop, Observation, escape_guard, project_plant
from jaxquad.sim.settings import LoopParams

Array = jax.Array


def closed_loop_field(controller, params: LoopParams):
    """The closed-loop vector field (t, (x, c)) -> (x', c') of plant (3.24) and controller (every drone's plant, for
    a formation), as one jitted function: a solver that transforms it again and again (the implicit methods linearise
    it at every stage) then reuses its traced jaxpr and JAX's cached jvp of it instead of re-interpreting the field
    each time (kvaerno5 on thesis-6.2: tracing 21.5 -> 10.0 s)."""
    plant = jax.vmap(plant_vector_field, (0, 0, 0, 0, None)) if controller.drones else plant_vector_field

    def field(t, state, args=None):
        x, c = state
        f, tau, dc = controller(params.gains, params.model, params.reference, exact_measurement(t, x), c)
        return plant(params.plant, x, f, tau, t), dc

    return jax.jit(field)


class ContinuousLoop(Loop):
    """Plant and controller as one ODE. Carry: ((x, c), prepared), `prepared` what a fixed-step solver refreshes once
    per output interval (ROS2's Jacobian; nothing for RK4). A state that escapes sim.escape_bound freezes: its field
    is zero there and it is not projected."""

    def _field(self, params: LoopParams, anchor):
        field = closed_loop_field(self.controller, params)
        at_rest = lambda z: jax.tree.map(jnp.zeros_like, z)  # noqa: E731
        return lambda t, y, args=None: escape_guard(lambda z: field(t, z), anchor, self.sim.escape_bound, at_rest)(y)

    def _method(self, params: LoopParams, y0):
        field = self._field(params, y0)
        if self.sim.checkpoint_steps:  # reverse mode recomputes each evaluation of the field instead of storing it
            field = jax.checkpoint(field, prevent_cse=False)  # inside the time loop CSE cannot undo the recompute
        return fixed_step_method(self.sim.solver, field, y0, self.sim.dt, self.sim.stiff_states)

    def init(self, params, x0, c0, key):
        x0 = self.each(with_rotor_state)(params.plant, x0)
        if c0 is None:
            c0 = self.controller.init(params.gains, params.model, params.reference,
                                      exact_measurement(jnp.zeros((), x0.rho.dtype), x0))  # fmt: skip
        y0 = (x0, c0)
        if self.sim.solver not in FIXED_STEP_SOLVERS:
            return y0, ()
        # step refreshes what the solver prepares at the first output interval (i % jacobian_every == 0 at i = 0), so
        # the start holds zeros of its shape: preparing here too would put a second copy of it in the program.
        prepare, _ = self._method(params, y0)
        shapes = jax.eval_shape(prepare, jnp.zeros((), x0.rho.dtype), y0)
        return y0, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def step(self, params, start, carry, i):
        sim, (y0, _) = self.sim, start
        y, prepared = carry
        prepare, step = self._method(params, y0)
        t_out = jnp.asarray(i, y0[0].rho.dtype) * sim.output_dt
        prepared = jax.lax.cond(i % sim.jacobian_every == 0, lambda: prepare(t_out, y), lambda: prepared)
        project = escape_guard(lambda z: (self.each(project_plant)(z[0]), self.controller.project(z[1])), y0, sim.escape_bound,
                               lambda z: z)  # fmt: skip
        return fixed_steps(step, y, prepared, t_out, sim.steps_per_output, sim.dt, project), prepared

    def observe(self, carry):
        (x, c), _ = carry
        return Observation(x=x, c=c)

    def steps_taken(self, last):
        return jnp.asarray(self.sim.steps_per_output * (self.sim.n_outputs - 1))

    @property
    def is_vector_field(self) -> bool:
        return True

    def rate(self, params, t, obs, terms):
        f, tau, dc = self.controller.commands(terms, obs.c)
        return self.each(plant_vector_field, (0, 0, 0, 0, None))(params.plant, obs.x, f, tau, t), dc

    def trajectory(self, params, start):
        if self.sim.solver in FIXED_STEP_SOLVERS:
            return super().trajectory(params, start)
        y0, _ = start
        sim = self.sim
        ts = sim.ts.astype(y0[0].rho.dtype)
        (xs, cs), failed, steps = solve_adaptive(sim.solver, self._field(params, y0), y0, ts, sim.rtol, sim.atol,
                                                 sim.max_steps)  # fmt: skip
        return Observation(x=xs, c=cs), None, failed, steps
