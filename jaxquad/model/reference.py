"""Reference paths rho_r(t) and the reference dynamics (3.7)-(3.16) of a four times differentiable path.

Every time derivative (rho_r' to rho_r'''', R_r', omega_r, omega_r', f_r', f_r'') comes from jax.jvp; nothing is
differentiated by hand.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.jets import flow_derivatives, time_derivatives
from jaxquad.core.so3 import skew, vee
from jaxquad.model.dynamics import E3
from jaxquad.model.params import QuadrotorModel

Array = jax.Array


class InfeasiblePathError(ValueError):
    """The path asks for a thrust the quadrotor cannot give (f_r <= 0, or upside down: r33 <= -1)."""


class Circle(eqx.Module):
    """rho_r = [cx + a cos(w t), cy + a sin(w t), z_sign (h + b sin(w t))] [m]; (3.8) is a = b = w = 1, h = 1.5, z_sign = -1."""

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

    def thrust_min(self, model: QuadrotorModel, horizon: float) -> Array:
        """min_t f_r = m sqrt(a^2 w^4 + max(g - |b| w^2, 0)^2), over all t."""
        w2 = self.rate**2
        return model.m * jnp.sqrt((self.radius * w2) ** 2 + jnp.maximum(model.g - jnp.abs(self.z_amplitude) * w2, 0.0) ** 2)


class Hover(eqx.Module):
    """rho_r constant."""

    point: Array
    """The hover point, NED (3,) [m]."""

    def position(self, t: Array) -> Array:
        return self.point + 0.0 * t

    def thrust_min(self, model: QuadrotorModel, horizon: float) -> Array:
        return model.m * model.g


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

    def thrust_min(self, model: QuadrotorModel, horizon: float) -> Array:
        period = 2.0 * jnp.pi / self.rate
        return _grid_thrust_min(self, model, jnp.linspace(0.0, period, 4097))


class UserPath(eqx.Module):
    """Any four times differentiable user function t -> rho_r(t) (NED, (3,) [m]), written in jax.numpy."""

    fn: Callable[[Array], Array] = eqx.field(static=True)

    def position(self, t: Array) -> Array:
        return self.fn(t)

    def thrust_min(self, model: QuadrotorModel, horizon: float) -> Array:
        return _grid_thrust_min(self, model, jnp.linspace(0.0, horizon, 20001))


Path = Circle | Hover | Lemniscate | UserPath


def circle(center=(0.0, 0.0), radius=1.0, rate=1.0, altitude=1.5, z_amplitude=1.0, z_sign=-1.0) -> Circle:
    """The circle family; the defaults are the thesis' path (3.8)."""
    if float(z_sign) not in (-1.0, 1.0):
        raise ValueError(f"z_sign must be -1 or +1, got {z_sign}")
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return Circle(f(center), f(radius), f(rate), f(altitude), f(z_amplitude), f(z_sign))


def hover(point=(0.0, 0.0, -1.0)) -> Hover:
    return Hover(jnp.asarray(point, dtype=jnp.float64))


def lemniscate(center=(0.0, 0.0), radius=1.0, rate=0.5, altitude=1.5, z_sign=-1.0) -> Lemniscate:
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return Lemniscate(f(center), f(radius), f(rate), f(altitude), f(z_sign))


class Reference(eqx.Module):
    """What a tracking controller is given of the task: the path, and f_min = min_t f_r for k_inf (4.14)/(4.15)."""

    path: Path
    f_min: Array
    """min over the horizon of f_r [N]."""
    horizon: float = eqx.field(static=True)
    """The end of the interval [0, horizon] [s] that the path was checked over and f_min taken on."""

    def check_covers(self, duration: float) -> None:
        """Raise ValueError unless a flight of `duration` seconds stays within the horizon (the two are given apart:
        make_reference's horizon and Simulation.duration)."""
        if duration > self.horizon * (1.0 + 1e-12):
            raise ValueError(
                f"the flight lasts {duration} s but its reference was checked and f_min taken over [0, {self.horizon}] s "
                f"only: build it with make_reference(path, model, horizon={duration}) (or load the scenario with "
                f"simulation.duration = {duration})"
            )


def thrust_direction_and_magnitude(model: QuadrotorModel, rho_r_ddot: Array) -> tuple[Array, Array]:
    """(3.10), (3.12): f_r = m ||g e3 - rho_r''|| and r = R_r e3 = (g e3 - rho_r'')/||g e3 - rho_r''||."""
    B = model.g * E3.astype(rho_r_ddot.dtype) - rho_r_ddot
    nB = jnp.linalg.norm(B)
    return B / nB, model.m * nB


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


def reference_kinematics(path: Path, model: QuadrotorModel, t: Array) -> tuple[Array, Array, Array, Array]:
    """(rho_r, rho_r', R_r, f_r) at t: the part of the reference that the virtual control needs."""
    p0, p1, p2 = time_derivatives(path.position, t, 2)
    r, f_r = thrust_direction_and_magnitude(model, p2)
    return p0, p1, minimal_rotation(r), f_r


def reference_state(path: Path, model: QuadrotorModel, t: Array) -> ReferenceState:
    """The reference state (3.9)-(3.15) at time t.

    rho_r and its first four derivatives come from nested jax.jvp in t. R_r and f_r depend on t only through
    p2 = rho_r'', so their first two derivatives are jvps along (p2, p3)' = (p3, p4).
    """
    p0, p1, p2, p3, p4 = time_derivatives(path.position, t, 4)

    def attitude_and_thrust(jet):
        r, f_r = thrust_direction_and_magnitude(model, jet[0])
        return minimal_rotation(r), f_r

    (R_r, f_r), (dR, df), (ddR, ddf) = flow_derivatives(attitude_and_thrust, (p2, p3), lambda jet: (jet[1], p4), 2)
    return ReferenceState(
        rho_r=p0,
        rho_r_dot=p1,
        R_r=R_r,
        omega_r=vee(R_r.T @ dR),
        # S(omega_r') = R_r'^T R_r' + R_r^T R_r''; the first term is symmetric, so vee keeps only the second.
        omega_r_dot=vee(R_r.T @ ddR),
        f_r=f_r,
        f_r_dot=df,
        f_r_ddot=ddf,
    )


def reference_torque(model: QuadrotorModel, ref: ReferenceState) -> Array:
    """(3.16): tau_r = J omega_r' - S(J omega_r) omega_r [N m]."""
    return model.J @ ref.omega_r_dot - skew(model.J @ ref.omega_r) @ ref.omega_r


@jax.jit
def _feasibility_samples(path: Path, model: QuadrotorModel, ts: Array):
    """(rho_r, r33, f_r) at each of ts."""

    def at(t):
        p0, _, R_r, f_r = reference_kinematics(path, model, t)
        return p0, R_r[2, 2], f_r

    return jax.vmap(at)(ts)


@jax.jit
def feasibility_margins(paths: Path, model: QuadrotorModel, ts: Array) -> tuple[Array, Array, Array]:
    """For a batch of paths (leading axis on every leaf): min over ts of f_r / (m g) and of 1 + r33, and whether
    the path is finite at every t; check_feasible's tests for many paths at once, 64 paths at a time."""

    def one(path):
        p0, r33, f_r = _feasibility_samples(path, model, ts)
        finite = jnp.all(jnp.isfinite(p0)) & jnp.all(jnp.isfinite(f_r))
        return jnp.min(f_r) / (model.m * model.g), jnp.min(1.0 + r33), finite

    return jax.lax.map(one, paths, batch_size=64)


def _grid_thrust_min(path: Path, model: QuadrotorModel, ts: Array) -> Array:
    return jnp.min(_feasibility_samples(path, model, ts)[2])


def check_feasible(path: Path, model: QuadrotorModel, horizon: float, n: int = 3001, margin: float = 1e-6) -> None:
    """Raise InfeasiblePathError unless f_r > 0 and r33 > -1 on a grid of n times over [0, horizon].

    Also raises ValueError if the path does not return a finite NED position of shape (3,).
    """
    out = jax.eval_shape(path.position, jnp.zeros(()))
    if out.shape != (3,):
        raise ValueError(f"the path must return a position of shape (3,) for a scalar t, got shape {out.shape}")
    ts = jnp.linspace(0.0, float(horizon), n)
    p0, r33, f_r = (np.asarray(a) for a in _feasibility_samples(path, model, ts))
    ts = np.asarray(ts)
    scale = float(model.m * model.g)
    bad = ~np.isfinite(p0).all(axis=1) | ~np.isfinite(f_r)
    if bad.any():
        i = int(np.argmax(bad))
        raise InfeasiblePathError(f"the path or its derivatives are not finite at t = {ts[i]:.6g} s")
    low = f_r <= margin * scale
    if low.any():
        i = int(np.argmax(low))
        raise InfeasiblePathError(
            f"infeasible path: f_r = {f_r[i]:.3g} N <= 0 at t = {ts[i]:.6g} s (the path accelerates downwards at g "
            f"or more: free fall cannot be tracked with positive thrust). Slow the path down."
        )
    flipped = 1.0 + r33 <= margin
    if flipped.any():
        i = int(np.argmax(flipped))
        raise InfeasiblePathError(
            f"infeasible path: r33 = {r33[i]:.6g} <= -1 at t = {ts[i]:.6g} s (a descent faster than free fall needs "
            f"the drone upside down, where (3.11) is singular). Slow the path's descent below g."
        )


def make_reference(path: Path, model: QuadrotorModel, horizon: float) -> Reference:
    """Check the path over [0, horizon] and pair it with f_min (for k_inf of (4.14)/(4.15)).

    Raises:
        InfeasiblePathError: f_r <= 0 or r33 <= -1 somewhere on the horizon.
    """
    check_feasible(path, model, horizon)
    return Reference(path=path, f_min=jnp.asarray(path.thrust_min(model, horizon)), horizon=float(horizon))
