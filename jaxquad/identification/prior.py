"""The plants a tuning run draws around an identified one: each member's fitted plant parameters exp(u_hat + z), z
normal with the fit's covariance of u (the logarithms) times plant_sigmas^2 (docs/identification.md, Tuning on it).

The covariance is the pseudo-inverse over the directions the logs fix (jaxquad.identification.fisher), so no draw
moves along a direction they leave open; there, under rotor-speed commands, every plant gives the same motion (a
common scale of m, J, b and the drags), in closed loop too, since the commands keep the vehicle's b.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model.params import QuadrotorModel

Array = jax.Array

PLANT_COMPONENTS = (
    "mass",
    "inertia_x",
    "inertia_y",
    "inertia_z",
    "thrust_coefficient",
    "torque_to_thrust",
    "motor_time_constant",
    "rotor_drag_x",
    "rotor_drag_y",
    "rotor_drag_z",
    "body_drag_x",
    "body_drag_y",
    "body_drag_z",
    "rotor_height",
)
"""The fitted scalars that are plant parameters (the sensors' are the loop's own, and are not drawn)."""


@dataclasses.dataclass(frozen=True)
class PlantPrior:
    """The spread of an identified plant: its plant components and a square root of their covariance in log terms."""

    names: tuple[str, ...]
    root: np.ndarray
    """S, (p, p): S S^T is the covariance of the components' logarithms."""

    @property
    def standard_errors(self) -> np.ndarray:
        """Each component's relative standard error."""
        return np.sqrt(np.sum(self.root**2, axis=1))

    def draw(self, plant: QuadrotorModel, key: Array, size: int, sigmas: float) -> QuadrotorModel:
        """The members' plants (`plant` with a leading member axis of `size`), each component times exp(z_i)."""
        z = sigmas * jax.random.normal(key, (size, len(self.names)), plant.m.dtype) @ jnp.asarray(self.root).T
        f = {n: jnp.exp(z[:, i]) for i, n in enumerate(self.names)}
        one = jnp.ones(size, plant.m.dtype)

        def vec(name):
            return jnp.stack([f.get(f"{name}_{a}", one) for a in "xyz"], axis=1)

        scale = vec("inertia")
        J = plant.J * jnp.sqrt(scale[:, :, None] * scale[:, None, :])
        out = dataclasses.replace(plant, m=plant.m * f.get("mass", one), J=J, J_inv=jnp.linalg.inv(J))
        if plant.aero is not None:
            aero = dataclasses.replace(
                plant.aero,
                rotor_drag=plant.aero.rotor_drag * vec("rotor_drag"),
                body_drag=plant.aero.body_drag * vec("body_drag"),
            )
            out = dataclasses.replace(out, aero=aero)
        p = plant.propulsion
        if p is not None:
            p = dataclasses.replace(
                p,
                b=p.b * f.get("thrust_coefficient", one),
                mixer=p.mixer.at[:, 3].multiply(f.get("torque_to_thrust", one)[:, None]),
                time_constant=p.time_constant * f.get("motor_time_constant", one),
                positions=p.positions.at[:, :, 2].multiply(f.get("rotor_height", one)[:, None]),
            )
            out = dataclasses.replace(out, propulsion=p)
        return out


def plant_prior(names: list[str], covariance, where: str) -> PlantPrior:
    """The PlantPrior of a fit's covariance of u over `names` (identification.json's "covariance"): the block of its
    plant components, its square root by eigendecomposition (a singular block is fine).

    Raises:
        JaxquadError: a matrix that is not square over the names, not finite, or not symmetric positive semi-definite.
    """
    C = np.asarray(covariance, dtype=np.float64)
    if C.shape != (len(names), len(names)) or not np.all(np.isfinite(C)):
        raise JaxquadError(f"{where}: covariance must be a finite {len(names)} x {len(names)} matrix over its names")
    keep = [i for i, n in enumerate(names) if n in PLANT_COMPONENTS]
    C = C[np.ix_(keep, keep)]
    lam, V = np.linalg.eigh(0.5 * (C + C.T))
    if lam.size and (lam[0] < -1e-9 * max(lam[-1], 1e-300) or np.max(np.abs(C - C.T)) > 1e-9 * np.max(np.abs(C))):
        raise JaxquadError(f"{where}: covariance is not symmetric positive semi-definite")
    return PlantPrior(names=tuple(names[i] for i in keep), root=V * np.sqrt(np.maximum(lam, 0.0)))
