"""The plant's rotors (the controller does not know them): the asbQuadcopter rotor block, with blade flapping, and
a first-order motor lag.

The commanded (f, tau) is mixed to rotor thrust commands T_c = M_c^-1 [f; tau] (the vehicle's layout and constants,
jaxquad.model.vehicle: what the flight software assumes), limited smoothly to the vehicle's
[min_rotor_thrust, max_rotor_thrust] (on the Mambo the block's saturation of the motor commands 10 to 500), and taken
to the rotor speed command w_c = sqrt(T_c / b_c) (the block's command to w^2). With a motor lag the rotor speeds are
plant states, w' = (w_c - w) / tau_m (RotorPy's motor model); without, w = w_c. Rotor i at D_i = (x_i, y_i, h) in body
axes gives the thrust b w_i^2 along its tip-path plane, its drag torque s_i k w_i^2 about body z, and the moment
D_i x F_i of its thrust. With flapping off the thrust is along -z and the wrench is M T, the rotors' own mixer M: the
rigid body (3.24) with ideal rotors in range. The rotors' own b and M (their torque-to-thrust ratio) may differ from
the b_c and M_c the commands assume (an identified plant, jaxquad.identification); by default they are the same.

Blade flapping (Prouty; Pounds, Mahony and Corke 2010; the block's and Corke's Robotics Toolbox form): the rotor
hub's velocity relative to the air V_i = v_air + omega x D_i, the advance ratio mu = ||V_i,xy|| / (w R) and the inflow
ratio lambda_c = V_i,z / (w R) tilt the tip-path plane by

    beta = ((8/3 theta_0 + 2 theta_1) - 2 lambda_c) mu / (1 - mu^2 / 2) back along V_i,xy (flap-back),
    a_1s = beta cos(j) - (16 / gamma) q / w,    b_1s = -beta sin(j) - (16 / gamma) p / w,

j the azimuth of V_i,xy, gamma = rho a c R^4 / I_b the Lock number; the thrust is
b w^2 (-cos b_1s sin a_1s, sin b_1s, -cos a_1s cos b_1s). beta cos j and beta sin j are written with V_i,x and V_i,y
directly, so that hover (V_i,xy = 0) has finite derivatives.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model.rotors import AIR_DENSITY, RADIUS, Rotors, smooth_clip
from jaxquad.model.vehicle import MAMBO, Vehicle

Array = jax.Array

ROTOR_HEIGHT = -0.015876
"""h: the rotor plane's offset along body z [m] (above the centre of mass; vehicleVars.m Airframe.h)."""
THETA_0 = np.deg2rad(14.6)
"""Blade root pitch theta_0 [rad] (vehicleVars.m Rotor.theta0)."""
THETA_1 = np.deg2rad(6.8) - THETA_0
"""Blade twist theta_1 = theta_tip - theta_0 [rad] (Rotor.thetaTip 6.8 deg)."""
LIFT_SLOPE, CHORD, BLADE_MASS = 5.5, 0.008, 3.75e-4
"""Blade lift slope a [1/rad], chord c [m] and mass [kg] (Rotor.a, Rotor.chord, Rotor.bladeMass)."""
LOCK_NUMBER = AIR_DENSITY * LIFT_SLOPE * CHORD * RADIUS**4 / (BLADE_MASS * RADIUS**2 / 4.0)
"""gamma = rho a c R^4 / I_b with I_b = m_b R^2 / 4 (Rotor.lock; hub inertia 0): 0.605."""


class Flapping(eqx.Module):
    """The blade-flapping constants of the rotor block."""

    lock: Array
    """gamma, the Lock number [-]."""
    pitch: Array
    """8/3 theta_0 + 2 theta_1 [rad]."""
    radius: Array
    """Rotor radius R [m]."""


class Propulsion(eqx.Module):
    """The plant's four rotors: the command side's mixer, limits and thrust coefficient, the rotors' own, their
    positions, and optionally the motor lag and the blade flapping."""

    rotors: Rotors
    """The command side: M_c, its inverse and the thrust limits (the vehicle's)."""
    b_command: Array
    """b_c: the thrust per squared rotor speed that the speed command assumes [N/(rad/s)^2]."""
    b: Array
    """b: the rotors' own thrust per squared rotor speed [N/(rad/s)^2]."""
    mixer: Array
    """M, (4, 4): the rotors' own map from rotor thrusts to (f, tau) (its last row their torque-to-thrust ratio)."""
    min_thrust: Array
    """The thrust of the lowest motor command [N] (the upper limit is rotors.max_thrust)."""
    positions: Array
    """D_i, (4, 3): the rotor hubs in body axes [m], rows in the mixer's order."""
    time_constant: Array
    """tau_m of the motor lag [s] (unused without lag)."""
    flapping: Flapping | None
    """The flapping constants, or None for thrust along -z."""
    lag: bool = eqx.field(static=True, default=False)
    """Whether the rotor speeds lag their command (plant state w)."""


def propulsion(vehicle: Vehicle = MAMBO, motor_time_constant: float = 0.0, blade_flapping: bool = False) -> Propulsion:
    """The vehicle's rotors (jaxquad.model.vehicle) with a motor lag of motor_time_constant [s] (0: none) and, if
    blade_flapping, the rotor block's flapping (the Mambo's blades only).

    Raises:
        JaxquadError: a negative time constant, or flapping on a vehicle whose blades are not the Mambo's.
    """
    if not motor_time_constant >= 0:
        raise JaxquadError(f"motor_time_constant must be >= 0 s, got {motor_time_constant}")
    if blade_flapping and vehicle.name != MAMBO.name:
        raise JaxquadError(
            f"blade_flapping needs the blade constants (Lock number, pitch, radius), known here for the Mambo only, "
            f"not the {vehicle.name}: set [plant] blade_flapping = false"
        )
    positions = np.concatenate([vehicle.positions, np.full((4, 1), ROTOR_HEIGHT)], axis=1)
    f64 = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))  # noqa: E731
    flapping = Flapping(lock=f64(LOCK_NUMBER), pitch=f64(8.0 / 3.0 * THETA_0 + 2.0 * THETA_1), radius=f64(RADIUS))
    rotors = vehicle.rotors()
    return Propulsion(
        rotors=rotors,
        b_command=f64(vehicle.thrust_coefficient),
        b=f64(vehicle.thrust_coefficient),
        mixer=rotors.mixer,
        min_thrust=f64(vehicle.min_rotor_thrust),
        positions=f64(positions),
        time_constant=f64(motor_time_constant),
        flapping=flapping if blade_flapping else None,
        lag=motor_time_constant > 0,
    )


def speed_command(p: Propulsion, f: Array, tau: Array) -> Array:
    """w_c, (4,): the rotor speeds that the command side takes to deliver (f, tau) (M_c, b_c), each rotor's thrust
    limited smoothly to [min_thrust, max_thrust] [rad/s]."""
    T = p.rotors.mixer_inverse @ jnp.concatenate([f[None], tau]) - p.min_thrust
    T_c = p.min_thrust + smooth_clip(T, p.rotors.max_thrust - p.min_thrust, p.rotors.smoothing)
    return jnp.sqrt(T_c / p.b_command)


def hover_speeds(p: Propulsion, weight: Array) -> Array:
    """The rotor speeds commanded for `weight` [N] with no torque, the motor lag's rest (a drone resting on the
    ground) [rad/s]."""
    return speed_command(p, weight, jnp.zeros(3, weight.dtype))


def motor_rate(p: Propulsion, w: Array, w_c: Array) -> Array:
    """w' = (w_c - w) / tau_m."""
    return (w_c - w) / p.time_constant


def _thrust_directions(fl: Flapping, positions: Array, w: Array, v_air: Array, omega: Array) -> Array:
    """(4, 3): each rotor's unit thrust direction in body axes, its tip-path plane tilted by a_1s, b_1s."""
    V = v_air[None] + jnp.cross(omega[None], positions)  # hub velocities relative to the air
    wR = w * fl.radius
    mu2 = (V[:, 0] ** 2 + V[:, 1] ** 2) / wR**2
    flap = (fl.pitch - 2.0 * V[:, 2] / wR) / (1.0 - mu2 / 2.0) / wR  # beta / ||V_xy||
    a1s = flap * V[:, 0] - 16.0 / fl.lock * omega[1] / w
    b1s = -flap * V[:, 1] - 16.0 / fl.lock * omega[0] / w
    return jnp.stack([-jnp.cos(b1s) * jnp.sin(a1s), jnp.sin(b1s), -jnp.cos(a1s) * jnp.cos(b1s)], axis=1)


def rotor_wrench(p: Propulsion, w: Array, v_air: Array, omega: Array) -> tuple[Array, Array]:
    """(F, tau) in body axes [N], [N m] of rotors spinning at w, with v_air the body's velocity relative to the air
    and omega its rate (both used by the flapping only)."""
    T = p.b * w**2
    if p.flapping is None:
        wrench = p.mixer @ T
        return jnp.concatenate([jnp.zeros(2, T.dtype), -wrench[:1]]), wrench[1:]
    F = T[:, None] * _thrust_directions(p.flapping, p.positions, w, v_air, omega)
    drag = p.mixer[3] @ T  # s_i kappa T_i = s_i k w_i^2 about body z
    tau = jnp.sum(jnp.cross(p.positions, F), axis=0) + jnp.concatenate([jnp.zeros(2, T.dtype), drag[None]])
    return jnp.sum(F, axis=0), tau
