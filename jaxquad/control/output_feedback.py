"""The output-feedback tracking controller of Section 5: it measures rho, R and omega, never the velocity.

Translation (5.3)-(5.8): a saturated PD on the estimates rho_e_hat, nu_e_hat of a double-filtered observer.
Attitude (5.12)-(5.24): a combined controller/observer on SO(3) whose estimates R_hat, omega_hat track Q = R_r^T R and
w = omega - Q^T omega_r; the torque (5.22) uses omega_hat, never the gyro directly.
omega_d and omega_d' follow by (4.22), (4.30) from f_d' and f_d'', total time derivatives of f_d along the estimator ODE
the controller integrates: in closed form for the PD law (jaxquad.control.chain), by jax.jvp with integral action.
Optionally with integral action on the measured position error (jaxquad.control.integral).
Readings of the thesis follow docs/model.md sections 5 and 9.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.base import ControlArgs, Controller, TrackingErrors, checked_gains
from jaxquad.control.chain import filter_direction_jet, nested_direction_jet
from jaxquad.control.integral import (
    DEFAULT_INTEGRAL_LIMIT,
    check_integral,
    integral_rate,
    integral_start,
    integral_term,
)
from jaxquad.control.saturation import DEFAULT_KINF_FACTOR, SATURATIONS, k_inf, pd_terms, virtual_control
from jaxquad.core import so3
from jaxquad.core.errors import JaxquadError
from jaxquad.core.so3 import newton_schulz, skew
from jaxquad.model.dynamics import E3
from jaxquad.model.initial_conditions import ball
from jaxquad.model.reference import ReferenceState, minimal_rotation, minimal_rotation_rates, reference_state
from jaxquad.model.sensors import Measurement

Array = jax.Array

TORQUES = ("thesis", "exact")
"""'thesis': the literal (5.22). 'exact': (5.22) + Delta (docs/model.md section 9.5), so (5.16), (5.21b), (B.2) hold
exactly."""

NUHAT_INPUTS = ("u", "actual")
"""Input of the nu_e_hat observer: 'u', the virtual control (5.5b); 'actual', Q (f/m) e3 - (f_r/m) e3 (A.8)."""

THESIS_DIRECTIONS = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
"""(5.24): v1 = e3, v2 = e1, v3 = v1 x v2 = e2, inertial frame."""


class OutputFeedbackGains(eqx.Module):
    """Gains of the output-feedback controller, SI units; diagonal matrices as 3-vectors."""

    k_rho: Array
    """Position gain of the PD on the estimates (5.3) [1/s^2]."""
    k_nu: Array
    """Velocity gain (5.3) [1/s]."""
    k0: Array
    """Slope of sigma at zero (4.13) [-]."""
    kinf_factor: Array
    """k_inf = kinf_factor f_min / m (4.14) [-]."""
    L: Array
    """(L1, L2, L3) of the observer (5.5), with L3 > 2 L2 / L1 [1/s]."""
    k: Array
    """(k1, k2, k3): weights of the directions v1..v3 (5.20a), (5.22) [N m]."""
    K_omega: Array
    """diag(K_omega) (5.20b), (5.22) [N m s]."""
    C_omega: Array
    """diag(C_omega), rate-observer gain (5.20b) [N m s]."""
    c_R: Array
    """Attitude innovation gain (5.20a) [1/(N m s)]."""
    c_omega: Array
    """Rate innovation gain (5.20b) [-]."""
    k_int: Array | None = None
    """Integral gain of the PID virtual control [1/s^3]; None without integral action."""


def output_feedback_gains(
    k_rho, k_nu, k0, kinf_factor, L, k, K_omega, C_omega, c_R, c_omega, k_int=None
) -> OutputFeedbackGains:
    """Checked OutputFeedbackGains from numbers (k_int None: no integral gain).

    Raises:
        JaxquadError: a gain that is not positive and finite, a wrong shape, kinf_factor outside (0, 1), or
            L3 <= 2 L2 / L1 (the observer condition of Sec. 5.2).
    """
    shapes = {
        "k_rho": (),
        "k_nu": (),
        "k0": (),
        "kinf_factor": (),
        "L": (3,),
        "k": (3,),
        "K_omega": (3,),
        "C_omega": (3,),
        "c_R": (),
        "c_omega": (),
    }
    values = dict(
        k_rho=k_rho,
        k_nu=k_nu,
        k0=k0,
        kinf_factor=kinf_factor,
        L=L,
        k=k,
        K_omega=K_omega,
        C_omega=C_omega,
        c_R=c_R,
        c_omega=c_omega,
    )
    if k_int is not None:
        shapes["k_int"], values["k_int"] = (), k_int
    out = checked_gains({n: (values[n], shape) for n, shape in shapes.items()}, "(5.3)-(5.22)")
    L1, L2, L3 = (float(x) for x in out["L"])
    if not L3 > 2.0 * L2 / L1:
        raise JaxquadError(
            f"observer gains L = {[L1, L2, L3]} violate L3 > 2 L2 / L1 = {2.0 * L2 / L1:g} (Sec. 5.2, the condition "
            f"for (5.9) to be a Lyapunov function); raise L3 above {2.0 * L2 / L1:g} or lower L2"
        )
    return OutputFeedbackGains(**out)


THESIS_OUTPUT_GAINS = {
    "k_rho": 0.5,
    "k_nu": 1.0,
    "k0": 10.0,
    "L": [1.0, 1.0, 3.0],  # Table 5.2
    "k": [2.0, 3.0, 4.0],
    "K_omega": [1.0, 1.0, 1.0],
    "C_omega": [1.0, 1.0, 1.0],
    "c_R": 1.0,
    "c_omega": 2.0,  # (5.26)
}
"""The thesis' output-feedback gains, as plain values (the scenario defaults of the output kind)."""


def thesis_output_gains() -> OutputFeedbackGains:
    """Table 5.2 (k_rho = 0.5, k_nu = 1, k0 = 10, L = (1, 1, 3)), (5.26), and k_inf = 0.9 f_min / m (4.14)."""
    return output_feedback_gains(**THESIS_OUTPUT_GAINS, kinf_factor=DEFAULT_KINF_FACTOR["joint"])


class EstimatorState(eqx.Module):
    """What the output-feedback controller integrates."""

    rho_e_hat: Array
    """Estimate of rho_e (5.5a) [m]."""
    nu_e_hat: Array
    """Estimate of nu_e (5.5b) [m/s]."""
    z: Array
    """Low-pass filter of the innovation rho_e - rho_e_hat (5.5c) [m]."""
    R_hat: Array
    """Estimate of Q = R_r^T R (5.19a)."""
    omega_hat: Array
    """Estimate of w = omega - R^T R_r omega_r (5.19b) [rad/s]."""
    xi: Array | None = None
    """Integral of the measured rho_e (jaxquad.control.integral) [m s]; None without integral action."""


class FilterState(eqx.Module):
    """Where R_d is differentiated: the translational estimates, the measured rho_e and thrust axis, and the
    reference quantities of their dynamics."""

    rho_e_hat: Array
    nu_e_hat: Array
    z: Array
    rho_e: Array
    """Measured (4.4) rho_e [m]."""
    q3: Array
    """Q e3, the measured thrust axis in the reference body frame (enters only with nuhat_input = 'actual')."""
    omega_r: Array
    f_r: Array
    f_r_dot: Array
    xi: Array | None = None
    """The integral of rho_e; None without integral action."""


class OutputFeedbackLaw(eqx.Module):
    """Every intermediate quantity of the output-feedback law at one instant."""

    ref: ReferenceState
    rho_e: Array
    """(4.4), from the measured position [m]."""
    Q: Array
    """R_r^T R, from the measured attitude."""
    w: Array
    """omega - Q^T omega_r, from the gyro [rad/s]."""
    u: Array
    """(5.3)/(5.4) [m/s^2]."""
    f: Array
    """(4.17) [N]."""
    R_d: Array
    """(4.20) with f_d from the estimates."""
    omega_d: Array
    omega_d_dot: Array
    R_e: Array
    """(5.12) R_e = R_d Q^T."""
    omega_e: Array
    """(5.14) omega_e = omega_d - w [rad/s]."""
    R_tilde: Array
    """(5.17) R_tilde = R_hat Q^T."""
    omega_tilde: Array
    """(5.18) omega_tilde = omega_hat - w [rad/s]."""
    delta_R: Array
    """(5.20a) [rad/s]."""
    delta_omega: Array
    """(5.20b) [N m]."""
    tau_observer: Array
    """(5.22), the torque the observer (5.19b) is driven by [N m]."""
    tau: Array
    """The torque applied: (5.22), plus Delta with torque = 'exact' [N m]."""
    derivative: EstimatorState
    """d/dt of the estimator state (5.5), (5.19)."""


OutputFeedbackTerms = OutputFeedbackLaw
"""The name before issue 37."""


class OutputFeedback(Controller):
    """The output-feedback controller of Section 5 (jaxquad.control.base.Controller), state EstimatorState.

    The variants are array leaves, not static settings: one compiled program serves all of them, and a batch may mix
    them (vmap over the controller).
    """

    exact_torque: Array
    """True: torque 'exact', (5.22) + Delta; False: 'thesis', the literal (5.22)."""
    actual_nuhat_input: Array
    """True: nuhat_input 'actual' (A.8); False: 'u' ((5.5b))."""
    directions: Array
    """Rows v1, v2, v3: the inertial directions of (5.24), unit vectors, at least two not parallel."""
    separate_saturation: Array
    """True: P and D saturated separately, as (4.12) for state feedback (not in the thesis: for the comparison of
    Sec. 4.2; (5.9) and (B.1) are derived for the joint (5.3)); False: the joint (5.3)."""
    integral: str = eqx.field(static=True)
    """'none' (the thesis' PD law), 'altitude' or 'position' (jaxquad.control.integral.INTEGRALS): static, as the
    estimator state has xi only with integral action."""
    integral_limit: float = eqx.field(static=True)
    """xi_max, the anti-windup bound on each entry of xi [m s]."""

    def __init__(
        self,
        torque: str = "thesis",
        nuhat_input: str = "u",
        directions=THESIS_DIRECTIONS,
        saturation: str = "joint",
        integral: str = "none",
        integral_limit: float = DEFAULT_INTEGRAL_LIMIT,
    ):
        if torque not in TORQUES:
            raise JaxquadError(f"unknown torque variant {torque!r}; choose one of {TORQUES}")
        if nuhat_input not in NUHAT_INPUTS:
            raise JaxquadError(f"unknown nuhat_input {nuhat_input!r}; choose one of {NUHAT_INPUTS}")
        if saturation not in SATURATIONS:
            raise JaxquadError(f"unknown saturation {saturation!r}; choose one of {SATURATIONS}")
        V = np.asarray(directions, dtype=np.float64)
        if V.shape != (3, 3) or not np.all(np.isfinite(V)):
            raise JaxquadError(f"directions must be three 3-vectors v1, v2, v3, got {directions!r}")
        if np.max(np.abs(np.linalg.norm(V, axis=1) - 1.0)) > 1e-9:
            raise JaxquadError(f"directions v_i must be unit vectors, got norms {np.linalg.norm(V, axis=1).tolist()}")
        if np.linalg.matrix_rank(V, tol=1e-6) < 2:
            raise JaxquadError(f"directions {V.tolist()} are all parallel: (5.20a) needs two that are not")
        check_integral(integral, integral_limit)
        self.integral, self.integral_limit = integral, integral_limit
        self.exact_torque = jnp.asarray(torque == "exact")
        self.actual_nuhat_input = jnp.asarray(nuhat_input == "actual")
        self.directions = jnp.asarray(V)
        self.separate_saturation = jnp.asarray(saturation == "separate")

    def init(self, args: ControlArgs, y: Measurement) -> EstimatorState:
        """Default estimator start: zero translational estimates, R_hat = Q(0) and omega_hat = w(0) as measured, and
        xi = 0 with integral action."""
        ref = reference_state(args.reference.path, args.model, y.t)
        Q = ref.R_r.T @ y.R
        zero = jnp.zeros(3, y.rho.dtype)
        xi = None if self.integral == "none" else integral_start(self.integral, y.rho.dtype)
        return EstimatorState(zero, zero, zero, Q, y.omega - Q.T @ ref.omega_r, xi)

    def start(self, args: ControlArgs, y: Measurement, given: dict[str, Array]) -> EstimatorState:
        """init with the given estimates over it (any of rho_e_hat, nu_e_hat, z, R_hat, omega_hat)."""
        return dataclasses.replace(self.init(args, y), **given)

    def batch_start(
        self, c0: EstimatorState, size: int, k_attitude, k_rate, attitude: float, rate: float
    ) -> EstimatorState:
        """R_hat = R_hat0 exp(S(a)), omega_hat = omega_hat0 + b with a, b drawn in balls of radii attitude and rate
        (jaxquad.model.initial_conditions.ball); the other estimates as in c0."""
        dt = c0.R_hat.dtype
        return EstimatorState(
            rho_e_hat=jnp.broadcast_to(c0.rho_e_hat, (size, 3)),
            nu_e_hat=jnp.broadcast_to(c0.nu_e_hat, (size, 3)),
            z=jnp.broadcast_to(c0.z, (size, 3)),
            R_hat=c0.R_hat[None] @ so3.exp(ball(k_attitude, size, attitude, dt)),
            omega_hat=c0.omega_hat[None] + ball(k_rate, size, rate, dt),
            xi=None if c0.xi is None else jnp.broadcast_to(c0.xi, (size, 3)),
        )

    @property
    def estimator(self) -> type:
        """EstimatorState: the observers (5.5) and (5.19)."""
        return EstimatorState

    def virtual_control(self, args: ControlArgs, rho_e_hat, nu_e_hat, xi=None) -> Array:
        """(5.3)/(5.4): u = -sigma(k_rho rho_e_hat + k_nu nu_e_hat) [m/s^2]; separately saturated, the (4.12) form;
        with integral action k_int xi joins the position term."""
        gains = args.gains
        kinf = k_inf(gains.kinf_factor, args.reference.f_min, args.model.m)
        pd = (*pd_terms(gains, rho_e_hat, nu_e_hat, integral_term(xi, gains.k_int)), gains.k0, kinf)
        return jnp.where(self.separate_saturation, virtual_control("separate", *pd), virtual_control("joint", *pd))

    def _thrust_vector(self, args: ControlArgs, s: FilterState) -> tuple[Array, Array]:
        u = self.virtual_control(args, s.rho_e_hat, s.nu_e_hat, s.xi)
        return u, s.f_r * E3.astype(u.dtype) + args.model.m * u

    def translational_filter(self, args: ControlArgs, s: FilterState, omega_r) -> tuple[Array, Array, Array]:
        """(5.5a)-(5.5c): (rho_e_hat', nu_e_hat', z')."""
        L1, L2, L3 = args.gains.L
        m = args.model.m
        u, F = self._thrust_vector(args, s)
        # A.8: the acceleration the thrust actually gives, Q (f/m) e3 - (f_r/m) e3
        a_actual = (jnp.linalg.norm(F) / m) * s.q3 - (s.f_r / m) * E3.astype(u.dtype)
        a = jnp.where(self.actual_nuhat_input, a_actual, u)
        rho_dot = -jnp.cross(omega_r, s.rho_e_hat) + s.nu_e_hat + L1 * s.z
        nu_dot = -jnp.cross(omega_r, s.nu_e_hat) + a + L2 * s.z
        z_dot = -jnp.cross(omega_r, s.z) - (L1 + L3) * s.z + (L1 + L3) * (s.rho_e - s.rho_e_hat)
        return rho_dot, nu_dot, z_dot

    def filter_flow(self, args: ControlArgs, ref: ReferenceState, Q, omega):
        """s -> s': the estimator ODE (5.5) that R_d is differentiated along, with omega_r', f_r'' of the reference.

        R_d depends on (rho_e_hat, nu_e_hat, f_r); its second derivative needs z' (hence rho_e) and q3' but never
        rho_e' or q3'', so rho_e moves with the estimated velocity and q3 with the measured gyro: neither choice can
        reach omega_d'. With integral action R_d depends on xi too, and omega_d' needs xi'', hence rho_e': the
        controller, which never measures the velocity, takes it from nu_e_hat.
        """
        e3 = E3.astype(ref.f_r.dtype)
        q3_rate_body = Q @ jnp.cross(omega, e3)

        def flow(s: FilterState) -> FilterState:
            rho_dot, nu_dot, z_dot = self.translational_filter(args, s, s.omega_r)
            return FilterState(
                rho_e_hat=rho_dot,
                nu_e_hat=nu_dot,
                z=z_dot,
                rho_e=-jnp.cross(s.omega_r, s.rho_e) + s.nu_e_hat,
                q3=q3_rate_body - jnp.cross(s.omega_r, s.q3),
                omega_r=ref.omega_r_dot,
                f_r=s.f_r_dot,
                f_r_dot=ref.f_r_ddot,
                xi=None if s.xi is None else integral_rate(self.integral, s.xi, s.rho_e, self.integral_limit),
            )

        return flow

    def desired_direction(self, args: ControlArgs, s: FilterState) -> Array:
        """(4.19) with u from the estimates: f_d = (f_r e3 + m u)/f, whose (3.11) is R_d (4.20)."""
        F = self._thrust_vector(args, s)[1]
        return F / jnp.linalg.norm(F)

    def law(self, args: ControlArgs, y: Measurement, c: EstimatorState | None = None) -> OutputFeedbackLaw:
        """All quantities of the control law from a measurement (rho, R, omega; y.nu is never read)."""
        assert c is not None, "the output-feedback law needs the estimator state c"
        gains, model = args.gains, args.model
        ref = reference_state(args.reference.path, model, y.t)
        rho_e = ref.position_error(y.rho)
        Q = ref.R_r.T @ y.R
        w = y.omega - Q.T @ ref.omega_r
        s = FilterState(
            rho_e_hat=c.rho_e_hat,
            nu_e_hat=c.nu_e_hat,
            z=c.z,
            rho_e=rho_e,
            q3=Q[:, 2],
            omega_r=ref.omega_r,
            f_r=ref.f_r,
            f_r_dot=ref.f_r_dot,
            xi=c.xi,
        )
        if c.xi is None:  # the PD law: Appendix A by hand
            chain = filter_direction_jet(self.separate_saturation, self.actual_nuhat_input, args, ref, s, Q, y.omega)
        else:
            thrust, direction = (functools.partial(fn, args) for fn in (self._thrust_vector, self.desired_direction))
            chain = nested_direction_jet(thrust, direction, s, self.filter_flow(args, ref, Q, y.omega))
        u, f, (f_d, f_d_dot, f_d_ddot) = chain
        R_d = minimal_rotation(f_d)
        omega_d, omega_d_dot = minimal_rotation_rates(f_d, f_d_dot, f_d_ddot)  # (4.22), (4.30)
        J = model.J
        V = self.directions.astype(Q.dtype)  # rows v_i
        R_e = R_d @ Q.T  # (5.12)
        omega_e = omega_d - w  # (5.14)
        R_tilde = c.R_hat @ Q.T  # (5.17)
        omega_tilde = c.omega_hat - w  # (5.18)
        Rhat_v = V @ c.R_hat  # rows R_hat^T v_i
        Rd_v = V @ R_d  # rows R_d^T v_i
        Q_v = V @ Q  # rows Q^T v_i = R^T R_r v_i
        delta_R = -gains.c_R * (gains.k @ jnp.cross(Rhat_v, Rd_v + Q_v))  # (5.20a)
        delta_omega = (
            -gains.c_omega * (J @ jnp.cross(omega_d, omega_e))
            - gains.c_omega * gains.K_omega * omega_e
            - gains.C_omega * omega_tilde
        )  # (5.20b)
        tau_d = J @ omega_d_dot - jnp.cross(J @ omega_d, omega_d)  # (5.23)
        tau_obs = (
            tau_d
            + jnp.cross(J @ (omega_d - c.omega_hat), omega_d)
            + gains.K_omega * (omega_d - c.omega_hat)
            + gains.k @ jnp.cross(Rd_v, Rhat_v)
        )  # (5.22)
        Delta = (
            jnp.cross(J @ w, w)
            - jnp.cross(J @ y.omega, y.omega)
            + J @ (Q.T @ ref.omega_r_dot - jnp.cross(y.omega, Q.T @ ref.omega_r))
        )  # S(J w) w - S(J omega) omega - J S(omega) Q^T omega_r + J Q^T omega_r'
        tau = jnp.where(self.exact_torque, tau_obs + Delta, tau_obs)
        rho_dot, nu_dot, z_dot = self.translational_filter(args, s, ref.omega_r)
        derivative = EstimatorState(
            rho_e_hat=rho_dot,
            nu_e_hat=nu_dot,
            z=z_dot,
            R_hat=c.R_hat @ skew(w + delta_R),  # (5.19a)
            omega_hat=model.J_inv @ (jnp.cross(J @ w, w) + tau_obs + delta_omega),  # (5.19b)
            xi=None if c.xi is None else integral_rate(self.integral, c.xi, rho_e, self.integral_limit),
        )
        return OutputFeedbackLaw(
            ref=ref,
            rho_e=rho_e,
            Q=Q,
            w=w,
            u=u,
            f=f,
            R_d=R_d,
            omega_d=omega_d,
            omega_d_dot=omega_d_dot,
            R_e=R_e,
            omega_e=omega_e,
            R_tilde=R_tilde,
            omega_tilde=omega_tilde,
            delta_R=delta_R,
            delta_omega=delta_omega,
            tau_observer=tau_obs,
            tau=tau,
            derivative=derivative,
        )

    def tracking_errors(self, law: OutputFeedbackLaw, y: Measurement) -> TrackingErrors:
        """The errors of (4.3) with R_e (5.12) and omega_e (5.14); nu_e is the true one, for metrics only."""
        nu_e = law.ref.velocity_error(y.R, y.nu)
        return TrackingErrors(rho_e=law.rho_e, nu_e=nu_e, R_e=law.R_e, omega_e=law.omega_e, f=law.f, tau=law.tau)

    def project(self, c: EstimatorState) -> EstimatorState:
        """One Newton-Schulz step of R_hat towards SO(3) (for fixed-step solvers)."""
        return eqx.tree_at(lambda s: s.R_hat, c, newton_schulz(c.R_hat))

    def outputs(self, law: OutputFeedbackLaw) -> tuple[Array, Array]:
        """(f, tau): the thrust (4.17) and the torque (5.22) (+ Delta with torque 'exact')."""
        return law.f, law.tau

    def state_rate(self, law: OutputFeedbackLaw, c: EstimatorState) -> EstimatorState:
        """d/dt of the estimator state, (5.5) and (5.19)."""
        return law.derivative
