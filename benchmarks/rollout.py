"""Closed-loop rollout throughput: simulated seconds per wall second and solver steps per second against batch size.

State feedback: thesis-6.1 ((3.8), k0 = 1), 30 s, member 0 from the thesis' initial state and the others drawn around
it. Modes: adaptive Dormand-Prince (diffrax Dopri5) and fixed-step RK4, in float64 and float32 ([simulation] dtype;
dopri5 at rtol 1e-5 in float32); the batch split over all CPU cores as JAX devices. In the same run:
scipy.integrate.solve_ivp (RK45, same tolerances) on the same vector field, one trajectory at a time.
Output feedback: thesis-6.2 (stiff: docs/model.md section 9.7), ROS2 at 5 ms (jaxquad.sim.integrators, the default) at
B = 1, 64, 1024 and the adaptive implicit diffrax Kvaerno5 at B = 1, 8, against scipy's Radau and LSODA over 30 s and
RK45 over a shorter span (its ~2e6 right-hand-side evaluations for 30 s take minutes), all on the same vector field;
the adaptive ones at rtol 1e-8, atol 1e-10.
Compile time is measured apart; run times are the best of repeats.

    python benchmarks/rollout.py [--quick] [--loops state output] [--modes dopri5 rk4] [--dtypes float64 float32]
                                 [--out benchmarks/results/rollout.json]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

import jaxquad
from jaxquad.app.scenario import load
from jaxquad.core.programs import in_dtype
from jaxquad.sim.batch import simulate_batch
from jaxquad.sim.continuous import closed_loop_field
from jaxquad.sim.settings import Simulation

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import time_best, write_results  # noqa: E402

THESIS_MEAN = {"thesis-6.1": 0.12749785576214617, "thesis-6.2": 0.3429712214511762}
"""Reference mean position errors (scipy RK45 and Radau, rtol 1e-8: tests/data/thesis_reference.json)."""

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


def batch_of_initial_states(scenario, B: int):
    """B initial states around the thesis' one; member 0 is the thesis' initial state itself."""
    spread = load(scenario.name, [f"batch.size={B}", "batch.position=0.2", "batch.attitude=0.1", "batch.seed=0"])
    x0 = spread.initial_batch()
    return jax.tree.map(lambda a, n: a.at[0].set(n), x0, scenario.initial)


def bench_jaxquad(mode: str, dtype: str, B: int, duration: float, repeats: int) -> dict:
    scenario = load("thesis-6.1")
    sim = Simulation(duration=duration, dtype=dtype, **MODES[mode][dtype])  # float32: [simulation] dtype
    dt = jnp.float64 if dtype == "float64" else jnp.float32
    args = (scenario.controller, sim, scenario.params, batch_of_initial_states(scenario, B))
    t0 = time.perf_counter()
    compiled = simulate_batch.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    # an AOT-compiled float32 program runs under the setting it was lowered in, on narrowed arguments (in_dtype, as
    # simulate_batch's own calls and lowering do)
    out = jax.block_until_ready(in_dtype(dtype, compiled, args))
    run_s = time_best(lambda: in_dtype(dtype, compiled, args), repeats)
    assert out.series.position_error.dtype == dt, "a silent dtype promotion"
    steps = float(np.sum(np.asarray(out.num_steps)))
    mean0 = float(out.metrics.mean_position_error[0])
    return dict(
        peer="jaxquad",
        mode=mode,
        dtype=dtype,
        batch=B,
        duration_s=duration,
        compile_s=compile_s,
        run_s=run_s,
        sim_s_per_wall_s=B * duration / run_s,
        steps_per_s=steps / run_s,
        mean_position_error=mean0,
        rel_error_vs_thesis=abs(mean0 / THESIS_MEAN["thesis-6.1"] - 1) if duration == 30.0 else None,
        diverged=int(np.sum(np.asarray(out.metrics.diverged))),
    )


def bench_output_feedback(solver: str, B: int, duration: float, repeats: int) -> dict:
    """thesis-6.2 with ROS2 at 5 ms (the scenario's default) or the adaptive implicit Kvaerno5, float64."""
    scenario = load("thesis-6.2", [f"simulation.duration={duration}", f"simulation.solver='{solver}'"])
    x0 = batch_of_initial_states(scenario, B)
    c0 = jax.tree.map(lambda a: jnp.broadcast_to(a, (B, *a.shape)), scenario.controller_initial)
    args = (scenario.controller, scenario.simulation, scenario.params, x0)
    t0 = time.perf_counter()
    compiled = simulate_batch.lower(*args, c0=c0).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args, c0=c0))
    run_s = time_best(lambda: compiled(*args, c0=c0), repeats)
    steps = float(np.sum(np.asarray(out.num_steps)))
    mean0 = float(out.metrics.mean_position_error[0])
    return dict(
        peer="jaxquad (output)",
        mode=solver,
        dtype="float64",
        batch=B,
        duration_s=duration,
        compile_s=compile_s,
        run_s=run_s,
        sim_s_per_wall_s=B * duration / run_s,
        steps_per_s=steps / run_s,
        steps_per_member=steps / B,
        mean_position_error=mean0,
        rel_error_vs_thesis=abs(mean0 / THESIS_MEAN["thesis-6.2"] - 1) if duration == 30.0 else None,
        diverged=int(np.sum(np.asarray(out.metrics.diverged))),
    )


@functools.cache
def flat_closed_loop(preset: str):
    """(scenario, initial state, jitted right-hand side, jitted Jacobian) of a preset's closed loop on the flat state
    vector that scipy integrates; compiled once per preset and shared by the scipy methods."""
    scenario = load(preset)
    field = closed_loop_field(scenario.controller, scenario.params)
    c0 = scenario.controller_initial if scenario.controller_initial is not None else jnp.zeros((0,))
    flat0, unravel = jax.flatten_util.ravel_pytree((scenario.initial, c0))
    flat_field = lambda t, y: jax.flatten_util.ravel_pytree(field(t, unravel(y)))[0]  # noqa: E731
    return scenario, flat0, jax.jit(flat_field), jax.jit(jax.jacfwd(flat_field, argnums=1))


def bench_scipy(duration: float, preset: str = "thesis-6.1", method: str = "RK45") -> dict:
    """solve_ivp (rtol 1e-8, atol 1e-10) on jaxquad's own closed-loop vector field, one trajectory; the implicit
    methods get its Jacobian by jax.jacfwd."""
    from scipy.integrate import solve_ivp

    scenario, flat0, rhs_jit, jac_jit = flat_closed_loop(preset)
    rhs = lambda t, y: np.asarray(rhs_jit(t, y))  # noqa: E731
    jac = lambda t, y: np.asarray(jac_jit(t, y))  # noqa: E731
    rhs(0.0, np.asarray(flat0))  # compile outside the timing
    implicit = method in ("Radau", "LSODA", "BDF")
    if implicit:
        jac(0.0, np.asarray(flat0))
    t0 = time.perf_counter()
    sol = solve_ivp(
        rhs,
        (0.0, duration),
        np.asarray(flat0),
        method=method,
        rtol=1e-8,
        atol=1e-10,
        dense_output=True,
        **({"jac": jac} if implicit else {}),
    )
    wall = time.perf_counter() - t0
    ts = np.linspace(0.0, duration, round(duration / 0.01) + 1)
    rho = sol.sol(ts)[:3].T
    rho_r = np.asarray(jax.vmap(scenario.params.reference.path.position)(jnp.asarray(ts)))
    mean = float(np.trapezoid(np.linalg.norm(rho - rho_r, axis=1), ts) / duration)
    return dict(
        peer=f"scipy solve_ivp {method}",
        mode="adaptive",
        dtype="float64",
        batch=1,
        duration_s=duration,
        compile_s=None,
        run_s=wall,
        sim_s_per_wall_s=duration / wall,
        steps_per_s=(len(sol.t) - 1) / wall,
        rhs_evaluations=int(sol.nfev),
        jacobian_evaluations=int(sol.njev),
        mean_position_error=mean,
        rel_error_vs_thesis=abs(mean / THESIS_MEAN[preset] - 1) if duration == 30.0 else None,
        diverged=int(sol.status < 0),
    )


def table(rows: list[dict]) -> str:
    head = (
        f"{'peer':<26}{'mode':<9}{'dtype':<9}{'B':>6}{'compile s':>11}{'run s':>9}"
        f"{'sim s/wall s':>14}{'steps/s':>12}{'rel err':>10}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        comp = "" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        err = "" if r["rel_error_vs_thesis"] is None else f"{r['rel_error_vs_thesis']:.1e}"
        lines.append(
            f"{r['peer']:<26}{r['mode']:<9}{r['dtype']:<9}{r['batch']:>6}{comp:>11}{r['run_s']:>9.3f}"
            f"{r['sim_s_per_wall_s']:>14.4g}{r['steps_per_s']:>12.3g}{err:>10}"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): B in {1, 4}, 2 s")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=None)
    ap.add_argument("--modes", nargs="+", choices=list(MODES), default=list(MODES), help="solvers of the state loop")
    ap.add_argument("--dtypes", nargs="+", choices=("float64", "float32"), default=["float64", "float32"])
    ap.add_argument("--loops", nargs="+", choices=("state", "output"), default=["state", "output"])
    ap.add_argument(
        "--output-batch-sizes",
        type=int,
        nargs="+",
        default=None,
        help="batch sizes of the output loop under ROS2 (kvaerno5: 1 and 8)",
    )
    ap.add_argument("--rk45-duration", type=float, default=None, help="span of scipy RK45 on the stiff loop [s]")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "rollout.json"))
    args = ap.parse_args(argv)
    duration = 2.0 if args.quick else 30.0
    sizes = args.batch_sizes or ([1, 4] if args.quick else [1, 16, 256, 1024, 4096])
    repeats = 1 if args.quick else 3
    rows = []
    if "state" in args.loops:
        rows.append(bench_scipy(duration))
        for mode in args.modes:
            for dtype in args.dtypes:
                for B in sizes:
                    if args.quick and dtype == "float32" and mode == "dopri5":
                        continue
                    rows.append(bench_jaxquad(mode, dtype, B, duration, repeats))
                    print(table(rows[-1:]).splitlines()[-1], flush=True)
        scipy_rate = rows[0]["sim_s_per_wall_s"]
        for r in rows:
            r["speedup_vs_scipy"] = r["sim_s_per_wall_s"] / scipy_rate
    if "output" in args.loops:
        of_duration = 1.0 if args.quick else 30.0  # quick: the program of the CLI test of thesis-5.3 (one compile)
        first = len(rows)
        for method, span in (
            ("Radau", of_duration),
            ("LSODA", of_duration),
            ("RK45", args.rk45_duration or (0.05 if args.quick else 1.0)),
        ):
            rows.append(bench_scipy(span, "thesis-6.2", method))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
        solver_sizes = {
            "ros2": args.output_batch_sizes or ([1] if args.quick else [1, 64, 1024]),
            "kvaerno5": [] if args.quick else [1, 8],
        }
        for solver, sizes_of in solver_sizes.items():
            for B in sizes_of:
                rows.append(bench_output_feedback(solver, B, of_duration, repeats))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
        radau_rate = rows[first]["sim_s_per_wall_s"]
        for r in rows[first:]:
            r["speedup_vs_scipy_radau"] = r["sim_s_per_wall_s"] / radau_rate
    print()
    print(table(rows))
    doc = {
        "benchmark": "rollout",
        "scenario": {"state": "thesis-6.1", "output": "thesis-6.2"},
        "jaxquad": jaxquad.__name__,
        "rows": rows,
    }
    write_results(doc, args.out)
    return rows


if __name__ == "__main__":
    main()
