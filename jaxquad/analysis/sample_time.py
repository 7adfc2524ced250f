"""How large may Ts be? The sampled-data loop linearised over one sample, on the reference, for a grid of Ts.

The one-sample map carry_k -> carry_{k+1} (jaxquad.sim.sampled.sample_step) is differentiated by jax.jacfwd at the
reference state at t = 0, with the controller and estimator started on it, noise off, in the local coordinates of
jaxquad.analysis.tangent (rotations perturbed as R exp(S(delta))), so SO(3) adds no spurious directions. The loop is
stable at Ts when every eigenvalue of that Jacobian lies in the closed unit disc (to STABILITY_TOL): the Mambo's
estimator has modes at exactly 1 (dead-reckoned x, y and yaw, and the covariance of its position filter, which no
measurement updates). One compiled program per (integrator, sensors) serves the whole grid (vmap over Ts).
`stability` analyses one loop; the study over integrators and sensors is jaxquad.studies.sample_time.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.analysis.tangent import floating, map_jacobian
from jaxquad.core.programs import compile_program
from jaxquad.model.dynamics import PlantState
from jaxquad.model.estimators import MamboEstimator
from jaxquad.model.reference import reference_state
from jaxquad.sim.rollout import on_mean_wind
from jaxquad.sim.sampled import initial_carry, sample_step
from jaxquad.sim.settings import Hardware, LoopParams, Sampling, mambo_hardware

Array = jax.Array

GRID = np.unique(np.concatenate([np.logspace(-6, -2, 25), [5e-3]]))
"""Ts from 1e-6 to 1e-2 s, six points a decade, and the Mambo's 5 ms."""
STABILITY_TOL = 1e-7
"""A loop is stable if its largest eigenvalue modulus is at most 1 + STABILITY_TOL."""


def reference_point(params: LoopParams, t=0.0) -> PlantState:
    """The plant state on the reference at time t (default t = 0)."""
    ref = reference_state(params.reference.path, params.model, jnp.asarray(t, params.reference.f_min.dtype))
    return PlantState(rho=ref.rho_r, nu=ref.R_r.T @ ref.rho_r_dot, R=ref.R_r, omega=ref.omega_r)


def carry_leaf(path, leaf) -> bool:
    """The carry's leaves that get local coordinates (jaxquad.analysis.tangent): the floating ones but the Kalman
    covariances (a gain schedule that no state feeds); the integer sample counter and the key are held."""
    return floating(path, leaf) and not getattr(path[-1], "name", "").endswith("_P")


def reference_carry(
    controller, sampling: Sampling, params: LoopParams, hardware: Hardware, Ts: Array, x0=None, c0=None
):
    """The sampled loop's carry on the reference: initial_carry at x0 (default: reference_point at t = 0) with the
    controller state c0 (default: its init there), the Mambo estimator's Kalman gains at their steady state rather
    than at P0."""
    carry = initial_carry(
        controller, sampling, params, hardware, reference_point(params) if x0 is None else x0, jax.random.key(0), c0
    )
    if sampling.sensors == "mambo":
        estimator = MamboEstimator(calibration=hardware.calibration, Ts=Ts, constants=hardware.estimator)
        carry = eqx.tree_at(lambda c: c.estimator, carry, estimator.settled(carry.estimator))
    return carry


def _jacobians(controller, sampling: Sampling, params: LoopParams, hardware: Hardware, Ts_grid: Array) -> Array:
    """one_sample_jacobians' program (compiled once per controller, settings and grid length; params are its
    inputs)."""

    def at(Ts):
        carry = reference_carry(controller, sampling, params, hardware, Ts)
        step = sample_step(controller, sampling, params, hardware, Ts)
        return map_jacobian(lambda c, _: step(c, 0), carry, jnp.zeros((0,), Ts.dtype), carry_leaf)

    return jax.vmap(at)(Ts_grid)


def one_sample_jacobians(
    controller, sampling: Sampling, params: LoopParams, hardware: Hardware, Ts_grid, timing: dict | None = None
) -> np.ndarray:
    """(len(Ts_grid), n, n): the one-sample Jacobian at the reference for each Ts (noise off, and the gusts: the loop
    on its mean wind). timing, if given, gets the seconds spent compiling (compile_s) and running (run_s) added to
    it."""
    args = (
        controller,
        sampling,
        on_mean_wind(params),
        hardware,
        jnp.asarray(Ts_grid, dtype=params.reference.f_min.dtype),
    )
    compiled = compile_program(_jacobians, args)  # kept in memory: the refined grid reuses it
    t0 = time.perf_counter()
    out = np.asarray(compiled())
    if timing is not None:
        timing["compile_s"] = timing.get("compile_s", 0.0) + compiled.timing.compile_s
        timing["run_s"] = timing.get("run_s", 0.0) + time.perf_counter() - t0
    return out


def spectral_radii(jacobians: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Largest eigenvalue modulus of each Jacobian, and its eigenvalues sorted by modulus (largest first)."""
    eigs = [np.linalg.eigvals(J) for J in jacobians]
    eigs = [e[np.argsort(-np.abs(e))] for e in eigs]
    return np.array([np.abs(e[0]) for e in eigs]), eigs


def largest_stable(grid: np.ndarray, radii: np.ndarray) -> float | None:
    """The largest Ts of the grid at which the loop is stable (None if it is stable at none)."""
    stable = np.flatnonzero(radii <= 1.0 + STABILITY_TOL)
    return float(grid[stable[-1]]) if stable.size else None


def stability(
    controller, params: LoopParams, sampling: Sampling, *, grid=GRID, refine: bool = True, timing: dict | None = None
) -> dict:
    """The loop of `sampling` (its controller_integrator and sensors, noise off) over the grid: the spectral radius,
    whether each Ts is stable, the largest stable grid Ts and, with `refine`, the stability bound located between it
    and the next grid point (a second grid of the same length, so the compiled program is reused). timing, if given,
    gets the seconds spent compiling and running added to it."""
    grid = np.asarray(grid, dtype=np.float64)
    sampling = dataclasses.replace(sampling, noise_scale=0.0)
    hardware = mambo_hardware(sampling)
    radii, eigs = spectral_radii(one_sample_jacobians(controller, sampling, params, hardware, grid, timing))
    ts_max = largest_stable(grid, radii)
    row = {
        "controller_integrator": sampling.controller_integrator,
        "sensors": sampling.sensors,
        "max_stable_Ts": ts_max,
        "stable": (radii <= 1.0 + STABILITY_TOL).tolist(),
        "spectral_radius": radii.tolist(),
        "dominant_eigenvalues": [_eig_summary(e, Ts) for e, Ts in zip(eigs, grid, strict=True)],
    }
    if refine and ts_max is not None and ts_max < grid[-1]:
        fine = np.linspace(ts_max, grid[np.searchsorted(grid, ts_max) + 1], len(grid))
        fine_radii, fine_eigs = spectral_radii(
            one_sample_jacobians(controller, sampling, params, hardware, fine, timing)
        )
        k = np.flatnonzero(fine_radii > 1.0 + STABILITY_TOL)[0]
        row["stability_bound_Ts"] = [float(fine[k - 1]), float(fine[k])]
        row["at_bound"] = _eig_summary(fine_eigs[k], fine[k])
    return row


def _eig_summary(eigs: np.ndarray, Ts: float) -> dict:
    """The dominant eigenvalue mu of the one-sample map and the continuous-time rate log(mu) / Ts it stands for."""
    mu = complex(eigs[0])
    s = np.log(mu) / Ts if mu != 0 else complex(-np.inf)
    return {"Ts": float(Ts), "modulus": abs(mu), "mu": [mu.real, mu.imag], "log_mu_over_Ts": [s.real, s.imag]}
