"""Rigid-body parameters of the quadrotor: the Parrot Mambo and the Crazyflie 2.1 presets, with a unit and a source on
every field."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model.aerodynamics import Aerodynamics
from jaxquad.model.propulsion import Propulsion

Array = jax.Array


class QuadrotorModel(eqx.Module):
    """Mass, inertia and gravity of a rigid-body quadrotor (3.24), and for a plant the air acting on it and its
    rotors.

    The same class describes the plant and the controller's nominal model, so that the two can differ
    (domain randomisation, model mismatch).
    """

    m: Array
    """Mass [kg]."""
    J: Array
    """Inertia about the centre of mass in body axes, shape (3, 3) [kg m^2]."""
    g: Array
    """Gravitational acceleration along +e3 (NED, down) [m/s^2]."""
    J_inv: Array
    """J^-1, (3, 3) [1/(kg m^2)]: kept beside J so that the vector field does no solve."""
    aero: Aerodynamics | None = None
    """Drag and wind acting on the plant (jaxquad.model.aerodynamics); None for the rigid body in still air, and
    always for the controller's model."""
    propulsion: Propulsion | None = None
    """The plant's rotors (jaxquad.model.propulsion: motor lag, blade flapping); None for ideal rotors, which deliver
    (f, tau) as commanded, and always for the controller's model."""


def make_model(m: float, J, g: float) -> QuadrotorModel:
    """A QuadrotorModel from numbers; J is a (3,) diagonal or a (3, 3) symmetric positive definite matrix.

    Raises:
        JaxquadError: a non-positive mass or gravity, or an inertia that is not symmetric positive definite.
    """
    J = np.asarray(J, dtype=np.float64)
    if J.shape == (3,):
        J = np.diag(J)
    if J.shape != (3, 3):
        raise JaxquadError(f"inertia must have shape (3,) or (3, 3), got {J.shape}")
    if not float(m) > 0:
        raise JaxquadError(f"mass must be positive, got m = {m} kg")
    if not float(g) > 0:
        raise JaxquadError(f"gravity must be positive (NED, +e3 down), got g = {g} m/s^2")
    if not np.allclose(J, J.T) or np.any(np.linalg.eigvalsh(J) <= 0):
        raise JaxquadError(f"inertia must be symmetric positive definite, got J = {J.tolist()} kg m^2")
    return QuadrotorModel(
        m=jnp.asarray(float(m)), J=jnp.asarray(J), g=jnp.asarray(float(g)), J_inv=jnp.asarray(np.linalg.inv(J))
    )


MAMBO_THESIS: dict[str, Any] = dict(m=0.063, J=(5.83e-5, 7.17e-5, 1.0e-4), g=9.81)
"""The Mambo as the thesis gives it (Sec. 3.4): m = 0.063 kg, J = diag(5.83e-5, 7.17e-5, 1e-4) kg m^2,
g = 9.81 m/s^2."""

MAMBO_SIMULINK: dict[str, Any] = dict(m=0.063, J=(5.82857e-5, 7.16914e-5, 1.0e-4), g=9.81)
"""The Mambo of MathWorks' asbQuadcopter model files (tasks/vehicleVars.m); the thesis rounds J to 3 digits."""


CRAZYFLIE_2_1: dict[str, Any] = dict(m=0.027, J=(1.4e-5, 1.4e-5, 2.17e-5), g=9.81)
"""The Bitcraze Crazyflie 2.1: 27 g (Bitcraze's datasheet), J = diag(1.4e-5, 1.4e-5, 2.17e-5) kg m^2 (Foerster's
2015 identification of the Crazyflie 2.0, 1.395e-5, 1.436e-5 and 2.173e-5, rounded)."""

MAMBO_SOURCES: dict[str, dict[str, Any]] = {"thesis": MAMBO_THESIS, "simulink": MAMBO_SIMULINK}
"""The Mambo's numbers by [model] source."""
MODEL_SOURCES: dict[str, dict[str, Any]] = MAMBO_SOURCES | {"crazyflie-2.1": CRAZYFLIE_2_1}
"""Every [model] and [plant] source: the Mambo's and the Crazyflie's (a [vehicle]'s default source)."""


def mambo(source: str = "thesis") -> QuadrotorModel:
    """The Parrot Mambo: source "thesis" (the default, used by every thesis scenario) or "simulink"."""
    if source not in MAMBO_SOURCES:
        raise JaxquadError(f"unknown Mambo parameter source {source!r}; choose one of {sorted(MAMBO_SOURCES)}")
    return make_model(**MAMBO_SOURCES[source])
