"""A flight log written by simulation (`jaxquad simulate --log`): the sampled loop flown sample by sample, its
commands, its sensors' readings, its estimator's output and a motion-capture pose recorded at every sample, in the
format of jaxquad.identification.log. Such logs of a known plant test the fit (jaxquad.identification.fit)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core import so3
from jaxquad.core.errors import JaxquadError
from jaxquad.model.propulsion import propulsion, speed_command
from jaxquad.sim.rollout import with_drawn_gusts
from jaxquad.sim.sampled import initial_carry, sample_step

Array = jax.Array

POSE_NOISE = (1e-3, 1e-3)
"""Motion capture's noise per sample: position sigma [m] and attitude sigma [rad] (a rotation exp(n) on the body side,
n of that sigma per axis), about what a marker-based system reports for a small drone."""


def check_recordable(scenario) -> None:
    """A JaxquadError unless record_flight can log the scenario: a sampled loop of one drone."""
    if scenario.sampling is None:
        raise JaxquadError(
            f"--log records the sampled loop's samples; {scenario.name} has no [sampling] section: add one"
        )
    if scenario.fleet.size:
        raise JaxquadError(f"--log records one drone's flight; {scenario.name} flies a formation")


def record_flight(scenario, pose_noise: tuple[float, float] = POSE_NOISE) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(t, columns) of the scenario's flight, one row per sample of its sampled loop (the nominal start, the first
    noise key): commands f, tau and motor_1..4 (the rotor speeds the plant's rotors are commanded), the pose with
    motion-capture noise, and with the Mambo's sensors their readings and the estimator's pose.

    Raises:
        JaxquadError: a scenario check_recordable refuses, or a flight that left the finite numbers.
    """
    check_recordable(scenario)
    sampling = scenario.sampling
    assert sampling is not None  # checked above
    params = with_drawn_gusts(scenario.params, scenario.simulation.duration)
    n = sampling.samples_per(scenario.simulation.duration, "[simulation] duration")
    key = scenario.noise_keys()[0]
    carry0 = initial_carry(
        scenario.controller, sampling, params, scenario.hardware, scenario.initial, key, scenario.controller_initial
    )
    rotors = params.plant.propulsion if params.plant.propulsion is not None else propulsion(scenario.vehicle)
    mambo = sampling.sensors == "mambo"

    @jax.jit
    def fly(carry0):
        Ts = jnp.asarray(sampling.Ts, carry0.x.rho.dtype)
        sample = sample_step(scenario.controller, sampling, params, scenario.hardware, Ts)

        def one(c, k):
            after = sample(c, k)
            row = {"x": c.x, "f": after.f, "tau": after.tau, "w_c": speed_command(rotors, after.f, after.tau)}
            row["y"] = after.y
            if mambo:
                row["readings"] = after.pending  # taken at t_k under the command acting up to t_k
            kp, kr = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, 1_000_003), k))
            row["pose"] = (
                c.x.rho + pose_noise[0] * jax.random.normal(kp, (3,), c.x.rho.dtype),
                c.x.R @ so3.exp(pose_noise[1] * jax.random.normal(kr, (3,), c.x.rho.dtype)),
            )
            return after, row

        return jax.lax.scan(one, carry0, jnp.arange(n))[1]

    rows = jax.device_get(fly(carry0))
    if not all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(rows)):
        raise JaxquadError(f"{scenario.name}: the flight left the finite numbers; a log of it would hold NaN")
    t = np.arange(n) * sampling.Ts
    rho, R = rows["pose"]
    euler = np.asarray(so3.to_euler(jnp.asarray(R)))
    cols = {
        "f": rows["f"],
        **{f"tau_{a}": rows["tau"][:, i] for i, a in enumerate("xyz")},
        **{f"motor_{i + 1}": rows["w_c"][:, i] for i in range(4)},
        **{a: rho[:, i] for i, a in enumerate("xyz")},
        **{a: euler[:, i] for i, a in enumerate(("roll", "pitch", "yaw"))},
    }
    if mambo:
        r, y = rows["readings"], rows["y"]
        est = np.asarray(so3.to_euler(jnp.asarray(y.R)))
        for i, a in enumerate("xyz"):
            cols |= {f"gyro_{a}": r.gyro[:, i], f"accel_{a}": r.accel[:, i], f"flow_{a}": r.flow[:, i]}
            cols |= {f"est_{a}": y.rho[:, i]}
        cols |= {"altitude": r.sonar, "pressure": r.pressure}
        cols |= {f"est_{a}": est[:, i] for i, a in enumerate(("roll", "pitch", "yaw"))}
    return t, {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}
