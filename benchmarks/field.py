"""The closed-loop vector field profiled: what one evaluation of plant (3.24), reference (3.9)-(3.15) and control law
costs per member, part by part, at growing batch sizes, with the XLA operation and fusion counts of each compiled
part. Everything a rollout, gradient, sweep or study does is evaluations of this field.

Parts, each vmapped over B members on one device, in float64 and float32, best of repeats:
- "field": closed_loop_field as the fixed-step loop calls it (one time t for the whole batch);
- "field, own t": the same with each member at its own t (as the adaptive solvers' batched steps are);
- "reference": reference_state at t (the path's four derivatives, R_r, omega_r, f_r and their rates), each member at
  its own t (with one t for all it is computed once per batch, not per member);
- "law": the control law given the reference (state feedback (4.11)-(4.29); output feedback (5.3)-(5.24)
  with its observers);
- "plant": plant_vector_field given (f, tau).

Each part runs LOOP times inside one jitted loop, as inside a rollout; per member-evaluation = its time / (LOOP B).
Counts come from the compiled HLO text: every instruction, and the fusions among them.

    python benchmarks/field.py [--quick] [--presets thesis-6.1 thesis-6.2] [--batch-sizes 64 512 4096]
                               [--dtypes float64 float32] [--out benchmarks/results/field.json]
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.model.dynamics import plant_vector_field
from jaxquad.model.reference import reference_state
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.continuous import closed_loop_field
from jaxquad.sim.loop import control_args

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import cast, time_best, write_results  # noqa: E402
from report import table  # noqa: E402


def hlo_counts(compiled) -> dict:
    """Instructions and fusions of a compiled program's HLO text."""
    text = compiled.as_text()
    instructions = len(re.findall(r"^\s+(?:ROOT\s+)?%?[\w.\-]+ = ", text, re.M))
    fusions = len(re.findall(r"= [^\n]*\bfusion\(", text))
    return {"hlo_instructions": instructions, "fusions": fusions}


LOOP = 50
"""Evaluations per timed program: each part runs LOOP times inside one jitted loop, every input moved a little at each
(vary), the outputs summed, so that XLA can neither hoist the work out of the loop nor drop it, and the per-call
dispatch is left out: the cost inside a rollout."""


def vary(i, a):
    """Every floating input leaf moved by 1e-12 i."""
    return jax.tree.map(lambda leaf: leaf + 1e-12 * i if jnp.issubdtype(leaf.dtype, jnp.floating) else leaf, a)


def looped(fn):
    """A jitted program evaluating fn LOOP times on vary(i, args), returning the sum of every output leaf."""

    def program(*a):
        def body(i, acc):
            out = fn(*vary(i.astype(acc.dtype), a))
            return acc + sum(jnp.sum(leaf) for leaf in jax.tree.leaves(out))

        return jax.lax.fori_loop(0, LOOP, body, jnp.zeros((), jax.tree.leaves(a)[0].dtype))

    return jax.jit(program)


def parts(scenario):
    """{name: (program, which inputs)}: each part vmapped over the batch, looped."""
    params = scenario.params
    controller = scenario.controller
    args = control_args(params)
    closed = closed_loop_field(controller, params)
    path, model = params.reference.path, params.model

    def field(t, x, c):
        return closed(t, (x, c))

    def law_given(ref, t, x, c):
        y = exact_measurement(t, x)
        if hasattr(controller, "law_at"):
            return controller.outputs(controller.law_at(args, ref, y, c))
        return controller(args, y, c)[:2]  # output feedback: its law computes its own reference

    return {
        "field": (looped(jax.vmap(field, in_axes=(None, 0, 0))), "shared"),
        "field, own t": (looped(jax.vmap(field)), "own"),
        "reference": (looped(jax.vmap(lambda t: reference_state(path, model, t))), "t"),
        "law": (looped(jax.vmap(law_given)), "ref"),
        "plant": (looped(jax.vmap(lambda x, f, tau: plant_vector_field(params.plant, x, f, tau))), "plant"),
    }


def measure(preset: str, B: int, dtype, repeats: int) -> list[dict]:
    scenario = load(preset, [f"batch.size={B}", "batch.position=0.3"])
    x = scenario.initial_batch()
    c0 = scenario.controller_initial_batch()
    init = jax.vmap(lambda xi: scenario.controller.init(control_args(scenario.params), exact_measurement(0.0, xi)))
    c = c0 if c0 is not None else init(x)
    rng = np.random.default_rng(0)
    t = jnp.asarray(rng.uniform(0.0, scenario.simulation.duration, B))
    x, c, t = cast(x, dtype), cast(c, dtype), t.astype(dtype)
    params = cast(scenario.params, dtype)
    scenario = type(scenario)(**{**scenario.__dict__, "params": params})
    path, model = params.reference.path, params.model
    ref = jax.vmap(lambda ti: reference_state(path, model, ti))(t)
    f = jnp.full((B,), float(params.model.m * params.model.g), dtype)
    tau = jnp.zeros((B, 3), dtype)
    inputs = {
        "shared": (t[0], x, c),
        "own": (t, x, c),
        "t": (t,),
        "ref": (ref, t, x, c),
        "plant": (x, f, tau),
    }
    rows = []
    for name, (fn, kind) in parts(scenario).items():
        a = inputs[kind]
        t0 = time.perf_counter()
        compiled = fn.lower(*a).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(*a))
        seconds = time_best(lambda compiled=compiled, a=a: jax.block_until_ready(compiled(*a)), repeats) / LOOP
        rows.append(
            {
                "preset": preset,
                "part": name,
                "dtype": jnp.dtype(dtype).name,
                "batch": B,
                "evaluation_ms": 1e3 * seconds,
                "us_per_member": 1e6 * seconds / B,
                "compile_s": compile_s,
                **hlo_counts(compiled),
            }
        )
        print(rows[-1], flush=True)
    return rows


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="thesis-6.1, B = 8, float64")
    ap.add_argument("--presets", nargs="+", default=["thesis-6.1", "thesis-6.2"])
    ap.add_argument("--batch-sizes", nargs="+", type=int, default=[64, 512, 4096])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--out", default="benchmarks/results/field.json")
    args = ap.parse_args(argv)
    presets, sizes, dtypes = (
        (["thesis-6.1"], [8], ["float64"]) if args.quick else (args.presets, args.batch_sizes, args.dtypes)
    )
    rows = []
    for preset in presets:
        for dtype in dtypes:
            for B in sizes:
                rows += measure(preset, B, jnp.dtype(dtype), repeats=3 if args.quick else 20)
    print("\n".join(table(rows)))
    write_results({"benchmark": "field", "device": str(jax.devices()[0]), "rows": rows}, args.out)
    return rows


if __name__ == "__main__":
    main()
