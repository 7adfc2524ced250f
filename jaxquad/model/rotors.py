"""A quadrotor's four rotors: (f, tau) mixed to rotor thrusts, each limited to what a rotor gives; and the Mambo's
rotor constants (jaxquad.model.vehicle.MAMBO is made of them).

Constants: asbQuadcopter's tasks/vehicleVars.m (docs/model.md section 8): arm d = 0.0624 m, rotor radius
0.033 m, Ct = 0.0107, Cq = Ct sqrt(Ct / 2), motor command 10..500 times commandToW2Gain 13840.8.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError

Array = jax.Array

ARM = 0.0624
"""Centre-to-rotor distance d [m]."""
RADIUS = 0.033
"""Rotor radius [m]."""
CT = 0.0107
"""Thrust coefficient [-]."""
CQ = CT * np.sqrt(CT / 2.0)
"""Torque coefficient [-]."""
AIR_DENSITY = 1.184
"""rho [kg/m^3]."""
COMMAND_TO_W2 = 13840.8
"""motorsToW2_Gain [(rad/s)^2 per command unit]."""
COMMAND_RANGE = (10.0, 500.0)
"""Motor command limits."""

THRUST_COEFFICIENT = CT * AIR_DENSITY * np.pi * RADIUS**2 * RADIUS**2
"""b: thrust = b omega^2 [N/(rad/s)^2]."""
TORQUE_TO_THRUST = CQ / CT * RADIUS
"""kappa = k/b: a rotor's drag torque per newton of thrust [m]."""
MAX_THRUST = COMMAND_RANGE[1] * COMMAND_TO_W2 * THRUST_COEFFICIENT
"""Thrust of one rotor at full command [N] (0.3266 N)."""

LAYOUT = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
"""Rotor positions in units of d sqrt(2)/2 along body (x forward, y right): front-right, rear-right, rear-left,
front-left (the X layout)."""
DIRECTIONS = (1.0, -1.0, 1.0, -1.0)
"""Spin directions: a rotor of direction s exerts s kappa T on the body about its z axis (down)."""


class Rotors(eqx.Module):
    """A quadrotor's mixer and rotor limits."""

    mixer: Array
    """(4, 4): [f, tau_x, tau_y, tau_z] = mixer @ T for rotor thrusts T [N]."""
    mixer_inverse: Array
    """mixer^-1, computed once (numpy): the rotor thrusts T of a wrench at every sample, evaluation and output sample
    are one 4 x 4 product instead of a linear solve each (an LU factorisation per member and call on the CPU)."""
    max_thrust: Array
    """Upper limit of each rotor [N] (the lower is 0)."""
    smoothing: Array
    """Width of the smooth saturation's corners [N]."""


def make_rotors(
    positions, spin, torque_to_thrust: float, max_thrust: float, smoothing_fraction: float = 0.01
) -> Rotors:
    """The mixer of rotors at `positions` (4, 2) [m] (body x, y) spinning `spin` (+-1 each), with drag torque
    torque_to_thrust per newton [m] and limits [0, max_thrust] [N]; the smooth saturation's corners
    smoothing_fraction of max_thrust wide (jaxquad.model.vehicle.Vehicle.rotors)."""
    if not smoothing_fraction > 0:
        raise JaxquadError(f"smoothing_fraction must be positive, got {smoothing_fraction}")
    pos = np.asarray(positions, dtype=np.float64)
    # Thrust T_i along -z at (x_i, y_i, 0): torque (x_i, y_i, 0) x (0, 0, -T_i) = (-y_i T_i, x_i T_i, 0).
    mixer = np.stack([np.ones(4), -pos[:, 1], pos[:, 0], torque_to_thrust * np.asarray(spin, dtype=np.float64)])
    f64 = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))  # noqa: E731
    return Rotors(
        mixer=f64(mixer),
        mixer_inverse=f64(np.linalg.inv(mixer)),
        max_thrust=f64(max_thrust),
        smoothing=f64(smoothing_fraction * max_thrust),
    )


def smooth_clip(T: Array, upper: Array, width: Array) -> Array:
    """clip(T, 0, upper) with corners rounded by softplus over `width`: smooth, so gradients pass through."""
    return T + width * (jax.nn.softplus(-T / width) - jax.nn.softplus((T - upper) / width))


def apply_rotors(rotors: Rotors, f: Array, tau: Array) -> tuple[Array, Array, Array]:
    """(f, tau) the rotors actually deliver for the commanded (f, tau), and whether any rotor was out of its range."""
    T = rotors.mixer_inverse @ jnp.concatenate([f[None], tau])
    out = jnp.any((T < 0.0) | (T > rotors.max_thrust))
    w = rotors.mixer @ smooth_clip(T, rotors.max_thrust, rotors.smoothing)
    return w[0], w[1:], out
