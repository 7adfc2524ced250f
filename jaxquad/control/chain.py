"""Appendix A in closed form: the jet (f_d, f_d', f_d'') of the desired thrust direction (4.19) that the feed-forward
omega_d, omega_d' (4.22), (4.30) needs: along the nominal error dynamics (4.5) for state feedback ((A.3)-(A.6)), along
the estimator ODE (5.5) for output feedback ((A.7)-(A.10)), then (A.13)/(A.14), (A.17)-(A.19); with integral action
(xi' and xi'' of jaxquad.control.integral) and scheduled gains (their own time derivatives) for state feedback.

State feedback takes it everywhere but in a formation, whose coupling terms move with the neighbours, output feedback
everywhere but with integral action; there they differentiate their own f_d by nested jvps along the same flows.
The two agree to rounding (tests/test_appendix_a.py, tests/test_output_feedback.py, tests/test_schedule.py), and the
closed form makes the whole closed-loop field about 1.5 to 2 times cheaper (docs/architecture.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.control.integral import integral_rates
from jaxquad.control.saturation import k_inf
from jaxquad.core.jets import flow_derivatives, time_derivatives
from jaxquad.model.dynamics import E3
from jaxquad.model.reference import ReferenceState, unit_vector_jet

Array = jax.Array
Jet = tuple
"""(x, x', x''); a gain's jet may hold None for derivatives that are zero (a constant gain)."""

PD_GAINS = ("k_rho", "k_nu", "k0", "k_int")
"""The gains the virtual control reads (k_int only with integral action)."""


def scaled(g: Jet, x: Jet) -> Jet:
    """The jet of g x by Leibniz' rule, g a gain's jet (scalar) and x a vector's."""
    if g[1] is None:
        return tuple(g[0] * d for d in x)
    return (g[0] * x[0], g[1] * x[0] + g[0] * x[1], g[2] * x[0] + 2.0 * g[1] * x[1] + g[0] * x[2])


def added(a: Jet, b: Jet) -> Jet:
    """The jet of a + b."""
    return tuple(x + y for x, y in zip(a, b, strict=True))


def sigma_jet(w: Jet, kinf: Array) -> Jet:
    """(4.13) with w = k0 e: sigma = k_inf w / B, B = sqrt(k_inf^2 + w^T w), and its first two derivatives along w's
    jet (A.13)/(A.14)."""
    w0, w1, w2 = w
    B = jnp.sqrt(kinf**2 + jnp.dot(w0, w0))
    B1 = jnp.dot(w0, w1) / B
    B2 = (jnp.dot(w1, w1) + jnp.dot(w0, w2) - B1**2) / B
    return (
        kinf * w0 / B,
        kinf * (w1 - w0 * (B1 / B)) / B,
        kinf * (w2 - 2.0 * w1 * (B1 / B) - w0 * (B2 / B) + 2.0 * w0 * (B1 / B) ** 2) / B,
    )


def gain_jets(gains, t: Array | None) -> dict[str, Jet]:
    """{name: jet} of the PD gains at time t: with a schedule their values and first two time derivatives (nested jvps
    of the scalar factors), constant gains with zero derivatives (None)."""
    names = [n for n in PD_GAINS if getattr(gains, n, None) is not None]
    if getattr(gains, "schedule", None) is None:
        return {n: (getattr(gains, n), None, None) for n in names}
    assert t is not None, "scheduled gains are evaluated at a time"
    g, g1, g2 = time_derivatives(lambda s: {n: getattr(gains.at(s), n) for n in names}, t, 2)
    return {n: (g[n], g1[n], g2[n]) for n in names}


def control_jet(saturation, G: dict[str, Jet], kinf, rho: Jet, nu: Jet, xi: Jet | None) -> Jet:
    """(u, u', u''): the virtual control -sigma(k0 (k_rho rho + k_int xi + k_nu nu)) (4.11), or
    -sigma(k0 (k_rho rho + k_int xi)) - sigma(k0 k_nu nu) (4.12), along the jets of rho, nu, xi (None without integral
    action) and of the gains G, (A.13)/(A.14).

    saturation: 'joint', 'separate', or a boolean array (True: separate) choosing between the two.
    """
    position = scaled(G["k_rho"], rho) if xi is None else added(scaled(G["k_rho"], rho), scaled(G["k_int"], xi))
    velocity = scaled(G["k_nu"], nu)

    def joint():
        return sigma_jet(scaled(G["k0"], added(position, velocity)), kinf)

    def separate():
        return added(sigma_jet(scaled(G["k0"], position), kinf), sigma_jet(scaled(G["k0"], velocity), kinf))

    if isinstance(saturation, str):
        s = joint() if saturation == "joint" else separate()
    else:
        s = tuple(jnp.where(saturation, x, y) for x, y in zip(separate(), joint(), strict=True))
    return tuple(-x for x in s)


def error_direction_jet(
    saturation: str, args, ref: ReferenceState, rho_e, nu_e, Q, omega, t=None, integral="none", xi=None, limit=None
):
    """(u, f, (f_d, f_d', f_d'')) of the state-feedback law: the virtual control (4.11)/(4.12), the thrust (4.17)
    and the desired direction's jet along (4.5), with the reference's omega_r', f_r'' and the measured omega in q3'
    (A.6); with integral action xi's jet along it, with scheduled gains theirs at t.

    args: the controller's ControlArgs (gains, nominal model, reference); integral, xi, limit: the controller's
    integral kind, its state (None without) and its anti-windup bound.
    """
    m, e3, zero = args.model.m, E3.astype(rho_e.dtype), jnp.zeros_like(rho_e)
    G = gain_jets(args.gains, t)
    kinf = k_inf(args.gains.kinf_factor, args.reference.f_min, m)
    w_r, w_r_dot, q3 = ref.omega_r, ref.omega_r_dot, Q[:, 2]

    def u_jet(rho, nu, xi_):
        return control_jet(saturation, G, kinf, rho, nu, xi_)

    xi0 = None if xi is None else (xi, zero, zero)
    u = u_jet((rho_e, zero, zero), (nu_e, zero, zero), xi0)[0]
    F = ref.f_r * e3 + m * u
    f = jnp.linalg.norm(F)
    rho_e_dot = -jnp.cross(w_r, rho_e) + nu_e  # (A.3)
    nu_e_dot = -jnp.cross(w_r, nu_e) + (f / m) * q3 - (ref.f_r / m) * e3  # (A.4)
    xi_dot, xi_ddot = (zero, zero) if xi is None else integral_rates(integral, xi, rho_e, rho_e_dot, limit)
    xi1 = None if xi is None else (xi, xi_dot, zero)
    u_dot = u_jet((rho_e, rho_e_dot, zero), (nu_e, nu_e_dot, zero), xi1)[1]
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
    xi2 = None if xi is None else (xi, xi_dot, xi_ddot)
    _, u_dot, u_ddot = u_jet((rho_e, rho_e_dot, rho_e_ddot), (nu_e, nu_e_dot, nu_e_ddot), xi2)
    F_dot, F_ddot = ref.f_r_dot * e3 + m * u_dot, ref.f_r_ddot * e3 + m * u_ddot
    return u, f, unit_vector_jet(F, F_dot, F_ddot)[:3]  # (A.18)/(A.19)


def nested_direction_jet(thrust, direction, state, flow):
    """(u, f, (f_d, f_d', f_d'')) by nested jvps of f_d along flow, where no closed form applies: thrust(state) ->
    (u, F), direction(state) -> f_d = F / ||F||, flow the law's own (4.5) or (5.5) with its extra states."""
    u, F = thrust(state)
    return u, jnp.linalg.norm(F), flow_derivatives(direction, state, flow, 2)


def filter_direction_jet(saturation, actual, args, ref: ReferenceState, s, Q: Array, omega: Array):
    """(u, f, (f_d, f_d', f_d'')) of the output-feedback law without integral action: the virtual control (5.3)/(5.4)
    on the estimates, the thrust and the desired direction's jet along the estimator ODE (5.5), with the measured
    rho_e in z' and the measured omega in q3' (A.8's input, `actual`, a boolean array).

    saturation: a boolean array (True: per term); s: the FilterState at this instant; args: the ControlArgs.
    """
    L1, L2, L3 = args.gains.L
    m, e3, zero = args.model.m, E3.astype(s.rho_e.dtype), jnp.zeros_like(s.rho_e)
    G = gain_jets(args.gains, None)
    kinf = k_inf(args.gains.kinf_factor, args.reference.f_min, m)
    w_r, w_r_dot, rho, nu, z = ref.omega_r, ref.omega_r_dot, s.rho_e_hat, s.nu_e_hat, s.z

    def u_jet(rho_, nu_):
        return control_jet(saturation, G, kinf, rho_, nu_, None)

    u = u_jet((rho, zero, zero), (nu, zero, zero))[0]
    F = ref.f_r * e3 + m * u
    f = jnp.linalg.norm(F)
    a = jnp.where(actual, (f / m) * s.q3 - (ref.f_r / m) * e3, u)
    rho_dot = -jnp.cross(w_r, rho) + nu + L1 * z  # (5.5a)
    nu_dot = -jnp.cross(w_r, nu) + a + L2 * z  # (5.5b)
    z_dot = -jnp.cross(w_r, z) - (L1 + L3) * z + (L1 + L3) * (s.rho_e - rho)  # (5.5c)
    u_dot = u_jet((rho, rho_dot, zero), (nu, nu_dot, zero))[1]
    F_dot = ref.f_r_dot * e3 + m * u_dot
    f_dot = jnp.dot(F, F_dot) / f  # (A.17)
    q3_dot = Q @ jnp.cross(omega, e3) - jnp.cross(w_r, s.q3)
    a_dot = jnp.where(actual, (f_dot / m) * s.q3 + (f / m) * q3_dot - (ref.f_r_dot / m) * e3, u_dot)
    rho_ddot = -jnp.cross(w_r_dot, rho) - jnp.cross(w_r, rho_dot) + nu_dot + L1 * z_dot
    nu_ddot = -jnp.cross(w_r_dot, nu) - jnp.cross(w_r, nu_dot) + a_dot + L2 * z_dot
    u_ddot = u_jet((rho, rho_dot, rho_ddot), (nu, nu_dot, nu_ddot))[2]
    return u, f, unit_vector_jet(F, F_dot, ref.f_r_ddot * e3 + m * u_ddot)[:3]  # (A.18)/(A.19)
