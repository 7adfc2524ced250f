"""The contract every controller fulfils, the tracking errors it reports, and the attitude pieces the controllers
share.

A controller is an equinox Module (its array leaves may be batched or differentiated; its static fields are part of
the compiled program). It sees only ControlArgs (its gains, its own nominal model of the vehicle, the reference), what
it measures (y: jaxquad.model.sensors.Measurement) and its own state c. The plant, the solver and the analyses are
never inside it.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model.params import QuadrotorModel
from jaxquad.model.reference import Reference
from jaxquad.model.sensors import Measurement

Array = jax.Array


class ControlArgs(eqx.Module):
    """What a controller is given besides its measurement and its state, passed once to every method (any leaf may
    carry a batch axis or be differentiated)."""

    gains: Any
    """The controller's gains pytree."""
    model: QuadrotorModel
    """Its nominal model of the vehicle."""
    reference: Reference
    """The path to track and its f_min."""


class TrackingErrors(eqx.Module):
    """The errors of (4.3) at one instant, as a controller defines them, plus its commands."""

    rho_e: Array
    """Position error in the reference body frame (4.4) [m]."""
    nu_e: Array
    """Velocity error (4.4) [m/s] (true, never estimated)."""
    R_e: Array
    """Attitude error (4.24) or (5.12)."""
    omega_e: Array
    """Rate error (4.26) or (5.14) [rad/s]."""
    f: Array
    """Thrust command [N]."""
    tau: Array
    """Torque command [N m]."""


class Controller(eqx.Module):
    """A tracking controller (abstract, in the style of diffrax's AbstractSolver).

    A subclass gives init, law, outputs, state_rate and tracking_errors. One evaluation of law is the whole control
    law at one instant: __call__, errors and any analysis (jaxquad.analysis.lyapunov) read from it, so that nothing
    recomputes the law. The other methods have defaults for a controller whose state needs nothing of them.
    """

    @abc.abstractmethod
    def init(self, args: ControlArgs, y: Measurement) -> Any:
        """The controller state at t0 from the first measurement (an empty array for a controller without state)."""

    @abc.abstractmethod
    def law(self, args: ControlArgs, y: Measurement, c: Any = None) -> Any:
        """Every intermediate quantity of the law at one measurement (a Module of arrays)."""

    @abc.abstractmethod
    def outputs(self, law: Any) -> tuple[Array, Array]:
        """(f, tau) from the law: the thrust [N] and torque [N m] commands."""

    @abc.abstractmethod
    def state_rate(self, law: Any, c: Any) -> Any:
        """c', the time derivative of the controller state c, from the law at c."""

    @abc.abstractmethod
    def tracking_errors(self, law: Any, y: Measurement) -> TrackingErrors:
        """The errors of (4.3) and the commands, from the law (nu_e the true one, for metrics only)."""

    def project(self, c: Any) -> Any:
        """c with its rotations moved back towards SO(3) (after a fixed-step solver step); the identity here."""
        return c

    def start(self, args: ControlArgs, y: Measurement, given: dict[str, Array]) -> Any:
        """The state at t0 with the `given` entries (a scenario's [initial] estimator keys) over init's; None where
        nothing is given: the loop then starts from init.

        Raises:
            JaxquadError: given entries for a controller that has none to take.
        """
        if given:
            raise JaxquadError(f"{type(self).__name__} has no estimator state to start at {sorted(given)}")
        return None

    def batch_start(self, c0: Any, size: int, k_attitude: Array, k_rate: Array, attitude: float, rate: float) -> Any:
        """size starts spread around c0 (a leading batch axis), the attitude and rate estimates drawn in balls of
        radii attitude [rad] and rate [rad/s] from the keys k_attitude and k_rate; None where the start is init's."""
        return None

    @property
    def estimator(self) -> type | None:
        """The Module type of the observer state the controller integrates, its estimates of what it does not
        measure; None for a controller that measures what it uses. Analyses of the estimation key on it
        (jaxquad.analysis.lyapunov)."""
        return None

    def __call__(self, args: ControlArgs, y: Measurement, c) -> tuple[Array, Array, Any]:
        """(f, tau, c'): the commands and the state's rate at a measurement, from one evaluation of the law."""
        law = self.law(args, y, c)
        return (*self.outputs(law), self.state_rate(law, c))

    def errors(self, args: ControlArgs, y: Measurement, c) -> TrackingErrors:
        """The errors of (4.3) and the commands at a measurement."""
        return self.tracking_errors(self.law(args, y, c), y)


def has_state(c: Any) -> bool:
    """Whether a controller state holds anything (state feedback carries an empty array); decided at trace time."""
    return any(leaf.size for leaf in jax.tree.leaves(c))


def attitude_restoring_term(k: Array, R_e: Array) -> Array:
    """sum_i k_i (e_i x R_e^T e_i), the potential-gradient term of (4.29); R_e^T e_i is row i of R_e."""
    eye = jnp.eye(3, dtype=R_e.dtype)
    return k @ jnp.cross(eye, R_e)


def checked_gains(values: dict[str, tuple[Any, tuple[int, ...]]], equations: str) -> dict[str, Array]:
    """name -> (value, shape) as float64 arrays, each checked positive, finite and of its shape; kinf_factor < 1.

    Raises:
        JaxquadError: naming the gain, its value and what (4.14) or the `equations` require.
    """
    out = {}
    for name, (value, shape) in values.items():
        a = np.asarray(value, dtype=np.float64)
        if a.shape != shape:
            raise JaxquadError(f"gain {name} must have shape {shape}, got {a.shape} ({value!r})")
        if not (np.all(np.isfinite(a)) and np.all(a > 0)):
            raise JaxquadError(
                f"gain {name} must be positive and finite, got {a.tolist()}; every gain of {equations} is > 0"
            )
        out[name] = jnp.asarray(a)
    if not float(out["kinf_factor"]) < 1.0:
        raise JaxquadError(
            f"kinf_factor = {float(out['kinf_factor'])} must be < 1 so that the thrust f_r e3 + m u stays positive "
            "(4.14): the thesis uses 0.9 saturated at once and 0.45 per term"
        )
    return out
