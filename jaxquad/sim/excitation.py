"""An identification experiment's excitation: random-phase multisines added to the controller's thrust and torques in
the flight software, before the rotors, so that a logged flight moves every axis (a yaw sweep included) that its
path alone would leave still (jaxquad.identification fits the plant to such logs).

Each of the four channels (f, tau_x, tau_y, tau_z) is sum_k a sqrt(2 / K) sin(2 pi f_k t + phi_k) over K frequencies
f_k spaced logarithmically across [f_lo, f_hi], with random phases phi_k: a signal of
RMS a, flat in power over the band.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError

Array = jax.Array


class Excitation(eqx.Module):
    """The multisines of the four command channels."""

    amplitudes: Array
    """(4, K): each component's amplitude, channels f [N] and tau_x, tau_y, tau_z [N m]."""
    frequencies: Array
    """(K,): the components' frequencies [Hz]."""
    phases: Array
    """(4, K): their phases [rad]."""

    def at(self, t: Array) -> tuple[Array, Array]:
        """(delta_f, delta_tau) added to the commands at time t [s]: [N], (3,) [N m]."""
        s = jnp.sum(self.amplitudes * jnp.sin(2.0 * jnp.pi * self.frequencies[None] * t + self.phases), axis=-1)
        return s[0], s[1:]


def excitation(
    thrust: float = 0.0, torque=(0.0, 0.0, 0.0), band=(0.2, 5.0), components: int = 16, seed: int = 0
) -> Excitation:
    """Multisines of RMS `thrust` [N] on f and `torque` (3,) [N m] on tau over `band` [Hz] in `components` frequencies,
    phases drawn from `seed` (numpy, so that the same seed gives the same experiment everywhere).

    Raises:
        JaxquadError: a negative RMS, a band that is not 0 < f_lo <= f_hi, or fewer than one component.
    """
    rms = np.concatenate([[thrust], np.asarray(torque, dtype=np.float64).reshape(-1)])
    if rms.shape != (4,) or not np.all(np.isfinite(rms)) or np.any(rms < 0):
        raise JaxquadError(
            f"excitation thrust = {thrust!r}, torque = {list(torque)!r}: give an RMS >= 0 [N] and three >= 0 [N m]"
        )
    lo, hi = (float(b) for b in band)
    if not 0 < lo <= hi < np.inf:
        raise JaxquadError(f"excitation band = {list(band)!r} must be [f_lo, f_hi] with 0 < f_lo <= f_hi [Hz]")
    if not (isinstance(components, int) and components >= 1):
        raise JaxquadError(f"excitation components = {components!r} must be a whole number >= 1")
    f = np.geomspace(lo, hi, components)
    phases = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, (4, components))
    amplitudes = rms[:, None] * np.sqrt(2.0 / components) * np.ones((1, components))
    f64 = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))  # noqa: E731
    return Excitation(amplitudes=f64(amplitudes), frequencies=f64(f), phases=f64(phases))
