"""The tuners side by side: adam against CMA-ES, Bayesian optimisation and random search (`jaxquad tune --method`),
on the tuning presets, several training seeds each, the same held-out validation batch for all.

Per preset and seed, adam runs as `jaxquad tune PRESET` does (its steps); its training wall time T sets the others'
budget: 3 T for CMA-ES and T for Bayesian optimisation and random search, so that the curves answer both "which is
best at adam's wall time" and "does adam reach CMA-ES's final objective in a third of CMA-ES's time". A fifth run,
cmaes-true, gives CMA-ES 3 T on the true objective (the true settling time in place of the surrogate). Training time
excludes validation and compiling (compile times are reported beside). Every run validates its incumbent every few
steps: the curves of validation objective against training rollouts and wall time come from those points; they are
plotted in tuning/results/tuners.png and kept beside --out as tuners-curves.json.

    python benchmarks/tuners.py [--quick] [--presets tune-sf tune-of tune-of-5ms] [--seeds 0 2 3] [--factor 3]
                                [--others-factor 1] [--add] [--summarize]
                                [--out benchmarks/results/tuners.json] [--plot tuning/results/tuners.png]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.studies.tuning import tune

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import write_results  # noqa: E402

RUNS = {
    "adam": ("adam", "surrogate"),
    "cmaes": ("cmaes", "surrogate"),
    "bo": ("bo", "surrogate"),
    "random": ("random", "surrogate"),
    "cmaes-true": ("cmaes", "true"),
}
"""Each run's label: ([tuning] method, objective). cmaes-true minimises the true objective (the true 2 % settling
time in place of the surrogate), which no gradient can."""
METHODS = tuple(RUNS)
SEARCHES = ("cmaes", "bo", "random")
"""The gradient-free runs on adam's objective, whose best result the others are timed against."""
VALIDATE_EVERY = {"adam": 5, "cmaes": 2, "random": 2, "bo": 5}
"""Steps between validations: about every 5 % of a run (a CMA-ES generation flies population x batch rollouts)."""
QUICK = [
    "simulation.solver='rk4'",
    "simulation.dt=0.02",
    "simulation.duration=2.0",
    "simulation.output_dt=0.04",
    "tuning.batch=2",
    "tuning.validation_batch=2",
    "tuning.population=3",
    "tuning.steps=3",
]
"""--quick: thesis-4.2 as tests/test_tuners.py flies it, so that a test run compiles nothing new for it."""


def curve(result) -> list[dict]:
    """(training rollouts, training seconds, validation objective, true objective) at every validation of the run:
    each validation comes before its step, so it counts what the steps before it spent."""
    points, rollouts, seconds = [], 0, 0.0
    for r in result.history:
        if "validation" in r:
            points.append(
                {
                    "rollouts": rollouts,
                    "wall_s": seconds,
                    "objective": r["validation"]["objective"],
                    "true_objective": r["validation"]["true_objective"],
                }
            )
        rollouts, seconds = r.get("rollouts", rollouts), r.get("wall_s", seconds)
    return points


def at(points: list[dict], wall_s: float, key: str = "objective") -> float:
    """The validation figure of the last point at or before wall_s (the incumbent a user would have then)."""
    return [p[key] for p in points if p["wall_s"] <= wall_s + 1e-9][-1]


def reached(points: list[dict], target: float) -> float | None:
    """The first training time at which the validation objective is at or below target (None: never)."""
    return next((p["wall_s"] for p in points if p["objective"] <= target), None)


def fly(preset: str, label: str, seed: int, extra: list[str], budget_s: float | None) -> dict:
    sc = load(preset, extra)
    method, objective = RUNS[label]
    section = {"method": method, "objective": objective, "seed": seed, "validate_every": VALIDATE_EVERY[method]}
    if budget_s is not None:
        section |= {"steps": 10**6, "budget_seconds": budget_s}
    t0 = time.perf_counter()
    result = tune(sc, section, progress=False)
    points = curve(result)
    v = result.validation
    return {
        "preset": preset,
        "method": label,
        "seed": seed,
        "steps": result.steps_done,
        "rollouts": result.budget["rollouts"],
        "train_s": result.budget["seconds"],
        "compile_s": result.timing["compile_s"],
        "command_s": time.perf_counter() - t0,
        "stopped_by": result.budget["stopped_by"],
        "start_objective": v["initial"]["objective"],
        "final_objective": v["tuned"]["objective"],
        "final_true_objective": v["tuned"]["true_objective"],
        "final_diverged": v["tuned"]["diverged"],
        "candidates": result.proposals["candidates"],
        "infeasible": result.proposals["infeasible"],
        "nan": result.proposals["nan"],
        "curve": points,
    }


def summarize(runs: list[dict], factor: float) -> tuple[list[dict], list[dict]]:
    """Per preset and method: the validation objective at adam's wall time and at the end, mean and spread over the
    seeds, the time to reach the best gradient-free result; per preset: the claim about adam and CMA-ES."""
    rows, claims = [], []
    for preset in dict.fromkeys(r["preset"] for r in runs):
        mine = [r for r in runs if r["preset"] == preset]
        seeds = sorted({r["seed"] for r in mine})
        get = {(r["method"], r["seed"]): r for r in mine}
        T = {s: get["adam", s]["train_s"] for s in seeds}
        best_free = {s: min(get[m, s]["final_objective"] for m in SEARCHES if (m, s) in get) for s in seeds}
        for m in METHODS:
            if not all((m, s) in get for s in seeds):
                continue
            equal = [at(get[m, s]["curve"], T[s]) if m != "adam" else get[m, s]["final_objective"] for s in seeds]
            final = [get[m, s]["final_objective"] for s in seeds]
            true = [get[m, s]["final_true_objective"] for s in seeds]
            times = [
                reached(
                    get[m, s]["curve"] + [{"wall_s": get[m, s]["train_s"], "objective": get[m, s]["final_objective"]}],
                    best_free[s],
                )
                for s in seeds
            ]
            rows.append(
                {
                    "preset": preset,
                    "method": m,
                    "seeds": len(seeds),
                    "objective_at_adam_time_mean": float(np.mean(equal)),
                    "objective_at_adam_time_min": min(equal),
                    "objective_at_adam_time_max": max(equal),
                    "final_objective_mean": float(np.mean(final)),
                    "final_objective_min": min(final),
                    "final_objective_max": max(final),
                    "final_true_objective_mean": float(np.mean(true)),
                    "train_s_mean": float(np.mean([get[m, s]["train_s"] for s in seeds])),
                    "rollouts_mean": float(np.mean([get[m, s]["rollouts"] for s in seeds])),
                    "compile_s_first": max(get[m, s]["compile_s"] for s in seeds),
                    "s_to_best_gradient_free": None if None in times else float(np.mean(times)),
                    "reached_best_gradient_free": sum(t is not None for t in times),
                    "infeasible": sum(get[m, s]["infeasible"] for s in seeds),
                    "nan": sum(get[m, s]["nan"] for s in seeds),
                }
            )
        if all(("cmaes", s) in get for s in seeds):
            wins = [
                get["adam", s]["final_objective"] <= get["cmaes", s]["final_objective"]
                and get["adam", s]["train_s"] <= get["cmaes", s]["train_s"] / 3 + 1e-9
                for s in seeds
            ]
            claims.append(
                {
                    "preset": preset,
                    "seeds": len(seeds),
                    "cmaes_budget": f"{factor:g} x adam's time",
                    "adam_reaches_cmaes_final_in_a_third_of_its_time": sum(wins),
                    "adam_final_mean": float(np.mean([get["adam", s]["final_objective"] for s in seeds])),
                    "cmaes_final_mean": float(np.mean([get["cmaes", s]["final_objective"] for s in seeds])),
                    "adam_train_s_mean": float(np.mean(list(T.values()))),
                    "cmaes_train_s_mean": float(np.mean([get["cmaes", s]["train_s"] for s in seeds])),
                }
            )
    return rows, claims


def plot(runs: list[dict], path: str) -> None:
    """Validation objective against training wall time and against training rollouts, per preset: the mean over
    the seeds as a line (each run's incumbent held between its validations), the seeds' range as a band."""
    from matplotlib.figure import Figure

    presets = list(dict.fromkeys(r["preset"] for r in runs))
    fig = Figure(figsize=(11, 3.8 * len(presets)))
    axes = fig.subplots(len(presets), 2, squeeze=False)
    for row, preset in zip(axes, presets, strict=True):
        for i, m in enumerate(METHODS):
            mine = [r for r in runs if r["preset"] == preset and r["method"] == m]
            if not mine:
                continue
            for ax, x in zip(row, ("wall_s", "rollouts"), strict=True):
                grid = np.linspace(0, max(r["train_s" if x == "wall_s" else "rollouts"] for r in mine), 200)
                ys = []
                for r in mine:
                    pts = r["curve"] + [
                        {x: r["train_s" if x == "wall_s" else "rollouts"], "objective": r["final_objective"]}
                    ]
                    xs, vs = np.array([p[x] for p in pts]), np.array([p["objective"] for p in pts])
                    ys.append(vs[np.clip(np.searchsorted(xs, grid, side="right") - 1, 0, len(vs) - 1)])
                ys = np.array(ys)
                ax.plot(grid, ys.mean(0), color=f"C{i}", label=m)
                ax.fill_between(grid, ys.min(0), ys.max(0), color=f"C{i}", alpha=0.2)
        row[0].set_xlabel("training wall time [s]")
        row[1].set_xlabel("training rollouts")
        row[1].set_xscale("symlog", linthresh=100)
        for ax in row:
            ax.set_ylabel(f"{preset}: validation objective [m]")
            ax.grid(alpha=0.3)
        row[0].legend()
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): thesis-4.2, 2-s flights, 2 seeds")
    ap.add_argument("--presets", nargs="+", default=None)
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds (validation keeps seed 1)")
    ap.add_argument("--factor", type=float, default=3.0, help="CMA-ES' budget in multiples of adam's training time")
    ap.add_argument("--others-factor", type=float, default=1.0, help="bo's and random's budget, likewise")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "tuners.json"))
    ap.add_argument(
        "--plot",
        default=None,
        help="the curves as PNG (default: tuning/results/tuners.png, which "
        "docs/benchmarks.md shows; with --quick, beside --out)",
    )
    ap.add_argument(
        "--add",
        action="store_true",
        help="keep the runs already in --out (and its curves file) of other presets, and summarise them with these",
    )
    ap.add_argument("--summarize", action="store_true", help="fly nothing: summarise and plot the runs in --out again")
    args = ap.parse_args(argv)
    if args.summarize:
        args.add, args.presets = True, ["(none)"]
    presets = args.presets or (["thesis-4.2"] if args.quick else ["tune-sf", "tune-of", "tune-of-5ms"])
    seeds = args.seeds or ([0, 2] if args.quick else [0, 2, 3])
    extra = QUICK if args.quick else []
    runs, adam_s = [], 0.0
    print(
        f"{'preset':<12} {'method':<7} {'seed':>4} {'steps':>6} {'rollouts':>9} {'train s':>8} {'compile s':>9} "
        f"{'start':>8} {'final':>8} {'true':>8} {'infeas':>6} {'nan':>4}"
    )
    for preset in presets if not args.summarize else []:
        for seed in seeds:
            for m in METHODS:
                factor = args.factor if RUNS[m][0] == "cmaes" else args.others_factor
                r = fly(preset, m, seed, extra, None if m == "adam" else factor * adam_s)
                adam_s = r["train_s"] if m == "adam" else adam_s
                runs.append(r)
                print(
                    f"{preset:<12} {m:<7} {seed:>4} {r['steps']:>6} {r['rollouts']:>9} {r['train_s']:>8.1f} "
                    f"{r['compile_s']:>9.1f} {r['start_objective']:>8.4f} {r['final_objective']:>8.4f} "
                    f"{r['final_true_objective']:>8.4f} {r['infeasible']:>6} {r['nan']:>4}",
                    flush=True,
                )
    curves_path = os.path.splitext(args.out)[0] + "-curves.json"
    if args.add and os.path.exists(args.out):
        with open(args.out) as fh, open(curves_path) as gh:
            kept, points = (
                json.load(fh)["runs"],
                {(c["preset"], c["method"], c["seed"]): c["points"] for c in json.load(gh)["curves"]},
            )
        runs = [
            {**r, "curve": points[r["preset"], r["method"], r["seed"]]} for r in kept if r["preset"] not in presets
        ] + runs
    rows, claims = summarize(runs, args.factor)
    for c in claims:
        k = c["adam_reaches_cmaes_final_in_a_third_of_its_time"]
        verdict = (
            "does"
            if k == c["seeds"]
            else "does not"
            if k == 0
            else f"does in {k} of {c['seeds']} seeds and does not otherwise"
        )
        print(
            f"{c['preset']}: adam {verdict} reach CMA-ES's final objective in a third of CMA-ES's time "
            f"({c['adam_reaches_cmaes_final_in_a_third_of_its_time']} of {c['seeds']} seeds; "
            f"adam {c['adam_final_mean']:.4f} "
            f"in {c['adam_train_s_mean']:.0f} s, CMA-ES {c['cmaes_final_mean']:.4f} in {c['cmaes_train_s_mean']:.0f} s)"
        )
    doc = {
        "benchmark": "tuners",
        "cmaes_factor": args.factor,
        "others_factor": args.others_factor,
        "validation_seed": 1,
        "summary": rows,
        "claims": claims,
        "runs": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
    }
    write_results(doc, args.out)
    curves = [{"preset": r["preset"], "method": r["method"], "seed": r["seed"], "points": r["curve"]} for r in runs]
    write_results({"benchmark": "tuners curves", "curves": curves}, curves_path)
    default = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tuning", "results", "tuners.png")
    plot(runs, args.plot or (os.path.splitext(args.out)[0] + ".png" if args.quick else default))
    return doc


if __name__ == "__main__":
    main()
