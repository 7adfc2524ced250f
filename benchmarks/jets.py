"""The derivative chains by nested jvp (what jaxquad uses where a chain is autodiff) against Taylor mode
(jax.experimental.jet, its oracle): program size, trace + lower and compile seconds, and run time per member evaluation
of each controller's whole law (the path to 4th order, the f_d chain to 2nd), forward and under reverse mode (the
gradient of the commands with respect to the gains), vmapped over a batch on one device, on the output-feedback law with
integral action, where its f_d chain is autodiff (SCENARIOS).

    python benchmarks/jets.py [--quick] [--out benchmarks/results/jets.json]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxquad.app.scenario import load
from jaxquad.control import chain, state_feedback
from jaxquad.control.base import ControlArgs
from jaxquad.core import jets
from jaxquad.model import reference
from jaxquad.model.sensors import exact_measurement

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import time_best, write_results  # noqa: E402
from compile import _count_eqns  # noqa: E402
from report import table  # noqa: E402

MODES = {
    "nested jvp": (jets.flow_derivatives, jets.time_derivatives),
    "taylor (jet)": (jets.taylor_flow_derivatives, jets.taylor_time_derivatives),
}
USERS = (reference, state_feedback, chain)
"""The modules that take the chains by name."""


@contextlib.contextmanager
def chains(mode: str):
    """The model and the controllers with the derivative chains of `mode`, for the duration of the block."""
    saved = [
        (m, name, getattr(m, name))
        for m in USERS
        for name in ("flow_derivatives", "time_derivatives")
        if hasattr(m, name)
    ]
    flow, time_ = MODES[mode]
    for m, name, _ in saved:
        setattr(m, name, flow if name == "flow_derivatives" else time_)
    try:
        yield
    finally:
        for m, name, fn in saved:
            setattr(m, name, fn)


SCENARIOS = {"thesis-6.2 with integral action": ("thesis-6.2", ["controller.integral='position'", "gains.k_int=0.5"])}
"""Where a law's f_d chain is autodiff, output feedback with integral action (the others take Appendix A in closed form,
jaxquad.control.chain; state feedback in a formation, whose law does not fit this benchmark's single drone):
scenario name -> (preset, overrides)."""


def law(scenario: str):
    """(commands(gains, t, x, c) -> (f, tau, c'), gains, batched (t, x, c)) of a scenario's controller."""
    s = load(*SCENARIOS[scenario])
    p = s.params
    x0 = s.initial
    c0 = s.controller_initial
    if c0 is None:
        c0 = s.controller.init(ControlArgs(p.gains, p.model, p.reference), exact_measurement(jnp.zeros(()), x0))

    def commands(gains, t, x, c):
        return s.controller(ControlArgs(gains, p.model, p.reference), exact_measurement(t, x), c)

    return commands, p.gains, x0, c0


def measure(scenario: str, mode: str, gradient: bool, B: int, evaluations: int, repeats: int) -> dict:
    commands, gains, x0, c0 = law(scenario)

    def scalar(g, t, x, c):
        f, tau, dc = commands(g, t, x, c)
        return f + jnp.sum(tau**2) + sum(jnp.sum(leaf) for leaf in jax.tree.leaves(dc))

    one = jax.grad(scalar) if gradient else commands
    batched = jax.vmap(one, in_axes=(None, 0, 0, 0))
    ts = jnp.linspace(0.0, 3.0, B)
    xs, cs = (jax.tree.map(lambda a: jnp.broadcast_to(a, (B, *a.shape)) + 0.0, v) for v in (x0, c0))

    def run(g, ts, xs, cs):
        def body(i, acc):
            return acc + sum(jnp.sum(leaf) for leaf in jax.tree.leaves(batched(g, ts + i * 1e-4, xs, cs)))

        return jax.lax.fori_loop(0, evaluations, body, jnp.zeros((), ts.dtype))

    with chains(mode):
        t0 = time.perf_counter()
        lowered = eqx.filter_jit(run).lower(gains, ts, xs, cs)
        trace_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        compiled = lowered.compile()
        compile_s = time.perf_counter() - t0
        jaxpr = jax.make_jaxpr(one)(gains, ts[0], x0, c0)
    run_s = time_best(lambda: compiled(gains, ts, xs, cs), repeats)
    text = lowered.as_text()
    return {
        "scenario": scenario,
        "chains": mode,
        "pass": "gradient" if gradient else "forward",
        "batch": B,
        "jaxpr_equations": _count_eqns(jaxpr.jaxpr),
        "stablehlo_ops": len(re.findall(r"\bstablehlo\.\w+", text)),
        "trace_lower_s": trace_s,
        "compile_s": compile_s,
        "ns_per_member_evaluation": run_s / (evaluations * B) * 1e9,
    }


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a smoke test: a batch of 8, few evaluations")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "jets.json"))
    args = ap.parse_args(argv)
    scenarios = tuple(SCENARIOS)
    B, evaluations, repeats = (8, 10, 1) if args.quick else (256, 2000, 3)
    rows = []
    for scenario in scenarios:
        for gradient in (False, True):
            for mode in MODES:
                rows.append(measure(scenario, mode, gradient, B, evaluations // (4 if gradient else 1), repeats))
                print(table(rows[-1:])[-1], flush=True)
    print()
    print("\n".join(table(rows)))
    write_results({"benchmark": "jets", "devices_used": 1, "rows": rows}, args.out)
    return rows


if __name__ == "__main__":
    main()
