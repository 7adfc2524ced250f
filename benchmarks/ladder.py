"""The scaling ladder: gradient methods against CMA-ES and sep-CMA-ES as the number of tuned parameters d grows, at
equal training wall time.

The problem family is tune-sf with its translational gains k_rho, k_nu, k0 scheduled over the path's phase
([tuning] gain_schedule, knots K; K = 1 is tune-sf itself, constant gains): d = 9 + 3 K, the rungs K = 1, 10, 50, 210
giving d = 12, 39, 159, 639. Beside the family, two problems of their own (PROBLEMS): "formation-16",
formation-distinct-16 with each drone's gains tuned apart ([tuning] per_drone, 10 s flights, the formation error
weighted 1, batches of 8 and 16 formations), and "estimator", tune-of-5ms with the Mambo estimator's constants tuned
beside the gains. Every (rung, method, seed) tunes for the same budget of training seconds (validation excluded, as
in tuners.py), on the same training batch for its seed and the same held-out validation batch. The first seed of
each (rung, method) compiles from cold (its compile time is reported); later seeds of the same shapes reuse the
compiled programs, which changes no training time.

Per rung it reports each method's incumbent validation objective at the budget (mean and seeds' range), and the
issue's claim: the best gradient method (least mean) reaches the better CMA-ES variant's final objective within a
fifth of that variant's wall time (its whole budget), in every seed; also the time that variant itself first
reached its final objective, and whether it improved on the start at all (where it did not, the claim holds
trivially, at 0 s). The crossover is the least d of the family from which the best gradient method's final
objective is at or below the better CMA-ES variant's on every higher rung (the problems' objectives are not the
family's, so they have their claims but no place in it). The curves (mean and seed band) go to
tuning/results/ladder.png (the family) and tuning/results/ladder-problems.png.

    python benchmarks/ladder.py [--quick] [--knots 1 10 50 210] [--problems formation-16 estimator]
                                [--methods adam lbfgs cmaes sep-cmaes] [--seeds 0 2 3] [--budget 40]
                                [--out benchmarks/results/ladder.json] [--plot tuning/results/ladder.png] [--add]

`--knots` or `--problems` with no values leaves that part out. `--add` keeps the runs of --out that this run does
not repeat (same rung, method and seed); a rung this run does not fly keeps its rows and claims as they were, with
or without its curves. Every run, row and claim carries the date its runs were flown (`date`; the runs of a document
written before runs had dates take that document's).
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
from common import dimension, provenance, save_figure, write_results  # noqa: E402
from parametrization import ESTIMATOR, FORMATION  # noqa: E402
from tuners import QUICK, VALIDATE_EVERY, curve, incumbent, reached, spent  # noqa: E402

PRESET = "tune-sf"
SCHEDULED = ("k_rho", "k_nu", "k0")
KNOTS = (1, 10, 50, 210)
PROBLEMS = {
    "formation-16": (
        "formation-distinct-16",
        FORMATION,
        {"per_drone": True, "formation_weight": 1.0, "batch": 8, "validation_batch": 16},
    ),
    "estimator": ("tune-of-5ms", [], {}),
}
"""The rungs beside the family: (preset, overrides, [tuning] settings); the estimator's also tune its gains and
ESTIMATOR (rung_problem)."""
METHODS = ("adam", "lbfgs", "cmaes", "sep-cmaes")
CMA = ("cmaes", "sep-cmaes")
SHARE = 0.2
"""The claim: the best gradient method reaches the better CMA-ES variant's final objective within this share of
that variant's wall time."""


def family_rung(knots: int) -> str:
    return f"knots-{knots}"


def knots_of(rung: str) -> int | None:
    """The family rung's K (None: a problem)."""
    return None if rung in PROBLEMS else int(rung.removeprefix("knots-"))


def rung_of(r: dict) -> str:
    """A run's, row's or claim's rung (documents written before the problems name the family's by knots alone)."""
    return r.get("rung") or family_rung(r["knots"])


def rung_problem(rung: str, extra: list[str]) -> tuple[str, list[str], dict]:
    """A rung's preset, overrides and own [tuning] settings (extra: the family's overrides, --quick's)."""
    if rung in PROBLEMS:
        preset, own, settings = PROBLEMS[rung]
        if rung == "estimator":
            settings = {**settings, "tune": [*load(preset, own).tuning({}).tuned, *ESTIMATOR]}
        return preset, own, settings
    knots = knots_of(rung)
    return (
        PRESET,
        extra,
        {"gain_schedule": {"gains": list(SCHEDULED), "knots": knots, "over": "phase"}} if knots > 1 else {},
    )


def section(method: str, seed: int, budget_s: float, settings: dict) -> dict:
    """The [tuning] table of one run: the rung's settings, the method, a budget of training time."""
    return {
        **settings,
        "method": method,
        "seed": seed,
        "validate_every": VALIDATE_EVERY.get(method, 2),
        "steps": 10**6,
        "budget_seconds": budget_s,
    }


def fly(rung: str, method: str, seed: int, budget_s: float, extra: list[str], cold: bool) -> dict:
    """One tuning run and what the summary reads of it (cold: JAX's in-process caches cleared first)."""
    if cold:
        jax.clear_caches()
    preset, overrides, settings = rung_problem(rung, extra)
    sc = load(preset, overrides)
    cfg = section(method, seed, budget_s, settings)
    t0 = time.perf_counter()
    result = tune(sc, cfg, progress=False)
    used, v = spent(result, t0), result.validation
    return {
        "rung": rung,
        "preset": preset,
        "knots": knots_of(rung),
        "d": dimension(sc, cfg),
        "method": method,
        "seed": seed,
        "budget_s": budget_s,
        **used,
        "compile_s": used["compile_s"] if cold else None,
        "date": provenance()["date"],
        "start_objective": v["initial"]["objective"],
        "final_objective": v["tuned"]["objective"],
        "worse_than_start": v["tuned"]["objective"] > v["initial"]["objective"],
        "curve": curve(result),
    }


def ident(r: dict) -> tuple:
    """A run's identity: (rung, method, seed)."""
    return rung_of(r), r["method"], r["seed"]


def flight_dates(runs: list[dict]) -> str:
    """When runs were flown: their date, or the first and the last."""
    dates = sorted({r["date"] for r in runs})
    return dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}"


def summarize(runs: list[dict], budget_s: float) -> tuple[list[dict], list[dict]]:
    """Per rung and method the incumbent's validation objective at the budget (mean, range); per rung the claim;
    each with the date its runs were flown."""
    rows, claims = [], []
    for rung in dict.fromkeys(rung_of(r) for r in runs):
        mine = [r for r in runs if rung_of(r) == rung]
        d, where = mine[0]["d"], {"rung": rung, "preset": mine[0].get("preset", PRESET), "knots": mine[0]["knots"]}
        final = {}
        for m in dict.fromkeys(r["method"] for r in mine):
            vals = [incumbent(r["curve"], budget_s)["objective"] for r in mine if r["method"] == m]
            compile_s = [r["compile_s"] for r in mine if r["method"] == m and r["compile_s"] is not None]
            final[m] = float(np.mean(vals))
            rows.append(
                {
                    **where,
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
                    "date": flight_dates([r for r in mine if r["method"] == m]),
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
                **where,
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
                "date": flight_dates([r for r in mine if r["method"] in (grad, cma)]),
            }
        )
    return rows, claims


def crossover(claims: list[dict]) -> int | None:
    """The least d of the family from which the best gradient method ends at or below the better CMA-ES variant on
    every higher rung (None: not even on the highest)."""
    found = None
    for c in sorted((c for c in claims if rung_of(c) not in PROBLEMS), key=lambda c: c["d"], reverse=True):
        if not c["gradient_at_or_below"]:
            break
        found = c["d"]
    return found


def curve_panel(ax, runs: list[dict], methods: list[str], title: str) -> None:
    """One rung's panel: each method's incumbent validation objective against training time, mean and seed band."""
    for i, m in enumerate(methods):
        mine = [r for r in runs if r["method"] == m]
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
    ax.set_title(title)
    ax.set_xlabel("training wall time [s]")
    ax.set_ylabel("validation objective [m]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)


def plot(runs: list[dict], rows: list[dict], path: str, family: bool) -> None:
    """family: one panel per rung of the family whose runs have curves, and one of the family's final objective
    against d; else one panel per problem."""
    from matplotlib.figure import Figure

    methods = list(dict.fromkeys(r["method"] for r in runs))
    rungs = [g for g in dict.fromkeys(rung_of(r) for r in runs) if (g in PROBLEMS) != family]
    fig = Figure(figsize=(4.2 * (len(rungs) + family), 3.8))
    axes = fig.subplots(1, len(rungs) + family, squeeze=False)[0]
    for ax, rung in zip(axes, rungs, strict=False):
        mine = [r for r in runs if rung_of(r) == rung]
        label = f"knots {mine[0]['knots']}" if family else rung
        curve_panel(ax, mine, methods, f"d = {mine[0]['d']} ({label})")
    axes[0].legend()
    if family:
        ax = axes[-1]
        for i, m in enumerate(methods):
            mine = [r for r in rows if r["method"] == m and rung_of(r) not in PROBLEMS]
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


def merged(runs: list[dict], out: str, curves_path: str, budget: float) -> tuple[list, list, list]:
    """--add: (runs with those of --out that this run does not repeat, --out's rows, its claims); a rung this run
    flies must find the curves of its kept runs. main summarises every rung whose runs have curves again, in place
    of its kept rows and claims."""
    with open(out) as fh:
        old = json.load(fh)
    points = {}
    if os.path.exists(curves_path):
        with open(curves_path) as fh:
            points = {ident(c): c["points"] for c in json.load(fh)["curves"]}
    if old["budget_s"] != budget:
        raise SystemExit(f"--add: {out} was flown at {old['budget_s']} s, not {budget} s")
    flown, done = {rung_of(r) for r in runs}, {ident(r) for r in runs}
    kept = [r for r in old["runs"] if ident(r) not in done]
    missing = [ident(r) for r in kept if rung_of(r) in flown and ident(r) not in points]
    if missing:
        raise SystemExit(f"--add: no curves of {missing} in {curves_path}: fly their rungs whole")
    # older documents: no rung or preset name, and no dates of their own (the document's)
    named = lambda r: {"rung": rung_of(r), "preset": r.get("preset", PRESET), "date": old["date"], **r}  # noqa: E731
    kept = [{**named(r), "curve": points.get(ident(r))} for r in kept]
    return kept + runs, [named(r) for r in old["summary"]], [named(c) for c in old["claims"]]


def order(rung: str) -> tuple:
    """The family by K, then the problems."""
    return (1, list(PROBLEMS).index(rung)) if rung in PROBLEMS else (0, knots_of(rung))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): 2-s flights, knots 1 and 4")
    ap.add_argument("--knots", nargs="*", type=int, default=None, help="the family's rungs (none: leave it out)")
    ap.add_argument(
        "--problems", nargs="*", choices=list(PROBLEMS), default=None, help="the problems (none: leave out)"
    )
    ap.add_argument("--methods", nargs="+", default=None)
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds (validation keeps seed 1)")
    ap.add_argument("--budget", type=float, default=None, help="training wall-time budget of every run [s]")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "ladder.json"))
    ap.add_argument(
        "--plot",
        default=None,
        help="the family's figure (default: tuning/results/ladder.png, the "
        "problems' beside it as ladder-problems.png; --quick: by --out)",
    )
    ap.add_argument(
        "--add",
        action="store_true",
        help="keep the runs already in --out that this run does not repeat (same rung, method and seed), and "
        "summarise them with these",
    )
    args = ap.parse_args(argv)
    knots_list = [1, 4] if args.quick and args.knots is None else KNOTS if args.knots is None else args.knots
    problems = ([] if args.quick else list(PROBLEMS)) if args.problems is None else args.problems
    rungs = [family_rung(k) for k in knots_list] + problems
    methods = args.methods or list(METHODS)
    seeds = args.seeds or ([0, 2] if args.quick else [0, 2, 3])
    budget = args.budget or (1.0 if args.quick else 40.0)
    extra = QUICK if args.quick else []
    print(
        f"{'rung':<12} {'d':>4} {'method':<10} {'seed':>4} {'steps':>6} {'rollouts':>9} {'train s':>8} "
        f"{'compile s':>9} {'start':>8} {'final':>8}"
    )
    runs = []
    for rung in rungs:
        for m in methods:
            for i, seed in enumerate(seeds):
                r = fly(rung, m, seed, budget, extra, cold=i == 0 and not args.quick)
                runs.append(r)
                c = "-" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
                print(
                    f"{rung:<12} {r['d']:>4} {m:<10} {seed:>4} {r['steps']:>6} {r['rollouts']:>9} "
                    f"{r['train_s']:>8.1f} {c:>9} {r['start_objective']:>8.4f} {r['final_objective']:>8.4f}",
                    flush=True,
                )
    curves_path = os.path.splitext(args.out)[0] + "-curves.json"
    rows, claims = [], []
    if args.add and os.path.exists(args.out):
        runs, rows, claims = merged(runs, args.out, curves_path, budget)
    position = {m: i for i, m in enumerate(METHODS)}
    runs.sort(key=lambda r: (order(rung_of(r)), position.get(r["method"], len(position)), r["seed"]))
    flown = {rung_of(r) for r in runs if r["curve"] is not None}  # these runs' rungs, and kept ones with curves
    new_rows, new_claims = summarize([r for r in runs if rung_of(r) in flown], budget)
    rows = [r for r in rows if rung_of(r) not in flown] + new_rows
    rows.sort(key=lambda r: (order(rung_of(r)), position.get(r["method"], len(position))))
    claims = sorted([c for c in claims if rung_of(c) not in flown] + new_claims, key=lambda c: order(rung_of(c)))
    found = crossover(claims)
    for c in claims:
        print(
            f"{rung_of(c)} (d = {c['d']}): {c['claim']}: {'holds' if c['holds'] else 'does not hold'} "
            f"({c['gradient']} {c['gradient_mean']:.4g} against {c['cma']} {c['cma_mean']:.4g}; seconds to it "
            f"{c['gradient_s_to_cma_final']}; {c['cma']} reached its own final at {c['cma_s_to_own_final']})"
            + ("" if c["cma_improved"] else f"; trivially: {c['cma']} never improved on the start")
        )
    print(f"crossover: the gradient side at or below CMA-ES from d = {found}")
    doc = {
        "benchmark": "ladder",
        "preset": PRESET,
        "scheduled": list(SCHEDULED),
        "problems": {k: {"preset": p, "overrides": o} for k, (p, o, _) in PROBLEMS.items()},
        "budget_s": budget,
        "validation_seed": 1,
        "share": SHARE,
        "summary": rows,
        "claims": claims,
        "crossover_d": found,
        "runs": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
    }
    write_results(doc, args.out)
    curves = [
        {"rung": rung_of(r), "knots": r["knots"], "method": r["method"], "seed": r["seed"], "points": r["curve"]}
        for r in runs
        if r["curve"] is not None
    ]
    write_results({"benchmark": "ladder curves", "curves": curves}, curves_path)
    here = os.path.dirname(os.path.abspath(__file__))
    family = args.plot or (
        os.path.splitext(args.out)[0] + ".png"
        if args.quick
        else os.path.join(here, "..", "tuning", "results", "ladder.png")
    )
    fresh = [r for r in runs if r["curve"] is not None]
    if any(rung_of(r) not in PROBLEMS for r in fresh):
        plot(fresh, rows, family, family=True)
    if any(rung_of(r) in PROBLEMS for r in fresh):
        plot(fresh, rows, os.path.splitext(family)[0] + "-problems.png", family=False)
    return doc


if __name__ == "__main__":
    main()
