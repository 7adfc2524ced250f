"""Continuous-time closed-loop rollouts: the jit boundary. Plant and controller stay separate functions.

Solvers: "dopri5", the adaptive explicit Dormand-Prince pair of MATLAB's ode45; "kvaerno5" and "kvaerno3", adaptive
L-stable ESDIRK methods for stiff loops (the output-feedback gains are stiff: docs/model.md section 9.7), all diffrax with
a PID step-size controller on rtol and atol; and at a fixed step in a lax.scan, "rk4", the classical Runge-Kutta
method, and "ros2", the L-stable Rosenbrock-W method of jaxquad.rosenbrock.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from .controllers.base import Measurement
from .dynamics import PlantState, plant_vector_field
from .metrics import Metrics, Series, series_at, summarize
from .parallel import per_member, sharded_vmap
from .params import QuadrotorModel
from .reference import Reference
from .rosenbrock import ros2_stepper
from .so3 import newton_schulz

Array = jax.Array

def _implicit(method):
    """An ESDIRK method whose stage equations are solved by a chord iteration (one Jacobian per stage) at the step
    tolerances; diffrax's default VeryChord (one Jacobian per step) rejects most steps of the output-feedback loop."""
    return lambda rtol, atol: method(root_finder=optx.Chord(rtol=rtol, atol=atol))


ADAPTIVE_SOLVERS = {
    "dopri5": lambda rtol, atol: diffrax.Dopri5(),
    "kvaerno5": _implicit(diffrax.Kvaerno5),
    "kvaerno3": _implicit(diffrax.Kvaerno3),
}
FIXED_STEP_SOLVERS = ("rk4", "ros2")
SOLVERS = (*ADAPTIVE_SOLVERS, *FIXED_STEP_SOLVERS)


@dataclasses.dataclass(frozen=True)
class Simulation:
    """Static settings of a rollout (part of the compiled program: changing one recompiles)."""

    duration: float = 30.0
    """End time [s]; the run starts at t = 0."""
    output_dt: float = 0.01
    """Spacing of the saved samples [s]; metrics are computed on them."""
    solver: str = "dopri5"
    """'dopri5' (adaptive explicit), 'kvaerno5' or 'kvaerno3' (adaptive implicit, for stiff loops), or at the fixed step
    dt, with R and the controller's rotations projected back onto SO(3) after each step: 'rk4' (explicit) or 'ros2'
    (linearly implicit in stiff_states, for stiff loops: jaxquad.rosenbrock)."""
    rtol: float = 1e-8
    """Relative tolerance of the adaptive solver."""
    atol: float = 1e-10
    """Absolute tolerance of the adaptive solver."""
    dt: float = 0.005
    """Step of the fixed-step solver [s]; must divide output_dt."""
    stiff_states: tuple[str, ...] | str = ("omega", "omega_hat")
    """ROS2: the state leaves (by name, in the plant's or the controller's state) whose Jacobian columns it computes
    and treats implicitly; the rest it treats explicitly. 'all' for the whole Jacobian."""
    jacobian_dt: float = 0.1
    """Time between ROS2's Jacobian refreshes [s], rounded to a whole number (at least one) of output_dt."""
    checkpoint_steps: bool = True
    """RK4 under reverse mode: recompute each step's stages from its start (jax.checkpoint) instead of storing them;
    less memory and, measured, faster value_and_grad (benchmarks/tuning.py)."""
    max_steps: int = 1_000_000
    """Step budget of the adaptive solver; a run that needs more is reported as diverged."""
    divergence_bound: float = 100.0
    """A run whose position error exceeds this [m] is reported as diverged."""
    escape_bound: float = 1e4
    """A state entry beyond this magnitude (or non-finite) freezes the run where it is (unless_escaped), reported as
    diverged (SI units: 10 km, 10 km/s, 1e4 rad/s)."""

    def __post_init__(self):
        if self.stiff_states != "all":
            names = (self.stiff_states,) if isinstance(self.stiff_states, str) else self.stiff_states
            if not all(isinstance(n, str) for n in names):
                raise ValueError(f"stiff_states must be 'all' or state leaf names, got {self.stiff_states!r}")
            object.__setattr__(self, "stiff_states", tuple(names))  # hashable: part of the compiled program
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; choose one of {SOLVERS}")
        for name in ("duration", "output_dt", "rtol", "atol", "dt", "jacobian_dt", "divergence_bound", "escape_bound"):
            if not getattr(self, name) > 0:
                raise ValueError(f"simulation {name} must be positive, got {getattr(self, name)}")
        if self.output_dt > self.duration:
            raise ValueError(f"output_dt = {self.output_dt} s exceeds the duration {self.duration} s")
        n = self.duration / self.output_dt
        if abs(n - round(n)) > 1e-9 * n:
            raise ValueError(f"duration {self.duration} s is not a whole number of output_dt = {self.output_dt} s")
        if self.solver in FIXED_STEP_SOLVERS:
            k = self.output_dt / self.dt
            if abs(k - round(k)) > 1e-9 * k or round(k) < 1:
                raise ValueError(
                    f"output_dt = {self.output_dt} s is not a whole number of {self.solver} steps dt = {self.dt} s; "
                    f"choose dt = output_dt / n"
                )

    @property
    def jacobian_every(self) -> int:
        """ROS2 refreshes its Jacobian at every jacobian_every-th output time."""
        return max(1, round(self.jacobian_dt / self.output_dt))

    @property
    def n_outputs(self) -> int:
        return round(self.duration / self.output_dt) + 1

    @property
    def ts(self) -> Array:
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
        """The same loop with other gains (e.g. under jax.grad)."""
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


class Rollout(eqx.Module):
    """Result of one rollout (leading batch axis on every leaf for a batch)."""

    ts: Array
    """Sample times (T,) [s]."""
    series: Series
    metrics: Metrics
    diagnostics: dict
    """The controller's diagnostic series at ts, each (T,) (Lyapunov functions and their rates for output feedback)."""
    x: PlantState | None
    """Plant states at ts (leading axis T), if kept."""
    controller_state: Any
    """Controller states at ts, if kept."""
    rho_r: Array | None
    """Reference positions at ts (T, 3) [m], if kept."""
    num_steps: Array
    """Solver steps taken (samples, for the sampled-data loop)."""
    measured: Measurement | None = None
    """Sampled-data loop: what the controller measured at the last sample before each of ts, if kept."""
    rotor_saturation: Array | None = None
    """Sampled-data loop with rotors: the fraction of samples at which a rotor command was out of its range."""


def measure(t: Array, x: PlantState) -> Measurement:
    """The ideal continuous-time sensor: the controller measures the plant state exactly."""
    return Measurement(t=t, rho=x.rho, nu=x.nu, R=x.R, omega=x.omega)


def closed_loop_field(controller, params: LoopParams):
    """The closed-loop vector field (t, (x, c)) -> (x', c') of plant (3.24) and controller."""

    def field(t, state, args=None):
        x, c = state
        f, tau, dc = controller(params.gains, params.model, params.reference, measure(t, x), c)
        return plant_vector_field(params.plant, x, f, tau), dc

    return field


def escaped(state, bound: float) -> Array:
    """Whether any entry of the state pytree is non-finite or larger than bound in magnitude."""
    return ~jnp.all(jnp.stack([jnp.all(jnp.abs(leaf) <= bound) for leaf in jax.tree.leaves(state)]))


def unless_escaped(fn, anchor, bound: float, otherwise):
    """y -> fn(y), or otherwise(y) where y has escaped (escaped(y, bound)). There fn is evaluated at `anchor` (a valid
    state) and discarded, never at the escaped state, so no NaN of the unused branch reaches a gradient (the
    double-where). fn(y) and otherwise(y) share one pytree structure."""

    def guarded(y):
        out = escaped(y, bound)
        value = fn(jax.tree.map(lambda a, b: jnp.where(out, b, a), y, anchor))
        return jax.tree.map(lambda v, w: jnp.where(out, w, v), value, otherwise(y))

    return guarded


def project_plant(x: PlantState) -> PlantState:
    """The plant state with one Newton-Schulz step of R towards SO(3)."""
    return PlantState(rho=x.rho, nu=x.nu, R=newton_schulz(x.R), omega=x.omega)


def project_attitude(controller):
    """(x, c) -> (x, c) with one Newton-Schulz step R <- R (3 I - R^T R) / 2 towards the polar factor of the plant's R,
    and the controller's own projection of its state (keeps every rotation on SO(3) under a fixed-step solver)."""

    def project(state):
        x, c = state
        return project_plant(x), controller.project(c)

    return project


def _axpy(a, x, y):
    """y + a x for pytrees x, y."""
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(field, t: Array, y, dt):
    """One classical RK4 step of y' = field(t, y) from t over dt (pytree y)."""
    # Stage i evaluates at t + c_i dt, y + c_i dt k_{i-1}, and the step adds dt sum_i b_i k_i. Each stage uses only
    # the one before, so a scan over the stages keeps one copy of the vector field in the program.
    dtype = jnp.asarray(t).dtype
    c = jnp.array([0.0, 0.5, 0.5, 1.0], dtype)
    b = jnp.array([1.0, 2.0, 2.0, 1.0], dtype) / 6.0

    def stage(carry, cb):
        k_prev, acc = carry
        ci, bi = cb
        k = field(t + ci * dt, _axpy(ci * dt, k_prev, y))
        return (k, _axpy(bi, k, acc)), None

    zeros = jax.tree.map(jnp.zeros_like, y)
    (_, incr), _ = jax.lax.scan(stage, (zeros, zeros), (c, b))
    return _axpy(dt, incr, y)


def _fixed_steps(prepare, step, y0, ts: Array, substeps: int, dt: float, project, checkpoint: bool, prepare_every: int = 1):
    """States at ts from y0 = y(ts[0]) and the steps taken: `substeps` steps y <- project(step(t, y, aux)) of dt between
    consecutive output times, aux = prepare(t_out, y) at every `prepare_every`-th output time; with `checkpoint`,
    reverse mode recomputes each step instead of storing its stages."""

    def one(y, t, aux):
        return project(step(t, y, aux))

    if checkpoint:
        one = jax.checkpoint(one)

    def between_outputs(carry, it):
        y, aux = carry
        i, t_out = it
        aux = jax.lax.cond(i % prepare_every == 0, lambda: prepare(t_out, y), lambda: aux)
        y = jax.lax.fori_loop(0, substeps, lambda j, yj: one(yj, t_out + j * dt, aux), y)
        return (y, aux), y

    aux0 = prepare(ts[0], y0)
    _, ys = jax.lax.scan(between_outputs, (y0, aux0), (jnp.arange(ts.shape[0] - 1), ts[:-1]))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), y0, ys), jnp.asarray(substeps * (ts.shape[0] - 1))


def _fixed_step_method(solver: str, field, y0, dt: float, stiff):
    """(prepare, step) of a fixed-step solver: prepare(t, y) once per output interval (ROS2's Jacobian; nothing for
    RK4), step(t, y, prepared) one step."""
    if solver == "ros2":
        return ros2_stepper(field, y0, dt, stiff)
    return (lambda t, y: ()), (lambda t, y, _: rk4_step(field, t, y, dt))


def _solve(field, y0, sim: Simulation, project):
    """(states at sim.ts, solver failed, steps)."""
    ts = sim.ts.astype(jax.tree.leaves(y0)[0].dtype)
    if sim.solver in FIXED_STEP_SOLVERS:
        prepare, step = _fixed_step_method(sim.solver, field, y0, sim.dt, sim.stiff_states)
        ys, steps = _fixed_steps(prepare, step, y0, ts, round(sim.output_dt / sim.dt), sim.dt, project, sim.checkpoint_steps,
                                 sim.jacobian_every)
        return ys, jnp.asarray(False), steps
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        ADAPTIVE_SOLVERS[sim.solver](sim.rtol, sim.atol),
        t0=ts[0],
        t1=ts[-1],
        dt0=None,
        y0=y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=sim.rtol, atol=sim.atol),
        max_steps=sim.max_steps,
        throw=False,
    )
    return sol.ys, sol.result != diffrax.RESULTS.successful, sol.stats["num_steps"]


def rollout(
    controller, sim: Simulation, params: LoopParams, x0: PlantState, c0: Any = None, keep_states: bool = True,
    diagnostics: bool = True,
) -> Rollout:  # fmt: skip
    """One closed-loop run from x0 (and controller state c0, by default controller.init) over [0, sim.duration].

    Pure and traceable (jit, vmap and grad it at the edge). With `diagnostics`, the controller's diagnostics are
    sampled at the output times, and each entry named V_* gets its total time derivative along the simulated loop by
    jax.jvp, as dV_*. A run whose state escapes sim.escape_bound is frozen there (unless_escaped) and flagged diverged.
    """
    params.reference.check_covers(sim.duration)
    t0 = jnp.zeros((), x0.rho.dtype)
    if c0 is None:
        c0 = controller.init(params.gains, params.model, params.reference, measure(t0, x0))
    field = closed_loop_field(controller, params)
    y0 = (x0, c0)
    # A state that escapes sim.escape_bound freezes there (its field is zero, it is not projected): the run stays
    # finite, its adaptive solver finishes instead of shrinking its step to the budget, its gradients stay finite.
    def guarded_field(t, y, args=None):
        at_rest = lambda z: jax.tree.map(jnp.zeros_like, z)  # noqa: E731
        return unless_escaped(lambda z: field(t, z), y0, sim.escape_bound, at_rest)(y)

    project = unless_escaped(project_attitude(controller), y0, sim.escape_bound, lambda y: y)
    (xs, cs), failed, steps = _solve(guarded_field, y0, sim, project)
    failed = failed | jnp.any(jax.vmap(lambda y: escaped(y, sim.escape_bound))((xs, cs)))
    ts = sim.ts.astype(x0.rho.dtype)

    def controller_diagnostics(t, x, c):
        return controller.diagnostics(params.gains, params.model, params.reference, measure(t, x), c)

    def at(t, x, c):
        err = controller.errors(params.gains, params.model, params.reference, measure(t, x), c)
        if not diagnostics:
            return series_at(err, x.R), {}, params.reference.path.position(t)
        diag, rates = jax.jvp(controller_diagnostics, (t, x, c), (jnp.ones_like(t), *field(t, (x, c))))
        diag |= {"d" + k: v for k, v in rates.items() if k.startswith("V_")}
        return series_at(err, x.R), diag, params.reference.path.position(t)

    series, diag, rho_r = jax.vmap(at)(ts, xs, cs)
    metrics = summarize(ts, series, failed, sim.divergence_bound)
    if not keep_states:
        xs, cs, rho_r = None, None, None
    elif not any(leaf.size for leaf in jax.tree.leaves(cs)):
        cs = None  # a controller without state (state feedback)
    return Rollout(
        ts=ts, series=series, metrics=metrics, diagnostics=diag, x=xs, controller_state=cs, rho_r=rho_r, num_steps=steps,
    )  # fmt: skip


@eqx.filter_jit
def simulate(controller, sim: Simulation, params: LoopParams, x0: PlantState, c0: Any = None) -> Rollout:
    """One rollout, jit-compiled (the compiled program is reused for equal shapes and settings)."""
    return rollout(controller, sim, params, x0, c0)


@eqx.filter_jit
def simulate_batch(
    controller, sim: Simulation, params: LoopParams, x0: PlantState, params_batched: bool = False,
    keep_states: bool = False, c0: Any = None,
) -> Rollout:  # fmt: skip
    """A batch of rollouts: x0 (and c0, if given) carry a leading batch axis, and params too if params_batched.

    The batch is split over all local devices (jaxquad.parallel) and vmapped within each. Shared gains and plant are
    given to every member as its own copy (LoopParams.split), so that a gradient with respect to them takes the fast
    path.
    """
    c_axis = None if c0 is None else 0
    if params_batched:
        fn = lambda p, x, c: rollout(controller, sim, p, x, c, keep_states=keep_states)  # noqa: E731
        return sharded_vmap(fn, (params, x0, c0), (0, 0, c_axis))
    fn = lambda own, shared, x, c: rollout(controller, sim, LoopParams.join(own, shared), x, c, keep_states=keep_states)  # noqa: E731
    return sharded_vmap(fn, (*params.split(x0.rho.shape[0]), x0, c0), (0, None, 0, c_axis))
