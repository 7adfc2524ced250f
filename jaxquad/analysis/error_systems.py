"""The reduced altitude error system of Sec. 5.2: (4.6) driven by the output-feedback law (5.3) and its observer (5.5).

rho_e' = -S(omega_r) rho_e + nu_e, nu_e' = -S(omega_r) nu_e + u, with u = -sigma(k_rho rho_e_hat + k_nu nu_e_hat):
the translational loop alone, as if the attitude loop were perfect (R_r^T R (f/m) e3 - (f_r/m) e3 = u). On it, (B.1)
is exactly the time derivative of (5.9).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.analysis.lyapunov import v_5_9, vdot_b1
from jaxquad.control.output_feedback import OutputFeedbackGains
from jaxquad.control.saturation import k_inf, sigma
from jaxquad.model.params import QuadrotorModel
from jaxquad.model.reference import Reference, reference_state
from jaxquad.sim.metrics import settling_time, time_average

Array = jax.Array


class AltitudeErrorState(eqx.Module):
    """The 15 states of the reduced system: the true errors (4.4) and the estimator (5.5)."""

    rho_e: Array
    nu_e: Array
    rho_e_hat: Array
    nu_e_hat: Array
    z: Array


def altitude_error_field(gains: OutputFeedbackGains, model: QuadrotorModel, reference: Reference):
    """(t, s) -> s' of (4.6) with (5.3) and (5.5); omega_r(t) of the reference path."""
    kinf = k_inf(gains.kinf_factor, reference.f_min, model.m)
    L1, L2, L3 = gains.L

    def field(t, s: AltitudeErrorState, args=None) -> AltitudeErrorState:
        w_r = reference_state(reference.path, model, t).omega_r
        u = -sigma(gains.k_rho * s.rho_e_hat + gains.k_nu * s.nu_e_hat, gains.k0, kinf)
        return AltitudeErrorState(
            rho_e=-jnp.cross(w_r, s.rho_e) + s.nu_e,
            nu_e=-jnp.cross(w_r, s.nu_e) + u,
            rho_e_hat=-jnp.cross(w_r, s.rho_e_hat) + s.nu_e_hat + L1 * s.z,
            nu_e_hat=-jnp.cross(w_r, s.nu_e_hat) + u + L2 * s.z,
            z=-jnp.cross(w_r, s.z) - (L1 + L3) * s.z + (L1 + L3) * (s.rho_e - s.rho_e_hat),
        )

    return field


def lyapunov_5_9(gains, model, reference, s: AltitudeErrorState) -> Array:
    """(5.9) on the reduced system."""
    kinf = k_inf(gains.kinf_factor, reference.f_min, model.m)
    return v_5_9(gains, kinf, s.rho_e, s.nu_e, s.rho_e_hat, s.nu_e_hat, s.z)


class AltitudeErrorRun(eqx.Module):
    ts: Array
    states: AltitudeErrorState
    V: Array
    """(5.9) at ts."""
    dV: Array
    """d/dt (5.9) along the flow, by jax.jvp."""
    B1: Array
    """(B.1) at ts."""
    mean_rho_e_norm: Array
    mean_nu_e_norm: Array
    settling_time: Array
    """Last time ||rho_e|| exceeds 2 % of its t = 0 value [s]."""


@eqx.filter_jit
def simulate_altitude_error(gains, model, reference, s0: AltitudeErrorState, ts: Array, rtol=1e-8, atol=1e-10) -> AltitudeErrorRun:
    """The reduced system from s0, saved at ts (dopri5: the reduced system is not stiff)."""
    field = altitude_error_field(gains, model, reference)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), diffrax.Dopri5(), t0=ts[0], t1=ts[-1], dt0=None, y0=s0, saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol), max_steps=100_000,
    )  # fmt: skip
    kinf = k_inf(gains.kinf_factor, reference.f_min, model.m)

    def at(t, s):
        V, dV = jax.jvp(lambda s_: lyapunov_5_9(gains, model, reference, s_), (s,), (field(t, s),))
        return V, dV, vdot_b1(gains, kinf, s.rho_e, s.nu_e, s.rho_e_hat, s.nu_e_hat, s.z)

    V, dV, B1 = jax.vmap(at)(ts, sol.ys)
    rho_n = jnp.linalg.norm(sol.ys.rho_e, axis=-1)
    return AltitudeErrorRun(
        ts=ts, states=sol.ys, V=V, dV=dV, B1=B1, mean_rho_e_norm=time_average(ts, rho_n),
        mean_nu_e_norm=time_average(ts, jnp.linalg.norm(sol.ys.nu_e, axis=-1)), settling_time=settling_time(ts, rho_n)[0],
    )  # fmt: skip
