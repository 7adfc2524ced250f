"""The sampled-data flight loop of the Mambo's flight software: every Ts the sensors are read, the estimator and the
controller run, and (f, tau) is held (zero-order hold) until the next sample while the plant (3.24) moves.

The controller's own states (the output-feedback observer) advance by a discrete integrator:
"euler" (forward Euler, what the Simulink model did), "rk4" (classical RK4 over the sample with the measurement held),
or "exact": the exponential map R_hat <- R_hat exp(Ts S(xi)) on SO(3) and the exponential Rosenbrock-Euler step
v <- v + Ts phi1(Ts A) v' (A = dv'/dv by jax.jacfwd) for the vector states, exact for their linear parts.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from .controllers.base import Measurement
from .dynamics import PlantState, plant_vector_field
from .estimators import MamboEstimator
from .metrics import series_at, summarize
from .parallel import sharded_vmap
from .rotors import Rotors, apply_rotors, mambo_rotors
from .sensors import SensorModel, mambo_sensors, read_sensors, sensor_model
from .simulate import LoopParams, Rollout, Simulation, escaped, measure, project_plant, rk4_step
from .so3 import exp as so3_exp
from .so3 import vee

Array = jax.Array

INTEGRATORS = ("euler", "rk4", "exact")
SENSOR_KINDS = ("ideal", "mambo")
"""'ideal': the controller measures the exact state at each sample (no noise, bias or delay, no estimator);
'mambo': the Mambo's sensors, their readings one sample late (Sensors.sensorDelay = 1), and its estimator
(jaxquad.estimators)."""


@dataclasses.dataclass(frozen=True)
class Sampling:
    """Static settings of the sampled-data loop ([sampling] in a scenario)."""

    Ts: float = 0.005
    """Sample time of sensors, estimator and controller [s]."""
    plant_substeps: int = 4
    """RK4 steps of the plant per sample."""
    controller_integrator: str = "euler"
    """'euler', 'rk4' or 'exact' (module docstring)."""
    sensors: str = "ideal"
    """'ideal' or 'mambo' (SENSOR_KINDS)."""
    rotors: bool = False
    """Mix (f, tau) to the four rotors and limit each to [0, max thrust] (jaxquad.rotors)."""
    noise_scale: float = 1.0
    """Factor on the Mambo's sensor noise sigmas (0: noise-free Mambo sensors)."""

    def __post_init__(self):
        if not (isinstance(self.Ts, int | float) and self.Ts > 0):
            raise ValueError(f"sampling Ts must be a positive number of seconds, got {self.Ts!r}")
        if not (isinstance(self.plant_substeps, int) and self.plant_substeps >= 1):
            raise ValueError(
                f"plant_substeps = {self.plant_substeps!r}: Ts must be a whole number (>= 1) of plant steps; "
                f"give an integer"
            )
        if self.controller_integrator not in INTEGRATORS:
            raise ValueError(f"unknown controller_integrator {self.controller_integrator!r}; choose one of {INTEGRATORS}")
        if self.sensors not in SENSOR_KINDS:
            raise ValueError(f"unknown sensors {self.sensors!r}; choose one of {SENSOR_KINDS}")
        if not self.noise_scale >= 0:
            raise ValueError(f"noise_scale must be >= 0, got {self.noise_scale}")

    def samples_per(self, interval: float, name: str) -> int:
        """interval / Ts as an integer, or a ValueError naming the interval."""
        n = interval / self.Ts
        if abs(n - round(n)) > 1e-9 * max(n, 1.0) or round(n) < 1:
            raise ValueError(f"{name} = {interval} s is not a whole number of samples Ts = {self.Ts} s")
        return round(n)


def plant_steps(Ts: float, plant_dt: float) -> int:
    """Ts / plant_dt as an integer number of plant steps, or a ValueError naming both."""
    n = Ts / plant_dt
    if not plant_dt > 0 or abs(n - round(n)) > 1e-9 * max(n, 1.0) or round(n) < 1:
        raise ValueError(f"Ts = {Ts} s is not a whole number of plant steps plant_dt = {plant_dt} s")
    return round(n)


class Hardware(eqx.Module):
    """What lies between the plant and the controller: sensors, the estimator's belief of them, and the rotors."""

    sensors: SensorModel
    calibration: SensorModel
    """The sensor constants the estimator assumes (by default the true ones)."""
    rotors: Rotors


def mambo_hardware(sampling: Sampling) -> Hardware:
    """The Mambo's sensors (noise scaled by sampling.noise_scale) and rotors, the estimator calibrated exactly."""
    sensors = sensor_model(sampling.Ts, noise_scale=sampling.noise_scale)
    return Hardware(sensors=sensors, calibration=mambo_sensors(sampling.Ts), rotors=mambo_rotors())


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


def controller_rate(controller, params: LoopParams, y: Measurement):
    """(t, c) -> c': the controller's state derivative with the measurement y held."""

    def rate(t, c):
        y_t = Measurement(t=t, rho=y.rho, nu=y.nu, R=y.R, omega=y.omega)
        return controller(params.gains, params.model, params.reference, y_t, c)[2]

    return rate


def exact_step(rate, t: Array, c, dc, Ts: float):
    """The 'exact' integrator: every (3, 3) leaf R moves by R exp(Ts vee(R^T R')); the other leaves v together by
    v + Ts phi1(Ts A) v', A = dv'/dv, with phi1(Z) = Z^-1 (e^Z - I) from one matrix exponential."""
    leaves, treedef = jax.tree.flatten(c)
    is_rotation = [leaf.shape == (3, 3) for leaf in leaves]
    rates = jax.tree.leaves(dc)
    vectors, unravel = ravel_pytree([leaf for leaf, r in zip(leaves, is_rotation) if not r])

    def vector_rate(v):
        it = iter(unravel(v))
        full = treedef.unflatten([leaf if r else next(it) for leaf, r in zip(leaves, is_rotation)])
        return ravel_pytree([d for d, r in zip(jax.tree.leaves(rate(t, full)), is_rotation) if not r])[0]

    n = vectors.shape[0]
    if n:
        v_dot = ravel_pytree([d for d, r in zip(rates, is_rotation) if not r])[0]
        A = jax.jacfwd(vector_rate)(vectors)
        M = jnp.zeros((n + 1, n + 1), vectors.dtype).at[:n, :n].set(Ts * A).at[:n, n].set(Ts * v_dot)
        vectors = vectors + jax.scipy.linalg.expm(M)[:n, n]
    it = iter(unravel(vectors))
    out = [leaf @ so3_exp(Ts * vee(leaf.T @ d)) if r else next(it) for leaf, d, r in zip(leaves, rates, is_rotation)]
    return treedef.unflatten(out)


def advance_controller(controller, integrator: str, params: LoopParams, y: Measurement, c, dc, Ts: float):
    """The controller state one sample on, from c and its rate dc at y."""
    if not any(leaf.size for leaf in jax.tree.leaves(c)):
        return c  # no controller state (state feedback)
    if integrator == "euler":
        return jax.tree.map(lambda a, d: a + Ts * d, c, dc)
    rate = controller_rate(controller, params, y)
    if integrator == "rk4":
        return controller.project(rk4_step(rate, y.t, c, Ts))
    return exact_step(rate, y.t, c, dc, Ts)


def initial_carry(controller, sampling: Sampling, params: LoopParams, hardware: Hardware, x0: PlantState, key: Array,
                  c0: Any = None) -> tuple[Carry, Array]:  # fmt: skip
    """The loop at t = 0 (the drone at rest: the ground holds its weight), and the key of the samples' noise."""
    dtype = x0.rho.dtype
    y0 = measure(jnp.zeros((), dtype), x0)
    if c0 is None:
        c0 = controller.init(params.gains, params.model, params.reference, y0)
    f0, tau0 = jnp.asarray(params.plant.m * params.plant.g, dtype), jnp.zeros(3, dtype)
    empty = jnp.zeros((0,), dtype)
    est0, pending0 = empty, empty
    if sampling.sensors == "mambo":
        key, key0 = jax.random.split(key)
        pending0 = read_sensors(hardware.sensors, params.plant, x0, f0, tau0, key0)
        est0 = MamboEstimator(calibration=hardware.calibration, Ts=jnp.asarray(sampling.Ts, dtype)).init(
            pending0, x0.rho, x0.R
        )
    carry = Carry(x=x0, c=c0, estimator=est0, pending=pending0, f=f0, tau=tau0, y=y0, saturated=jnp.zeros((), jnp.int32))
    return carry, key


def sample_step(controller, sampling: Sampling, params: LoopParams, hardware: Hardware, key: Array, Ts: Array):
    """(carry, k) -> carry one sample later: sensors at t = k Ts, estimator, controller, its integrator, rotors, and
    the plant under the held (f, tau). Ts is an argument (not sampling.Ts) so that a study can vmap over it."""
    estimator = MamboEstimator(calibration=hardware.calibration, Ts=Ts)
    h = Ts / sampling.plant_substeps

    def sample(carry: Carry, k) -> Carry:
        t = k * Ts
        x = carry.x
        if sampling.sensors == "mambo":
            r = read_sensors(hardware.sensors, params.plant, x, carry.f, carry.tau, jax.random.fold_in(key, k))
            y, est = estimator.update(carry.estimator, carry.pending, t)  # last sample's readings: one late
            pending = r
        else:
            y, est, pending = measure(t, x), carry.estimator, carry.pending
        f, tau, dc = controller(params.gains, params.model, params.reference, y, carry.c)
        c = advance_controller(controller, sampling.controller_integrator, params, y, carry.c, dc, Ts)
        out = jnp.asarray(False)
        if sampling.rotors:
            f, tau, out = apply_rotors(hardware.rotors, f, tau)
        field = lambda s, z: plant_vector_field(params.plant, z, f, tau)  # noqa: E731
        x = jax.lax.fori_loop(0, sampling.plant_substeps, lambda i, z: project_plant(rk4_step(field, t + i * h, z, h)), x)
        return Carry(x=x, c=c, estimator=est, pending=pending, f=f, tau=tau, y=y, saturated=carry.saturated + out)

    return sample


def sampled_rollout(
    controller, sim: Simulation, sampling: Sampling, params: LoopParams, hardware: Hardware, x0: PlantState,
    key: Array, c0: Any = None, keep_states: bool = True,
) -> Rollout:  # fmt: skip
    """One sampled-data run over [0, sim.duration], saved every sim.output_dt (a whole number of samples).

    The tracking errors and metrics are those of the true state; `measured` holds what the controller used. The noise
    of sample k is drawn from fold_in(key, k). A run whose plant or controller state escapes sim.escape_bound freezes
    there and is reported as diverged. num_steps counts samples.
    """
    params.reference.check_covers(sim.duration)
    per_output = sampling.samples_per(sim.output_dt, "output_dt")
    sampling.samples_per(sim.duration, "duration")
    dtype = x0.rho.dtype
    start, key = initial_carry(controller, sampling, params, hardware, x0, key, c0)
    sample = sample_step(controller, sampling, params, hardware, key, jnp.asarray(sampling.Ts, dtype))

    def guarded(carry: Carry, k) -> Carry:
        # Once (x, c) has escaped, the sample runs on the initial carry and its result is discarded (double-where).
        gone = escaped((carry.x, carry.c), sim.escape_bound)
        stepped = sample(jax.tree.map(lambda a, b: jnp.where(gone, b, a), carry, start), k)
        return jax.tree.map(lambda a, b: jnp.where(gone, b, a), stepped, carry)

    if sim.checkpoint_steps:  # reverse mode recomputes each sample instead of storing its intermediates
        guarded = jax.checkpoint(guarded)

    def between_outputs(carry, j):
        carry = jax.lax.fori_loop(0, per_output, lambda i, cy: guarded(cy, j * per_output + i), carry)
        return carry, (carry.x, carry.c, carry.y)

    n_out = sim.n_outputs
    last, (xs, cs, ys) = jax.lax.scan(between_outputs, start, jnp.arange(n_out - 1))
    prepend = lambda a, b: jax.tree.map(lambda u, v: jnp.concatenate([u[None], v]), a, b)  # noqa: E731
    xs, cs, ys = prepend(start.x, xs), prepend(start.c, cs), prepend(start.y, ys)
    ts = sim.ts.astype(dtype)
    failed = jnp.any(jax.vmap(lambda x, c: escaped((x, c), sim.escape_bound))(xs, cs))

    def at(t, x, c):
        err = controller.errors(params.gains, params.model, params.reference, measure(t, x), c)
        return series_at(err, x.R), params.reference.path.position(t)

    series, rho_r = jax.vmap(at)(ts, xs, cs)
    metrics = summarize(ts, series, failed, sim.divergence_bound)
    samples = (n_out - 1) * per_output
    if not keep_states:
        xs, cs, rho_r, ys = None, None, None, None
    elif not any(leaf.size for leaf in jax.tree.leaves(cs)):
        cs = None
    return Rollout(
        ts=ts, series=series, metrics=metrics, diagnostics={}, x=xs, controller_state=cs, rho_r=rho_r,
        num_steps=jnp.asarray(samples), measured=ys,
        rotor_saturation=last.saturated / samples if sampling.rotors else None,
    )  # fmt: skip


@eqx.filter_jit
def simulate_sampled_batch(
    controller, sim: Simulation, sampling: Sampling, params: LoopParams, hardware: Hardware, x0: PlantState,
    keys: Array, params_batched: bool = False, keep_states: bool = False, c0: Any = None,
) -> Rollout:  # fmt: skip
    """A batch of sampled-data runs: x0, keys (one noise stream per member) and c0 (if given) carry a leading batch
    axis, params too if params_batched; split over the local devices and vmapped within each (shared gains and plant
    as one copy per member: LoopParams.split)."""
    c_axis = None if c0 is None else 0
    if params_batched:
        fn = lambda p, x, k, c: sampled_rollout(controller, sim, sampling, p, hardware, x, k, c, keep_states)  # noqa: E731
        return sharded_vmap(fn, (params, x0, keys, c0), (0, 0, 0, c_axis))

    def fn(own, shared, x, k, c):
        return sampled_rollout(controller, sim, sampling, LoopParams.join(own, shared), hardware, x, k, c, keep_states)

    return sharded_vmap(fn, (*params.split(x0.rho.shape[0]), x0, keys, c0), (0, None, 0, 0, c_axis))
