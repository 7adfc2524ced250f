"""The sampled-data flight loop of the Mambo's flight software: every Ts the sensors are read, the estimator and the
controller run, and (f, tau) is held (zero-order hold) until the next sample while the plant (3.24) moves.

The controller's own states (the output-feedback observer) advance by a discrete integrator:
"euler" (forward Euler, what the Simulink model did), "rk4" (classical RK4 over the sample with the measurement held),
or "exact": the exponential map R_hat <- R_hat exp(Ts S(xi)) on SO(3) and the exponential Rosenbrock-Euler step
v <- v + Ts phi1(Ts A) v' (A = dv'/dv by jax.jacfwd) for the vector states, exact for their linear parts.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.control.base import has_state
from jaxquad.model.dynamics import PlantState, plant_vector_field, with_rotor_state
from jaxquad.model.estimators import MamboEstimator
from jaxquad.model.rotors import apply_rotors
from jaxquad.model.sensors import Measurement, exact_measurement, read_sensors
from jaxquad.sim.fleet import ONE, Fleet
from jaxquad.sim.integrators import exact_step, rk4_step
from jaxquad.sim.loop import (
    Anchored,
    FixedIntervalLoop,
    Observation,
    control_args,
    escape_guard,
    project_plant,
)
from jaxquad.sim.settings import Hardware, LoopParams, Sampling

Array = jax.Array


class Carry(eqx.Module):
    """The loop's state between samples."""

    x: PlantState
    c: Any
    """Controller state."""
    estimator: Any
    """Estimator state (an empty array with ideal sensors)."""
    pending: Any
    """Readings waiting out the sensor delay (an empty array with ideal sensors)."""
    f: Array
    """Held thrust acting on the plant [N]."""
    tau: Array
    """Held torque acting on the plant [N m]."""
    y: Measurement
    """The measurement the controller last used."""
    saturated: Array
    """Samples at which a rotor command was out of range."""
    key: Array
    """The noise key of the run: sample k draws from fold_in(key, k)."""


def controller_rate(controller, params: LoopParams, y: Measurement):
    """(t, c) -> c': the controller's state derivative with the measurement y held."""

    args = control_args(params)

    def rate(t, c):
        y_t = Measurement(t=t, rho=y.rho, nu=y.nu, R=y.R, omega=y.omega)
        return controller(args, y_t, c)[2]

    return rate


def advance_controller(controller, integrator: str, params: LoopParams, y: Measurement, c, dc, Ts: float | Array):
    """The controller state one sample on, from c and its rate dc at y."""
    if not has_state(c):
        return c  # state feedback
    if integrator == "euler":
        return jax.tree.map(lambda a, d: a + Ts * d, c, dc)
    rate = controller_rate(controller, params, y)
    if integrator == "rk4":
        return controller.project(rk4_step(rate, y.t, c, Ts))
    return exact_step(rate, y.t, c, dc, Ts)


def initial_carry(
    controller,
    sampling: Sampling,
    params: LoopParams,
    hardware: Hardware,
    x0: PlantState,
    key: Array,
    c0: Any = None,
    fleet: Fleet = ONE,
) -> Carry:
    """The loop at t = 0 (the drone at rest: the ground holds its weight), with the key of the samples' noise; a
    formation's drones each with their own sensors and estimator (a leading drone axis, noise keys folded by drone)."""
    dtype = x0.rho.dtype
    each = fleet.each
    x0 = each(with_rotor_state)(params.plant, x0)
    y0 = each(lambda x: exact_measurement(jnp.zeros((), dtype), x))(x0)  # a formation's: stamped per drone
    if c0 is None:
        c0 = controller.init(control_args(params), y0)
    f0 = jnp.asarray(params.plant.m * params.plant.g, dtype)
    tau0 = jnp.zeros((*f0.shape, 3), dtype)
    empty = jnp.zeros((0,), dtype)
    est0, pending0 = empty, empty
    if sampling.sensors == "mambo":
        key, key0 = jax.random.split(key)
        estimator = MamboEstimator(
            calibration=hardware.calibration, Ts=jnp.asarray(sampling.Ts, dtype), constants=hardware.estimator
        )
        read = lambda plant, x, f, tau, k: read_sensors(hardware.sensors, plant, jnp.zeros((), dtype), x, f, tau, k)  # noqa: E731
        pending0 = each(read)(params.plant, x0, f0, tau0, fleet.keys(key0))
        est0 = each(estimator.init)(pending0, x0.rho, x0.R)
    return Carry(
        x=x0,
        c=c0,
        estimator=est0,
        pending=pending0,
        f=f0,
        tau=tau0,
        y=y0,
        saturated=jnp.zeros(f0.shape, jnp.int32),
        key=key,
    )


def sample_step(controller, sampling: Sampling, params: LoopParams, hardware: Hardware, Ts: Array, fleet: Fleet = ONE):
    """(carry, k) -> carry one sample later: sensors at t = k Ts, estimator, controller, its integrator, rotors, and
    the plant under the held (f, tau). Ts is an argument (not sampling.Ts) so that a study can vmap over it."""
    estimator = MamboEstimator(calibration=hardware.calibration, Ts=Ts, constants=hardware.estimator)
    h = Ts / sampling.plant_substeps
    each = fleet.each
    args = control_args(params)

    def sample(carry: Carry, k) -> Carry:
        t = k * Ts
        x = carry.x
        if sampling.sensors == "mambo":
            read = lambda plant, x_, f_, tau_, key: read_sensors(hardware.sensors, plant, t, x_, f_, tau_, key)  # noqa: E731
            r = each(read)(params.plant, x, carry.f, carry.tau, fleet.keys(jax.random.fold_in(carry.key, k)))
            # last sample's readings: one late
            y, est = each(lambda e, p: estimator.update(e, p, t))(carry.estimator, carry.pending)
            pending = r
        else:
            y, est, pending = each(lambda x_: exact_measurement(t, x_))(x), carry.estimator, carry.pending
        f, tau, dc = controller(args, y, carry.c)
        c = advance_controller(controller, sampling.controller_integrator, params, y, carry.c, dc, Ts)
        if hardware.excitation is not None:  # an identification experiment's multisines, on top of the law's command
            df, dtau = hardware.excitation.at(t)
            f, tau = f + df, tau + dtau
        out = jnp.zeros(jnp.shape(f), bool)
        if sampling.rotors:
            f, tau, out = each(lambda f_, tau_: apply_rotors(hardware.rotors, f_, tau_))(f, tau)

        def field(s, z):
            return each(lambda p, z_, f_, tau_: plant_vector_field(p, z_, f_, tau_, s))(params.plant, z, f, tau)

        x = jax.lax.fori_loop(
            0, sampling.plant_substeps, lambda i, z: each(project_plant)(rk4_step(field, t + i * h, z, h)), x
        )
        return Carry(
            x=x, c=c, estimator=est, pending=pending, f=f, tau=tau, y=y, saturated=carry.saturated + out, key=carry.key
        )

    return sample


class SampledLoop(FixedIntervalLoop):
    """The sampled-data loop (module docstring); carry: Anchored(Carry, the Carry at t = 0). num_steps counts samples.
    The tracking errors and metrics are those of the true state; the observation's y is what the controller used."""

    sampling: Sampling = eqx.field(static=True)
    hardware: Hardware

    @property
    def samples_per_output(self) -> int:
        """Samples between consecutive output times (a ValueError if output_dt is not a whole number of Ts)."""
        return self.sampling.samples_per(self.sim.output_dt, "output_dt")

    def init(self, params, x0, c0, key):
        _ = self.samples_per_output  # output_dt and duration whole numbers of samples, else a ValueError naming them
        self.sampling.samples_per(self.sim.duration, "duration")
        if key is None:
            key = jax.random.key(0)
        carry0 = initial_carry(self.controller, self.sampling, params, self.hardware, x0, key, c0, self.fleet)
        return Anchored(state=carry0, anchor=carry0)

    def step(self, params, carry, i):
        start = carry.anchor
        Ts = jnp.asarray(self.sampling.Ts, start.x.rho.dtype)
        sample = sample_step(self.controller, self.sampling, params, self.hardware, Ts, self.fleet)

        def one(cy: Carry, k) -> Carry:  # an escaped (x, c) stays where it is
            return escape_guard(
                lambda z: sample(z, k), start, self.sim.escape_bound, lambda z: z, watched=lambda z: (z.x, z.c)
            )(cy)

        if self.sim.checkpoint_steps:  # reverse mode recomputes each sample instead of storing its intermediates
            one = jax.checkpoint(one, prevent_cse=False)  # inside the time loop CSE cannot undo the recompute
        per_output = self.samples_per_output
        state = jax.lax.fori_loop(0, per_output, lambda j, cy: one(cy, i * per_output + j), carry.state)
        return Anchored(state=state, anchor=start)

    def observe(self, carry):
        return Observation(x=carry.state.x, c=carry.state.c, y=carry.state.y)

    def steps_taken(self, last):
        return jnp.asarray((self.sim.n_outputs - 1) * self.samples_per_output)

    def extras(self, last):
        if not self.sampling.rotors:
            return {}
        return {"rotor_saturation": last.state.saturated / self.steps_taken(last)}
