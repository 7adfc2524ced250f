"""Every benchmark in one run, quick (a smoke test) or full, with the peers side by side: writes benchmarks/results.json
and benchmarks/results.md (one table of the state-feedback loop across simulators, with ratios).

Peers: scipy's solve_ivp on our vector field (inside rollout.py) and, with --peers, RotorPy 3.0.0 flying its own SE3
controller on a circle, sequential and batched in torch. RotorPy and torch are no dependency of jaxquad: --peers makes
an environment for them in benchmarks/.peers (torch's CPU build, so that pip does not fetch the CUDA one) and runs
rotorpy_peer.py there.

Each benchmark runs in a process of its own (a process that compiles every benchmark's programs runs out of memory
mappings: vm.max_map_count) and writes its JSON beside the results file; --resume reuses those written by an
earlier, interrupted run instead of running them again.

    python benchmarks/run_all.py [--quick] [--peers] [--peer-duration S] [--only rollout tuning gradients sampled sweep
                                 compile jets convergence tuners formation identification
                                 field ladder parametrization]
                                 [--resume] [--update] [--out benchmarks/results.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPTS = (
    "rollout",
    "tuning",
    "gradients",
    "sampled",
    "sweep",
    "compile",
    "jets",
    "convergence",
    "tuners",
    "formation",
    "identification",
    "field",
    "ladder",
    "parametrization",
)
PEER_ENV = os.path.join(HERE, ".peers")
PEER_PACKAGES = ("torch==2.13.0", "rotorpy==3.0.0", "roma==1.8.0", "torchdiffeq==0.2.5")
"""RotorPy 3.0.0 imports roma and torchdiffeq without requiring them: they are installed beside it."""


def peer_python() -> str:
    """The Python of benchmarks/.peers, made and filled on first use (JAXQUAD_PEER_PYTHON names another one)."""
    if os.environ.get("JAXQUAD_PEER_PYTHON"):
        return os.environ["JAXQUAD_PEER_PYTHON"]
    python = os.path.join(PEER_ENV, "bin", "python")
    if not os.path.exists(python):
        subprocess.run([sys.executable, "-m", "venv", PEER_ENV], check=True)
        subprocess.run([python, "-m", "pip", "install", "--quiet", "torch==2.13.0"], check=True)
        subprocess.run([python, "-m", "pip", "install", "--quiet", "rotorpy==3.0.0"], check=True)
        subprocess.run([python, "-m", "pip", "install", "--quiet", "--no-deps", *PEER_PACKAGES[2:]], check=True)
    return python


def rotorpy(quick: bool, out: str, duration: float) -> None:
    sizes = ["10"] if quick else ["1", "100", "1000"]
    subprocess.run(
        [
            peer_python(),
            os.path.join(HERE, "rotorpy_peer.py"),
            "--duration",
            str(2.0 if quick else duration),
            "--batch-sizes",
            *sizes,
            "--out",
            out,
        ],
        check=True,
    )


def benchmark(name: str, quick: bool, out: str) -> None:
    """benchmarks/NAME.py in a process of its own, its JSON to out."""
    subprocess.run(
        [sys.executable, os.path.join(HERE, f"{name}.py"), *(["--quick"] if quick else []), "--out", out], check=True
    )


def comparison(results: dict) -> list[dict]:
    """The state-feedback loop across simulators: one row per (peer, mode, dtype, batch), with the ratio to RotorPy's
    best batched rate where RotorPy ran."""
    rows = []
    for r in results.get("rollout", {}).get("rows", []):
        if r["peer"] in ("jaxquad", "scipy solve_ivp RK45") and r.get("duration_s") in (2.0, 30.0):
            rows.append(
                {
                    "peer": r["peer"],
                    "mode": r["mode"],
                    "dtype": r["dtype"],
                    "batch": r["batch"],
                    "duration_s": r["duration_s"],
                    "sim_s_per_wall_s": r["sim_s_per_wall_s"],
                }
            )
    for r in results.get("sampled", {}).get("throughput", []):
        plant = "" if r.get("plant", "rigid") == "rigid" else f", {r['plant']} plant"
        rows.append(
            {
                "peer": "jaxquad (5 ms sampled loop)",
                "mode": f"{r['sensors']} sensors{plant}",
                "dtype": "float64",
                "batch": r["batch"],
                "duration_s": r["duration_s"],
                "sim_s_per_wall_s": r["sim_seconds_per_wall_second"],
            }
        )
    for r in results.get("rotorpy", {}).get("rows", []):
        rows.append(
            {
                "peer": r["peer"],
                "mode": r["mode"],
                "dtype": r["dtype"],
                "batch": r["batch"],
                "duration_s": r["duration_s"],
                "sim_s_per_wall_s": r["sim_seconds_per_wall_second"],
            }
        )
    rotorpy_best = max((r["sim_s_per_wall_s"] for r in rows if r["peer"].startswith("RotorPy")), default=None)
    for r in rows:
        r["ratio_to_rotorpy_best"] = r["sim_s_per_wall_s"] / rotorpy_best if rotorpy_best else None
    return rows


def markdown(rows: list[dict], device: str, sweeps: list[dict]) -> str:
    lines = [
        f"State-feedback loop on a circle, simulated seconds per wall second ({device}).",
        "",
        "| peer | mode | dtype | B | sim s / wall s | ratio to RotorPy's best |",
        "|---|---|---|---:|---:|---:|",
    ]
    for r in rows:
        ratio = "–" if r["ratio_to_rotorpy_best"] is None else f"{r['ratio_to_rotorpy_best']:.3g}"
        lines.append(
            f"| {r['peer']} | {r['mode']} | {r['dtype']} | {r['batch']} | {r['sim_s_per_wall_s']:,.1f} | {ratio} |"
        )
    if sweeps:
        lines += [
            "",
            "Sweeps (benchmarks/sweep.py), 30-s rollouts per hour:",
            "",
            "| chunk | rollouts | per hour | peak RSS [MiB] |",
            "|---:|---:|---:|---:|",
        ]
        lines += [
            f"| {r['chunk']} | {r['rollouts']} | {r['rollouts_per_hour']:,.0f} | {r['peak_rss_mib']:.0f} |"
            for r in sweeps
        ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="every benchmark at its smoke-test size")
    ap.add_argument("--peers", action="store_true", help="also run RotorPy (makes benchmarks/.peers on first use)")
    ap.add_argument("--only", nargs="+", choices=SCRIPTS, default=list(SCRIPTS), help="a subset of the benchmarks")
    ap.add_argument(
        "--peer-duration",
        type=float,
        default=30.0,
        help="RotorPy's flight length [s] (B = 1000 at 30 s takes about 20 minutes here)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="reuse each benchmark's JSON that an earlier run of the same size wrote, run the others",
    )
    ap.add_argument(
        "--update",
        action="store_true",
        help="replace only the benchmarks run (--only) in --out, keeping its others and its comparison with the "
        "run before",
    )
    ap.add_argument("--out", default=os.path.join(HERE, "results.json"))
    ap.add_argument(
        "--note", default="", help="what changed since the previous results file (shown beside its figures)"
    )
    args = ap.parse_args(argv)
    out_dir = os.path.join(os.path.dirname(os.path.abspath(args.out)), "results")
    os.makedirs(out_dir, exist_ok=True)
    kept: dict = {}
    if args.update and os.path.exists(args.out):
        with open(args.out) as fh:
            kept = json.load(fh)
        if kept.get("quick") != args.quick:
            raise SystemExit(f"--update: {args.out} holds a {'quick' if kept.get('quick') else 'full'} run; match it")
    results = dict(kept.get("benchmarks", {}))
    runs = {name: lambda out, name=name: benchmark(name, args.quick, out) for name in args.only}
    if args.peers:
        runs["rotorpy"] = lambda out: rotorpy(args.quick, out, args.peer_duration)
    for name, run in runs.items():
        path = os.path.join(out_dir, f"{name}{'-quick' if args.quick else ''}.json")
        print(f"\n== {name} ==", flush=True)
        if args.resume and os.path.exists(path):
            print(f"reusing {path}", flush=True)
        else:
            run(path)
        with open(path) as fh:
            results[name] = json.load(fh)
    import jaxquad  # noqa: F401  (every core a JAX device, as in the benchmarks' own processes)

    sys.path.insert(0, HERE)  # the shared helpers beside this script
    import common
    import report

    rows = comparison(results)
    doc = {"quick": args.quick, "benchmarks": results, "comparison": rows}
    if args.update:  # the whole file's provenance stays the full run's; each benchmark carries its own
        doc |= {k: kept[k] for k in ("previous", "date", "machine", "device", "device_count", "jax") if k in kept}
        doc["updated"] = [*kept.get("updated", []), {**common.provenance(), "benchmarks": args.only}]
    elif not args.quick and os.path.exists(args.out):  # the run this one replaces, kept beside it
        with open(args.out) as fh:
            old = json.load(fh)
        if not old.get("quick"):
            doc["previous"] = {"date": old.get("date"), "note": args.note, "figures": report.key_figures(old)}
    common.write_results(doc, args.out, stamp=not (args.update and kept))
    device = common.device_description()
    md = markdown(rows, device, results.get("sweep", {}).get("rows", []))
    with open(os.path.splitext(args.out)[0] + ".md", "w") as fh:
        fh.write(md)
    print(md)
    if not args.quick and os.path.abspath(args.out) == os.path.abspath(os.path.join(HERE, "results.json")):
        # docs/benchmarks.md and the README's headline figures follow the results file
        subprocess.run([sys.executable, os.path.join(HERE, "..", "docs", "generate.py")], check=True)
    return doc


if __name__ == "__main__":
    main()
