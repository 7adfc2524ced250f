"""Sweep throughput: thirty-second rollouts per hour of a gain sweep in fixed-size chunks, and the process's peak
memory (the process's high-water mark so far: chunk sizes run in increasing order), against the chunk size.

State feedback on thesis-4.2's loop (RK4 at 25 ms, 30 s, float64), a 4 x 4 grid of (k_rho, k_nu) times 1,024 starts
around rest at the origin (16,384 rollouts), every chunk split over all CPU cores as JAX devices. The first chunk
(which compiles) is timed apart; the rate is that of the chunks after it, in 30-s rollouts (a --quick run's 2-s
flights count 2/30).

    python benchmarks/sweep.py [--quick] [--chunks 1024 4096] [--out benchmarks/results/sweep.json]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time

import jax

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import build
from jaxquad.app.schema import resolve

sweep_module = sys.modules["jaxquad.studies.sweep"]

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import write_results  # noqa: E402


def sweep_scenario(points_per_axis: int, starts: int, chunk: int, duration: float):
    grid = [0.6 + 2.4 * i / max(points_per_axis - 1, 1) for i in range(points_per_axis)]
    raw = {
        "name": "bench-sweep",
        "gains": {"k0": 10.0},
        "simulation": {"solver": "rk4", "dt": 0.025, "output_dt": 0.05, "duration": duration},
        "batch": {"size": starts, "position": 0.5, "velocity": 0.2, "attitude": 0.3, "rate": 0.5},
        "sweep": {"kind": "grid", "chunk": chunk, "gains": {"k_rho": grid, "k_nu": [g / 1.8 for g in grid]}},
    }
    return build(resolve(raw), name="bench-sweep")


def bench(chunk: int, points_per_axis: int, starts: int, duration: float) -> dict:
    scenario = sweep_scenario(points_per_axis, starts, chunk, duration)
    spec = scenario.sweep()
    times = []
    real = sweep_module.sweep_chunk

    def timed(*args):
        t0 = time.perf_counter()
        out = real(*args)
        out = jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
        return out

    sweep_module.sweep_chunk = timed
    try:
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            doc = sweep_module.run_sweep(scenario, spec, out, progress=False)
            wall = time.perf_counter() - t0
    finally:
        sweep_module.sweep_chunk = real
    total = spec.values.shape[0] * starts
    steady = times[1:] or times
    rate = chunk * len(steady) / sum(steady)
    return {
        "chunk": chunk,
        "rollouts": total,
        "duration_s": duration,
        "wall_s": wall,
        "first_chunk_s": times[0],
        "chunk_s": sum(steady) / len(steady),
        "rollouts_per_hour": 3600.0 * rate * duration / 30.0,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "diverged": sum(p["diverged"] for p in doc["points"]),
    }


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): 2 s flights, chunk 64")
    ap.add_argument("--chunks", type=int, nargs="+", default=None)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "sweep.json"))
    args = ap.parse_args(argv)
    chunks = args.chunks or ([64] if args.quick else [1024, 4096])
    duration = 2.0 if args.quick else 30.0
    rows = []
    print(
        f"{'chunk':>6} {'rollouts':>9} {'first chunk s':>14} {'chunk s':>8} "
        f"{'30-s rollouts / hour':>21} {'peak RSS MiB':>13}"
    )
    for chunk in chunks:
        r = bench(chunk, 4, 32 if args.quick else 1024, duration)
        rows.append(r)
        print(
            f"{chunk:>6} {r['rollouts']:>9} {r['first_chunk_s']:>14.2f} {r['chunk_s']:>8.2f} "
            f"{r['rollouts_per_hour']:>21,.0f} {r['peak_rss_mib']:>13.0f}",
            flush=True,
        )
    write_results({"benchmark": "sweep", "rows": rows}, args.out)
    return rows


if __name__ == "__main__":
    main()
