"""What a closed loop is run with: the static settings of a rollout (Simulation) and of the sampled-data loop
(Sampling), the numbers of a loop that may be batched or differentiated (LoopParams), and the hardware between plant
and controller (Hardware)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.core.errors import JaxquadError
from jaxquad.core.keys import key
from jaxquad.core.parallel import per_member
from jaxquad.model.estimators import EstimatorConstants, mambo_estimator
from jaxquad.model.params import QuadrotorModel
from jaxquad.model.reference import Reference
from jaxquad.model.rotors import Rotors
from jaxquad.model.sensors import SensorModel, mambo_sensors, sensor_model
from jaxquad.model.vehicle import MAMBO
from jaxquad.sim.arguments import check_gains
from jaxquad.sim.excitation import Excitation
from jaxquad.sim.integrators import FIXED_STEP_SOLVERS, SOLVERS

Array = jax.Array

RTOL_MIN = 1e-14
"""The smallest relative tolerance: about 50 float64 roundings (eps = 2.2e-16)."""
RTOL_MIN_FLOAT32 = 1e-5
"""The smallest relative tolerance in float32: about 80 float32 roundings (eps = 1.2e-7)."""
DTYPES = ("float64", "float32")
"""[simulation] dtype: the floating type a rollout computes in (jaxquad.core.programs.compile_program)."""
ATOL_MIN = 1e-20
"""The smallest absolute tolerance (positions and rates far below it are rounding noise in float64)."""
MAX_STEPS = 10**8
"""The largest step budget of the adaptive solver."""
MAX_OUTPUTS = 1e12
"""The most output samples a flight can ask for (jaxquad.app.limits refuses far fewer on memory)."""

INTEGRATORS = ("euler", "rk4", "exact")
"""How the sampled-data loop advances the controller's own state over a sample (jaxquad.sim.sampled)."""
SENSOR_KINDS = ("ideal", "mambo")
"""'ideal': the controller measures the exact state at each sample (no noise, bias or delay, no estimator);
'mambo': the Mambo's sensors, their readings one sample late (Sensors.sensorDelay = 1), and its estimator
(jaxquad.model.estimators)."""


@dataclasses.dataclass(frozen=True)
class Simulation:
    """Static settings of a rollout (part of the compiled program: changing one recompiles); each field declares its
    [simulation] key (jaxquad.core.keys), __post_init__ checks them together."""

    duration: float = key(
        30.0, unit="s", doc="End time; the run starts at t = 0. The path is checked and f_min taken over it."
    )
    output_dt: float = key(
        0.01, unit="s", doc="Spacing of the saved samples; metrics are computed on them. Must divide duration."
    )
    solver: str = key(
        "dopri5",
        type="string",
        doc='"dopri5" (adaptive explicit, ode45\'s method), "kvaerno5" | '
        '"kvaerno3" (adaptive implicit), "rk4" (fixed step dt), "ros2" (fixed step, linearly implicit in '
        "stiff_states); the fixed-step solvers project R and the controller's rotations back onto SO(3) "
        "after each step (jaxquad.sim.integrators).",
    )
    rtol: float = key(
        1e-8, doc="Relative tolerance of the adaptive solvers; at least 1e-14 (float64 resolves no less)."
    )
    atol: float = key(1e-10, doc="Absolute tolerance of the adaptive solvers; at least 1e-20.")
    dt: float = key(0.005, unit="s", doc="Step of rk4 and ros2; must divide output_dt.")
    stiff_states: tuple[str, ...] | str = key(
        ("omega", "omega_hat"),
        type='list of strings | "all"',
        doc="ros2: the state leaves (by name, of the plant's or the controller's "
        "state) treated implicitly (their Jacobian columns), the rest "
        'explicitly; "all": the whole Jacobian.',
    )
    jacobian_dt: float = key(
        0.1,
        unit="s",
        doc="ros2: time between Jacobian refreshes, rounded to a whole number (at least one) of output_dt.",
    )
    checkpoint_steps: bool = key(
        True,
        type="boolean",
        doc="Reverse mode through fixed steps: rk4 and ros2 recompute "
        "each evaluation of the field, the sampled loop each sample (jax.checkpoint), instead "
        "of storing their intermediates: less memory and, measured, faster gradients and "
        "compiles (benchmarks/tuning.py).",
    )
    max_steps: int = key(
        1_000_000,
        type="integer",
        doc="Step budget of the adaptive solvers, at most 1e8; a run that needs more is reported as diverged.",
    )
    divergence_bound: float = key(100.0, unit="m", doc="A run whose position error exceeds it is reported as diverged.")
    escape_bound: float = key(
        1e4,
        unit="SI",
        doc="A state entry beyond it (or non-finite) freezes the run there "
        "(jaxquad.sim.loop.escape_guard), reported as diverged (10 km, 10 km/s, 1e4 "
        "rad/s).",
    )
    dtype: str = key(
        "float64",
        type="string",
        doc='"float64" (the accuracy reference: every comparison with the thesis and scipy) | "float32" (sweeps, '
        "CMA-ES populations, the convergence map: position errors and settling times within 1e-4 relative of "
        "float64's on the thesis scenarios, tests/test_float32.py); float32 needs rtol >= 1e-5.",
    )

    def __post_init__(self):
        if self.stiff_states != "all":
            names = (self.stiff_states,) if isinstance(self.stiff_states, str) else self.stiff_states
            if not all(isinstance(n, str) for n in names):
                raise JaxquadError(f"stiff_states must be 'all' or state leaf names, got {self.stiff_states!r}")
            object.__setattr__(self, "stiff_states", tuple(names))  # hashable: part of the compiled program
        if self.solver not in SOLVERS:
            raise JaxquadError(f"unknown solver {self.solver!r}; choose one of {SOLVERS}")
        if self.dtype not in DTYPES:
            raise JaxquadError(f"simulation dtype = {self.dtype!r} is unknown; choose one of {DTYPES}")
        for name in ("duration", "output_dt", "rtol", "atol", "dt", "jacobian_dt", "divergence_bound", "escape_bound"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 < value < math.inf):
                raise JaxquadError(f"simulation {name} must be a positive, finite number, got {value!r}")
        if self.rtol < RTOL_MIN or self.atol < ATOL_MIN:
            raise JaxquadError(
                f"simulation rtol = {self.rtol:g}, atol = {self.atol:g}: below rtol {RTOL_MIN:g} or atol "
                f"{ATOL_MIN:g} float64 cannot meet the tolerance, and the adaptive solver would shrink its "
                f"step until max_steps; raise them"
            )
        if self.dtype == "float32" and self.solver not in FIXED_STEP_SOLVERS and self.rtol < RTOL_MIN_FLOAT32:
            raise JaxquadError(
                f"simulation rtol = {self.rtol:g} with dtype = 'float32': float32 cannot meet a relative tolerance "
                f"below {RTOL_MIN_FLOAT32:g} (eps = 1.2e-7), and {self.solver} would shrink its step until "
                f"max_steps; set rtol >= {RTOL_MIN_FLOAT32:g} (and atol to match), or solver = 'rk4'"
            )
        if not (isinstance(self.max_steps, int) and 1 <= self.max_steps <= MAX_STEPS):
            raise JaxquadError(
                f"simulation max_steps must be an integer from 1 to {MAX_STEPS:.0e}, got {self.max_steps!r}"
            )
        if self.output_dt > self.duration:
            raise JaxquadError(f"output_dt = {self.output_dt} s exceeds the duration {self.duration} s")
        n = self.duration / self.output_dt
        if not n <= MAX_OUTPUTS:
            raise JaxquadError(
                f"duration / output_dt = {n:.3g} output samples, more than {MAX_OUTPUTS:.0e}; raise "
                f"output_dt or shorten the duration"
            )
        if abs(n - round(n)) > 1e-9 * n:
            raise JaxquadError(f"duration {self.duration} s is not a whole number of output_dt = {self.output_dt} s")
        if self.solver in FIXED_STEP_SOLVERS:
            k = self.output_dt / self.dt
            if abs(k - round(k)) > 1e-9 * k or round(k) < 1:
                raise JaxquadError(
                    f"output_dt = {self.output_dt} s is not a whole number of {self.solver} steps dt = {self.dt} s; "
                    f"choose dt = output_dt / n"
                )

    @property
    def steps_per_output(self) -> int:
        """Fixed-step solver steps between consecutive output times."""
        return round(self.output_dt / self.dt)

    @property
    def jacobian_every(self) -> int:
        """ROS2 refreshes its Jacobian at every jacobian_every-th output time."""
        return max(1, round(self.jacobian_dt / self.output_dt))

    @property
    def n_outputs(self) -> int:
        """T, the output samples: duration / output_dt + 1."""
        return round(self.duration / self.output_dt) + 1

    @property
    def ts(self) -> Array:
        """The output times (T,) [s]: 0, output_dt, ..., duration."""
        return jnp.arange(self.n_outputs) * self.output_dt


class LoopParams(eqx.Module):
    """The numbers of one closed loop: any of them may carry a batch axis (gain sweeps, domain randomisation)."""

    gains: Any
    """The controller's gains pytree."""
    plant: QuadrotorModel
    """The simulated vehicle."""
    model: QuadrotorModel
    """The controller's nominal model of the vehicle."""
    reference: Reference
    """The path to track and its f_min."""

    def with_gains(self, gains) -> LoopParams:
        """The same loop with other gains (e.g. under jax.grad).

        Raises:
            JaxquadError: gains of another type than the loop's (a dict, None, the other controller's), or of other
                shapes (jaxquad.sim.arguments.check_gains).
        """
        check_gains(gains, self.gains)
        return dataclasses.replace(self, gains=gains)

    def split(self, n: int) -> tuple[tuple, tuple]:
        """((gains, plant) with one copy per member of a batch of n, (model, reference) shared); LoopParams.join
        undoes it inside the batch function.

        A gradient with respect to shared gains or plant then keeps each member's cotangent apart until the batch
        is done, instead of adding them up across the devices at every solver step (measured on 2 CPU devices, RK4,
        B = 64, 10 s: value_and_grad 0.35 s against 5.4 s). The model and the reference stay shared, because the
        reference state is computed from them once per time step for the whole batch (copied per member, the
        forward pass loses about 20 %); a gradient with respect to them takes the slow path.
        """
        return per_member((self.gains, self.plant), n), (self.model, self.reference)

    @staticmethod
    def join(own: tuple, shared: tuple) -> LoopParams:
        """The inverse of split, for one member."""
        return LoopParams(gains=own[0], plant=own[1], model=shared[0], reference=shared[1])


@dataclasses.dataclass(frozen=True)
class Sampling:
    """Static settings of the sampled-data loop; each field declares its [sampling] key (jaxquad.core.keys),
    __post_init__ checks them together."""

    Ts: float = key(0.005, unit="s", doc="Sample time of sensors, estimator and controller (the Mambo: 5 ms).")
    plant_substeps: int = key(4, type="integer", doc="RK4 plant steps per sample (or give plant_dt).")
    controller_integrator: str = key(
        "euler",
        type="string",
        doc='"euler" (the Simulink model), "rk4", or "exact" '
        "(exp map on SO(3) for R_hat, exponential Rosenbrock-Euler for the "
        "rest).",
    )
    sensors: str = key(
        "ideal",
        type="string",
        doc='"ideal": the exact state each sample; "mambo": the Mambo\'s sensors, one sample late, and its estimator.',
    )
    rotors: bool = key(
        False,
        type="boolean",
        doc="Mix (f, tau) to the four rotors, each limited to [0, max_rotor_thrust] of [vehicle] (the "
        "Mambo: 0.3266 N; jaxquad.model.rotors).",
    )
    noise_scale: float = key(1.0, doc="Factor on the Mambo's sensor noise sigmas (0: noise-free).")

    def __post_init__(self):
        if not (isinstance(self.Ts, int | float) and self.Ts > 0):
            raise JaxquadError(f"sampling Ts must be a positive number of seconds, got {self.Ts!r}")
        if not (isinstance(self.plant_substeps, int) and self.plant_substeps >= 1):
            raise JaxquadError(
                f"plant_substeps = {self.plant_substeps!r}: Ts must be a whole number (>= 1) of plant steps; "
                f"give an integer"
            )
        if self.controller_integrator not in INTEGRATORS:
            raise JaxquadError(
                f"unknown controller_integrator {self.controller_integrator!r}; choose one of {INTEGRATORS}"
            )
        if self.sensors not in SENSOR_KINDS:
            raise JaxquadError(f"unknown sensors {self.sensors!r}; choose one of {SENSOR_KINDS}")
        if not self.noise_scale >= 0:
            raise JaxquadError(f"noise_scale must be >= 0, got {self.noise_scale}")

    def samples_per(self, interval: float, name: str) -> int:
        """interval / Ts as an integer, or a ValueError naming the interval."""
        n = interval / self.Ts
        if abs(n - round(n)) > 1e-9 * max(n, 1.0) or round(n) < 1:
            raise JaxquadError(f"{name} = {interval} s is not a whole number of samples Ts = {self.Ts} s")
        return round(n)


def plant_steps(Ts: float, plant_dt: float) -> int:
    """Ts / plant_dt as an integer number of plant steps, or a ValueError naming both."""
    n = Ts / plant_dt
    if not plant_dt > 0 or abs(n - round(n)) > 1e-9 * max(n, 1.0) or round(n) < 1:
        raise JaxquadError(f"Ts = {Ts} s is not a whole number of plant steps plant_dt = {plant_dt} s")
    return round(n)


class Hardware(eqx.Module):
    """What lies between the plant and the controller: sensors, the estimator's belief of them, and the rotors."""

    sensors: SensorModel
    calibration: SensorModel
    """The sensor constants the estimator assumes (by default the true ones)."""
    rotors: Rotors
    estimator: EstimatorConstants = eqx.field(default_factory=mambo_estimator)
    """The estimator's filter weight and noise covariances ([estimator]; the Mambo's by default)."""
    excitation: Excitation | None = None
    """Multisines added to the commands before the rotors ([excitation], jaxquad.sim.excitation), or None."""


def mambo_hardware(
    sampling: Sampling,
    rotors: Rotors | None = None,
    estimator: EstimatorConstants | None = None,
    excitation: Excitation | None = None,
) -> Hardware:
    """The Mambo's sensors (noise scaled by sampling.noise_scale), the estimator calibrated exactly with its constants
    (default the Mambo's, jaxquad.model.estimators), the vehicle's rotors (default the Mambo's;
    jaxquad.model.vehicle) and an identification experiment's excitation (default none)."""
    sensors = sensor_model(sampling.Ts, noise_scale=sampling.noise_scale)
    return Hardware(
        sensors=sensors,
        calibration=mambo_sensors(sampling.Ts),
        rotors=MAMBO.rotors() if rotors is None else rotors,
        estimator=mambo_estimator() if estimator is None else estimator,
        excitation=excitation,
    )
