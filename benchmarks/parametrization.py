"""What a larger theta buys: each richer parametrisation tuned against the one it extends, on the same problem.

Three pairs, each on one or two scenarios:
- a gain schedule (k_rho, k_nu, k0 over the path's phase, 16 knots each: [tuning] gain_schedule) against the
  constant gains, on tune-sf's circle and on the same problem flying the lemniscate;
- each drone's own gains ([tuning] per_drone) against one factor on every drone's, on formation-distinct-4 and
  formation-distinct-16 (10 s flights; the formation error weighted 1 in the objective);
- the Mambo estimator's constants ([estimator]: the complementary filter's weight and the Kalman filters' noise
  covariances, all but the vision update's, which the Mambo model leaves off) tuned beside the gains, against the
  gains alone, on tune-of-5ms and mambo-6.1 (the 5 ms loop, its sensors' noise on).

Both sides of a pair are tuned by adam for the same number of steps from the same start (a schedule's equal knots
are the constant gains), on the same training batch, and judged on the same held-out validation batch; each returns
its best validated set (select = "best"). A row gives the validation objective, the mean position error, the x-y
drift at the end and, for a formation, its mean formation error, at the start and tuned, with the training and
compile time. The claim per pair: the richer side's validation objective is at or below the other's. The curves
(validation objective against training time) go to tuning/results/parametrization.png, their points beside --out as
parametrization-curves.json.

    python benchmarks/parametrization.py [--quick] [--cases circle lemniscate formation-4 formation-16 tune-of-5ms
                                         mambo-6.1] [--out benchmarks/results/parametrization.json]
                                         [--plot tuning/results/parametrization.png]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.app.tuning_report import FLOORS
from jaxquad.studies.tuning import tune

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import dimension, save_figure, write_results  # noqa: E402
from tuners import QUICK, curve, spent  # noqa: E402

SCHEDULE = {"gains": ["k_rho", "k_nu", "k0"], "knots": 16, "over": "phase"}
ESTIMATOR = (
    "accel_weight",
    "altitude_process_noise",
    "altitude_measurement_noise",
    "velocity_process_noise",
    "velocity_measurement_noise",
    "position_process_noise",
)
"""The [estimator] keys tuned beside the gains: all but position_measurement_noise, which changes nothing while the
Mambo model's vision update is off."""
FORMATION = ["simulation.duration=10"]
CASES = {
    "circle": ("tune-sf", [], {"steps": 60}, "schedule"),
    "lemniscate": ("tune-sf", ["trajectory.kind='lemniscate'"], {"steps": 60}, "schedule"),
    "formation-4": ("formation-distinct-4", FORMATION, {"steps": 30, "formation_weight": 1.0}, "per_drone"),
    "formation-16": (
        "formation-distinct-16",
        FORMATION,
        {"steps": 30, "formation_weight": 1.0, "batch": 8, "validation_batch": 16},
        "per_drone",
    ),
    "tune-of-5ms": ("tune-of-5ms", [], {"steps": 40}, "estimator"),
    "mambo-6.1": ("mambo-6.1", [], {"steps": 20, "batch": 16, "validation_batch": 32}, "estimator"),
}
"""Each case: (preset, its overrides, the [tuning] settings both sides share, the richer side's kind)."""
SIDES = {
    "schedule": ("constant gains", "schedule"),
    "per_drone": ("one factor", "per drone"),
    "estimator": ("gains alone", "gains and estimator"),
}
QUICK_SETTINGS = {"steps": 2, "batch": 2, "validation_batch": 2}
"""--quick: two steps on two members (with QUICK's short flights on the circle)."""
FIGURES = ("objective", "mean_position_error", "xy_drift", "mean_formation_error")


def richer(kind: str, preset: str, extra: list[str], quick: bool) -> dict:
    """The [tuning] settings that make a case's richer side (quick: a schedule of 2 knots)."""
    if kind == "schedule":
        return {"gain_schedule": {**SCHEDULE, "knots": 2} if quick else SCHEDULE}
    if kind == "per_drone":
        return {"per_drone": True}
    gains = load(preset, extra).tuning({}).tuned  # the preset's tuned gains, by default every tunable one
    return {"tune": [*gains, *ESTIMATOR]}


def fly(case: str, side: int, quick: bool) -> dict:
    """One side of a case (0: the base, 1: the richer): its tuning run and what the summary reads of it."""
    preset, extra, shared, kind = CASES[case]
    if quick:  # QUICK's short flights; its batches are QUICK_SETTINGS
        extra = [*extra, *(o for o in QUICK if o.startswith("simulation."))]
    section = {
        "method": "adam",
        "seed": 0,
        "select": "best",
        **shared,
        **(QUICK_SETTINGS if quick else {}),
        **(richer(kind, preset, extra, quick) if side else {}),
    }
    sc = load(preset, extra)
    if not quick:
        jax.clear_caches()  # every side compiles as a user's first command does
    t0 = time.perf_counter()
    result = tune(sc, section, progress=False)
    used, v = spent(result, t0), result.validation
    return {
        "case": case,
        "preset": preset,
        "side": SIDES[kind][side]
        + (f", {section['gain_schedule']['knots']} knots" if "gain_schedule" in section else ""),
        "d": dimension(sc, section),
        **used,
        **{f"start_{k}": v["initial"].get(k) for k in FIGURES if k in v["initial"]},
        **{f"tuned_{k}": v["tuned"].get(k) for k in FIGURES if k in v["tuned"]},
        "best_step": result.selection["best_step"],
        "curve": curve(result),
    }


def claims(runs: list[dict]) -> list[dict]:
    """Per case: the richer side's validation objective against the base's, and the relative change of each
    figure (none where both are below the figure's floor, jaxquad.app.tuning_report.FLOORS: a continuous-time
    loop's x-y drift is rounding)."""
    out = []
    for case in dict.fromkeys(r["case"] for r in runs):
        sides = [r for r in runs if r["case"] == case]
        if len(sides) != 2:
            continue
        base, rich = sides
        change = {
            f"{k}_change_pct": 100.0 * (rich[f"tuned_{k}"] / base[f"tuned_{k}"] - 1.0)
            for k in FIGURES
            if base.get(f"tuned_{k}") is not None
            and rich.get(f"tuned_{k}") is not None
            and max(base[f"tuned_{k}"], rich[f"tuned_{k}"]) >= FLOORS.get(k, 0.0)
            and base[f"tuned_{k}"] > 0
        }
        out.append(
            {
                "case": case,
                "claim": f"the validation objective tuned with {rich['side']} is at or below that with {base['side']}",
                "holds": rich["tuned_objective"] <= base["tuned_objective"],
                "base_objective": base["tuned_objective"],
                "richer_objective": rich["tuned_objective"],
                **change,
            }
        )
    return out


def plot(runs: list[dict], path: str) -> None:
    """One panel per case, three to a row: each side's best validation objective against training time."""
    from matplotlib.figure import Figure

    cases = list(dict.fromkeys(r["case"] for r in runs))
    columns = min(len(cases), 3)
    rows = -(-len(cases) // columns)
    fig = Figure(figsize=(4.4 * columns, 3.6 * rows))
    axes = fig.subplots(rows, columns, squeeze=False).ravel()
    for ax in axes[len(cases) :]:
        ax.set_visible(False)
    for ax, case in zip(axes, cases, strict=False):
        for i, r in enumerate(x for x in runs if x["case"] == case):
            xs = [p["wall_s"] for p in r["curve"]]
            ax.plot(xs, np.minimum.accumulate([p["objective"] for p in r["curve"]]), "o-", ms=3, color=f"C{i}")
            ax.plot([], [], color=f"C{i}", label=f"{r['side']} (d = {r['d']})")
        ax.set_title(case)
        ax.set_xlabel("training wall time [s]")
        ax.set_ylabel("best validation objective [m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    save_figure(fig, path)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a smoke test: the circle only, 2 knots, 2 steps of 2 s")
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=None)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "parametrization.json"))
    ap.add_argument(
        "--plot", default=None, help="the figure (default: tuning/results/parametrization.png; --quick: by --out)"
    )
    args = ap.parse_args(argv)
    cases = args.cases or (["circle"] if args.quick else list(CASES))
    print(f"{'case':<13} {'side':<20} {'d':>4} {'steps':>5} {'train s':>8} {'compile s':>9} {'start':>8} {'tuned':>8}")
    runs = []
    for case in cases:
        for side in (0, 1):
            r = fly(case, side, args.quick)
            runs.append(r)
            print(
                f"{case:<13} {r['side']:<20} {r['d']:>4} {r['steps']:>5} {r['train_s']:>8.1f} {r['compile_s']:>9.1f} "
                f"{r['start_objective']:>8.4f} {r['tuned_objective']:>8.4f}",
                flush=True,
            )
    found = claims(runs)
    for c in found:
        print(
            f"{c['case']}: {c['claim']}: {'holds' if c['holds'] else 'does not hold'} ({c['richer_objective']:.4g} "
            f"against {c['base_objective']:.4g}; {c['objective_change_pct']:+.1f} %)"
        )
    doc = {
        "benchmark": "parametrization",
        "method": "adam",
        "seed": 0,
        "validation_seed": 1,
        "summary": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
        "claims": found,
    }
    write_results(doc, args.out)
    curves = [{"case": r["case"], "side": r["side"], "points": r["curve"]} for r in runs]
    write_results(
        {"benchmark": "parametrization curves", "curves": curves}, os.path.splitext(args.out)[0] + "-curves.json"
    )
    default = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tuning", "results", "parametrization.png")
    plot(runs, args.plot or (os.path.splitext(args.out)[0] + ".png" if args.quick else default))
    return doc


if __name__ == "__main__":
    main()
