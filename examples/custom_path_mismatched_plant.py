"""Your own path, flown by a plant the controller does not know exactly: a climbing figure with a 20 % heavier drone
and a 10 % larger inertia, under the state-feedback gains of Table 4.2 and its nominal Mambo model.

    python examples/custom_path_mismatched_plant.py [--duration 20]
"""

import argparse

import jax.numpy as jnp
import numpy as np

import jaxquad as jq


def path(t):
    """rho_r(t), NED [m]: a 1 m circle at 0.5 rad/s, climbing from 1 m at 5 cm/s; any jax.numpy function of t that
    is four times differentiable."""
    return jnp.stack([jnp.cos(0.5 * t), jnp.sin(0.5 * t), -1.0 - 0.05 * t])


def main(duration: float = 20.0) -> dict:
    model = jq.mambo()  # what the controller assumes
    plant = jq.make_model(m=1.2 * model.m, J=1.1 * model.J, g=model.g)  # what actually flies
    reference = jq.make_reference(jq.UserPath(path), model, duration)  # checks f_r > 0, finds f_min for k_inf
    x0 = jq.PlantState(rho=jnp.array([1.0, 0.0, 0.0]), nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    sim = jq.Simulation(duration=duration, solver="dopri5", output_dt=0.05)
    results = {}
    for name, flown in (("nominal plant", model), ("heavier plant", plant)):
        params = jq.LoopParams(gains=jq.thesis_gains(k0=10.0), plant=flown, model=model, reference=reference)
        run = jq.simulate(jq.StateFeedback("joint"), sim, params, x0)
        e = np.asarray(run.series.position_error)
        results[name] = {"mean_position_error": float(run.metrics.mean_position_error), "final_error": float(e[-1])}
        print(
            f"{name:>14}: mean position error {results[name]['mean_position_error']:.4f} m, "
            f"final {results[name]['final_error']:.4f} m"
        )
    return results


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="flight length [s]")
    main(ap.parse_args().duration)
