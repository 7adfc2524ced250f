"""Closed-loop rollout throughput: simulated seconds per wall second and solver steps per second against batch size.

Scenario: thesis-6.1 (state feedback, (3.8), k0 = 1), 30 s, member 0 from the thesis' initial state and the others
drawn around it. Modes: adaptive Dormand-Prince (diffrax Dopri5) and fixed-step RK4, in float64 and float32; the
batch split over all CPU cores as JAX devices. In the same run: scipy.integrate.solve_ivp (RK45, same tolerances) on
the same vector field, one trajectory at a time. Compile time is measured apart; run times are the best of repeats.

    python benchmarks/rollout.py [--quick] [--out benchmarks/results/rollout.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

import jaxquad
from jaxquad.scenario import load
from jaxquad.simulate import LoopParams, Simulation, closed_loop_field, simulate_batch

THESIS_MEAN = 0.12749785576214617  # reference mean position error of thesis-6.1 (scipy RK45, rtol 1e-8)

MODES = {
    # name: (solver settings per dtype)
    "dopri5": {
        "float64": dict(solver="dopri5", rtol=1e-8, atol=1e-10, output_dt=0.01),
        "float32": dict(solver="dopri5", rtol=1e-5, atol=1e-7, output_dt=0.01),
    },
    "rk4": {
        "float64": dict(solver="rk4", dt=0.025, output_dt=0.1),
        "float32": dict(solver="rk4", dt=0.025, output_dt=0.1),
    },
}


def cast(tree, dtype):
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def batch_of_initial_states(scenario, B: int):
    """B initial states around the thesis' one; member 0 is the thesis' initial state itself."""
    spread = load("thesis-6.1", [f"batch.size={B}", "batch.position=0.2", "batch.attitude=0.1", "batch.seed=0"])
    x0 = spread.initial_batch()
    return jax.tree.map(lambda a, n: a.at[0].set(n), x0, scenario.initial)


def time_best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def bench_jaxquad(mode: str, dtype: str, B: int, duration: float, repeats: int) -> dict:
    scenario = load("thesis-6.1")
    sim = Simulation(duration=duration, **MODES[mode][dtype])
    dt = jnp.float64 if dtype == "float64" else jnp.float32
    params = cast(scenario.params, dt)
    x0 = cast(batch_of_initial_states(scenario, B), dt)
    args = (scenario.controller, sim, params, x0)
    t0 = time.perf_counter()
    compiled = simulate_batch.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))
    run_s = time_best(lambda: compiled(*args), repeats)
    assert out.series.position_error.dtype == dt, "a silent dtype promotion"
    steps = float(np.sum(np.asarray(out.num_steps)))
    mean0 = float(out.metrics.mean_position_error[0])
    return dict(
        peer="jaxquad", mode=mode, dtype=dtype, batch=B, duration_s=duration, compile_s=compile_s, run_s=run_s,
        sim_s_per_wall_s=B * duration / run_s, steps_per_s=steps / run_s,
        mean_position_error=mean0,
        rel_error_vs_thesis=abs(mean0 / THESIS_MEAN - 1) if duration == 30.0 else None,
        diverged=int(np.sum(np.asarray(out.metrics.diverged))),
    )  # fmt: skip


def bench_scipy(duration: float) -> dict:
    """solve_ivp RK45 (rtol 1e-8, atol 1e-10) on jaxquad's own closed-loop vector field, one trajectory."""
    from scipy.integrate import solve_ivp

    scenario = load("thesis-6.1")
    field = closed_loop_field(scenario.controller, scenario.params)
    x0 = scenario.initial
    flat0, unravel = jax.flatten_util.ravel_pytree((x0, jnp.zeros((0,))))
    rhs_jit = jax.jit(lambda t, y: jax.flatten_util.ravel_pytree(field(t, unravel(y)))[0])
    rhs = lambda t, y: np.asarray(rhs_jit(t, y))  # noqa: E731
    rhs(0.0, np.asarray(flat0))  # compile outside the timing
    t0 = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, duration), np.asarray(flat0), method="RK45", rtol=1e-8, atol=1e-10, dense_output=True)
    wall = time.perf_counter() - t0
    ts = np.linspace(0.0, duration, round(duration / 0.01) + 1)
    rho = sol.sol(ts)[:3].T
    rho_r = np.asarray(jax.vmap(scenario.params.reference.path.position)(jnp.asarray(ts)))
    mean = float(np.trapezoid(np.linalg.norm(rho - rho_r, axis=1), ts) / duration)
    return dict(
        peer="scipy solve_ivp RK45", mode="adaptive", dtype="float64", batch=1, duration_s=duration, compile_s=None,
        run_s=wall, sim_s_per_wall_s=duration / wall, steps_per_s=(len(sol.t) - 1) / wall, rhs_evaluations=sol.nfev,
        mean_position_error=mean, rel_error_vs_thesis=abs(mean / THESIS_MEAN - 1) if duration == 30.0 else None,
        diverged=0,
    )  # fmt: skip


def table(rows: list[dict]) -> str:
    head = f"{'peer':<22}{'mode':<9}{'dtype':<9}{'B':>6}{'compile s':>11}{'run s':>9}{'sim s/wall s':>14}{'steps/s':>12}{'rel err':>10}"
    lines = [head, "-" * len(head)]
    for r in rows:
        comp = "" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        err = "" if r["rel_error_vs_thesis"] is None else f"{r['rel_error_vs_thesis']:.1e}"
        lines.append(
            f"{r['peer']:<22}{r['mode']:<9}{r['dtype']:<9}{r['batch']:>6}{comp:>11}{r['run_s']:>9.3f}"
            f"{r['sim_s_per_wall_s']:>14.0f}{r['steps_per_s']:>12.3g}{err:>10}"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): B in {1, 4}, 2 s")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=None)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "rollout.json"))
    args = ap.parse_args(argv)
    duration = 2.0 if args.quick else 30.0
    sizes = args.batch_sizes or ([1, 4] if args.quick else [1, 16, 256, 1024, 4096])
    repeats = 1 if args.quick else 3
    rows = [bench_scipy(duration)]
    for mode in MODES:
        for dtype in ("float64", "float32"):
            for B in sizes:
                if args.quick and dtype == "float32" and mode == "dopri5":
                    continue
                rows.append(bench_jaxquad(mode, dtype, B, duration, repeats))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
    scipy_rate = rows[0]["sim_s_per_wall_s"]
    for r in rows:
        r["speedup_vs_scipy"] = r["sim_s_per_wall_s"] / scipy_rate
    print()
    print(table(rows))
    doc = {
        "benchmark": "rollout",
        "scenario": "thesis-6.1",
        "device": f"{len(jax.devices())} x {jax.devices()[0].device_kind} ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores)",
        "jax": jax.__version__,
        "jaxquad": jaxquad.__name__,
        "rows": rows,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(doc, fh, indent=1)
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
