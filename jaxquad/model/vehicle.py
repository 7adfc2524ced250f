"""A quadrotor's airframe and rotors: arm, layout, spin directions, rotor coefficients and limits, motor lag; the
Mambo and the Crazyflie 2.1 as presets.

A Vehicle is host-side data (scenario files give it as [vehicle], docs/model.md section 14). It makes the rotors of
the sampled loop (jaxquad.model.rotors), the plant's rotor block (jaxquad.model.propulsion) and the thrust limits that
feasibility and the effort metrics count. Its nominal mass and inertia are a [model] source (jaxquad.model.params).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model import rotors as mambo

LAYOUTS = ("x", "+")
"""'x': rotors at d sqrt(2)/2 (+-1, +-1) (front-right, rear-right, rear-left, front-left); '+': at d (1, 0), (0, 1),
(-1, 0), (0, -1) (front, right, rear, left); body x forward, y right."""
_UNIT_POSITIONS = {
    "x": np.sqrt(2.0) / 2.0 * np.asarray(mambo.LAYOUT),
    "+": np.asarray(((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))),
}


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """A quadrotor's rotors and airframe ([vehicle] keys); every number SI."""

    name: str
    source: str
    """The [model] source of its nominal mass and inertia (jaxquad.model.params.MODEL_SOURCES)."""
    arm: float
    """d: centre-to-rotor distance [m]."""
    layout: str
    """'x' or '+' (LAYOUTS)."""
    spin: tuple[float, ...]
    """s_i = +-1 per rotor in the layout's order: rotor i exerts s_i kappa T_i on the body about its z axis (down)."""
    thrust_coefficient: float
    """b: T = b w^2 [N/(rad/s)^2] (the rotor speeds of a motor lag and of blade flapping)."""
    torque_to_thrust: float
    """kappa = k / b: a rotor's drag torque per newton of thrust [m]."""
    min_rotor_thrust: float
    """A rotor's least thrust [N] (the plant's rotor block; the sampled loop's rotors limit at 0)."""
    max_rotor_thrust: float
    """A rotor's largest thrust [N]; the top rotor speed is sqrt(max_rotor_thrust / b)."""
    motor_time_constant: float
    """tau_m of the motor lag w' = (w_c - w) / tau_m [s] (0: none); the plant flies it unless [plant] says otherwise."""

    def __post_init__(self):
        for name in ("arm", "thrust_coefficient", "torque_to_thrust", "max_rotor_thrust"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and not isinstance(value, bool) and 0 < value < math.inf):
                raise JaxquadError(f"[vehicle] {name} = {value!r} must be a positive, finite number")
        for name in ("min_rotor_thrust", "motor_time_constant"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value < math.inf):
                raise JaxquadError(f"[vehicle] {name} = {value!r} must be a finite number >= 0")
        if self.min_rotor_thrust >= self.max_rotor_thrust:
            raise JaxquadError(
                f"[vehicle] min_rotor_thrust = {self.min_rotor_thrust!r} N must lie below max_rotor_thrust = "
                f"{self.max_rotor_thrust!r} N"
            )
        if self.layout not in LAYOUTS:
            raise JaxquadError(f"[vehicle] layout = {self.layout!r} is unknown; choose one of {LAYOUTS}")
        spin = tuple(self.spin) if isinstance(self.spin, list | tuple) else ()
        if len(spin) != 4 or any(s not in (1, -1) or isinstance(s, bool) for s in spin) or sum(spin) != 0:
            raise JaxquadError(
                f"[vehicle] spin = {self.spin!r} must be four of +1 and -1, two of each (the drag torques cancel "
                f"at hover), e.g. [1, -1, 1, -1]"
            )
        object.__setattr__(self, "spin", tuple(float(s) for s in spin))

    @property
    def positions(self) -> np.ndarray:
        """(4, 2): the rotor hubs' (x, y) in body axes [m], in the layout's order."""
        return self.arm * _UNIT_POSITIONS[self.layout]

    @property
    def max_total_thrust(self) -> float:
        """The most thrust the four rotors give together, with no torque [N]."""
        return 4.0 * self.max_rotor_thrust

    @property
    def max_rotor_speed(self) -> float:
        """sqrt(max_rotor_thrust / b) [rad/s]."""
        return float(np.sqrt(self.max_rotor_thrust / self.thrust_coefficient))

    def table(self) -> dict:
        """The vehicle as resolved [vehicle] keys (plain values: the spin as a list)."""
        values = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        return {"name": self.name} | {k: v for k, v in values.items() if k not in ("name", "source")}

    def rotors(self, smoothing_fraction: float = 0.01) -> mambo.Rotors:
        """The mixer and limits of jaxquad.model.rotors."""
        return mambo.make_rotors(
            self.positions, self.spin, self.torque_to_thrust, self.max_rotor_thrust, smoothing_fraction
        )


MAMBO = Vehicle(
    name="mambo",
    source="thesis",
    arm=mambo.ARM,
    layout="x",
    spin=mambo.DIRECTIONS,
    thrust_coefficient=mambo.THRUST_COEFFICIENT,
    torque_to_thrust=mambo.TORQUE_TO_THRUST,
    min_rotor_thrust=mambo.COMMAND_RANGE[0] * mambo.COMMAND_TO_W2 * mambo.THRUST_COEFFICIENT,
    max_rotor_thrust=mambo.MAX_THRUST,
    motor_time_constant=0.0,
)
"""The Parrot Mambo of MathWorks' asbQuadcopter model (tasks/vehicleVars.m; jaxquad.model.rotors): motor commands 10
to 500, no motor lag (the Simulink model has none)."""

CRAZYFLIE_THRUST_COEFFICIENT = 2.3e-8
"""b of the Crazyflie 2.x [N/(rad/s)^2] (RotorPy's crazyflie_params, after Foerster 2015)."""
CRAZYFLIE = Vehicle(
    name="crazyflie-2.1",
    source="crazyflie-2.1",
    arm=0.046,
    layout="x",
    spin=(1.0, -1.0, 1.0, -1.0),
    thrust_coefficient=CRAZYFLIE_THRUST_COEFFICIENT,
    torque_to_thrust=7.8e-10 / CRAZYFLIE_THRUST_COEFFICIENT,
    min_rotor_thrust=0.0,
    max_rotor_thrust=CRAZYFLIE_THRUST_COEFFICIENT * 2500.0**2,
    motor_time_constant=0.005,
)
"""The Bitcraze Crazyflie 2.1 (docs/model.md section 14): arm 46 mm (92 mm motor to motor), X layout; b = 2.3e-8
N/(rad/s)^2, k = 7.8e-10 N m/(rad/s)^2, rotor speeds 0 to 2500 rad/s (0.144 N a rotor) and tau_m = 5 ms, RotorPy's
crazyflie_params (Folk et al. 2023), which cites Foerster's 2015 identification of the Crazyflie 2.0."""

VEHICLES = {v.name: v for v in (MAMBO, CRAZYFLIE)}
"""The vehicle presets by [vehicle] name."""


def vehicle(name: str = "mambo", **overrides) -> Vehicle:
    """The preset `name` with some of its numbers replaced ([vehicle] keys).

    Raises:
        JaxquadError: an unknown name or key, or a value out of range (the message names it).
    """
    if name not in VEHICLES:
        raise JaxquadError(f"[vehicle] name = {name!r} is unknown; choose one of {sorted(VEHICLES)}")
    keys = {f.name for f in dataclasses.fields(Vehicle)} - {"name", "source"}
    unknown = sorted(set(overrides) - keys)
    if unknown:
        raise JaxquadError(f"[vehicle] unknown key(s) {unknown}; choose among {sorted(keys)}")
    return dataclasses.replace(VEHICLES[name], **overrides)
