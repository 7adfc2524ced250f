"""The parameters `jaxquad identify` can fit: plant parameters of [plant] and [vehicle], and sensor constants, each
with the map from an unconstrained coordinate u to its value (docs/identification.md).

A positive parameter is exp(u), so that u moves in relative terms; a bias is TYPICAL * u. Either way a unit step of
u is a comparable change, and the Fisher information in u says how well the logs fix each direction.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model.aerodynamics import Aerodynamics
from jaxquad.model.params import QuadrotorModel
from jaxquad.model.propulsion import Propulsion, propulsion
from jaxquad.model.sensors import SensorModel
from jaxquad.model.vehicle import Vehicle

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One fitted quantity."""

    size: int
    unit: str
    positive: bool
    """exp(u) if positive, else TYPICAL * u."""
    typical: float = 1.0
    """The scale of a bias' coordinate [unit]."""
    doc: str = ""


PARAMETERS: dict[str, Parameter] = {
    "mass": Parameter(1, "kg", True, doc="[plant] mass m"),
    "inertia": Parameter(3, "kg m^2", True, doc="[plant] inertia: the diagonal J_xx, J_yy, J_zz"),
    "thrust_coefficient": Parameter(1, "N/(rad/s)^2", True, doc="[vehicle] thrust_coefficient b"),
    "torque_to_thrust": Parameter(1, "m", True, doc="[vehicle] torque_to_thrust kappa"),
    "motor_time_constant": Parameter(1, "s", True, doc="[plant] motor_time_constant tau_m"),
    "rotor_drag": Parameter(3, "N s/m", True, doc="[plant] rotor_drag D"),
    "body_drag": Parameter(3, "N s^2/m^2", True, doc="[plant] body_drag c_D"),
    "rotor_height": Parameter(1, "m", True, doc="-h: the rotor plane's height above the centre of mass (flapping)"),
    "command_delay": Parameter(1, "s", True, doc="the delay d from a logged command to the rotors acting on it"),
    "gyro_bias": Parameter(3, "rad/s", False, 0.01, "the gyroscope's bias omega_bias (3.21)"),
    "accel_bias": Parameter(3, "m/s^2", False, 0.1, "the accelerometer's bias A_bias (3.18)"),
    "gyro_scale": Parameter(3, "-", True, doc="the gyroscope's scale factors omega_SFCC (3.21)"),
    "accel_scale": Parameter(3, "-", True, doc="the accelerometer's scale factors A_SFCC (3.18)"),
}
"""Everything --fit may name."""
STARTS = {"motor_time_constant": 0.02, "rotor_drag": 1e-3, "body_drag": 1e-4, "command_delay": 2.5e-3}
"""Where a positive parameter that the starting plant lacks (no lag, no drag) starts [its unit]."""
COMPONENTS = {3: ("x", "y", "z")}
"""The names of a vector parameter's components."""


def component_names(names: tuple[str, ...]) -> list[str]:
    """Every scalar of the fitted parameters, in the order of u: 'mass', 'inertia_x', ..."""
    out = []
    for n in names:
        size = PARAMETERS[n].size
        out += [n] if size == 1 else [f"{n}_{a}" for a in COMPONENTS[size]]
    return out


def positive_components(names: tuple[str, ...]) -> np.ndarray:
    """Whether each scalar of component_names(names) is fitted as a logarithm."""
    return np.array([PARAMETERS[n].positive for n in names for _ in range(PARAMETERS[n].size)], dtype=bool)


def check_names(names, flapping: bool) -> tuple[str, ...]:
    """The --fit names, checked, in PARAMETERS' order.

    Raises:
        JaxquadError: none, an unknown or repeated name, or rotor_height on a plant without blade flapping.
    """
    names = [n.strip() for n in names if n.strip()]
    if not names:
        raise JaxquadError(f"--fit names nothing; choose from {', '.join(PARAMETERS)}")
    for n in names:
        if n not in PARAMETERS:
            raise JaxquadError(f"--fit {n!r} is unknown; choose from {', '.join(PARAMETERS)}")
        if names.count(n) > 1:
            raise JaxquadError(f"--fit names {n!r} twice")
    if "rotor_height" in names and not flapping:
        raise JaxquadError(
            "--fit rotor_height: the rotor height acts through blade flapping only; the plant has none ([plant] "
            "blade_flapping = true)"
        )
    return tuple(n for n in PARAMETERS if n in names)


@dataclasses.dataclass(frozen=True)
class PlantSpec:
    """The plant of a fit: the starting plant and sensors, what is fitted, and how values become a plant."""

    names: tuple[str, ...]
    """Fitted parameters, in PARAMETERS' order."""
    start: dict[str, np.ndarray]
    """Every parameter's starting value (fitted or not), (size,) each [its unit]."""
    base: QuadrotorModel
    """The starting plant (mass, gravity, air, rotors)."""
    vehicle: Vehicle
    sensors: SensorModel
    lag: bool
    """Whether the rotor speeds lag their command (a state of each window)."""

    def u0(self) -> np.ndarray:
        """The starting coordinates."""
        return np.concatenate([to_u(n, self.start[n]) for n in self.names]) if self.names else np.zeros(0)

    def values(self, u: Array) -> dict[str, Array]:
        """Every parameter's value at coordinates u (the fitted ones from u, the rest their start)."""
        out = {n: jnp.asarray(v) for n, v in self.start.items()}
        i = 0
        for n in self.names:
            p = PARAMETERS[n]
            out[n] = jnp.exp(u[i : i + p.size]) if p.positive else p.typical * u[i : i + p.size]
            i += p.size
        return out

    def plant(self, v: dict[str, Array]) -> QuadrotorModel:
        """The plant of values v (its rotors always modelled, so that motor commands can drive it)."""
        J = v["inertia"]
        base = self.base
        aero = Aerodynamics(
            rotor_drag=v["rotor_drag"],
            body_drag=v["body_drag"],
            wind=base.aero.wind if base.aero is not None else jnp.zeros(3),
        )
        p0 = base.propulsion if base.propulsion is not None else propulsion(self.vehicle)
        spin = jnp.asarray(np.asarray(self.vehicle.spin, dtype=np.float64))
        positions = p0.positions.at[:, 2].set(-v["rotor_height"][0])
        prop = Propulsion(
            rotors=p0.rotors,  # the command side keeps the vehicle's constants
            b_command=p0.b_command,
            b=v["thrust_coefficient"][0],
            mixer=p0.mixer.at[3].set(v["torque_to_thrust"][0] * spin),
            min_thrust=p0.min_thrust,
            positions=positions,
            time_constant=v["motor_time_constant"][0],
            flapping=p0.flapping,
            lag=self.lag,
        )
        return QuadrotorModel(
            m=v["mass"][0], J=jnp.diag(J), g=base.g, J_inv=jnp.diag(1.0 / J), aero=aero, propulsion=prop
        )


def _torque_to_thrust(p: Propulsion, vehicle: Vehicle) -> float:
    """The rotors' own kappa: their mixer's yaw row over the spin directions."""
    return float(np.asarray(p.mixer[3]) @ np.asarray(vehicle.spin, dtype=np.float64) / 4.0)


def to_u(name: str, value) -> np.ndarray:
    """The coordinates of a parameter's value."""
    p = PARAMETERS[name]
    value = np.asarray(value, dtype=np.float64).reshape(p.size)
    return np.log(value) if p.positive else value / p.typical


def plant_spec(plant: QuadrotorModel, vehicle: Vehicle, sensors: SensorModel, names) -> PlantSpec:
    """The fit of `names` starting from `plant` (a scenario's [plant]), its vehicle and its sensors.

    Raises:
        JaxquadError: a bad name (check_names), or a plant whose inertia is not diagonal.
    """
    flapping = plant.propulsion is not None and plant.propulsion.flapping is not None
    names = check_names(names, flapping)
    J = np.asarray(plant.J)
    if np.any(np.abs(J - np.diag(np.diag(J))) > 0):
        raise JaxquadError("identify fits a diagonal inertia; the starting plant's J has products of inertia")
    p = plant.propulsion
    rotors = p if p is not None else propulsion(vehicle)  # where the rotor plane sits (flapping's h)
    aero = plant.aero
    given: dict[str, Any] = {
        "mass": [float(plant.m)],
        "inertia": np.diag(J),
        "thrust_coefficient": [vehicle.thrust_coefficient if p is None else float(p.b)],
        "torque_to_thrust": [vehicle.torque_to_thrust if p is None else _torque_to_thrust(p, vehicle)],
        "motor_time_constant": [0.0 if p is None or not p.lag else float(p.time_constant)],
        "rotor_drag": np.zeros(3) if aero is None else np.asarray(aero.rotor_drag),
        "body_drag": np.zeros(3) if aero is None else np.asarray(aero.body_drag),
        "rotor_height": [-float(rotors.positions[0, 2])],
        "command_delay": [0.0],
        "gyro_bias": np.asarray(sensors.gyro_bias),
        "accel_bias": np.asarray(sensors.accel_bias),
        "gyro_scale": np.asarray(sensors.gyro_scale),
        "accel_scale": np.asarray(sensors.accel_scale),
    }
    start = {k: np.asarray(v, dtype=np.float64).reshape(PARAMETERS[k].size) for k, v in given.items()}
    for n in names:  # a positive parameter cannot start at 0 in log coordinates
        if PARAMETERS[n].positive and np.any(start[n] <= 0):
            start[n] = np.where(start[n] > 0, start[n], STARTS[n])
    lag = "motor_time_constant" in names or bool(start["motor_time_constant"][0] > 0)
    return PlantSpec(names=names, start=start, base=plant, vehicle=vehicle, sensors=sensors, lag=lag)
