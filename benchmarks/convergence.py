"""Convergence-study throughput: 30-s starts per second of `jaxquad study convergence convergence-sf` (state feedback,
thesis-6.1's loop, RK4 at 25 ms, float64, chunks of 4,096 split over every CPU core as JAX devices), with its
compile time and peak memory; beside it, the same starts flown as plain rollouts (run_batch, no start construction
and no criterion), so that the study's own cost shows.

    python benchmarks/convergence.py [--quick] [--samples 100000] [--out benchmarks/results/convergence.json]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import jax

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.sim.batch import run_batch
from jaxquad.studies.convergence import error_starts, plant_start, run_convergence

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import write_results  # noqa: E402


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): 200 starts of 2 s")
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "convergence.json"))
    args = ap.parse_args(argv)
    samples = args.samples or (200 if args.quick else 100_000)
    duration = 2.0 if args.quick else 30.0
    sc = load("convergence-sf", [f"simulation.duration={duration}"])
    spec = sc.convergence({"samples": samples})
    t0 = time.perf_counter()
    doc = run_convergence(sc, spec, None, progress=not args.quick)
    wall = time.perf_counter() - t0
    timing = doc["timing"]
    rows = [
        {
            "what": "study convergence convergence-sf",
            "starts": samples,
            "horizon_s": duration,
            "chunk": min(spec.chunk, samples),
            "wall_s": wall,
            "compile_s": timing["compile_s"],
            "run_s": timing["run_s"],
            "starts_per_s": samples / timing["run_s"],
            "minutes_per_100k_starts": 1e5 / (samples / timing["run_s"]) / 60.0,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "converged_fraction": doc["fractions"]["converged"],
        }
    ]
    n = min(spec.chunk, samples)  # one chunk's starts as plain rollouts: compile, then the best of two runs
    R_e, d_rho, d_v, omega_e, _ = error_starts(spec)
    x0 = jax.jit(jax.vmap(lambda *a: plant_start(sc.controller, sc.params, *a)))(
        R_e[:n], d_rho[:n], d_v[:n], omega_e[:n]
    )
    t0 = time.perf_counter()
    jax.block_until_ready(run_batch(sc.loop, sc.params, x0).metrics)
    first = time.perf_counter() - t0
    runs = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(run_batch(sc.loop, sc.params, x0).metrics)
        runs.append(time.perf_counter() - t0)
    rows.append(
        {
            "what": "the same starts as plain rollouts (run_batch)",
            "starts": n,
            "horizon_s": duration,
            "chunk": n,
            "wall_s": first + sum(runs),
            "compile_s": first - min(runs),
            "run_s": min(runs),
            "starts_per_s": n / min(runs),
            "minutes_per_100k_starts": 1e5 / (n / min(runs)) / 60.0,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "converged_fraction": None,
        }
    )
    print(f"{'what':<46} {'starts':>7} {'compile s':>10} {'run s':>8} {'starts/s':>9} {'min/100k':>9} {'peak MiB':>9}")
    for r in rows:
        print(
            f"{r['what']:<46} {r['starts']:>7} {r['compile_s']:>10.1f} {r['run_s']:>8.1f} {r['starts_per_s']:>9.1f} "
            f"{r['minutes_per_100k_starts']:>9.2f} {r['peak_rss_mib']:>9.0f}"
        )
    write_results({"benchmark": "convergence", "rows": rows}, args.out)
    return rows


if __name__ == "__main__":
    main()
