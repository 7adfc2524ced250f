"""Tuning-step cost: time per optimiser step against batch size and horizon, value_and_grad over forward time, and
the memory XLA plans for a step with and without checkpointing ([simulation] checkpoint_steps: jax.checkpoint of
each evaluation of the closed-loop field).

Loops: tune-sf (state feedback from Table 4.2 on (3.8), RK4 at 25 ms, output every 50 ms) over a grid of batch sizes
and horizons, and tune-of at its preset size (output feedback, the stiff loop's ROS2 at 10 ms, B = 16, 10 s);
float64, the batch split over all CPU cores as JAX devices. "forward" is the batch objective alone
(jaxquad.studies.tuning.evaluate), "step" the jitted update (value_and_grad, clipping, adam); both best of repeats
after a compile measured apart. Memory: XLA's buffer assignment of the compiled step (arguments, outputs and
temporaries: Compiled.memory_analysis()).

    python benchmarks/tuning.py [--quick] [--out benchmarks/results/tuning.json]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import equinox as eqx
import jax

from jaxquad.app.scenario import load
from jaxquad.studies.tuning import draw_batch, evaluate, make_objective, make_optimizer
from jaxquad.studies.tuning.adam import OptimizerSettings, train_step

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import time_best, write_results  # noqa: E402


def bench(B: int, horizon: float, repeats: int, checkpoint_steps: bool = True, preset: str = "tune-sf") -> dict:
    scenario = load(
        preset, [f"simulation.duration={horizon}", f"simulation.checkpoint_steps={str(checkpoint_steps).lower()}"]
    )
    cfg = scenario.tuning({"batch": B})
    objective = make_objective(scenario, cfg)
    settings = OptimizerSettings.of(cfg)
    theta = objective.gain_map.theta0()
    state = make_optimizer(settings).init(theta)
    batch = draw_batch(scenario, cfg, B, cfg.seed)
    t0 = time.perf_counter()
    compiled = eqx.filter_jit(train_step).lower(objective, settings, theta, state, batch).compile()
    step_compile_s = time.perf_counter() - t0
    memory = compiled.compiled.memory_analysis()  # the jax.stages.Compiled inside equinox's wrapper
    t0 = time.perf_counter()
    jax.block_until_ready(evaluate(objective, theta, batch))
    forward_compile_s = time.perf_counter() - t0
    forward_s = time_best(lambda: evaluate(objective, theta, batch), repeats)
    step_s = time_best(lambda: compiled(objective, settings, theta, state, batch), repeats)
    step_bytes = memory.argument_size_in_bytes + memory.output_size_in_bytes + memory.temp_size_in_bytes
    return dict(
        scenario=preset,
        batch=B,
        horizon_s=horizon,
        checkpoint_steps=checkpoint_steps,
        forward_s=forward_s,
        step_s=step_s,
        grad_over_forward=step_s / forward_s,
        step_compile_s=step_compile_s,
        forward_compile_s=forward_compile_s,
        step_memory_mib=step_bytes / 2**20,
        sim_s_per_wall_s_in_step=B * horizon / step_s,
    )


def table(rows: list[dict]) -> str:
    head = (
        "| loop | B | horizon [s] | checkpointed | forward [s] | step [s] | step / forward | step compile [s] "
        "| step memory [MiB] |"
    )
    lines = [head, "|---|" + "---:|" * 8]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['batch']} | {r['horizon_s']:g} | {'yes' if r['checkpoint_steps'] else 'no'} "
            f"| {r['forward_s']:.3f} | {r['step_s']:.3f} | {r['grad_over_forward']:.1f} | {r['step_compile_s']:.1f} "
            f"| {r['step_memory_mib']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): B = 2, 2 s")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "tuning.json"))
    args = ap.parse_args(argv)
    repeats = 1 if args.quick else 3
    grid = [(2, 2.0)] if args.quick else [(8, 10.0), (32, 10.0), (128, 10.0), (8, 30.0), (32, 30.0), (128, 30.0)]
    rows = []
    for B, horizon in grid:
        rows.append(bench(B, horizon, repeats))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    if not args.quick:  # B = 32 over 30 s again, without jax.checkpoint; tune-of at its preset size
        rows.append(bench(32, 30.0, repeats, checkpoint_steps=False))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
        rows.append(bench(16, 10.0, repeats, preset="tune-of"))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(table(rows))
    doc = {
        "benchmark": "tuning",
        "scenario": "tune-sf" if args.quick else "tune-sf, tune-of",
        "dtype": "float64",
        "rows": rows,
    }
    write_results(doc, args.out)
    return rows


if __name__ == "__main__":
    main()
