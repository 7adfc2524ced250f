"""jax.grad of a batch's mean position error with respect to the state-feedback gains, then a few optax steps by
hand on their logarithms (so every gain stays positive).

    python examples/gradient_steps.py [--duration 10] [--steps 5]
"""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import optax

import jaxquad as jq

NAMES = ("k_rho", "k_nu", "k0", "K_omega", "K_R")
"""The gains tuned here (k_inf's factor stays as it is: (4.14) needs it below 1)."""


def problem(duration: float):
    """(value_and_grad of the batch-mean position error [m] as a function of theta = ln(gain / starting gain),
    compiled once; theta at the starting gains)."""
    sc = jq.load("tune-sf", [f"simulation.duration={duration}", "batch.size=16", "batch.position=0.5"])
    x0, gains0 = sc.initial_batch(), sc.params.gains

    def loss(theta):
        gains = dataclasses.replace(gains0, **{n: getattr(gains0, n) * jnp.exp(theta[n]) for n in NAMES})
        run = jq.simulate_batch(sc.controller, sc.simulation, sc.params.with_gains(gains), x0)
        return jnp.mean(run.metrics.mean_position_error)

    # theta placed on every device, as the compiled program returns its gradient: one compile for every step
    return jax.jit(jax.value_and_grad(loss)), jq.replicated({n: jnp.zeros_like(getattr(gains0, n)) for n in NAMES})


def descend(value_and_grad, theta, steps: int) -> list[float]:
    """A few adam steps by hand; returns the loss before each."""
    optimizer = optax.adam(0.05)
    state = optimizer.init(theta)
    history = []
    for i in range(steps):
        value, grad = value_and_grad(theta)
        updates, state = optimizer.update(grad, state)
        theta = optax.apply_updates(theta, updates)
        history.append(float(value))
        print(f"step {i}: mean position error {float(value):.5f} m, dJ/d ln k_rho = {float(grad['k_rho']):+.5f}")
    return history


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="flight length [s]")
    ap.add_argument("--steps", type=int, default=5, help="optimiser steps")
    args = ap.parse_args()
    descend(*problem(args.duration), args.steps)
