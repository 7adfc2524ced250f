"""The scaling ladder: gradient methods against CMA-ES and sep-CMA-ES as the number of tuned parameters d grows, at
equal training wall time.

The problem family is tune-sf with its translational gains k_rho, k_nu, k0 scheduled over the path's phase
([tuning] gain_schedule, knots K; K = 1 is tune-sf itself, constant gains): d = 9 + 3 K, the rungs K = 1, 10, 50, 210
giving d = 12, 39, 159, 639. Every (rung, method, seed) tunes for the same budget of training seconds (validation
excluded, as in tuners.py), on the same training batch for its seed and the same held-out validation batch. The
first seed of each (rung, method) compiles from cold (its compile time is reported); later seeds of the same shapes
reuse the compiled programs, which changes no training time.

Per rung it reports each method's incumbent validation objective at the budget (mean and seeds' range), and the
issue's claim: the best gradient method (least mean) reaches the better CMA-ES variant's final objective within a
fifth of that variant's wall time (its whole budget), in every seed; also the time that variant itself first
reached its final objective, and whether it improved on the start at all (where it did not, the claim holds
trivially, at 0 s). The crossover is the least d from which the best gradient method's final objective is
at or below the better CMA-ES variant's on every higher rung. The curves (mean and seed band) go to
tuning/results/ladder.png.

    python benchmarks/ladder.py [--quick] [--knots 1 10 50 210] [--methods adam lbfgs cmaes sep-cmaes]
                                [--seeds 0 2 3] [--budget 45] [--out benchmarks/results/ladder.json]
                                [--plot tuning/results/ladder.png] [--add]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.studies.tuning import tune
from jaxquad.studies.tuning.config import GRADIENT_METHODS

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import save_figure, write_results  # noqa: E402
from tuners import QUICK, VALIDATE_EVERY, curve, incumbent, reached  # noqa: E402

PRESET = "tune-sf"
SCHEDULED = ("k_rho", "k_nu", "k0")
KNOTS = (1, 10, 50, 210)
METHODS = ("adam", "lbfgs", "cmaes", "sep-cmaes")
CMA = ("cmaes", "sep-cmaes")
SHARE = 0.2
"""The claim: the best gradient method reaches the better CMA-ES variant's final objective within this share of
that variant's wall time."""


def section(method: str, knots: int, seed: int, budget_s: float) -> dict:
    """The [tuning] table of one run: the method on the rung's schedule (none at K = 1), a budget of training time."""
    s = {
        "method": method,
        "seed": seed,
        "validate_every": VALIDATE_EVERY.get(method, 2),
        "steps": 10**6,
        "budget_seconds": budget_s,
    }
    if knots > 1:
        s["gain_schedule"] = {"gains": list(SCHEDULED), "knots": knots, "over": "phase"}
    return s


def fly(knots: int, method: str, seed: int, budget_s: float, extra: list[str], cold: bool) -> dict:
    """One tuning run and what the summary reads of it (cold: JAX's in-process caches cleared first)."""
    if cold:
        jax.clear_caches()
    t0 = time.perf_counter()
    result = tune(load(PRESET, extra), section(method, knots, seed, budget_s), progress=False)
    v = result.validation
    return {
        "knots": knots,
        "d": dimension(knots, extra),
        "method": method,
        "seed": seed,
        "budget_s": budget_s,
        "steps": result.steps_done,
        "rollouts": result.budget["rollouts"],
        "train_s": result.budget["seconds"],
        "compile_s": result.timing["compile_s"] if cold else None,
        "command_s": time.perf_counter() - t0,
        "start_objective": v["initial"]["objective"],
        "final_objective": v["tuned"]["objective"],
        "worse_than_start": v["tuned"]["objective"] > v["initial"]["objective"],
        "curve": curve(result),
    }


def ident(r: dict) -> tuple:
    """A run's identity: (knots, method, seed)."""
    return r["knots"], r["method"], r["seed"]


def dimension(knots: int, extra: list[str]) -> int:
    """d of a rung: the tuned entries of theta (tune-sf's 12, three of them replaced by K knots each)."""
    from jaxquad.studies.tuning import make_objective

    sc = load(PRESET, extra)
    obj = make_objective(sc, sc.tuning(section("adam", knots, 0, 1.0)))
    return int(sum(np.size(x) for x in jax.tree.leaves(obj.gain_map.theta0())))


def summarize(runs: list[dict], budget_s: float) -> tuple[list[dict], list[dict], int | None]:
    """Per rung and method the incumbent's validation objective at the budget (mean, range); per rung the claim;
    the crossover d."""
    rows, claims = [], []
    for knots in dict.fromkeys(r["knots"] for r in runs):
        mine = [r for r in runs if r["knots"] == knots]
        d = mine[0]["d"]
        final = {}
        for m in dict.fromkeys(r["method"] for r in mine):
            vals = [incumbent(r["curve"], budget_s)["objective"] for r in mine if r["method"] == m]
            compile_s = [r["compile_s"] for r in mine if r["method"] == m and r["compile_s"] is not None]
            final[m] = float(np.mean(vals))
            rows.append(
                {
                    "knots": knots,
                    "d": d,
                    "method": m,
                    "seeds": len(vals),
                    "objective_mean": final[m],
                    "objective_min": float(min(vals)),
                    "objective_max": float(max(vals)),
                    "start_objective": mine[0]["start_objective"],
                    "compile_s": compile_s[0] if compile_s else None,
                    "steps_mean": float(np.mean([r["steps"] for r in mine if r["method"] == m])),
                    "rollouts_mean": float(np.mean([r["rollouts"] for r in mine if r["method"] == m])),
                }
            )
        cmas = [m for m in CMA if m in final]
        grads = [m for m in final if m in GRADIENT_METHODS]
        if not cmas or not grads:
            continue
        cma = min(cmas, key=final.get)
        grad = min(grads, key=final.get)
        target = final[cma]
        times = [reached(r["curve"], target) for r in mine if r["method"] == grad]
        own = [reached(r["curve"], incumbent(r["curve"], budget_s)["objective"]) for r in mine if r["method"] == cma]
        claims.append(
            {
                "knots": knots,
                "d": d,
                "gradient": grad,
                "cma": cma,
                "gradient_mean": final[grad],
                "cma_mean": target,
                "gradient_s_to_cma_final": times,
                "cma_s_to_own_final": own,
                "budget_s": budget_s,
                "claim": f"{grad} reaches {cma}'s {budget_s:g}-s objective within {SHARE * budget_s:g} s",
                "holds": all(t is not None and t <= SHARE * budget_s for t in times),
                "cma_improved": target < mine[0]["start_objective"],
                "gradient_at_or_below": final[grad] <= target,
            }
        )
    crossover = None
    for c in sorted(claims, key=lambda c: c["d"], reverse=True):
        if not c["gradient_at_or_below"]:
            break
        crossover = c["d"]
    return rows, claims, crossover


def plot(runs: list[dict], rows: list[dict], path: str) -> None:
    """One panel per rung (incumbent validation objective against training time, mean and seed band, per method)
    and one of the final objective against d."""
    from matplotlib.figure import Figure

    rungs = list(dict.fromkeys(r["knots"] for r in runs))
    methods = list(dict.fromkeys(r["method"] for r in runs))
    fig = Figure(figsize=(4.2 * (len(rungs) + 1), 3.8))
    axes = fig.subplots(1, len(rungs) + 1, squeeze=False)[0]
    for ax, knots in zip(axes, rungs, strict=False):
        for i, m in enumerate(methods):
            mine = [r for r in runs if r["knots"] == knots and r["method"] == m]
            if not mine:
                continue
            grid = np.linspace(0, max(r["train_s"] for r in mine), 200)
            ys = []
            for r in mine:
                xs = np.array([p["wall_s"] for p in r["curve"]])
                best = np.minimum.accumulate([p["objective"] for p in r["curve"]])
                ys.append(best[np.clip(np.searchsorted(xs, grid, side="right") - 1, 0, len(best) - 1)])
            ys = np.array(ys)
            ax.plot(grid, ys.mean(0), color=f"C{i}", label=m)
            ax.fill_between(grid, ys.min(0), ys.max(0), color=f"C{i}", alpha=0.2)
        ax.set_title(f"d = {mine[0]['d']} (knots {knots})")
        ax.set_xlabel("training wall time [s]")
        ax.set_ylabel("validation objective [m]")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend()
    ax = axes[-1]
    for i, m in enumerate(methods):
        mine = [r for r in rows if r["method"] == m]
        ds = [r["d"] for r in mine]
        ax.plot(ds, [r["objective_mean"] for r in mine], "o-", color=f"C{i}", label=m)
        ax.fill_between(
            ds, [r["objective_min"] for r in mine], [r["objective_max"] for r in mine], color=f"C{i}", alpha=0.2
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("d (tuned parameters)")
    ax.set_ylabel("validation objective at the budget [m]")
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, path)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): 2-s flights, knots 1 and 4")
    ap.add_argument("--knots", nargs="+", type=int, default=None)
    ap.add_argument("--methods", nargs="+", default=None)
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds (validation keeps seed 1)")
    ap.add_argument("--budget", type=float, default=None, help="training wall-time budget of every run [s]")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "ladder.json"))
    ap.add_argument("--plot", default=None, help="the figure (default: tuning/results/ladder.png; --quick: by --out)")
    ap.add_argument(
        "--add",
        action="store_true",
        help="keep the runs already in --out that this run does not repeat (same knots, method and seed), and "
        "summarise them with these",
    )
    args = ap.parse_args(argv)
    knots_list = args.knots or ([1, 4] if args.quick else list(KNOTS))
    methods = args.methods or list(METHODS)
    seeds = args.seeds or ([0, 2] if args.quick else [0, 2, 3])
    budget = args.budget or (1.0 if args.quick else 45.0)
    extra = QUICK if args.quick else []
    print(
        f"{'knots':>5} {'d':>4} {'method':<10} {'seed':>4} {'steps':>6} {'rollouts':>9} {'train s':>8} "
        f"{'compile s':>9} {'start':>8} {'final':>8}"
    )
    runs = []
    for knots in knots_list:
        for m in methods:
            for i, seed in enumerate(seeds):
                r = fly(knots, m, seed, budget, extra, cold=i == 0 and not args.quick)
                runs.append(r)
                c = "-" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
                print(
                    f"{knots:>5} {r['d']:>4} {m:<10} {seed:>4} {r['steps']:>6} {r['rollouts']:>9} "
                    f"{r['train_s']:>8.1f} {c:>9} {r['start_objective']:>8.4f} {r['final_objective']:>8.4f}",
                    flush=True,
                )
    curves_path = os.path.splitext(args.out)[0] + "-curves.json"
    if args.add and os.path.exists(args.out):
        with open(args.out) as fh, open(curves_path) as gh:
            old, points = json.load(fh), {ident(c): c["points"] for c in json.load(gh)["curves"]}
        if old["budget_s"] != budget:
            raise SystemExit(f"--add: {args.out} was flown at {old['budget_s']} s, not {budget} s")
        done = {ident(r) for r in runs}
        kept = [{**r, "curve": points[ident(r)]} for r in old["runs"] if ident(r) not in done]
        order = {m: i for i, m in enumerate(METHODS)}
        runs = sorted(kept + runs, key=lambda r: (r["knots"], order.get(r["method"], len(order)), r["seed"]))
    rows, claims, crossover = summarize(runs, budget)
    for c in claims:
        print(
            f"d = {c['d']}: {c['claim']}: {'holds' if c['holds'] else 'does not hold'} "
            f"({c['gradient']} {c['gradient_mean']:.4g} against {c['cma']} {c['cma_mean']:.4g}; seconds to it "
            f"{c['gradient_s_to_cma_final']}; {c['cma']} reached its own final at {c['cma_s_to_own_final']})"
            + ("" if c["cma_improved"] else f"; trivially: {c['cma']} never improved on the start")
        )
    print(f"crossover: the gradient side at or below CMA-ES from d = {crossover}")
    doc = {
        "benchmark": "ladder",
        "preset": PRESET,
        "scheduled": list(SCHEDULED),
        "budget_s": budget,
        "validation_seed": 1,
        "share": SHARE,
        "summary": rows,
        "claims": claims,
        "crossover_d": crossover,
        "runs": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
    }
    write_results(doc, args.out)
    curves = [{"knots": r["knots"], "method": r["method"], "seed": r["seed"], "points": r["curve"]} for r in runs]
    write_results({"benchmark": "ladder curves", "curves": curves}, curves_path)
    default = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tuning", "results", "ladder.png")
    plot(runs, rows, args.plot or (os.path.splitext(args.out)[0] + ".png" if args.quick else default))
    return doc


if __name__ == "__main__":
    main()
