"""The closed loop linearised on its reference by jax.jacfwd: its poles, the loop broken at each plant input with its
margins, and its set-point bandwidth, for the continuous-time loop and for the sampled-data loop of [sampling].

Operating point (operating_point): the reference at time t, (3.9)-(3.15): the plant at rho_r, nu_r = R_r^T rho_r',
R_r, omega_r, and the controller started on it by its init, so that every error of (4.4)-(4.26) or (5.12)-(5.18)
is zero (state feedback's integral xi = 0; output feedback's rho_e_hat = nu_e_hat = z = 0, R_hat = Q = I,
omega_hat = w = 0); rotors that lag at the speeds of the controller's command there. hover_params puts a hover at
the path's point at t = 0 in place of the path, with the scenario's vehicle, gains and f_min (so its k_inf). Time is
frozen at t: on a moving path A is the frozen-time A(t) of the variational equation. Gusts are left out (the mean
wind alone), as in jaxquad.analysis.sample_time.

Coordinates (jaxquad.analysis.tangent), in this order: the plant's rho [m, NED], nu [m/s, body axes], the rotation
vector delta_R of R = R_0 exp(S(delta_R)) [rad, body axes], omega [rad/s], the rotor speeds w [rad/s] where the
motors lag; then the controller's state: the integral xi [m s] of integral action, or the output-feedback estimator's
rho_e_hat, nu_e_hat, z, the rotation vector of R_hat, omega_hat (and xi).

Plant and controller, linearised apart: x' = F(x, u) with u = (f, tau_x, tau_y, tau_z) [N, N m] gives A_p, B_p; the
controller measures the exact y = (rho, nu, R, omega), y = C_p x (C_p = I, or [I 0] with rotor speeds); c' = G(y, c)
and u = K(y, c) give A_k, B_k, C_k, D_k. Broken at input i, the others closed, the plant's u_i is an external e and
the loop returns the controller's u_i: L_i(s) = -u_i / e = -k_i (sI - A_i)^-1 b_i with b_i = [B_p e_i; 0],
k_i = [D_k,i C_p, C_k,i] and A_i = A_cl - b_i k_i, so that 1 + L_i = 0 closes it again (negative feedback).

The sampled loop over sample k = round(t / Ts): the one-sample map (jaxquad.sim.sampled.sample_step) with an additive
disturbance d on the commands, z_k+1 = Phi z_k + Gamma d_k (the plant, and the accelerometer, receive u + d, held over
the sample), and the command u_k = H z_k, the rows of Phi of the held (f, tau) it leaves in the carry. Broken at input
i: L_i(z) = -h_i (zI - A_i)^-1 Gamma_i, A_i = Phi - Gamma_i h_i.

Set point: the path moved by a constant offset (SetPoint; its derivatives, so every feed-forward, unchanged), to the
drone's position: T_j(s) = e_j^T C_r (sI - A)^-1 B_r e_j per inertial axis j; the bandwidth is its -3 dB frequency.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.analysis import lti
from jaxquad.analysis.sample_time import STABILITY_TOL, carry_leaf, reference_carry, reference_point
from jaxquad.analysis.tangent import Chart, field_jacobian, map_jacobian
from jaxquad.core.programs import compile_program
from jaxquad.model.dynamics import PlantState, plant_vector_field
from jaxquad.model.propulsion import speed_command
from jaxquad.model.reference import hover
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.continuous import closed_loop_field
from jaxquad.sim.loop import control_args
from jaxquad.sim.sampled import sample_step
from jaxquad.sim.settings import Hardware, LoopParams, Sampling

Array = jax.Array

CHANNELS = ("f", "tau_x", "tau_y", "tau_z")
"""The plant inputs at which the loop is broken, in the order of u."""
AXES = ("x", "y", "z")
"""The inertial (NED) axes of the set-point transfer."""
NEUTRAL = 1e-9
"""The continuous loop is stable when every pole has Re s <= NEUTRAL max |s|: neutral modes (an integral entry that
no error drives) count as stable."""
BODE_PER_DECADE = 40
"""Points per decade of the frequency responses kept for the Bode plot."""


class SetPoint(eqx.Module):
    """A path moved by a constant offset [m, NED]: its derivatives, and so the reference's attitude, rate and thrust,
    stay those of the path."""

    path: Any
    offset: Array

    def position(self, t: Array) -> Array:
        return self.path.position(t) + self.offset


def _with_path(params: LoopParams, path) -> LoopParams:
    return dataclasses.replace(params, reference=dataclasses.replace(params.reference, path=path))


def hover_params(params: LoopParams) -> LoopParams:
    """params with a hover at the path's point at t = 0 in place of the path (vehicle, gains, f_min kept)."""
    return _with_path(params, hover(params.reference.path.position(jnp.zeros((), params.reference.f_min.dtype))))


def operating_point(controller, params: LoopParams, t: Array) -> tuple[PlantState, Any]:
    """(x, c) on the reference at t (the module docstring)."""
    x = reference_point(params, t)
    args = control_args(params)
    y = exact_measurement(t, x)
    c = controller.init(args, y)
    p = params.plant.propulsion
    if p is not None and p.lag:
        f, tau, _ = controller(args, y, c)
        x = dataclasses.replace(x, w=speed_command(p, f, tau))
    return x, c


def _measured(x: PlantState) -> PlantState:
    """What the controller measures of the plant state (the rotor speeds left out)."""
    return PlantState(rho=x.rho, nu=x.nu, R=x.R, omega=x.omega)


def _commands(f: Array, tau: Array) -> Array:
    return jnp.concatenate([f[None], tau])


def _continuous(controller, params: LoopParams, t: Array) -> dict[str, Array]:
    """The Jacobians of the continuous loop at operating_point(t) (continuous_models' program)."""
    args = control_args(params)
    x0, c0 = operating_point(controller, params, t)
    y_chart, c_chart = Chart(_measured(x0)), Chart(c0)
    nx, nc, ny = Chart(x0).size, c_chart.size, y_chart.size
    f0, tau0, _ = controller(args, exact_measurement(t, x0), c0)
    plant = field_jacobian(lambda x, u: plant_vector_field(params.plant, x, u[0], u[1:], t), x0, _commands(f0, tau0))
    C_p = map_jacobian(lambda x, _: _measured(x), x0, jnp.zeros((0,), t.dtype))
    rate = lambda c, dy: controller(args, exact_measurement(t, y_chart.perturb(dy)), c)[2]  # noqa: E731
    controller_rate = field_jacobian(rate, c0, jnp.zeros(ny, t.dtype))

    def command(v):
        f, tau, _ = controller(args, exact_measurement(t, y_chart.perturb(v[nc:])), c_chart.perturb(v[:nc]))
        return _commands(f, tau)

    controller_output = jax.jacfwd(command)(jnp.zeros(nc + ny, t.dtype))

    def closed(z, offset):
        return closed_loop_field(controller, _with_path(params, SetPoint(params.reference.path, offset)))(t, z)

    z0, no_offset = (x0, c0), jnp.zeros(3, t.dtype)
    loop = field_jacobian(closed, z0, no_offset)
    reference_rate = jax.jvp(lambda s: operating_point(controller, params, s), (t,), (jnp.ones_like(t),))[1]
    residual = jax.jvp(Chart(z0).coordinates, (z0, z0), (closed(z0, no_offset), reference_rate))[1]
    n = nx + nc
    return {
        "A_p": plant[:, :nx],
        "B_p": plant[:, nx:],
        "C_p": C_p,
        "A_k": controller_rate[:, :nc],
        "B_k": controller_rate[:, nc:],
        "C_k": controller_output[:, :nc],
        "D_k": controller_output[:, nc:],
        "A": loop[:, :n],
        "B_r": loop[:, n:],
        "residual": residual,
        "rho": x0.rho,
    }


def _names(chart: Chart, bare: str) -> list[tuple[str, int]]:
    return [(name or bare, size) for name, size in zip(chart.names, chart.sizes, strict=True)]


@dataclasses.dataclass(frozen=True)
class ContinuousModel:
    """The continuous loop linearised at one operating point (NumPy, float64; the module docstring)."""

    t: float
    """The frozen time [s]."""
    rho: np.ndarray
    """The reference position there [m, NED]."""
    A_p: np.ndarray
    B_p: np.ndarray
    C_p: np.ndarray
    A_k: np.ndarray
    B_k: np.ndarray
    C_k: np.ndarray
    D_k: np.ndarray
    A: np.ndarray
    """The closed loop's Jacobian, from the closed-loop field directly (equal to A_cl of the parts)."""
    B_r: np.ndarray
    """d (state') / d (set-point offset), (n, 3)."""
    states: list[tuple[str, int]]
    """(name, coordinates) of each state, plant then controller."""
    residual: float
    """The largest entry of the loop's rate minus the reference's at the point, in the coordinates: zero where the
    reference is a solution of the closed loop, not where the plant differs from the controller's model."""

    @property
    def A_cl(self) -> np.ndarray:
        """The closed loop assembled from plant and controller: [[A_p + B_p D_k C_p, B_p C_k], [B_k C_p, A_k]]."""
        top = np.hstack([self.A_p + self.B_p @ self.D_k @ self.C_p, self.B_p @ self.C_k])
        return np.vstack([top, np.hstack([self.B_k @ self.C_p, self.A_k])])

    def loop_at_input(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_i, b_i, c_i) of L_i(s) = c_i (sI - A_i)^-1 b_i, the loop broken at input i (CHANNELS)."""
        b = np.concatenate([self.B_p[:, i], np.zeros(self.A_k.shape[0])])
        k = np.concatenate([self.D_k[i] @ self.C_p, self.C_k[i]])
        return self.A_cl - np.outer(b, k), b, -k

    @property
    def C_r(self) -> np.ndarray:
        """The position rows (3, n) of the state."""
        return np.eye(self.A.shape[0])[:3]


def continuous_models(controller, params: LoopParams, times, timing: dict | None = None) -> list[ContinuousModel]:
    """The continuous loop linearised at each time of `times` [s] on params' path (one compiled program for all;
    timing, if given, gets compile_s and run_s added)."""
    dtype = params.reference.f_min.dtype
    ts = [jnp.asarray(t, dtype) for t in times]
    compiled = compile_program(_continuous, (controller, params, ts[0]))
    x0, c0 = eqx.filter_eval_shape(operating_point, controller, params, ts[0])
    states = _names(Chart(x0), "x") + _names(Chart(c0), "xi")  # state feedback's state is its integral xi
    t0 = time.perf_counter()
    out = []
    for t in ts:
        m = {k: np.asarray(v, np.float64) for k, v in compiled.run((controller, params, t)).items()}
        residual = float(np.max(np.abs(m.pop("residual")), initial=0.0))
        out.append(ContinuousModel(t=float(t), states=states, residual=residual, **m))
    _add_timing(timing, compiled.timing.compile_s, time.perf_counter() - t0)
    return out


class _Disturbed(eqx.Module):
    """A controller whose commands get an additive disturbance d = (d_f, d_tau): the plant receives u + d."""

    controller: Any
    d: Array

    def __call__(self, args, y, c):
        f, tau, dc = self.controller(args, y, c)
        return f + self.d[0], tau + self.d[1:], dc

    def project(self, c):
        return self.controller.project(c)


def _sampled(controller, sampling: Sampling, params: LoopParams, hardware: Hardware, k: Array) -> Array:
    """[Phi, Gamma] of sample k (sampled_model's program)."""
    Ts = jnp.asarray(sampling.Ts, params.reference.f_min.dtype)
    x0, c0 = operating_point(controller, params, k * Ts)
    carry = reference_carry(controller, sampling, params, hardware, Ts, x0, c0)

    def step(cy, d):
        return sample_step(_Disturbed(controller, d), sampling, params, hardware, Ts)(cy, k)

    return map_jacobian(step, carry, jnp.zeros(4, Ts.dtype), carry_leaf)


@dataclasses.dataclass(frozen=True)
class SampledModel:
    """The sampled-data loop linearised over one sample at one operating point (the module docstring)."""

    t: float
    """The sample's time k Ts [s]."""
    Ts: float
    Phi: np.ndarray
    """The one-sample map's Jacobian: its eigenvalues are the discrete poles."""
    Gamma: np.ndarray
    """d (carry_k+1) / d (disturbance on the commands), (n, 4)."""
    H: np.ndarray
    """The commands u_k = H z_k, (4, n)."""
    states: list[tuple[str, int]]

    def loop_at_input(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_i, b_i, c_i) of L_i(z) = c_i (zI - A_i)^-1 b_i, the loop broken at input i."""
        return self.Phi - np.outer(self.Gamma[:, i], self.H[i]), self.Gamma[:, i], -self.H[i]


def sampled_model(
    controller, sampling: Sampling, params: LoopParams, hardware: Hardware, t: float, timing: dict | None = None
) -> SampledModel:
    """The sampled loop linearised over the sample nearest t (timing as continuous_models')."""
    k = jnp.asarray(round(t / sampling.Ts), jnp.int32)
    compiled = compile_program(_sampled, (controller, sampling, params, hardware, k))
    t0 = time.perf_counter()
    J = np.asarray(compiled(), np.float64)
    _add_timing(timing, compiled.timing.compile_s, time.perf_counter() - t0)
    Ts = jnp.asarray(sampling.Ts, params.reference.f_min.dtype)
    x0, c0 = eqx.filter_eval_shape(operating_point, controller, params, k * Ts)
    chart = Chart(
        eqx.filter_eval_shape(reference_carry, controller, sampling, params, hardware, Ts, x0, c0), carry_leaf
    )
    n = chart.size
    Phi = J[:, :n]
    H = Phi[np.concatenate([chart.rows("f"), chart.rows("tau")])]
    return SampledModel(
        t=int(k) * sampling.Ts, Ts=sampling.Ts, Phi=Phi, Gamma=J[:, n:], H=H, states=_names(chart, "carry")
    )


def _add_timing(timing: dict | None, compile_s: float, run_s: float) -> None:
    if timing is not None:
        timing["compile_s"] = timing.get("compile_s", 0.0) + compile_s
        timing["run_s"] = timing.get("run_s", 0.0) + run_s


def _bode(loops, grid: np.ndarray, point, margins: dict) -> dict:
    """The loops' responses on BODE_PER_DECADE points a decade over the grid's span: magnitude [dB] and phase [deg]
    per channel, unwrapped and shifted by whole turns to lie in (-360, 0] at the critical gain crossover (at the
    lowest frequency where there is none), where the phase margin is then phase + 180."""
    w = np.logspace(np.log10(grid[0]), np.log10(grid[-1]), int(BODE_PER_DECADE * np.log10(grid[-1] / grid[0])) + 1)
    out: dict = {"frequency": w.tolist()}
    for name, (A, b, c) in zip(CHANNELS, loops, strict=True):
        H = lti.transfer(A, b, c, point(w))
        phase = np.degrees(np.unwrap(np.angle(H)))
        anchor = margins[name]["gain_crossover"] or w[0]
        phase -= 360.0 * np.ceil(np.interp(np.log(anchor), np.log(w), phase) / 360.0)
        out[name] = {"magnitude_db": (20.0 * np.log10(np.abs(H))).tolist(), "phase_deg": phase.tolist()}
    return out


def _margins(loops, grid: np.ndarray, point) -> dict:
    def loop(A, b, c):
        return lambda w: lti.transfer(A, b, c, point(w))

    return {name: lti.margins(loop(*abc), grid) for name, abc in zip(CHANNELS, loops, strict=True)}


def continuous_report(model: ContinuousModel) -> dict:
    """The continuous loop's JSON section: its states, poles (slowest first, each with the states it lives in),
    stability, margins per input channel, set-point bandwidth and dc gain per axis, and the loops' Bode data."""
    eigs, where = lti.participation(model.A, model.states)
    loops = [model.loop_at_input(i) for i in range(len(CHANNELS))]
    grid = lti.frequency_grid(np.concatenate([eigs, *(np.linalg.eigvals(A) for A, _, _ in loops)]))
    s = lambda w: 1j * w  # noqa: E731
    set_point = [lambda w, j=j: lti.transfer(model.A, model.B_r[:, j], model.C_r[j], s(w)) for j in range(3)]
    scale = float(np.max(np.abs(eigs)))
    margins = _margins(loops, grid, s)
    return {
        "states": [{"name": n, "size": k} for n, k in model.states],
        "poles": lti.modes(eigs, states=where),
        "max_real_part": float(np.max(eigs.real)),
        "stable": bool(np.max(eigs.real) <= NEUTRAL * scale),
        "reference_residual": model.residual,
        "margins": margins,
        "bandwidth": {a: lti.bandwidth(T, grid) for a, T in zip(AXES, set_point, strict=True)},
        "set_point_dc_gain": {a: float(np.abs(T(grid[:1]))[0]) for a, T in zip(AXES, set_point, strict=True)},
        "frequency_range": [float(grid[0]), float(grid[-1])],
        "bode": _bode(loops, grid, s, margins),
    }


def sampled_report(model: SampledModel, integrator: str, sensors: str) -> dict:
    """The sampled loop's JSON section: Ts, its settings, the discrete poles z with their equivalent s = log(z) / Ts,
    the spectral radius and stability (jaxquad.analysis.sample_time), margins per input channel on the unit circle
    up to the Nyquist frequency, and the loops' Bode data."""
    eigs, where = lti.participation(model.Phi, model.states)
    loops = [model.loop_at_input(i) for i in range(len(CHANNELS))]
    grid = lti.frequency_grid(np.concatenate([eigs, *(np.linalg.eigvals(A) for A, _, _ in loops)]), model.Ts)
    z = lambda w: np.exp(1j * w * model.Ts)  # noqa: E731
    radius = float(np.max(np.abs(eigs)))
    margins = _margins(loops, grid, z)
    return {
        "t": model.t,
        "Ts": model.Ts,
        "controller_integrator": integrator,
        "sensors": sensors,
        "states": [{"name": n, "size": k} for n, k in model.states],
        "poles": lti.modes(eigs, model.Ts, where),
        "spectral_radius": radius,
        "stable": radius <= 1.0 + STABILITY_TOL,
        "margins": margins,
        "frequency_range": [float(grid[0]), float(grid[-1])],
        "bode": _bode(loops, grid, z, margins),
    }
