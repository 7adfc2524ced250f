"""Compile time of jaxquad's main programs, and the time to first result of the matching commands, cold and warm.

For each program (simulate per solver and loop, the tuning update of tune-sf, tune-of and tune-of-5ms, a sweep chunk,
the sample-time study's Jacobians), in a process of its own:
- trace, lower and compile seconds (jax.jit(...).trace, .lower, .compile, with no cache);
- the size of the lowered program: StableHLO text size and op count, and the jaxpr's equation count;
- the process's peak resident memory while compiling, and the growth over what it held before;
- for three of them, the XLA compile with XLA:CPU's newer fusion emitters beside the classic ones jaxquad uses
  (`emitters`);
- the command's time to first result, as a user meets it: the whole CLI command in a fresh process with empty
  caches (cold), then again in another fresh process (warm: JAX's persistent cache and jaxquad's saved programs),
  with the compile_s the command's own JSON reports (tune runs one step; sample-time compiles one program per
  integrator and sensor kind, the measured program being one of them).

    python benchmarks/compile.py [--quick] [--only NAME ...] [--no-commands] [--no-emitters]
                                 [--out benchmarks/results/compile.json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
SWEEP_FILE = os.path.join(HERE, "..", "tuning", "sweeps", "k-rho-k-nu.toml")

PROGRAMS = {
    # name: (what, preset or file, --set overrides, the CLI command after `jaxquad`)
    "simulate thesis-6.1 (dopri5)": ("simulate", "thesis-6.1", [], ["simulate", "thesis-6.1"]),
    "simulate thesis-6.1 (rk4)": (
        "simulate",
        "thesis-6.1",
        ["simulation.solver='rk4'"],
        ["simulate", "thesis-6.1", "--set", "simulation.solver='rk4'"],
    ),
    "simulate thesis-6.2 (ros2)": ("simulate", "thesis-6.2", [], ["simulate", "thesis-6.2"]),
    "simulate thesis-6.2 (kvaerno5)": (
        "simulate",
        "thesis-6.2",
        ["simulation.solver='kvaerno5'"],
        ["simulate", "thesis-6.2", "--set", "simulation.solver='kvaerno5'"],
    ),
    "simulate mambo-6.1 (5 ms, state feedback)": ("simulate", "mambo-6.1", [], ["simulate", "mambo-6.1"]),
    "simulate mambo-6.2 (5 ms, output feedback)": ("simulate", "mambo-6.2", [], ["simulate", "mambo-6.2"]),
    "tune tune-sf (update)": ("tune", "tune-sf", [], ["tune", "tune-sf", "--steps", "1"]),
    "tune tune-of (update)": ("tune", "tune-of", [], ["tune", "tune-of", "--steps", "1"]),
    "tune tune-of-5ms (update)": ("tune", "tune-of-5ms", [], ["tune", "tune-of-5ms", "--steps", "1"]),
    "sweep k-rho-k-nu (chunk)": ("sweep", SWEEP_FILE, [], ["sweep", SWEEP_FILE]),
    "study sample-time thesis-6.2": ("sample-time", "thesis-6.2", [], ["study", "sample-time", "thesis-6.2"]),
}
EMITTERS = ("simulate thesis-6.1 (dopri5)", "simulate thesis-6.2 (ros2)", "tune tune-of (update)")
"""Programs measured a second time, back to back, with XLA:CPU's newer fusion emitters (XLA's own default), beside
jaxquad's default of the classic ones (jaxquad.runtime): the evidence for that default, in the same run."""
NEW_EMITTERS = "--xla_cpu_use_fusion_emitters=true"
EMITTER_FIELDS = ("trace_s", "lower_s", "compile_s", "peak_rss_mib", "first_run_s")
"""What the emitter comparison keeps of each measure_program row."""

QUICK = {
    "simulate thesis-6.1 (rk4)": (
        "simulate",
        "thesis-6.1",
        ["simulation.solver='rk4'", "simulation.duration=2.0"],
        ["simulate", "thesis-6.1", "--set", "simulation.solver='rk4'", "--set", "simulation.duration=2.0"],
    ),
}


def _rss_mib(field: str) -> float:
    """VmRSS (now) or VmHWM (peak) of this process [MiB]."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def program_of(what: str, source: str, overrides: list[str]):
    """(fn, args, kwargs) of the program the command compiles (the same function and arguments it builds)."""
    import jax.numpy as jnp

    from jaxquad.app.report import scenario_program
    from jaxquad.app.scenario import load

    scenario = load(source, overrides)
    if what == "simulate":
        return scenario_program(scenario, keep_states=False)  # the CLI's program without --plot
    if what == "tune":
        from jaxquad.studies.tuning import draw_batch, make_objective
        from jaxquad.studies.tuning.adam import OptimizerSettings, make_optimizer, train_step

        cfg = scenario.tuning()
        objective, settings = make_objective(scenario, cfg), OptimizerSettings.of(cfg)
        theta = objective.gain_map.theta0()
        batch = draw_batch(scenario, cfg, cfg.batch, cfg.seed)
        return train_step, (objective, settings, theta, make_optimizer(settings).init(theta), batch), {}
    if what == "sweep":
        from jaxquad.core.parallel import batch_mesh
        from jaxquad.model.initial_conditions import unit_offsets
        from jaxquad.studies.sweep import sweep_base, sweep_chunk

        spec = scenario.sweep()
        B = scenario.batch.size
        chunk = min(spec.chunk, spec.values.shape[0] * B)
        flat = jnp.arange(chunk)
        offsets = unit_offsets(scenario.batch.seed, B, scenario.initial.rho.dtype)[flat % B]
        rows = jnp.asarray(spec.values)[flat // B]
        return sweep_chunk, (sweep_base(scenario), spec.names, rows, offsets, None, batch_mesh()), {}
    if what == "sample-time":
        import dataclasses

        from jaxquad.analysis.sample_time import GRID, _jacobians
        from jaxquad.sim.settings import Sampling, mambo_hardware

        sampling = dataclasses.replace(scenario.sampling or Sampling(), sensors="mambo", noise_scale=0.0)
        grid = jnp.asarray(GRID, scenario.initial.rho.dtype)
        return _jacobians, (scenario.controller, sampling, scenario.params, mambo_hardware(sampling), grid), {}
    raise ValueError(what)


def measure_program(name: str) -> dict:
    """Trace, lower and compile one program here (no persistent cache), with its size and the memory it took."""
    import jaxquad  # noqa: F401, I001  (first: float64, every core a device, EQX_ON_ERROR before equinox loads)
    import equinox as eqx
    import jax

    what, source, overrides, _ = {**PROGRAMS, **QUICK}[name]
    fn, args, kwargs = program_of(what, source, overrides)
    dynamic, static = eqx.partition((fn, args, kwargs), eqx.is_array)
    leaves, tree = jax.tree.flatten(dynamic)

    def flat(*flat_leaves):
        f, a, kw = eqx.combine(jax.tree.unflatten(tree, flat_leaves), static)
        return f(*a, **kw)

    rss0 = _rss_mib("VmRSS")
    t0 = time.perf_counter()
    traced = jax.jit(flat).trace(*leaves)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    peak = _rss_mib("VmHWM")
    text = lowered.as_text()
    t4 = time.perf_counter()
    jax.block_until_ready(compiled(*leaves))
    run_s = time.perf_counter() - t4
    return {
        "program": name,
        "trace_s": t1 - t0,
        "lower_s": t2 - t1,
        "compile_s": t3 - t2,
        "total_s": t3 - t0,
        "stablehlo_chars": len(text),
        "stablehlo_ops": len(re.findall(r"\bstablehlo\.\w+", text)),
        "jaxpr_eqns": _count_eqns(traced.jaxpr.jaxpr),
        "rss_before_mib": rss0,
        "peak_rss_mib": peak,
        "compile_growth_mib": peak - rss0,
        "first_run_s": run_s,
    }


def _count_eqns(jaxpr) -> int:
    """Equations of a jaxpr, those of its sub-jaxprs (loop bodies, branches, custom rules) included."""
    from jax.extend import core as jex_core

    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for p in eqn.params.values():
            for sub in p if isinstance(p, tuple | list) else (p,):
                if isinstance(sub, jex_core.ClosedJaxpr):
                    n += _count_eqns(sub.jaxpr)
                elif isinstance(sub, jex_core.Jaxpr):
                    n += _count_eqns(sub)
    return n


def command_times(name: str, folder: str) -> dict:
    """The CLI command, cold (empty caches in folder) then warm (the same caches), each in a fresh process."""
    command = {**PROGRAMS, **QUICK}[name][3]
    env = {
        **os.environ,
        "JAXQUAD_CACHE_DIR": os.path.join(folder, "xla"),
        "JAXQUAD_PROGRAM_DIR": os.path.join(folder, "programs"),
    }
    out = {}
    for run in ("cold", "warm"):
        files = os.path.join(folder, run)
        os.makedirs(files, exist_ok=True)
        argv = list(command)
        if command[0] == "sweep":
            argv += ["--out", os.path.join(files, "sweep")]
        else:
            argv += ["--json", os.path.join(files, "out.json")]
        if command[0] == "tune":
            argv += ["--checkpoint", os.path.join(files, "ckpt.npz")]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "jaxquad", *argv], env=env, check=True, capture_output=True)
        wall = time.perf_counter() - t0
        doc_path = (
            os.path.join(files, "sweep", "sweep.json") if command[0] == "sweep" else os.path.join(files, "out.json")
        )
        with open(doc_path) as fh:
            timing = json.load(fh).get("timing", {})
        out[f"command_{run}_s"] = wall
        out[f"command_{run}_compile_s"] = timing.get("compile_s")
    return out


def measured(name: str, xla_flags: str | None = None) -> dict:
    """measure_program in a fresh process (with XLA_FLAGS = xla_flags if given)."""
    env = {**os.environ, **({"XLA_FLAGS": xla_flags} if xla_flags else {})}
    res = subprocess.run(
        [sys.executable, __file__, "--program", name], check=True, capture_output=True, text=True, env=env
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def one(name: str, cli: bool) -> dict:
    """measure_program in a fresh process, then the command's cold and warm starts."""
    row = measured(name)
    if cli:
        folder = tempfile.mkdtemp(prefix="jaxquad-compile-")
        try:
            row |= command_times(name, folder)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
    return row


def table(rows: list[dict]) -> str:
    head = (
        "| program | trace [s] | lower [s] | compile [s] | StableHLO ops | jaxpr eqns | peak RSS [MiB] | "
        "command cold [s] | command warm [s] | warm compile_s [s] |"
    )
    lines = [head, "|---|" + "---:|" * 9]
    for r in rows:
        fmt = lambda x: "–" if x is None else f"{x:.1f}"  # noqa: E731
        lines.append(
            f"| {r['program']} | {r['trace_s']:.1f} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | "
            f"{r['stablehlo_ops']:,} | {r['jaxpr_eqns']:,} | {r['peak_rss_mib']:,.0f} | "
            f"{fmt(r.get('command_cold_s'))} | {fmt(r.get('command_warm_s'))} | "
            f"{fmt(r.get('command_warm_compile_s'))} |"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small program (a smoke test)")
    ap.add_argument("--only", nargs="+", choices=list(PROGRAMS), help="a subset of the programs")
    ap.add_argument("--no-commands", action="store_true", help="the programs only, not the CLI commands' times")
    ap.add_argument("--no-emitters", action="store_true", help="skip the comparison of XLA:CPU's fusion emitters")
    ap.add_argument("--program", help=argparse.SUPPRESS)  # the child process: measure one program, print its JSON
    ap.add_argument("--out", default=os.path.join(HERE, "results", "compile.json"))
    args = ap.parse_args(argv)
    if args.program:
        print(json.dumps(measure_program(args.program)))
        return []
    import jaxquad  # noqa: F401  (the devices the measuring processes have, for the provenance)

    sys.path.insert(0, HERE)  # the shared helpers beside this script
    from common import write_results

    names = list(QUICK) if args.quick else (args.only or list(PROGRAMS))
    rows = []
    for name in names:
        rows.append(one(name, cli=not args.no_commands))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(table(rows))
    doc = {"benchmark": "compile", "dtype": "float64", "rows": rows}
    if not args.quick and not args.no_emitters:
        doc["emitters"] = emitter_rows([n for n in names if n in EMITTERS])
    write_results(doc, args.out)
    return rows


def emitter_rows(names: list[str]) -> list[dict]:
    """Each program with the classic fusion emitters (jaxquad's default) and the new ones (XLA's), back to back."""
    rows = []
    for name in names:
        for emitters, flags in (("classic (jaxquad)", None), ("new (XLA default)", NEW_EMITTERS)):
            r = measured(name, flags)
            rows.append({"program": name, "fusion_emitters": emitters, **{k: r[k] for k in EMITTER_FIELDS}})
            print(f"{name} [{emitters}]: compile {r['compile_s']:.1f} s, peak {r['peak_rss_mib']:,.0f} MiB", flush=True)
    return rows


if __name__ == "__main__":
    main()
