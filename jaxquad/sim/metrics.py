"""Tracking metrics: the error measure (4.3), the time-averaged position error, the 2 % settling time, overshoot,
SO(3) drift, and the control effort: RMS and peak thrust and torques, the rotor thrusts and the time at their
limits."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.base import TrackingErrors
from jaxquad.core.so3 import orthonormality_defect, rotation_angle
from jaxquad.model.rotors import Rotors

Array = jax.Array


class Series(eqx.Module):
    """Time series of one rollout at its output times (Rollout.series), each (T,) but for the vectors tau (T, 3),
    position_offset (T, 3) and rotor_thrust (T, 4); a formation's carry a drone axis after the time axis."""

    position_error: Array
    """||rho - rho_r|| [m]."""
    error_measure: Array
    """(4.3): ||rho_e|| + ||nu_e|| + ||log R_e|| + ||omega_e||."""
    rho_e_norm: Array
    """||rho_e|| (4.4) [m]."""
    nu_e_norm: Array
    """||nu_e|| (4.4) [m/s]."""
    angle_R_e: Array
    """||log R_e|| [rad] (the rotation angle, MATLAB's norm(logm(R_e)))."""
    omega_e_norm: Array
    """||omega_e|| [rad/s]."""
    f: Array
    """Thrust [N]."""
    tau_norm: Array
    """||tau|| [N m]."""
    rotation_defect: Array
    """||R^T R - I||_F of the simulated attitude."""
    tau: Array
    """The commanded torque (tau_x, tau_y, tau_z) in body axes [N m]."""
    position_offset: Array
    """rho - rho_r in the inertial frame (NED) [m]."""
    rotor_thrust: Array
    """The rotor thrusts T = M^-1 [f; tau] that the command asks of the vehicle's four rotors [N] (before any
    limit)."""
    at_rotor_limit: Array
    """1 where a commanded rotor thrust lies outside [0, max_rotor_thrust], else 0."""


def series_at(err: TrackingErrors, R: Array, position_offset: Array, rotors: Rotors) -> Series:
    """The Series entries at one instant, from the controller's errors, the simulated attitude R, rho - rho_r and
    the vehicle's rotors (jaxquad.model.rotors)."""
    T = rotors.mixer_inverse @ jnp.concatenate([err.f[None], err.tau])
    rho_e_norm = jnp.linalg.norm(err.rho_e)
    nu_e_norm = jnp.linalg.norm(err.nu_e)
    angle = rotation_angle(err.R_e)
    omega_e_norm = jnp.linalg.norm(err.omega_e)
    return Series(
        position_error=rho_e_norm,  # ||R_r^T (rho_r - rho)|| = ||rho_r - rho||
        error_measure=rho_e_norm + nu_e_norm + angle + omega_e_norm,
        rho_e_norm=rho_e_norm,
        nu_e_norm=nu_e_norm,
        angle_R_e=angle,
        omega_e_norm=omega_e_norm,
        f=err.f,
        tau_norm=jnp.linalg.norm(err.tau),
        rotation_defect=orthonormality_defect(R),
        tau=err.tau,
        position_offset=position_offset,
        rotor_thrust=T,
        at_rotor_limit=jnp.any((T < 0.0) | (T > rotors.max_thrust)).astype(T.dtype),
    )


def time_average(ts: Array, x: Array) -> Array:
    """(1/(t_N - t_0)) integral of x over the samples ts, by the trapezoidal rule."""
    return jnp.trapezoid(x, ts) / (ts[-1] - ts[0])


def settling_time(ts: Array, err: Array, fraction: float = 0.02, scale: Array | None = None) -> tuple[Array, Array]:
    """(the last time err exceeds fraction * scale (default err(t0)), linearly interpolated between samples; settled).

    If err still exceeds the threshold at the last sample, the run has not settled and the time returned is t_N.
    """
    thr = fraction * (err[0] if scale is None else scale)
    above = err > thr
    n = err.shape[0]
    i = n - 1 - jnp.argmax(above[::-1])
    settled = ~above[-1]
    j = jnp.minimum(i + 1, n - 1)
    drop = err[i] - err[j]
    frac = jnp.where(drop > 0, (err[i] - thr) / jnp.where(drop > 0, drop, 1.0), 0.0)
    t = jnp.where(settled, ts[i] + frac * (ts[j] - ts[i]), ts[-1])
    return t, settled


class Metrics(eqx.Module):
    """Summary of one rollout, each field a scalar (Rollout.metrics)."""

    mean_position_error: Array
    """Time average of ||rho - rho_r|| over the run [m]."""
    settling_time: Array
    """Last time ||rho - rho_r|| exceeds 2 % of its t0 value [s] (the duration if it never settles)."""
    settled: Array
    """Whether the position error ends below that 2 % band."""
    final_position_error: Array
    """||rho - rho_r|| at the end [m]."""
    max_position_error: Array
    """Largest ||rho - rho_r|| [m]."""
    xy_drift: Array
    """The horizontal error ||(rho - rho_r)_xy|| at the end [m]: where the loop flies an estimate whose x, y drift
    (the Mambo's position filter has no measurement), the drift it has left the drone with."""
    mean_error_measure: Array
    """Time average of (4.3)."""
    max_rotation_defect: Array
    """Largest ||R^T R - I||_F over the run."""
    diverged: Array
    """The solver failed, a state became non-finite, or the position error left the divergence bound."""
    overshoot: Array
    """How far the drone passes the reference along its start's offset e0 = rho(0) - rho_r(0), as a fraction of
    ||e0||: max over t of max(0, -e(t) . e0) / ||e0||^2 with e = rho - rho_r (a step response's overshoot; 0 for a
    start on the path) [-]."""
    rms_thrust: Array
    """sqrt of the time average of f^2 [N]."""
    peak_thrust: Array
    """Largest f [N]."""
    rms_torque: Array
    """(3,): sqrt of the time average of tau_i^2 per body axis [N m]."""
    peak_torque: Array
    """(3,): largest |tau_i| per body axis [N m]."""
    peak_rotor_thrust: Array
    """Largest commanded rotor thrust [N] (against the vehicle's max_rotor_thrust)."""
    time_at_rotor_limits: Array
    """Time during which a commanded rotor thrust lies outside [0, max_rotor_thrust] [s] (trapezoidal on the output
    samples)."""


def overshoot(s: Series) -> Array:
    """Metrics.overshoot from the series' position_offset (T, 3)."""
    e0 = s.position_offset[0]
    scale = jnp.dot(e0, e0)
    passed = jnp.max(jnp.maximum(-(s.position_offset @ e0), 0.0))
    return jnp.where(scale > 0.0, passed / jnp.where(scale > 0.0, scale, 1.0), 0.0)


def summarize(ts: Array, s: Series, solver_failed: Array, divergence_bound: float) -> Metrics:
    """Metrics of one rollout from its series."""
    finite = jnp.all(jnp.isfinite(s.error_measure)) & jnp.all(jnp.isfinite(s.rotation_defect))
    t_settle, settled = settling_time(ts, s.position_error)
    max_err = jnp.max(s.position_error)
    diverged = solver_failed | ~finite | ~(max_err <= divergence_bound)
    settled = settled & ~diverged  # a diverged run is never settled (its frozen error may sit inside the band)
    return Metrics(
        mean_position_error=time_average(ts, s.position_error),
        settling_time=jnp.where(settled, t_settle, ts[-1]),
        settled=settled,
        final_position_error=s.position_error[-1],
        max_position_error=max_err,
        xy_drift=jnp.linalg.norm(s.position_offset[-1, :2]),
        mean_error_measure=time_average(ts, s.error_measure),
        max_rotation_defect=jnp.max(s.rotation_defect),
        diverged=diverged,
        overshoot=overshoot(s),
        rms_thrust=jnp.sqrt(time_average(ts, s.f**2)),
        peak_thrust=jnp.max(s.f),
        rms_torque=jnp.sqrt(jax.vmap(lambda x: time_average(ts, x**2), 1)(s.tau)),
        peak_torque=jnp.max(jnp.abs(s.tau), axis=0),
        peak_rotor_thrust=jnp.max(s.rotor_thrust),
        time_at_rotor_limits=jnp.trapezoid(s.at_rotor_limit, ts),
    )


def pooled(m: Metrics) -> Metrics:
    """A formation's drone metrics (a trailing drone axis) pooled into one member's: the means of the time-averaged
    and final errors (the x-y drifts among them), the RMS efforts and the overshoots, the largest of the largest
    errors, defects, settling times, peak efforts and times at the rotor limits; settled if every drone is, diverged
    if any is. The per-axis torques keep their axis last (the drone axis before it)."""
    mean, top = lambda a: jnp.mean(a, axis=-1), lambda a: jnp.max(a, axis=-1)  # noqa: E731
    return Metrics(
        overshoot=mean(m.overshoot),
        rms_thrust=mean(m.rms_thrust),
        peak_thrust=top(m.peak_thrust),
        rms_torque=jnp.mean(m.rms_torque, axis=-2),
        peak_torque=jnp.max(m.peak_torque, axis=-2),
        peak_rotor_thrust=top(m.peak_rotor_thrust),
        time_at_rotor_limits=top(m.time_at_rotor_limits),
        mean_position_error=mean(m.mean_position_error),
        settling_time=top(m.settling_time),
        settled=jnp.all(m.settled, axis=-1),
        final_position_error=mean(m.final_position_error),
        max_position_error=top(m.max_position_error),
        xy_drift=mean(m.xy_drift),
        mean_error_measure=mean(m.mean_error_measure),
        max_rotation_defect=top(m.max_rotation_defect),
        diverged=jnp.any(m.diverged, axis=-1),
    )


class FormationMetrics(eqx.Module):
    """A formation's own measures over one rollout, over every pair of drones i < j (whatever the communication
    graph, so that graphs compare, "none" included)."""

    formation_error: Array
    """Series (T,): the mean over pairs of ||(rho_i - rho_j) - (rho_r,i - rho_r,j)|| [m]."""
    mean_formation_error: Array
    """Its time average [m]."""
    final_formation_error: Array
    """Its last value [m]."""
    formation_settling_time: Array
    """The last time the formation error exceeds 2 % of its largest value [s] (the duration if it never settles): a
    formation that starts in shape has no error at t0 to measure against."""
    formation_settled: Array
    """Whether the formation error ends below that band."""
    min_distance: Array
    """The least distance between two drones over the flight [m] (a collision indicator)."""
    min_distance_time: Array
    """When it occurs [s]."""


def formation_metrics(ts: Array, rho: Array, rho_r: Array) -> FormationMetrics:
    """FormationMetrics from the drones' positions rho and references rho_r, each (T, N, 3)."""
    i, j = np.triu_indices(rho.shape[1], 1)
    relative = (rho[:, i] - rho[:, j]) - (rho_r[:, i] - rho_r[:, j])
    error = jnp.mean(jnp.linalg.norm(relative, axis=-1), axis=1)
    distance = jnp.min(jnp.linalg.norm(rho[:, i] - rho[:, j], axis=-1), axis=1)
    t_settle, settled = settling_time(ts, error, scale=jnp.max(error))
    k = jnp.argmin(distance)
    return FormationMetrics(
        formation_error=error,
        mean_formation_error=time_average(ts, error),
        final_formation_error=error[-1],
        formation_settling_time=t_settle,
        formation_settled=settled,
        min_distance=distance[k],
        min_distance_time=ts[k],
    )


def over_survivors(values, diverged, stat=np.mean) -> float | None:
    """stat (host-side) of per-member values over the members that did not diverge; None if every member did."""
    v = np.asarray(values, dtype=np.float64)[~np.asarray(diverged, dtype=bool)]
    return float(stat(v)) if v.size else None
