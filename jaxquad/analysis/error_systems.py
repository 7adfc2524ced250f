"""The reduced altitude error system of Sec. 5.2: (4.6) driven by the output-feedback law (5.3) and its observer (5.5).

rho_e' = -S(omega_r) rho_e + nu_e, nu_e' = -S(omega_r) nu_e + u, with u = -sigma(k_rho rho_e_hat + k_nu nu_e_hat):
the translational loop alone, as if the attitude loop were perfect (R_r^T R (f/m) e3 - (f_r/m) e3 = u). On it, (B.1)
is exactly the time derivative of (5.9).
"""

from __future__ import annotations

from typing import cast

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.analysis.lyapunov import v_5_9, vdot_b1
from jaxquad.control.base import ControlArgs
from jaxquad.control.output_feedback import FilterState, OutputFeedback, OutputFeedbackGains
from jaxquad.control.saturation import k_inf
from jaxquad.model.dynamics import E3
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
    """(t, s) -> s' of (4.6) with (5.3) and (5.5), the last two by the controller's own code (virtual_control and
    translational_filter of the output-feedback controller with the joint saturation and nuhat_input 'u', the law
    (B.1) is derived for); omega_r(t) and f_r(t) of the reference path."""
    controller = OutputFeedback()  # built here, not at import: its constants are JAX arrays
    args = ControlArgs(gains=gains, model=model, reference=reference)

    def field(t, s: AltitudeErrorState, _=None) -> AltitudeErrorState:
        ref = reference_state(reference.path, model, t)
        u = controller.virtual_control(args, s.rho_e_hat, s.nu_e_hat)
        filtered = FilterState(
            rho_e_hat=s.rho_e_hat,
            nu_e_hat=s.nu_e_hat,
            z=s.z,
            rho_e=s.rho_e,
            q3=cast(Array, E3.astype(u.dtype)),
            omega_r=ref.omega_r,
            f_r=ref.f_r,
            f_r_dot=ref.f_r_dot,
        )
        rho_e_hat_dot, nu_e_hat_dot, z_dot = controller.translational_filter(args, filtered, ref.omega_r)
        return AltitudeErrorState(
            rho_e=-jnp.cross(ref.omega_r, s.rho_e) + s.nu_e,
            nu_e=-jnp.cross(ref.omega_r, s.nu_e) + u,
            rho_e_hat=rho_e_hat_dot,
            nu_e_hat=nu_e_hat_dot,
            z=z_dot,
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
def simulate_altitude_error(
    gains, model, reference, s0: AltitudeErrorState, ts: Array, rtol=1e-8, atol=1e-10
) -> AltitudeErrorRun:
    """The reduced system from s0, saved at ts (dopri5: the reduced system is not stiff)."""
    field = altitude_error_field(gains, model, reference)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Dopri5(),
        t0=ts[0],
        t1=ts[-1],
        dt0=None,
        y0=s0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=100_000,
    )
    kinf = k_inf(gains.kinf_factor, reference.f_min, model.m)

    def at(t, s):
        V, dV = jax.jvp(lambda s_: lyapunov_5_9(gains, model, reference, s_), (s,), (field(t, s),))
        return V, dV, vdot_b1(gains, kinf, s.rho_e, s.nu_e, s.rho_e_hat, s.nu_e_hat, s.z)

    V, dV, B1 = jax.vmap(at)(ts, sol.ys)
    rho_n = jnp.linalg.norm(sol.ys.rho_e, axis=-1)
    return AltitudeErrorRun(
        ts=ts,
        states=sol.ys,
        V=V,
        dV=dV,
        B1=B1,
        mean_rho_e_norm=time_average(ts, rho_n),
        mean_nu_e_norm=time_average(ts, jnp.linalg.norm(sol.ys.nu_e, axis=-1)),
        settling_time=settling_time(ts, rho_n)[0],
    )
