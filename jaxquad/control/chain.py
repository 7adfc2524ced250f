"""Appendix A in closed form: the jet (f_d, f_d', f_d'') of the desired thrust direction (4.19) that the feed-forward
omega_d, omega_d' (4.22), (4.30) needs, for the PD laws: along the nominal error dynamics (4.5) for state feedback
((A.3)-(A.6)), along the estimator ODE (5.5) for output feedback ((A.7)-(A.10)), then (A.13)/(A.14), (A.17)-(A.19).

The controllers take it where it applies (no integral action, no formation coupling, constant gains); elsewhere they
differentiate their own f_d by nested jvps along the same flows. The two agree to rounding (tests/test_appendix_a.py,
tests/test_output_feedback.py), and the closed form makes the whole closed-loop field about 1.3 to 1.6 times cheaper
(docs/architecture.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.control.saturation import k_inf
from jaxquad.model.dynamics import E3
from jaxquad.model.reference import ReferenceState, unit_vector_jet

Array = jax.Array


def sigma_jet(e: Array, e_dot: Array, e_ddot: Array, k0: Array, kinf: Array) -> tuple[Array, Array, Array]:
    """(4.13) sigma = k0 k_inf e / B, B = sqrt(k_inf^2 + k0^2 e^T e), and its first two derivatives along e's jet
    (A.13)/(A.14)."""
    B = jnp.sqrt(kinf**2 + k0**2 * jnp.dot(e, e))
    B_dot = k0**2 * jnp.dot(e, e_dot) / B
    B_ddot = (k0**2 * (jnp.dot(e_dot, e_dot) + jnp.dot(e, e_ddot)) - B_dot**2) / B
    k = k0 * kinf
    return (
        k * e / B,
        k * (e_dot - e * (B_dot / B)) / B,
        k * (e_ddot - 2.0 * e_dot * (B_dot / B) - e * (B_ddot / B) + 2.0 * e * (B_dot / B) ** 2) / B,
    )


def control_jet(saturation, args, rho_jet: tuple, nu_jet: tuple) -> tuple[Array, Array, Array]:
    """(u, u', u''): the virtual control -sigma(k_rho rho + k_nu nu) (4.11), or -sigma(k_rho rho) - sigma(k_nu nu)
    (4.12), along the jets (rho, rho', rho'') and (nu, nu', nu''), (A.13)/(A.14).

    saturation: 'joint', 'separate', or a boolean array (True: separate) choosing between the two.
    """
    gains = args.gains
    kinf = k_inf(gains.kinf_factor, args.reference.f_min, args.model.m)
    position = [gains.k_rho * d for d in rho_jet]
    velocity = [gains.k_nu * d for d in nu_jet]

    def joint():
        return sigma_jet(*(p + v for p, v in zip(position, velocity, strict=True)), gains.k0, kinf)

    def separate():
        a, b = sigma_jet(*position, gains.k0, kinf), sigma_jet(*velocity, gains.k0, kinf)
        return tuple(x + y for x, y in zip(a, b, strict=True))

    if isinstance(saturation, str):
        s = joint() if saturation == "joint" else separate()
    else:
        s = tuple(jnp.where(saturation, x, y) for x, y in zip(separate(), joint(), strict=True))
    return tuple(-x for x in s)


def error_direction_jet(saturation: str, args, ref: ReferenceState, rho_e: Array, nu_e: Array, Q: Array, omega):
    """(u, f, (f_d, f_d', f_d'')) of the state-feedback law: the virtual control (4.11)/(4.12), the thrust (4.17)
    and the desired direction's jet along (4.5), with the reference's omega_r', f_r'' and the measured omega in q3'
    (A.6). args: the controller's ControlArgs (gains, nominal model, reference)."""
    m, e3, zero = args.model.m, E3.astype(rho_e.dtype), jnp.zeros_like(rho_e)
    w_r, w_r_dot, q3 = ref.omega_r, ref.omega_r_dot, Q[:, 2]
    u = control_jet(saturation, args, (rho_e, zero, zero), (nu_e, zero, zero))[0]
    F = ref.f_r * e3 + m * u
    f = jnp.linalg.norm(F)
    rho_e_dot = -jnp.cross(w_r, rho_e) + nu_e  # (A.3)
    nu_e_dot = -jnp.cross(w_r, nu_e) + (f / m) * q3 - (ref.f_r / m) * e3  # (A.4)
    u_dot = control_jet(saturation, args, (rho_e, rho_e_dot, zero), (nu_e, nu_e_dot, zero))[1]
    f_dot = jnp.dot(F, ref.f_r_dot * e3 + m * u_dot) / f  # (A.17)
    q3_dot = Q @ jnp.cross(omega, e3) - jnp.cross(w_r, q3)
    rho_e_ddot = -jnp.cross(w_r_dot, rho_e) - jnp.cross(w_r, rho_e_dot) + nu_e_dot  # (A.5)
    nu_e_ddot = (  # (A.6)
        -jnp.cross(w_r_dot, nu_e)
        - jnp.cross(w_r, nu_e_dot)
        + (f_dot / m) * q3
        + (f / m) * q3_dot
        - (ref.f_r_dot / m) * e3
    )
    _, u_dot, u_ddot = control_jet(saturation, args, (rho_e, rho_e_dot, rho_e_ddot), (nu_e, nu_e_dot, nu_e_ddot))
    F_dot, F_ddot = ref.f_r_dot * e3 + m * u_dot, ref.f_r_ddot * e3 + m * u_ddot
    return u, f, unit_vector_jet(F, F_dot, F_ddot)[:3]  # (A.18)/(A.19)


def filter_direction_jet(saturation, actual, args, ref: ReferenceState, s, Q: Array, omega: Array):
    """(u, f, (f_d, f_d', f_d'')) of the output-feedback law: the virtual control (5.3)/(5.4) on the estimates, the
    thrust and the desired direction's jet along the estimator ODE (5.5), with the measured rho_e in z' and the
    measured omega in q3' (A.8's input, `actual`, a boolean array).

    saturation: a boolean array (True: per term); s: the FilterState at this instant; args: the ControlArgs.
    """
    L1, L2, L3 = args.gains.L
    m, e3, zero = args.model.m, E3.astype(s.rho_e.dtype), jnp.zeros_like(s.rho_e)
    w_r, w_r_dot, rho, nu, z = ref.omega_r, ref.omega_r_dot, s.rho_e_hat, s.nu_e_hat, s.z
    u = control_jet(saturation, args, (rho, zero, zero), (nu, zero, zero))[0]
    F = ref.f_r * e3 + m * u
    f = jnp.linalg.norm(F)
    a = jnp.where(actual, (f / m) * s.q3 - (ref.f_r / m) * e3, u)
    rho_dot = -jnp.cross(w_r, rho) + nu + L1 * z  # (5.5a)
    nu_dot = -jnp.cross(w_r, nu) + a + L2 * z  # (5.5b)
    z_dot = -jnp.cross(w_r, z) - (L1 + L3) * z + (L1 + L3) * (s.rho_e - rho)  # (5.5c)
    u_dot = control_jet(saturation, args, (rho, rho_dot, zero), (nu, nu_dot, zero))[1]
    F_dot = ref.f_r_dot * e3 + m * u_dot
    f_dot = jnp.dot(F, F_dot) / f  # (A.17)
    q3_dot = Q @ jnp.cross(omega, e3) - jnp.cross(w_r, s.q3)
    a_dot = jnp.where(actual, (f_dot / m) * s.q3 + (f / m) * q3_dot - (ref.f_r_dot / m) * e3, u_dot)
    rho_ddot = -jnp.cross(w_r_dot, rho) - jnp.cross(w_r, rho_dot) + nu_dot + L1 * z_dot
    nu_ddot = -jnp.cross(w_r_dot, nu) - jnp.cross(w_r, nu_dot) + a_dot + L2 * z_dot
    u_ddot = control_jet(saturation, args, (rho, rho_dot, rho_ddot), (nu, nu_dot, nu_ddot))[2]
    return u, f, unit_vector_jet(F, F_dot, ref.f_r_ddot * e3 + m * u_ddot)[:3]  # (A.18)/(A.19)
