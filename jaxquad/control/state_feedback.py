"""The state-feedback tracking controller of Section 4: thrust (4.17), desired attitude (4.19)-(4.22), torque (4.29),
optionally with integral action on the position error (jaxquad.control.integral).

The feed-forward omega_d, omega_d' needs f_d' and f_d'' (Appendix A, (A.3)-(A.19)): total time derivatives of the
controller's own f_d along its own nominal model (3.24) evaluated at what it measures. They are taken in closed form
(jaxquad.control.chain), with integral action and scheduled gains too; in a formation, whose coupling terms move with
the neighbours, by jax.jvp. omega_d, omega_d' follow from them by (4.22) and (4.30).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.base import ControlArgs, Controller, TrackingErrors, attitude_restoring_term, checked_gains
from jaxquad.control.chain import error_direction_jet, nested_direction_jet
from jaxquad.control.coupling import Coupling, coupling_flow, coupling_terms
from jaxquad.control.integral import (
    DEFAULT_INTEGRAL_LIMIT,
    check_integral,
    integral_rate,
    integral_start,
    integral_term,
)
from jaxquad.control.saturation import DEFAULT_KINF_FACTOR, SATURATIONS, k_inf, pd_terms, virtual_control
from jaxquad.control.schedule import GainSchedule
from jaxquad.core.errors import JaxquadError
from jaxquad.core.jets import flow_derivatives
from jaxquad.model.dynamics import E3
from jaxquad.model.params import QuadrotorModel, mambo
from jaxquad.model.reference import ReferenceState, minimal_rotation, minimal_rotation_rates, reference_state
from jaxquad.model.sensors import Measurement

Array = jax.Array


class StateFeedbackGains(eqx.Module):
    """Gains of the state-feedback controller, SI units; diagonal matrices as 3-vectors."""

    k_rho: Array
    """Position gain of the PD virtual control [1/s^2]."""
    k_nu: Array
    """Velocity gain of the PD virtual control [1/s]."""
    k0: Array
    """Slope of the saturation sigma at zero (4.13) [-]."""
    kinf_factor: Array
    """k_inf = kinf_factor f_min / m (4.14)/(4.15) [-]; 0.9 saturated at once, 0.45 per term."""
    k: Array
    """(k1, k2, k3): weights of the attitude potential (4.29) [-]."""
    K_omega: Array
    """diag(K_omega), rate gain of (4.29), (3,) [N m s]."""
    K_R: Array
    """diag(K_R), attitude gain of (4.29), (3,) [N m]."""
    k_int: Array | None = None
    """Integral gain of the PID virtual control [1/s^3]; None without integral action."""
    k_c: Array | None = None
    """Formation coupling on the neighbours' position errors [1/s^2] (jaxquad.control.coupling); None alone."""
    k_cv: Array | None = None
    """Formation coupling on the neighbours' velocity errors [1/s]; None alone."""
    schedule: GainSchedule | None = None
    """Factors on some of the gains along the flight (jaxquad.control.schedule); None: constant gains."""

    def at(self, t: Array) -> StateFeedbackGains:
        """The gains at time t: each scheduled gain times its factor (the gains themselves without a schedule)."""
        if self.schedule is None:
            return self
        factors = self.schedule.factors(t)
        scaled: dict[str, Any] = {n: getattr(self, n) * f for n, f in factors.items()}
        return dataclasses.replace(self, schedule=None, **scaled)


def state_feedback_gains(
    k_rho, k_nu, k0, kinf_factor, k, K_omega, K_R, k_int=None, k_c=None, k_cv=None
) -> StateFeedbackGains:
    """Checked StateFeedbackGains from numbers (k_int None: no integral gain; k_c, k_cv None: no formation).

    Raises:
        JaxquadError: a gain that is not positive and finite, a wrong shape, or kinf_factor outside (0, 1).
    """
    shapes = {"k_rho": (), "k_nu": (), "k0": (), "kinf_factor": (), "k": (3,), "K_omega": (3,), "K_R": (3,)}
    values = dict(k_rho=k_rho, k_nu=k_nu, k0=k0, kinf_factor=kinf_factor, k=k, K_omega=K_omega, K_R=K_R)
    for name, value in (("k_int", k_int), ("k_c", k_c), ("k_cv", k_cv)):
        if value is not None:
            shapes[name], values[name] = (), value
    if (k_c is None) != (k_cv is None):
        raise JaxquadError(f"a formation's coupling takes both gains k_c and k_cv, got k_c = {k_c}, k_cv = {k_cv}")
    out: dict[str, Any] = checked_gains({n: (values[n], shape) for n, shape in shapes.items()}, "(4.11)-(4.29)")
    return StateFeedbackGains(**out)


TABLE_4_2 = {"k_rho": 1.8, "k_nu": 1.0, "k0": 10.0}
"""Table 4.2 (Section 6.1 flies k0 = 1)."""
ATTITUDE_4_32: dict[str, Any] = {"k": [0.9, 1.0, 1.1], "K_omega": 30.0, "K_R": 70.0}
"""(4.32): k, and K_omega, K_R as factors on the inertia J."""


def thesis_gain_values(J) -> dict:
    """Table 4.2 with (4.32) for the inertia diagonal J, as plain values (the scenario defaults of the state kind)."""
    J = np.asarray(J, dtype=np.float64)
    return {
        **TABLE_4_2,
        "k": list(ATTITUDE_4_32["k"]),
        "K_omega": (ATTITUDE_4_32["K_omega"] * J).tolist(),
        "K_R": (ATTITUDE_4_32["K_R"] * J).tolist(),
    }


def thesis_gains(
    k0: float = 10.0, saturation: str = "joint", model: QuadrotorModel | None = None
) -> StateFeedbackGains:
    """Table 4.2 (k_rho = 1.8, k_nu = 1, k0 = 10) with (4.32): k = (0.9, 1, 1.1), K_omega = 30 J, K_R = 70 J.

    Section 6.1 uses k0 = 1. J is the diagonal of the model's inertia (default: the thesis' Mambo).
    """
    values = thesis_gain_values(np.diag(np.asarray((model or mambo()).J))) | {"k0": k0}
    return state_feedback_gains(**values, kinf_factor=DEFAULT_KINF_FACTOR[saturation])


class StateFeedbackLaw(eqx.Module):
    """Every intermediate quantity of the state-feedback law at one instant (for diagnostics and metrics)."""

    ref: ReferenceState
    rho_e: Array
    """(4.4) rho_e = R_r^T (rho_r - rho), reference body frame [m]."""
    nu_e: Array
    """(4.4) nu_e = nu_r - R_r^T R nu [m/s]."""
    u: Array
    """Virtual control (4.11)/(4.12) [m/s^2]."""
    f: Array
    """Thrust (4.17) [N]."""
    f_d: Array
    """Desired thrust direction (4.19), reference body frame."""
    R_d: Array
    """Desired relative attitude (4.20)."""
    omega_d: Array
    """vee(R_d^T R_d') (4.21)/(4.22) [rad/s]."""
    omega_d_dot: Array
    """omega_d' (4.30) [rad/s^2]."""
    R_e: Array
    """Attitude error (4.24) R_e = R_d^T R_r^T R."""
    omega_e: Array
    """Rate error (4.25)/(4.26) omega_e = omega - R^T R_r omega_r - R_e^T omega_d [rad/s]."""
    tau: Array
    """Torque [N m] that makes J omega_e' equal (4.29) on the nominal model."""


StateFeedbackTerms = StateFeedbackLaw
"""The name before issue 37."""


class ErrorState(eqx.Module):
    """Where the controller differentiates its desired attitude: the tracking errors and the reference quantities
    that their nominal dynamics (4.5) involve (docs/model.md section 4)."""

    rho_e: Array
    """(4.4) [m]."""
    nu_e: Array
    """(4.4) [m/s]."""
    q3: Array
    """Q e3 = R_r^T R e3, the measured thrust axis in the reference body frame."""
    omega_r: Array
    """Reference body rate (3.13) [rad/s]."""
    f_r: Array
    """Reference thrust (3.10) [N]."""
    f_r_dot: Array
    """f_r' [N/s]."""
    xi: Array | None = None
    """Integral of rho_e (jaxquad.control.integral) [m s]; None without integral action."""
    coupling: Coupling | None = None
    """A formation member's view of its neighbours (jaxquad.control.coupling); None for a drone alone."""
    t: Array | None = None
    """Time [s], along which scheduled gains change (t' = 1); None where the gains are constant."""


class StateFeedback(Controller):
    """The state-feedback controller of Section 4 (jaxquad.control.base.Controller): a pure function with no
    internal state, or with integral action the integral xi of the position error as its state."""

    saturation: str = eqx.field(static=True, default="joint")
    """'joint' (4.11) or 'separate' (4.12)."""
    integral: str = eqx.field(static=True, default="none")
    """'none' (the thesis' PD law), 'altitude' or 'position' (jaxquad.control.integral.INTEGRALS)."""
    integral_limit: float = eqx.field(static=True, default=DEFAULT_INTEGRAL_LIMIT)
    """xi_max, the anti-windup bound on each entry of xi [m s]."""

    def __check_init__(self):
        if self.saturation not in SATURATIONS:
            raise JaxquadError(f"unknown saturation {self.saturation!r}; choose one of {SATURATIONS}")
        check_integral(self.integral, self.integral_limit)

    def init(self, args: ControlArgs, y: Measurement) -> Array:
        """The controller state at t0: xi = 0, or without integral action an empty array (so that solvers can carry
        it)."""
        return integral_start(self.integral, y.rho.dtype)

    def thrust_vector(
        self, args: ControlArgs, rho_e, nu_e, f_r, xi=None, coupling: Coupling | None = None, t: Array | None = None
    ):
        """(u, f_r e3 + m u): the virtual control (4.11)/(4.12), with k_int xi where there is integral action and a
        formation's coupling terms where there are neighbours, and the thrust vector whose norm is f (4.17); with a
        gain schedule, the gains at time t."""
        gains, model = (args.gains if t is None else args.gains.at(t)), args.model
        kinf = k_inf(gains.kinf_factor, args.reference.f_min, model.m)
        coupled = None if coupling is None else coupling_terms(coupling, gains.k_c, gains.k_cv, rho_e, nu_e)
        u = virtual_control(
            self.saturation, *pd_terms(gains, rho_e, nu_e, integral_term(xi, gains.k_int), coupled), gains.k0, kinf
        )
        return u, f_r * E3.astype(u.dtype) + model.m * u

    def thrust_at(self, args: ControlArgs, z: ErrorState):
        """thrust_vector at an error state: (u, f_r e3 + m u) with its integral and coupling."""
        return self.thrust_vector(args, z.rho_e, z.nu_e, z.f_r, z.xi, z.coupling, z.t)

    def integral_state(self, c: Array | None) -> Array | None:
        """The integral xi in the controller state c; None without integral action (c is then empty, not read)."""
        return None if self.integral == "none" else c

    def error_flow(self, args: ControlArgs, ref: ReferenceState, Q, omega):
        """z -> z': the nominal error dynamics (4.5) under this controller's own thrust, with the actual thrust
        direction q3 = Q e3, q3' = Q S(omega) e3 - S(omega_r) q3, and the reference's omega_r', f_r'' at this instant.

        f_d'' needs q3' but never q3'', so Q and omega enter q3' as the measured values: omega' never matters (the
        torque does not feed its own feed-forward), and the tests check this chain against Appendix A.
        """
        model = args.model
        e3 = E3.astype(ref.f_r.dtype)
        q3_rate_body = Q @ jnp.cross(omega, e3)  # Q S(omega) e3

        def flow(z: ErrorState) -> ErrorState:
            f = jnp.linalg.norm(self.thrust_at(args, z)[1])
            return ErrorState(
                rho_e=-jnp.cross(z.omega_r, z.rho_e) + z.nu_e,
                nu_e=-jnp.cross(z.omega_r, z.nu_e) + (f / model.m) * z.q3 - (z.f_r / model.m) * e3,
                q3=q3_rate_body - jnp.cross(z.omega_r, z.q3),
                omega_r=ref.omega_r_dot,
                f_r=z.f_r_dot,
                f_r_dot=ref.f_r_ddot,
                xi=None if z.xi is None else integral_rate(self.integral, z.xi, z.rho_e, self.integral_limit),
                coupling=None if z.coupling is None else coupling_flow(z.coupling, z.omega_r),
                t=None if z.t is None else jnp.ones_like(z.t),
            )

        return flow

    def desired_direction(self, args: ControlArgs, z: ErrorState) -> Array:
        """(4.19): f_d = (f_r e3 + m u)/f, the unit vector whose (3.11) is R_d (4.20)."""
        F = self.thrust_at(args, z)[1]
        return F / jnp.linalg.norm(F)

    def error_state(
        self,
        ref: ReferenceState,
        y: Measurement,
        xi: Array | None = None,
        coupling: Coupling | None = None,
        scheduled: bool = False,
    ) -> ErrorState:
        """(4.4), the thrust axis Q e3, the integral xi (None without integral action), a formation's coupling
        (None alone) and, for scheduled gains, the time at a measurement."""
        return ErrorState(
            rho_e=ref.position_error(y.rho),
            nu_e=ref.velocity_error(y.R, y.nu),
            q3=ref.R_r.T @ y.R[:, 2],
            omega_r=ref.omega_r,
            f_r=ref.f_r,
            f_r_dot=ref.f_r_dot,
            xi=xi,
            coupling=coupling,
            t=y.t if scheduled else None,
        )

    def law(self, args: ControlArgs, y: Measurement, c: Array | None = None) -> StateFeedbackLaw:
        """All quantities of the control law at one measurement and state c (xi; without integral action the empty
        state, not read)."""
        return self.law_at(args, reference_state(args.reference.path, args.model, y.t), y, c)

    def thrust_rate(self, args: ControlArgs, ref: ReferenceState, y: Measurement, c, coupling: Coupling):
        """(f, f'): the thrust (4.17) and its derivative along the error flow (4.5), at the reference state ref (what
        a formation member tells its neighbours, jaxquad.control.formation)."""
        z = self.error_state(ref, y, self.integral_state(c), coupling, _scheduled(args))
        thrust = lambda z_: jnp.linalg.norm(self.thrust_at(args, z_)[1])  # noqa: E731
        return flow_derivatives(thrust, z, self.error_flow(args, ref, ref.R_r.T @ y.R, y.omega), 1)

    def law_at(
        self,
        args: ControlArgs,
        ref: ReferenceState,
        y: Measurement,
        c: Array | None = None,
        coupling: Coupling | None = None,
    ) -> StateFeedbackLaw:
        """law at the reference state ref (computed once by the caller), with a formation's coupling if given."""
        gains = args.gains.at(y.t)
        z = self.error_state(ref, y, self.integral_state(c), coupling, _scheduled(args))
        Q = ref.R_r.T @ y.R
        if coupling is None:  # Appendix A by hand
            chain = error_direction_jet(
                self.saturation, args, ref, z.rho_e, z.nu_e, Q, y.omega, y.t, self.integral, z.xi, self.integral_limit
            )
        else:
            thrust, direction = (functools.partial(fn, args) for fn in (self.thrust_at, self.desired_direction))
            chain = nested_direction_jet(thrust, direction, z, self.error_flow(args, ref, Q, y.omega))
        u, f, (f_d, f_d_dot, f_d_ddot) = chain
        R_d = minimal_rotation(f_d)
        omega_d, omega_d_dot = minimal_rotation_rates(f_d, f_d_dot, f_d_ddot)  # (4.22), (4.30)
        R_e = R_d.T @ Q
        omega_e = y.omega - Q.T @ ref.omega_r - R_e.T @ omega_d
        J, w = args.model.J, y.omega
        J_omega_e_dot = -gains.K_omega * omega_e + gains.K_R * attitude_restoring_term(gains.k, R_e)  # (4.29)
        # tau = (4.29) - S(J w) w - J S(w) Q^T omega_r + J Q^T omega_r' - J S(omega_e) R_e^T omega_d + J R_e^T omega_d'
        Re_omega_d = R_e.T @ omega_d
        tau = (
            J_omega_e_dot
            - jnp.cross(J @ w, w)
            + J
            @ (
                Q.T @ ref.omega_r_dot
                + R_e.T @ omega_d_dot
                - jnp.cross(w, Q.T @ ref.omega_r)
                - jnp.cross(omega_e, Re_omega_d)
            )
        )
        return StateFeedbackLaw(
            ref=ref,
            rho_e=z.rho_e,
            nu_e=z.nu_e,
            u=u,
            f=f,
            f_d=f_d,
            R_d=R_d,
            omega_d=omega_d,
            omega_d_dot=omega_d_dot,
            R_e=R_e,
            omega_e=omega_e,
            tau=tau,
        )

    def tracking_errors(self, law: StateFeedbackLaw, y: Measurement) -> TrackingErrors:
        """The errors of (4.3) and the commands."""
        return TrackingErrors(rho_e=law.rho_e, nu_e=law.nu_e, R_e=law.R_e, omega_e=law.omega_e, f=law.f, tau=law.tau)

    def outputs(self, law: StateFeedbackLaw) -> tuple[Array, Array]:
        """(f, tau): the thrust (4.17) and the torque (4.29)."""
        return law.f, law.tau

    def state_rate(self, law: StateFeedbackLaw, c: Array) -> Array:
        """xi' (jaxquad.control.integral); without integral action the state is empty, and so is its rate."""
        if self.integral == "none":
            return jnp.zeros_like(c)
        return integral_rate(self.integral, c, law.rho_e, self.integral_limit)


def _scheduled(args: ControlArgs) -> bool:
    """Whether the gains change along the flight (a schedule), so that the error state carries the time."""
    return getattr(args.gains, "schedule", None) is not None
