"""Sampled-data loop throughput: simulated seconds per wall second against batch size, ideal against Mambo sensors,
the rigid body against the richer plant of mambo-real-6.1 (rotor block with flapping, motor lag, drag, gusts), and the
cost per sample of each stage (sensors, estimator chain, controller, plant substeps).

State feedback thesis-6.1 over 2 s at Ts = 5 ms, 4 RK4 plant substeps, float64; batch split over all CPU cores as JAX
devices, members drawn around the thesis' start, one noise stream each. Stage costs: each stage alone, vmapped over the
batch and repeated over 200 samples in a lax.scan, per member and sample. Compile time is measured apart; run times are
the best of repeats.

    python benchmarks/sampled.py [--quick] [--batch-sizes 1 64 1024 4096] [--out benchmarks/results/sampled.json]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.control.base import ControlArgs
from jaxquad.model.dynamics import plant_vector_field
from jaxquad.model.estimators import MamboEstimator
from jaxquad.model.sensors import exact_measurement, read_sensors
from jaxquad.sim.batch import simulate_sampled_batch
from jaxquad.sim.integrators import rk4_step
from jaxquad.sim.settings import Sampling, Simulation, mambo_hardware

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import time_best, write_results  # noqa: E402

STAGE_SAMPLES = 200


def throughput(sc, sensors: str, B: int, duration: float, repeats: int, plant: str = "rigid") -> dict:
    smp = Sampling(sensors=sensors, rotors=sensors == "mambo")
    sim = Simulation(duration=duration, output_dt=0.05)
    sc_b = load("thesis-6.1", [f"batch.size={B}", "batch.position=0.5", "batch.velocity=0.5", "batch.attitude=0.3"])
    args = (
        sc.controller,
        sim,
        smp,
        sc.params,
        mambo_hardware(smp),
        sc_b.initial_batch(),
        jax.random.split(jax.random.key(0), B),
    )
    t0 = time.perf_counter()
    compiled = simulate_sampled_batch.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    run_s = time_best(lambda: compiled(*args), repeats)
    out = compiled(*args)
    samples = duration / smp.Ts
    return {
        "sensors": sensors,
        "plant": plant,
        "batch": B,
        "duration_s": duration,
        "compile_s": compile_s,
        "run_s": run_s,
        "sim_seconds_per_wall_second": B * duration / run_s,
        "member_samples_per_second": B * samples / run_s,
        "diverged": int(jnp.sum(out.metrics.diverged)),
    }


def stage_costs(sc, B: int, repeats: int) -> dict:
    """Microseconds per member and sample of each stage of the Mambo loop."""
    smp = Sampling(sensors="mambo")
    hw = mambo_hardware(smp)
    p, x = sc.params, sc.initial
    xs = jax.tree.map(lambda a: jnp.broadcast_to(a, (B, *a.shape)), x)
    keys = jax.random.split(jax.random.key(0), B)
    f, tau = jnp.asarray(0.6), jnp.zeros(3)
    est = MamboEstimator(calibration=hw.calibration, Ts=jnp.asarray(smp.Ts))
    r0 = read_sensors(hw.sensors, p.plant, jnp.zeros(()), x, f, tau, keys[0])
    e0 = jax.tree.map(lambda a: jnp.broadcast_to(a, (B, *a.shape)), est.init(r0, x.rho, x.R))
    readings = jax.vmap(lambda z, k: read_sensors(hw.sensors, p.plant, jnp.zeros(()), z, f, tau, k))(xs, keys)
    y = jax.vmap(lambda z: exact_measurement(jnp.zeros(()), z))(xs)
    c = jnp.zeros((B, 0))
    h = smp.Ts / smp.plant_substeps

    def repeat(step, carry):
        return jax.lax.scan(lambda s, i: (step(s, i), None), carry, jnp.arange(STAGE_SAMPLES))[0]

    def sensors(acc, i):
        r = jax.vmap(
            lambda z, k: read_sensors(hw.sensors, p.plant, jnp.zeros(()), z, f, tau, jax.random.fold_in(k, i))
        )(xs, keys)
        return acc + r.accel

    def estimator(e, i):
        return jax.vmap(lambda s, r: est.update(s, r, i * smp.Ts)[1])(e, readings)

    def controller(acc, i):
        y_i = eqx.tree_at(lambda m: m.t, y, jnp.full((B,), i * smp.Ts))  # a new time each sample: nothing to hoist
        f_i, tau_i, _ = jax.vmap(lambda m, s: sc.controller(ControlArgs(p.gains, p.model, p.reference), m, s))(y_i, c)
        return acc + f_i + jnp.sum(tau_i, axis=-1)  # both outputs used: no part of the law is dead code

    def plant(z, i):
        field = lambda t, q: plant_vector_field(p.plant, q, f, tau)  # noqa: E731
        substeps = lambda a: jax.lax.fori_loop(0, smp.plant_substeps, lambda j, b: rk4_step(field, j * h, b, h), a)  # noqa: E731
        return jax.vmap(substeps)(z)

    stages = {
        "sensors": (sensors, jnp.zeros((B, 3))),
        "estimator": (estimator, e0),
        "controller": (controller, jnp.zeros(B)),
        "plant (4 RK4 substeps)": (plant, xs),
    }
    out = {}
    for name, (step, carry) in stages.items():
        fn = eqx.filter_jit(lambda carry, step=step: repeat(step, carry))
        jax.block_until_ready(fn(carry))
        out[name] = 1e6 * time_best(lambda fn=fn, carry=carry: fn(carry), repeats) / (B * STAGE_SAMPLES)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): B = 8, 0.5 s")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=None)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "sampled.json"))
    args = ap.parse_args(argv)
    sizes = args.batch_sizes or ([8] if args.quick else [1, 64, 1024, 4096])
    duration = 0.5 if args.quick else 2.0
    repeats = 1 if args.quick else 2
    sc = load("thesis-6.1")
    rows = []
    real = load("mambo-real-6.1")
    print(
        f"{'sensors':<7} {'plant':<6} {'B':>5} {'compile s':>9} {'run s':>8} "
        f"{'sim s / wall s':>15} {'member-samples/s':>17}"
    )
    for sensors, plant, scenario in (("ideal", "rigid", sc), ("mambo", "rigid", sc), ("mambo", "richer", real)):
        for B in sizes:
            row = throughput(scenario, sensors, B, duration, repeats, plant)
            rows.append(row)
            print(
                f"{sensors:<7} {plant:<6} {B:>5} {row['compile_s']:>9.2f} {row['run_s']:>8.3f} "
                f"{row['sim_seconds_per_wall_second']:>15.1f} {row['member_samples_per_second']:>17.0f}",
                flush=True,
            )
    B_stage = 8 if args.quick else 1024
    costs = stage_costs(sc, B_stage, repeats)
    print(f"\ncost per member and sample, B = {B_stage} (microseconds)")
    for name, us in costs.items():
        print(f"  {name:<24} {us:8.2f}")
    write_results(
        {
            "throughput": rows,
            "stage_us_per_member_sample": costs,
            "stage_batch": B_stage,
            "Ts": 0.005,
            "plant_substeps": 4,
        },
        args.out,
    )


if __name__ == "__main__":
    main()
