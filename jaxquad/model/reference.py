"""Reference paths rho_r(t) and the reference dynamics (3.7)-(3.16) of a four times differentiable path.

Every time derivative (rho_r' to rho_r'''', R_r', omega_r, omega_r', f_r', f_r'') comes from jax.jvp; nothing is
differentiated by hand.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.core.jets import time_derivatives
from jaxquad.core.so3 import skew
from jaxquad.model.dynamics import E3, thrust_direction_and_magnitude
from jaxquad.model.feasibility import MARGIN, Extremes, sampled_extremes
from jaxquad.model.params import QuadrotorModel

Array = jax.Array


class InfeasiblePathError(JaxquadError):
    """The path asks for a thrust the quadrotor cannot give (f_r <= 0, or upside down: r33 <= -1)."""


class Circle(eqx.Module):
    """rho_r = [cx + a cos(w t), cy + a sin(w t), z_sign (h + b sin(w t))] [m]; (3.8) is a = b = w = 1, h = 1.5,
    z_sign = -1."""

    center: Array
    """(cx, cy) [m]."""
    radius: Array
    """a [m]."""
    rate: Array
    """w [rad/s]."""
    altitude: Array
    """h [m]; with z_sign = -1 the path flies h above the origin (NED)."""
    z_amplitude: Array
    """b [m]."""
    z_sign: Array
    """-1 (the thesis' printed (3.8), used in Sec. 6) or +1 (what reproduces Table 4.1)."""

    def position(self, t: Array) -> Array:
        wt = self.rate * t
        return jnp.stack(
            [
                self.center[0] + self.radius * jnp.cos(wt),
                self.center[1] + self.radius * jnp.sin(wt),
                self.z_sign * (self.altitude + self.z_amplitude * jnp.sin(wt)),
            ]
        )

    def extremes(self, model: QuadrotorModel, horizon: float) -> Extremes:
        """Closed forms over [0, horizon]. g e3 - rho_r'' = [A cos, A sin, q] with A = a w^2 and q = g + c sin(w t),
        c = z_sign b w^2: f_r = m sqrt(A^2 + q^2) and r33 = q / sqrt(A^2 + q^2), which grows with q. So all three
        follow from the range [q_lo, q_hi] of q, that is of sin(w t) over [0, w horizon]: f_r's largest is at the end
        of that range farther from 0."""
        w = self.rate
        w2 = w**2
        A = self.radius * w2
        c = self.z_sign * self.z_amplitude * w2
        theta = w * horizon
        s_hi = jnp.where(theta >= 0.5 * jnp.pi, 1.0, jnp.sin(theta))
        t_hi = jnp.where(theta >= 0.5 * jnp.pi, 0.5 * jnp.pi / w, horizon)
        s_lo = jnp.where(theta >= 1.5 * jnp.pi, -1.0, jnp.minimum(0.0, jnp.sin(theta)))
        t_lo = jnp.where(theta >= 1.5 * jnp.pi, 1.5 * jnp.pi / w, jnp.where(jnp.sin(theta) < 0.0, horizon, 0.0))
        rising = c >= 0.0
        q_lo, t_q_lo = jnp.where(rising, model.g + c * s_lo, model.g + c * s_hi), jnp.where(rising, t_lo, t_hi)
        # q's largest is at least q(0) = g > 0, so 0 lies above [q_lo, q_hi] or inside it, never below
        distance = jnp.maximum(q_lo, 0.0)  # of 0 from [q_lo, q_hi]: 0 where q crosses zero
        c_abs = jnp.where(c != 0.0, jnp.abs(c), 1.0)
        crossing = jnp.arcsin(jnp.minimum(model.g / c_abs, 1.0))  # the first w t with q = 0 (when it has one)
        t_cross = jnp.where(rising, jnp.pi + crossing, crossing) / w
        t_f = jnp.where(q_lo > 0.0, t_q_lo, t_cross)
        norm = jnp.sqrt(A**2 + q_lo**2)
        tilt = jnp.where(norm > 0.0, 1.0 + q_lo / jnp.where(norm > 0.0, norm, 1.0), 0.0)
        q_hi, t_q_hi = jnp.where(rising, model.g + c * s_hi, model.g + c * s_lo), jnp.where(rising, t_hi, t_lo)
        top = jnp.abs(q_hi) >= jnp.abs(q_lo)
        f_max = model.m * jnp.sqrt(A**2 + jnp.where(top, q_hi, q_lo) ** 2)
        return Extremes(
            model.m * jnp.sqrt(A**2 + distance**2), t_f, tilt, t_q_lo, None, f_max, jnp.where(top, t_q_hi, t_q_lo)
        )


class Hover(eqx.Module):
    """rho_r constant."""

    point: Array
    """The hover point, NED (3,) [m]."""

    def position(self, t: Array) -> Array:
        return self.point + 0.0 * t

    def extremes(self, model: QuadrotorModel, horizon: float) -> Extremes:
        """f_r = m g and r33 = 1 at every t."""
        return Extremes(
            model.m * model.g, jnp.zeros(()), jnp.full((), 2.0), jnp.zeros(()), None, model.m * model.g, jnp.zeros(())
        )


class Lemniscate(eqx.Module):
    """Lemniscate of Gerono at constant altitude: [cx + a cos(w t), cy + (a/2) sin(2 w t), z_sign h] [m]."""

    center: Array
    """(cx, cy) [m]."""
    radius: Array
    """a: half the width of the figure eight [m]."""
    rate: Array
    """w [rad/s]: one figure eight takes 2 pi / w."""
    altitude: Array
    """h [m]."""
    z_sign: Array
    """-1 for altitude above the origin (NED), +1 below."""

    def position(self, t: Array) -> Array:
        wt = self.rate * t
        return jnp.stack(
            [
                self.center[0] + self.radius * jnp.cos(wt),
                self.center[1] + 0.5 * self.radius * jnp.sin(2.0 * wt),
                self.z_sign * self.altitude + 0.0 * t,
            ]
        )

    def extremes(self, model: QuadrotorModel, horizon: float) -> Extremes:
        """Closed forms over [0, horizon]. With A = a w^2 and u = sin^2(w t), ||rho_r''||^2 = A^2 F(u) with
        F(u) = cos^2 (1 + 16 sin^2) = (1 - u)(1 + 16 u): f_r = m sqrt(g^2 + A^2 F), r33 = g / sqrt(g^2 + A^2 F) > 0.
        F is concave in u, and u runs over [0, u_end], u_end = sin^2(min(w horizon, pi/2)): F's minimum is at an end
        (0 at w t = pi/2), its maximum 289/64 at u = 15/32 or at u_end: f_r is largest, and r33 smallest, there."""
        A = self.radius * self.rate**2
        theta = jnp.minimum(self.rate * horizon, 0.5 * jnp.pi)
        u_end = jnp.sin(theta) ** 2
        F = lambda u: (1.0 - u) * (1.0 + 16.0 * u)  # noqa: E731
        F_min = jnp.minimum(1.0, F(u_end))
        u_max = jnp.minimum(u_end, 15.0 / 32.0)
        t_max = jnp.arcsin(jnp.sqrt(u_max)) / self.rate
        return Extremes(
            model.m * jnp.sqrt(model.g**2 + A**2 * F_min),
            jnp.where(F(u_end) < 1.0, theta / self.rate, 0.0),
            1.0 + model.g / jnp.sqrt(model.g**2 + A**2 * F(u_max)),
            t_max,
            None,
            model.m * jnp.sqrt(model.g**2 + A**2 * F(u_max)),
            t_max,
        )


class UserPath(eqx.Module):
    """Any four times differentiable user function t -> rho_r(t) (NED, (3,) [m]), written in jax.numpy."""

    fn: Callable[[Array], Array] = eqx.field(static=True)
    """t -> rho_r(t) (static: part of the compiled program)."""

    def position(self, t: Array) -> Array:
        return self.fn(t)

    def extremes(self, model: QuadrotorModel, horizon: float) -> Extremes:
        """Sampled on a grid that resolves the path's minima (jaxquad.model.feasibility; host-side, not traceable)."""
        return sampled_extremes(self, model, horizon)


class OffsetPath(eqx.Module):
    """A formation member's path: rho_r(t) + R_r(t) d, the base path with the offset d fixed in the base reference's
    body frame R_r (3.11). R_r is the minimal rotation of e3 onto the base's thrust direction (g e3 - rho_r'') / ||.||:
    the offset tilts with the thrust but keeps its heading (R_r never yaws)."""

    base: Circle | Hover | Lemniscate | UserPath
    offset: Array
    """d, in the base reference's body frame (3,) [m]."""
    g: Array
    """Gravity of (3.10) for the base's R_r [m/s^2]."""

    def position(self, t: Array) -> Array:
        p2 = time_derivatives(self.base.position, t, 2)[2]
        B = self.g * jnp.array([0.0, 0.0, 1.0], dtype=p2.dtype) - p2
        return self.base.position(t) + minimal_rotation(B / jnp.linalg.norm(B)) @ self.offset

    def extremes(self, model: QuadrotorModel, horizon: float) -> Extremes:
        """Sampled on a grid that resolves the path's minima (jaxquad.model.feasibility; host-side, not traceable)."""
        return sampled_extremes(self, model, horizon)


def offset_path(base, offset, g: float) -> OffsetPath:
    """The base path moved by the offset d (3,) [m] in its reference body frame (OffsetPath)."""
    return OffsetPath(base=base, offset=jnp.asarray(offset, dtype=jnp.float64), g=jnp.asarray(float(g)))


PathFunction = Circle | Hover | Lemniscate | UserPath | OffsetPath
"""Any path rho_r(t) a reference is built from (not pathlib's Path)."""
Path = PathFunction
"""The name before issue 37."""


_closed_form_extremes = jax.jit(lambda path, model, horizon: path.extremes(model, horizon))


def extremes(path: PathFunction, model: QuadrotorModel, horizon: float) -> Extremes:
    """The path's extremes over [0, horizon]: a user path's from its grid (host-side), the closed forms as one
    compiled program (run op by op, their few dozen operations would each compile on a command's first call)."""
    if isinstance(path, UserPath | OffsetPath):
        return path.extremes(model, horizon)
    return _closed_form_extremes(path, model, horizon)


def thrust_min(path: PathFunction, model: QuadrotorModel, horizon: float) -> Array | float:
    """f_min = min over [0, horizon] of f_r [N] (for k_inf, (4.14)/(4.15))."""
    return extremes(path, model, horizon).f_min


def _check_path(center, radius, rate, altitude, z_sign, z_amplitude=0.0) -> None:
    """A path's numbers as docs/scenarios.md states them: rate > 0, radius and z_amplitude >= 0, all finite, z_sign
    -1 or +1 (traced values pass unchecked: a sweep checks its own)."""
    values = {"center": center, "radius": radius, "rate": rate, "altitude": altitude, "z_amplitude": z_amplitude}
    if any(isinstance(v, jax.core.Tracer) for v in (*values.values(), z_sign)):
        return
    for name, v in values.items():
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise JaxquadError(f"[trajectory] {name} = {v!r} must be finite")
    if not float(rate) > 0:
        raise JaxquadError(f"[trajectory] rate = {rate!r} must be > 0 [rad/s]: the path parameter must advance")
    for name in ("radius", "z_amplitude"):
        if float(values[name]) < 0:
            raise JaxquadError(f"[trajectory] {name} = {values[name]!r} must be >= 0 [m]")
    if float(z_sign) not in (-1.0, 1.0):
        raise JaxquadError(f"z_sign must be -1 or +1, got {z_sign}")


def circle(center=(0.0, 0.0), radius=1.0, rate=1.0, altitude=1.5, z_amplitude=1.0, z_sign=-1.0) -> Circle:
    """The circle family; the defaults are the thesis' path (3.8).

    Raises:
        JaxquadError: rate <= 0, radius or z_amplitude < 0, a number that is not finite, or z_sign not +-1.
    """
    _check_path(center, radius, rate, altitude, z_sign, z_amplitude)
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return Circle(f(center), f(radius), f(rate), f(altitude), f(z_amplitude), f(z_sign))


def hover(point=(0.0, 0.0, -1.0)) -> Hover:
    """Hovering at point, NED (3,) [m] (the default: 1 m above the origin)."""
    return Hover(jnp.asarray(point, dtype=jnp.float64))


def lemniscate(center=(0.0, 0.0), radius=1.0, rate=0.5, altitude=1.5, z_sign=-1.0) -> Lemniscate:
    """The figure-eight family (checked as circle is)."""
    _check_path(center, radius, rate, altitude, z_sign)
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return Lemniscate(f(center), f(radius), f(rate), f(altitude), f(z_sign))


class Reference(eqx.Module):
    """What a tracking controller is given of the task: the path, and f_min = min_t f_r for k_inf (4.14)/(4.15)."""

    path: PathFunction
    """The path rho_r(t): a Circle, Hover, Lemniscate, UserPath or OffsetPath."""
    f_min: Array
    """min over the horizon of f_r [N]."""
    horizon: float = eqx.field(static=True)
    """The end of the interval [0, horizon] [s] that the path was checked over and f_min taken on."""

    def check_covers(self, duration: float) -> None:
        """Raise ValueError unless a flight of `duration` seconds stays within the horizon (the two are given apart:
        make_reference's horizon and Simulation.duration)."""
        if duration > self.horizon * (1.0 + 1e-12):
            raise JaxquadError(
                f"the flight lasts {duration} s but its reference was checked and f_min taken over "
                f"[0, {self.horizon}] s "
                f"only: build it with make_reference(path, model, horizon={duration}) (or load the scenario with "
                f"simulation.duration = {duration})"
            )


def minimal_rotation(b: Array) -> Array:
    """(3.11): the rotation R with R e3 = b that turns e3 onto the unit vector b about e3 x b; singular at b3 = -1."""
    b1, b2, b3 = b[0], b[1], b[2]
    q = 1.0 + b3
    return jnp.array(
        [
            [1.0 - b1 * b1 / q, -b1 * b2 / q, b1],
            [-b1 * b2 / q, 1.0 - b2 * b2 / q, b2],
            [-b1, -b2, b3],
        ]
    )


def unit_vector_jet(B: Array, B_dot: Array, B_ddot: Array) -> tuple[Array, ...]:
    """(b, b', b'', n, n', n''): b = B/n and n = ||B|| along B's jet, in closed form, (A.1)/(A.2) for r, (A.18)/(A.19)
    for f_d; n, n', n'' give f_r and its derivatives (A.15)/(A.16) and the thrust's (A.17)."""
    n = jnp.linalg.norm(B)
    b = B / n
    n_dot = jnp.dot(b, B_dot)
    n_ddot = (jnp.dot(B_dot, B_dot) + jnp.dot(B, B_ddot) - n_dot**2) / n
    b_dot = (B_dot - b * n_dot) / n
    return b, b_dot, (B_ddot - 2.0 * b_dot * n_dot - b * n_ddot) / n, n, n_dot, n_ddot


def minimal_rotation_rates(b: Array, b_dot: Array, b_ddot: Array) -> tuple[Array, Array]:
    """(3.14), (3.15): omega = vee(R^T R') and omega' of R = (3.11) along a unit vector's jet (b, b', b''), in closed
    form (as (4.22), (4.30) with b = f_d). The same numbers as nested jvps through R's nine entries (to rounding;
    tests/test_reference.py) with a fraction of their operations (docs/architecture.md, the field)."""
    q = 1.0 + b[2]
    omega = jnp.stack(
        [-b_dot[1] + b[1] * b_dot[2] / q, b_dot[0] - b[0] * b_dot[2] / q, (b[1] * b_dot[0] - b[0] * b_dot[1]) / q]
    )
    omega_dot = jnp.stack(
        [
            -b_ddot[1] + (b_dot[1] * b_dot[2] + b[1] * b_ddot[2]) / q - b[1] * b_dot[2] ** 2 / q**2,
            b_ddot[0] - (b_dot[0] * b_dot[2] + b[0] * b_ddot[2]) / q + b[0] * b_dot[2] ** 2 / q**2,
            (b[1] * b_ddot[0] - b[0] * b_ddot[1]) / q - (b[1] * b_dot[0] - b[0] * b_dot[1]) * b_dot[2] / q**2,
        ]
    )
    return omega, omega_dot


class ReferenceState(eqx.Module):
    """The reference trajectory at one time: (3.7)-(3.15), all derivatives by autodiff."""

    rho_r: Array
    """rho_r, NED (3,) [m]."""
    rho_r_dot: Array
    """rho_r', NED (3,) [m/s]."""
    R_r: Array
    """R_r (3.11), body to inertial."""
    omega_r: Array
    """omega_r = vee(R_r^T R_r') (3.13), body (3,) [rad/s]."""
    omega_r_dot: Array
    """omega_r' (3.15), body (3,) [rad/s^2]."""
    f_r: Array
    """f_r (3.10) [N]."""
    f_r_dot: Array
    """f_r' [N/s]."""
    f_r_ddot: Array
    """f_r'' [N/s^2]."""

    @property
    def nu_r(self) -> Array:
        """nu_r = R_r^T rho_r' (3.13), body (3,) [m/s]."""
        return self.R_r.T @ self.rho_r_dot

    def position_error(self, rho: Array) -> Array:
        """(4.4) rho_e = R_r^T (rho_r - rho), in the reference body frame [m]."""
        return self.R_r.T @ (self.rho_r - rho)

    def velocity_error(self, R: Array, nu: Array) -> Array:
        """(4.4) nu_e = R_r^T (rho_r' - R nu) = nu_r - R_r^T R nu [m/s]."""
        return self.R_r.T @ (self.rho_r_dot - R @ nu)


def reference_kinematics(path: PathFunction, model: QuadrotorModel, t: Array) -> tuple[Array, Array, Array, Array]:
    """(rho_r, rho_r', R_r, f_r) at t: the part of the reference that the virtual control needs."""
    p0, p1, p2 = time_derivatives(path.position, t, 2)
    r, f_r = thrust_direction_and_magnitude(model, p2)
    return p0, p1, minimal_rotation(r), f_r


def reference_state(path: PathFunction, model: QuadrotorModel, t: Array) -> ReferenceState:
    """The reference state (3.9)-(3.15) at time t.

    rho_r and its first four derivatives come from nested jax.jvp in t. r and f_r/m are the direction and the norm of
    B = g e3 - p2, so their derivatives follow from B' = -p3, B'' = -p4 in closed form (3.12), (A.1)/(A.2),
    (A.15)/(A.16), and omega_r, omega_r' from r's by (3.14), (3.15).
    """
    p0, p1, p2, p3, p4 = time_derivatives(path.position, t, 4)
    r, dr, ddr, n, dn, ddn = unit_vector_jet(model.g * E3.astype(p2.dtype) - p2, -p3, -p4)
    f_r, df, ddf = model.m * n, model.m * dn, model.m * ddn
    omega_r, omega_r_dot = minimal_rotation_rates(r, dr, ddr)
    return ReferenceState(
        rho_r=p0,
        rho_r_dot=p1,
        R_r=minimal_rotation(r),
        omega_r=omega_r,
        omega_r_dot=omega_r_dot,
        f_r=f_r,
        f_r_dot=df,
        f_r_ddot=ddf,
    )


def reference_torque(model: QuadrotorModel, ref: ReferenceState) -> Array:
    """(3.16): tau_r = J omega_r' - S(J omega_r) omega_r [N m]."""
    return model.J @ ref.omega_r_dot - skew(model.J @ ref.omega_r) @ ref.omega_r


def check_feasible(
    path: PathFunction, model: QuadrotorModel, horizon: float, max_thrust: float | None = None
) -> Extremes:
    """Raise InfeasiblePathError unless f_r > 0 and r33 > -1 at every t in [0, horizon] (from the path's extremes:
    closed forms, or a grid that resolves its extremes), and f_r < max_thrust [N] where given (the vehicle's four
    rotors together, jaxquad.model.vehicle.Vehicle.max_total_thrust); else return those extremes.

    Also raises ValueError if the path does not return a finite NED position of shape (3,).
    """
    out = jax.eval_shape(path.position, jnp.zeros(()))
    if out.shape != (3,):
        raise JaxquadError(f"the path must return a position of shape (3,) for a scalar t, got shape {out.shape}")
    ex = extremes(path, model, horizon)
    f_min, t_f, tilt, t_tilt = (float(v) for v in ex[:4])
    if ex.t_not_finite is not None or not (math.isfinite(f_min) and math.isfinite(tilt)):
        where = "" if ex.t_not_finite is None else f" at t = {ex.t_not_finite:.6g} s"
        raise InfeasiblePathError(f"the path or its derivatives are not finite{where}")
    if f_min <= MARGIN * float(model.m * model.g):
        raise InfeasiblePathError(
            f"infeasible path: f_r = {f_min:.3g} N <= 0 at t = {t_f:.6g} s (the path accelerates downwards at g "
            f"or more: free fall cannot be tracked with positive thrust). Slow the path down."
        )
    if tilt <= MARGIN:
        raise InfeasiblePathError(
            f"infeasible path: r33 = {tilt - 1.0:.6g} <= -1 at t = {t_tilt:.6g} s (a descent faster than free fall "
            f"needs the drone upside down, where (3.11) is singular). Slow the path's descent below g."
        )
    f_max = float(ex.f_max)
    if max_thrust is not None and f_max >= (1.0 - MARGIN) * max_thrust:
        raise InfeasiblePathError(
            f"infeasible path: f_r = {f_max:.4g} N at t = {float(ex.t_f_max):.6g} s, more than the vehicle's four "
            f"rotors give together ({max_thrust:.4g} N, {max_thrust / float(model.m * model.g):.3g} times the "
            f"weight {float(model.m * model.g):.4g} N). Slow the path down or shrink it."
        )
    return ex


def make_reference(
    path: PathFunction, model: QuadrotorModel, horizon: float, max_thrust: float | None = None
) -> Reference:
    """Check the path over [0, horizon] (against the vehicle's max_thrust [N] where given) and pair it with f_min
    (for k_inf of (4.14)/(4.15)).

    Raises:
        InfeasiblePathError: f_r <= 0, r33 <= -1 or f_r >= max_thrust somewhere on the horizon.
    """
    f_min = check_feasible(path, model, horizon, max_thrust).f_min
    return Reference(path=path, f_min=jnp.asarray(f_min), horizon=float(horizon))
