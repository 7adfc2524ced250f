"""The tuners side by side at equal training wall time: every method of `jaxquad tune --method` on tune-sf, tune-of,
tune-of-5ms and tune-sf-robust, several training seeds each, the same held-out validation batch for all.

Each (preset, method, seed) runs once, with budget_seconds the largest budget (180 s by default) and select = "best".
Its figure at a budget b is the incumbent it held then: the least validation objective among its validations up to
b s of training, the start's included (what it would have returned had its budget been b, but for the step in
flight at b, which no method's reading counts); at the largest budget, which every run flew, what it
returned. A method whose steps depend on its budget (PER_BUDGET:
hybrid switches from CMA-ES to lm at a share of it) runs once per budget instead, and each budget is read from its
own run. On a preset with [tuning] max_error (tune-sf-robust: "start"), only validated sets within the bound count,
as select = "best" returns them. Every budget is read twice: over training time alone, and with the run's compile
time counted inside it (the incumbent at b - compile_s), because a user waits for the compile too. Training time
excludes validation.

Per preset and budget, the summary gives each method's mean validation objective with the seeds' range, the claim
the issue asks for is stated whichever way it falls (the default method at or below CMA-ES), and on every row
whether the method returned gains worse on validation than the start's. The curves (validation objective against
training time and rollouts, mean and seed band) go to tuning/results/tuners.png, their points beside --out as
tuners-curves.json; where some runs' curves are gone (kept runs), the others are drawn beside --out instead
(tuners-drawn.png), so that a figure of some runs does not replace that of all.

    python benchmarks/tuners.py [--quick] [--presets tune-sf tune-of tune-of-5ms tune-sf-robust] [--seeds 0 2 3]
                                [--methods adam lm lbfgs hybrid cmaes random] [--budgets 60 180] [--default METHOD]
                                [--add]
                                [--summarize] [--out benchmarks/results/tuners.json] [--plot tuning/results/tuners.png]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax
import numpy as np

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.studies.tuning import tune

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import provenance, save_figure, write_results  # noqa: E402

RUNS = {
    "adam": {"method": "adam"},
    "adam-b128": {"method": "adam", "batch": 128},
    "lm": {"method": "lm"},
    "lbfgs": {"method": "lbfgs"},
    "hybrid": {"method": "hybrid"},
    "cmaes-grad": {"method": "cmaes-grad"},
    "cmaes": {"method": "cmaes"},
    "bo": {"method": "bo"},
    "random": {"method": "random"},
    "cmaes-true": {"method": "cmaes", "objective": "true"},
}
"""Each run's label: its [tuning] settings over the preset's. adam-b128 is adam on a training batch of 128 (in the
gradient benchmark a value_and_grad member costs 2.4 times less there than in a batch of 16); cmaes-true minimises
the true objective (the true 2 % settling time in place of the surrogate), which no gradient can."""
METHODS = ("adam", "lm", "lbfgs", "hybrid", "cmaes", "random")
"""The runs by default."""
PER_BUDGET = ("hybrid",)
"""Methods flown once per budget: what they do depends on the budget itself."""
PRESETS = ("tune-sf", "tune-of", "tune-of-5ms", "tune-sf-robust")
VALIDATE_EVERY = {"adam": 5, "lm": 2, "lbfgs": 2, "hybrid": 2, "cmaes": 2, "cmaes-grad": 2, "random": 2, "bo": 5}
"""Steps between validations: a few seconds of training each (a CMA-ES generation flies population x batch
rollouts, an lm step 5 x batch and the Jacobian's tangents)."""
QUICK = [
    "simulation.solver='rk4'",
    "simulation.dt=0.02",
    "simulation.duration=2.0",
    "simulation.output_dt=0.04",
    "tuning.batch=2",
    "tuning.validation_batch=2",
    "tuning.population=3",
]
"""--quick: thesis-4.2 as tests/test_tuners.py flies it, so that a test run compiles nothing new for it."""


def curve(result) -> list[dict]:
    """(training rollouts, training seconds, validation figures) at every validation of the run: each validation
    comes before its step, so it counts what the steps before it spent; the last is the last iterate's."""
    points, rollouts, seconds = [], 0, 0.0
    for r in result.history:
        if "validation" in r:
            v = r["validation"]
            points.append(
                {
                    "rollouts": rollouts,
                    "wall_s": seconds,
                    "objective": v["objective"],
                    "true_objective": v["true_objective"],
                    "max_position_error": v["max_position_error"],
                    "diverged": v["diverged"],
                }
            )
        rollouts, seconds = r.get("rollouts", rollouts), r.get("wall_s", seconds)
    return points


def within(point: dict, bound: float | None, start: dict) -> bool:
    """Whether a validation is within the bound (None: no bound), as Selection keeps it: its largest error (over
    the members that did not diverge; None: all did) at most the bound, and no more members diverged than at the
    start (curves recorded before "diverged": none)."""
    largest = point["max_position_error"]
    diverged = point.get("diverged", 0) <= start.get("diverged", 0)
    return bound is None or (largest is not None and largest <= bound and diverged)


def incumbent(points: list[dict], wall_s: float, bound: float | None = None) -> dict:
    """The best validated point at or before wall_s of training (the start's where wall_s <= 0), of those whose
    largest error is within the run's [tuning] max_error bound if it had one: what select = "best" returns there."""
    kept = [p for p in points[1:] if within(p, bound, points[0])]
    return min((p for p in points[:1] + kept if p["wall_s"] <= max(wall_s, 0.0) + 1e-9), key=lambda p: p["objective"])


def reached(points: list[dict], target: float, bound: float | None = None) -> float | None:
    """The first training time at which the validation objective is at or below target, within the run's max_error
    bound if it had one (None: never)."""
    ok = lambda p: p["objective"] <= target and within(p, bound, points[0])  # noqa: E731
    return next((p["wall_s"] for p in points if ok(p)), None)


def fly(preset: str, label: str, seed: int, extra: list[str], budget_s: float, cold: bool = True) -> dict:
    """One tuning run of budget_s seconds of training, and what the summary reads of it. cold: JAX's in-process
    caches are cleared first, so that every run compiles its programs as a user's first command does (a run after
    another of the same shapes would otherwise find them compiled, and its compile time counted as none); --quick,
    a smoke test, keeps them."""
    if cold:
        jax.clear_caches()
    sc = load(preset, extra)
    section = {
        **RUNS[label],
        "seed": seed,
        "validate_every": VALIDATE_EVERY[RUNS[label]["method"]],
        "steps": 10**6,
        "budget_seconds": budget_s,
    }
    t0 = time.perf_counter()
    result = tune(sc, section, progress=False)
    used, v = spent(result, t0), result.validation
    return {
        "preset": preset,
        "method": label,
        "seed": seed,
        "budget_s": budget_s,
        **used,
        "stopped_by": result.budget["stopped_by"],
        "start_objective": v["initial"]["objective"],
        "final_objective": v["tuned"]["objective"],
        "final_true_objective": v["tuned"]["true_objective"],
        "start_max_position_error": v["initial"]["max_position_error"],
        "final_max_position_error": v["tuned"]["max_position_error"],
        "final_diverged": v["tuned"]["diverged"],
        "best_step": result.selection["best_step"],
        "validations": result.selection["validations"],
        "worse_than_start": v["tuned"]["objective"] > v["initial"]["objective"],
        "candidates": result.proposals["candidates"],
        "infeasible": result.proposals["infeasible"],
        "nan": result.proposals["nan"],
        "curve": curve(result),
    }


def spent(result, t0: float) -> dict:
    """What a tuning run spent: its steps, training rollouts and seconds, its compile seconds, and the command's
    wall time since t0 (perf_counter)."""
    return {
        "steps": result.steps_done,
        "rollouts": result.budget["rollouts"],
        "train_s": result.budget["seconds"],
        "compile_s": result.timing["compile_s"],
        "command_s": time.perf_counter() - t0,
    }


def _spread(values: list[float]) -> dict:
    return {"mean": float(np.mean(values)), "min": float(min(values)), "max": float(max(values))}


FLOWN_BUDGET = 180.0
"""The budget of runs recorded before budget_s was (every method then flew the largest budget, 180 s)."""


def key(r: dict) -> tuple:
    """A run's identity: (preset, method, seed, the budget it flew)."""
    return r["preset"], r["method"], r["seed"], r.get("budget_s", FLOWN_BUDGET)


def answers(method: str, flown: float, b: float) -> bool:
    """Whether a run of the method, flown with budget `flown`, answers budget b: a PER_BUDGET method's run only its
    own budget, any other's every budget up to its own."""
    return abs(flown - b) < 1e-9 if method in PER_BUDGET else flown >= b - 1e-9


def run_for(runs: dict, method: str, seed: int, b: float) -> dict | None:
    """The run of (method, seed) that answers budget b: the one of least flown budget at or above b (for a
    PER_BUDGET method, the one flown at b)."""
    fits = [r for (m, s, flown), r in runs.items() if m == method and s == seed and answers(m, flown, b)]
    return min(fits, key=lambda r: r.get("budget_s", FLOWN_BUDGET)) if fits else None


def bound(r: dict, max_error) -> float | None:
    """The largest validation error [m] a run's returned set may have under its preset's [tuning] max_error."""
    if max_error != "start":
        return max_error
    start = r["start_max_position_error"]
    return math.inf if start is None else start  # a start whose every member diverged bounds nothing


def reading(r: dict, b: float, whole: bool, max_error) -> tuple[float, float]:
    """A run's incumbent objective at budget b, over training time and with its compile counted: read off its curve
    (whole: what it returned, its last step and final validation included), or, for a kept run whose curve is gone,
    from the readings it was written with (its "at")."""
    if "curve" not in r:
        return tuple(r["at"][f"{b:g}"])
    limit = bound(r, max_error)
    return (
        incumbent(r["curve"], math.inf if whole else b, limit)["objective"],
        incumbent(r["curve"], b - r["compile_s"], limit)["objective"],
    )


def readable(r: dict | None, budgets: list[float]) -> bool:
    """Whether the summary can read a run at every budget: by its curve, or by the readings it was written with."""
    return r is not None and ("curve" in r or all(f"{b:g}" in r.get("at", {}) for b in budgets))


def figure(flown: dict, m: str, b: float, seeds: list[int], max_error, whole: bool) -> tuple[dict, dict, dict]:
    """Method m at budget b over the seeds, of the runs flown ((method, seed, budget) -> run): the incumbent's
    objective over training time and with the compile counted (mean and range), and the runs by seed. With whole
    (b is the largest budget, which every method flew) the training-time reading is what each run returned, its
    last step and final validation included; below it, every reading stops at b."""
    get = {s: run_for(flown, m, s, b) for s in seeds}
    train, counted = zip(*(reading(get[s], b, whole, max_error) for s in seeds), strict=True)
    return _spread(list(train)), _spread(list(counted)), get


def written_readings(runs: list[dict], budgets: list[float], max_errors: dict) -> None:
    """Every run with its curve gains its readings at the budgets it answers ("at": budget -> [training time, with
    the compile counted]), so that a later --add can summarise it once the curves file is gone."""
    for r in runs:
        if "curve" in r:
            r["at"] = {
                f"{b:g}": list(reading(r, b, b == max(budgets), max_errors.get(r["preset"])))
                for b in budgets
                if answers(r["method"], key(r)[3], b)
            }


def read_from_rows(runs: list[dict], rows: list[dict]) -> None:
    """A kept run with neither its curve nor its readings, alone in a kept summary row of its method (seeds: one),
    takes its readings from that row, which holds exactly its figures."""
    for row in (x for x in rows if x["seeds"] == 1):
        (seed,) = row["seed_list"]
        for r in runs:
            if (r["preset"], r["method"], r["seed"]) == (row["preset"], row["method"], seed) and "curve" not in r:
                r.setdefault("at", {})[f"{row['budget_s']:g}"] = [row["objective_mean"], row["with_compile_mean"]]


def summarize(
    runs: list[dict], budgets: list[float], presets: dict[str, tuple], kept: dict | None = None
) -> tuple[list[dict], list[dict]]:
    """Per preset, method and budget: the validation objective of the incumbent over training time alone and with
    the compile counted, within the preset's max_error bound, mean and range over the seeds the method has flown;
    per preset and budget, the claims about its default method and CMA-ES, from those rows where both have the same
    seeds (presets: preset -> (default method, max_error)). A method with a run that cannot be read (its curve gone,
    and no readings written) keeps its rows of kept (a document of this script); a preset whose two rows differ in
    their seeds keeps kept's claims about the same default. The speed claim reads the default's runs at the
    smallest budget: its time to CMA-ES' objective from a curve, and for a run whose curve is gone whether its
    reading there is at or below it (its time then None)."""
    kept = kept or {"summary": [], "claims": []}
    rows, claims = [], []
    for preset in dict.fromkeys(r["preset"] for r in runs):
        default, max_error = presets[preset]
        mine = [r for r in runs if r["preset"] == preset]
        flown = {key(r)[1:]: r for r in mine}
        seeds_of = {
            m: [s for s in sorted({r["seed"] for r in mine}) if all(run_for(flown, m, s, b) for b in budgets)]
            for m in dict.fromkeys(r["method"] for r in mine)
        }

        for m, seeds in seeds_of.items():
            if not all(readable(run_for(flown, m, s, b), [b]) for s in seeds for b in budgets):
                rows += [x for x in kept["summary"] if (x["preset"], x["method"]) == (preset, m)]
                continue
            for b in budgets if seeds else []:
                train, counted, get = figure(flown, m, b, seeds, max_error, b == max(budgets))
                rows.append(
                    {
                        "preset": preset,
                        "method": m,
                        "budget_s": b,
                        "seeds": len(seeds),
                        "seed_list": seeds,
                        "objective_mean": train["mean"],
                        "objective_min": train["min"],
                        "objective_max": train["max"],
                        "with_compile_mean": counted["mean"],
                        "with_compile_min": counted["min"],
                        "with_compile_max": counted["max"],
                        "compile_s_mean": float(np.mean([get[s]["compile_s"] for s in seeds])),
                        "start_objective": float(np.mean([get[s]["start_objective"] for s in seeds])),
                        "worse_than_start": sum(get[s]["worse_than_start"] for s in seeds),
                        "infeasible": sum(get[s]["infeasible"] for s in seeds),
                        "nan": sum(get[s]["nan"] for s in seeds),
                    }
                )
        mine_rows = {(x["method"], x["budget_s"]): x for x in rows if x["preset"] == preset}
        pair = [mine_rows.get((m, b)) for m in (default, "cmaes") for b in budgets]
        seeds = pair[0]["seed_list"] if pair[0] else []
        b_max, b_min = max(budgets), min(budgets)
        fastest = [run_for(flown, default, s, b_min) for s in seeds]
        if not seeds or any(x is None or x["seed_list"] != seeds for x in pair):
            claims += [c for c in kept["claims"] if c["preset"] == preset and c["claim"].startswith(f"{default} ")]
            continue
        for b in budgets:
            for counting, field in (("training time", "objective"), ("training and compile time", "with_compile")):
                d, c = mine_rows[(default, b)], mine_rows[("cmaes", b)]
                claims.append(
                    {
                        "preset": preset,
                        "budget_s": b,
                        "counting": counting,
                        "seeds": len(seeds),
                        "claim": f"{default} at or below CMA-ES",
                        "holds": d[f"{field}_mean"] <= c[f"{field}_mean"],
                        f"{default}_mean": d[f"{field}_mean"],
                        f"{default}_range": [d[f"{field}_min"], d[f"{field}_max"]],
                        "cmaes_mean": c[f"{field}_mean"],
                        "cmaes_range": [c[f"{field}_min"], c[f"{field}_max"]],
                    }
                )
        if default == "cmaes":  # the speed claim compares a method with CMA-ES: none to make where it is CMA-ES
            continue
        if not all(readable(r, [b_min]) for r in fastest):
            speed = f"{default} reaches"
            claims += [c for c in kept["claims"] if c["preset"] == preset and c["claim"].startswith(speed)]
            continue
        target = mine_rows[("cmaes", b_max)]["objective_mean"]
        times = [reached(r["curve"], target, bound(r, max_error)) if "curve" in r else None for r in fastest]
        within_b = [
            t is not None and t <= b_min if "curve" in r else reading(r, b_min, b_min == b_max, max_error)[0] <= target
            for r, t in zip(fastest, times, strict=True)
        ]
        claims.append(
            {
                "preset": preset,
                "budget_s": b_min,
                "counting": "training time",
                "seeds": len(seeds),
                "claim": f"{default} reaches CMA-ES' {b_max:g}-s objective within {b_min:g} s",
                "holds": all(within_b),
                f"{default}_s_to_target": times,
                f"{default}_within": within_b,
                f"{default}_from_reading": ["curve" not in r for r in fastest],
                "cmaes_mean": target,
            }
        )
    return rows, claims


def plot(runs: list[dict], path: str, max_errors: dict) -> None:
    """The incumbent's validation objective (within the preset's max_error bound, max_errors: preset -> it) against
    training wall time and against training rollouts, per preset: the mean over the seeds as a line, the seeds'
    range as a band."""
    from matplotlib.figure import Figure

    largest = {}
    for r in runs:  # a PER_BUDGET method's curve: its run of the largest budget
        if key(r)[:3] not in largest or key(r)[3] > key(largest[key(r)[:3]])[3]:
            largest[key(r)[:3]] = r
    runs = list(largest.values())
    presets = list(dict.fromkeys(r["preset"] for r in runs))
    fig = Figure(figsize=(11, 3.8 * len(presets)))
    axes = fig.subplots(len(presets), 2, squeeze=False)
    for row, preset in zip(axes, presets, strict=True):
        for i, m in enumerate(dict.fromkeys(r["method"] for r in runs)):
            mine = [r for r in runs if r["preset"] == preset and r["method"] == m]
            if not mine:
                continue
            for ax, x in zip(row, ("wall_s", "rollouts"), strict=True):
                grid = np.linspace(0, max(r["train_s" if x == "wall_s" else "rollouts"] for r in mine), 200)
                ys = []
                for r in mine:
                    xs = np.array([p[x] for p in r["curve"]])
                    limit = bound(r, max_errors.get(preset))
                    best = np.minimum.accumulate(
                        [
                            p["objective"] if i == 0 or within(p, limit, r["curve"][0]) else np.inf
                            for i, p in enumerate(r["curve"])
                        ]
                    )
                    ys.append(best[np.clip(np.searchsorted(xs, grid, side="right") - 1, 0, len(best) - 1)])
                ys = np.array(ys)
                ax.plot(grid, ys.mean(0), color=f"C{i}", label=m)
                ax.fill_between(grid, ys.min(0), ys.max(0), color=f"C{i}", alpha=0.2)
        row[0].set_xlabel("training wall time [s]")
        row[1].set_xlabel("training rollouts")
        row[1].set_xscale("symlog", linthresh=100)
        for ax in row:
            ax.set_ylabel(f"{preset}: validation objective [m]")
            ax.set_yscale("log")
            ax.grid(alpha=0.3)
        row[0].legend()
    save_figure(fig, path)


def kept_document(out: str, quick: bool) -> dict:
    """The runs --add keeps: --out's, or where it is absent (a fresh checkout: benchmarks/results/ is not kept),
    the tuners section of benchmarks/results.json, whose runs carry no curves."""
    if os.path.exists(out):
        with open(out) as fh:
            return json.load(fh)
    results = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json")
    with open(results) as fh:
        doc = json.load(fh)
    if doc.get("quick") != quick or "tuners" not in doc["benchmarks"]:
        return {"runs": [], "summary": [], "claims": []}
    return doc["benchmarks"]["tuners"]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): thesis-4.2, 2-s flights, 2 seeds")
    ap.add_argument("--presets", nargs="+", default=None)
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds (validation keeps seed 1)")
    ap.add_argument("--methods", nargs="+", default=None, choices=tuple(RUNS))
    ap.add_argument("--budgets", nargs="+", type=float, default=None, help="training wall-time budgets [s]")
    ap.add_argument(
        "--default",
        default=None,
        help="the method the claims are about (default: each preset's, as `jaxquad tune PRESET` chooses it)",
    )
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "tuners.json"))
    ap.add_argument(
        "--plot",
        default=None,
        help="the curves as PNG (default: tuning/results/tuners.png, which "
        "docs/benchmarks.md shows; with --quick, or where some runs' curves are gone, beside --out)",
    )
    ap.add_argument(
        "--add",
        action="store_true",
        help="keep the runs already in --out (and its curves file; where --out is absent, benchmarks/results.json's) "
        "that this run does not repeat, and summarise them with these",
    )
    ap.add_argument("--summarize", action="store_true", help="fly nothing: summarise and plot the runs in --out again")
    args = ap.parse_args(argv)
    if args.summarize:
        args.add = True
    presets = args.presets or (["thesis-4.2"] if args.quick else list(PRESETS))
    seeds = args.seeds or ([0, 2] if args.quick else [0, 2, 3])
    methods = args.methods or list(METHODS)
    budgets = sorted(args.budgets or ([0.5, 1.0] if args.quick else [60.0, 180.0]))
    extra = QUICK if args.quick else []
    runs = []
    print(
        f"{'preset':<14} {'method':<9} {'seed':>4} {'steps':>6} {'rollouts':>9} {'train s':>8} {'compile s':>9} "
        f"{'start':>8} {'final':>8} {'best step':>9} {'infeas':>6} {'nan':>4}"
    )
    for preset in presets if not args.summarize else []:
        for seed in seeds:
            for m, b in [(x, b) for x in methods for b in (budgets if x in PER_BUDGET else [budgets[-1]])]:
                r = fly(preset, m, seed, extra, b, cold=not args.quick)
                runs.append(r)
                print(
                    f"{preset:<14} {m:<9} {seed:>4} {r['steps']:>6} {r['rollouts']:>9} {r['train_s']:>8.1f} "
                    f"{r['compile_s']:>9.1f} {r['start_objective']:>8.4f} {r['final_objective']:>8.4f} "
                    f"{r['best_step']:>9} {r['infeasible']:>6} {r['nan']:>4}",
                    flush=True,
                )
    curves_path = os.path.splitext(args.out)[0] + "-curves.json"
    kept = None
    if args.add:
        kept = kept_document(args.out, args.quick)
        points = {}
        if os.path.exists(curves_path):
            with open(curves_path) as fh:
                points = {key(c): c["points"] for c in json.load(fh)["curves"]}
        done = {key(r) for r in runs}
        old = [{**r, **({"curve": points[key(r)]} if key(r) in points else {})} for r in kept["runs"]]
        read_from_rows(old, kept["summary"])
        runs = [r for r in old if key(r) not in done] + runs
    settings = {p: load(p, extra).tuning() for p in dict.fromkeys(r["preset"] for r in runs)}
    defaults = {p: args.default or cfg.method for p, cfg in settings.items()}
    max_errors = {p: cfg.max_error for p, cfg in settings.items()}
    rows, claims = summarize(runs, budgets, {p: (defaults[p], max_errors[p]) for p in settings}, kept)
    written_readings(runs, budgets, max_errors)
    for c in claims:
        figures = ", ".join(f"{k} {v}" for k, v in c.items() if k.endswith(("_mean", "_range", "_to_target")))
        print(
            f"{c['preset']} at {c['budget_s']:g} s of {c['counting']}: {c['claim']}: "
            f"{'holds' if c['holds'] else 'does not hold'} ({c['seeds']} seeds; {figures})"
        )
    worse = [f"{r['preset']} {r['method']} seed {r['seed']}" for r in runs if r["worse_than_start"]]
    print(f"runs that returned gains worse on validation than the start's: {worse or 'none'}")
    doc = {
        "benchmark": "tuners",
        "budgets_s": budgets,
        "default": defaults,
        "validation_seed": 1,
        "summary": rows,
        "claims": claims,
        "runs": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
    }
    # nothing flown: the runs keep the provenance they were flown with
    kept_provenance = args.summarize and "date" in kept
    if kept_provenance:
        doc |= {k: kept[k] for k in provenance() if k in kept}
    write_results(doc, args.out, stamp=not kept_provenance)
    curves = [
        {"preset": r["preset"], "method": r["method"], "seed": r["seed"], "budget_s": key(r)[3], "points": r["curve"]}
        for r in runs
        if "curve" in r
    ]
    write_results({"benchmark": "tuners curves", "curves": curves}, curves_path)
    default = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tuning", "results", "tuners.png")
    drawn = [r for r in runs if "curve" in r]  # a kept run whose curve is gone is summarised, not drawn
    path = args.plot or (os.path.splitext(args.out)[0] + ".png" if args.quick else default)
    if drawn and len(drawn) < len(runs) and not args.plot:  # a figure of some runs does not replace that of all
        path = os.path.splitext(args.out)[0] + "-drawn.png"
        print(f"{len(runs) - len(drawn)} runs have no curve: the {len(drawn)} others are drawn in {path}")
    if drawn:
        plot(drawn, path, max_errors)
    return doc


if __name__ == "__main__":
    main()
