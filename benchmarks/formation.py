"""Formation throughput: batches of formation-distinct-4 (four distinct drones, complete graph) over 30 s, simulated
formation seconds per wall second, beside the same number of drones flown alone (thesis-6.1's single-drone loop,
same solver, same batch of drones) in the same run.

The formation is one compiled program: its drones a vmapped axis inside the closed loop, its batch split over all
CPU cores as JAX devices. Both feed-forwards (exact: three rounds of the law per instant; states: one), RK4 at 10 ms
and dopri5 (rtol 1e-8). Compile time is measured apart (lower + compile); run times are the best of repeats.

    python benchmarks/formation.py [--quick] [--batch-sizes 1 256] [--out benchmarks/results/formation.json]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.sim.batch import run_batch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import time_best, write_results  # noqa: E402

SOLVERS = {"rk4": ["simulation.solver='rk4'", "simulation.dt=0.01"], "dopri5": ["simulation.solver='dopri5'"]}


def measure(scenario, B: int, repeats: int) -> dict:
    """compile_s, run_s and the batch's metrics of one batch of the scenario."""
    args = scenario.rollout_arguments(scenario.params, scenario.initial_batch())
    t0 = time.perf_counter()
    compiled = run_batch.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    run_s = time_best(lambda: compiled(*args), repeats)
    return {"compile_s": compile_s, "run_s": run_s, "rollout": compiled(*args)}


def row(peer: str, solver: str, feedforward: str, B: int, drones: int, duration: float, m: dict) -> dict:
    r = m["rollout"]
    out = {
        "peer": peer,
        "solver": solver,
        "feedforward": feedforward,
        "batch": B,
        "drones": drones * B,
        "duration_s": duration,
        "compile_s": m["compile_s"],
        "run_s": m["run_s"],
        "sim_s_per_wall_s": B * duration / m["run_s"],
        "drone_sim_s_per_wall_s": drones * B * duration / m["run_s"],
        "diverged": int(np.sum(np.asarray(r.metrics.diverged))),
        "steps_max": int(np.max(np.asarray(r.num_steps))),
    }
    if r.formation is not None:
        out["mean_formation_error"] = float(np.mean(np.asarray(r.formation.mean_formation_error)))
    return out


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a smoke test: B = 2, 2 s, RK4 and the exact feed-forward")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=None)
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "formation.json")
    )
    args = ap.parse_args(argv)
    sizes = args.batch_sizes or ([2] if args.quick else [1, 256])
    duration = 2.0 if args.quick else 30.0
    solvers = ["rk4"] if args.quick else list(SOLVERS)
    feedforwards = ["exact"] if args.quick else ["exact", "states"]
    common = [f"simulation.duration={duration}", "simulation.output_dt=0.05"]
    rows = []
    for solver in solvers:
        for B in sizes:
            batch = [f"batch.size={B}", "batch.position=0.2"]
            repeats = 3 if B <= 16 else 2
            for ff in feedforwards:
                sc = load("formation-distinct-4", common + SOLVERS[solver] + batch + [f"formation.feedforward='{ff}'"])
                rows.append(
                    row("jaxquad formation", solver, ff, B, sc.controller.drones, duration, measure(sc, B, repeats))
                )
                print(rows[-1], flush=True)
            alone = load("thesis-6.1", common + SOLVERS[solver] + [f"batch.size={4 * B}", "batch.position=0.2"])
            rows.append(row("jaxquad, drones alone", solver, "-", 4 * B, 1, duration, measure(alone, 4 * B, repeats)))
            print(rows[-1], flush=True)
    cols = (
        "peer",
        "solver",
        "feedforward",
        "batch",
        "drones",
        "compile_s",
        "run_s",
        "sim_s_per_wall_s",
        "drone_sim_s_per_wall_s",
    )
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols))
    write_results({"description": __doc__.split("\n\n")[0].replace("\n", " "), "rows": rows}, args.out)
    return rows


if __name__ == "__main__":
    main()
