"""`jaxquad identify` measured: whether its standard errors are calibrated, where a fit's time goes, and whether
gains tuned on the identified plant carry over to the "real" one better than gains tuned on the nominal plant.

Calibration: one true plant (TRUTH, every fitted parameter off the preset's estimate by 5 to 50 %), flown in
mambo-real-excited for `--duration` s (30 s, as the recovery test's logs) under `--seeds` noise seeds (sensor noise,
motion-capture noise, excitation phases), each log fitted from the preset's nominal plant. For every identified
scalar, and every ratio an open direction leaves fixed (thrust_coefficient / mass, ...), z = (fit - truth) / SE in the
fit's coordinates (logarithms; a bias in its unit). The standard errors are calibrated when |z| <= 2 in about 95 % of
fits; at least 85 % is the target.

Sim to real: TRUTH flown 60 s (seed 0) is identified, with a 20 s log of another seed held out. tune-sf's gains are
then tuned, by adam with the same steps, batches and seeds, on three plants in the same continuous-time loop (10 s
flights, RK4 at 5 ms, the motor lag's step): the controller's rigid-body model (tune-sf as it is), the nominal rich
plant (mambo-real-6.1's estimates: 20 ms lag, blade flapping, its drag) and the identified plant ([tuning]
plant_from, draws spread by the fit's standard errors). Each tuned set, and the starting gains, are flown on
TRUTH's plant on held-out starts (`jaxquad evaluate`), and the validation objective is compared.

    python benchmarks/identification.py [--quick] [--seeds 20] [--duration 30] [--skip-tuning]
                                        [--out benchmarks/results/identification.json] [--plot tuning/results]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.identify import document, identify
from jaxquad.app.scenario import load
from jaxquad.identification.log import check_log
from jaxquad.identification.recording import record_flight

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import write_results  # noqa: E402
from report import table  # noqa: E402

PRESET = "mambo-real-excited"
FIT = ("mass", "inertia", "thrust_coefficient", "torque_to_thrust", "motor_time_constant", "rotor_drag")
FIT_SENSORS = ("gyro_bias", "accel_bias")
TRUTH = {
    "mass": 0.0725,
    "inertia": [6.41e-5, 7.89e-5, 1.2e-4],
    "motor_time_constant": 0.03,
    "rotor_drag": [0.02, 0.02, 0.0147],
    "thrust_coefficient": 4.484e-8,
    "torque_to_thrust": 0.002655,
}
"""The "real" plant: mass +15 %, inertia +10 to 20 %, motor lag 30 ms against the preset's 20 ms, rotor drag +30 %, the
rotors' thrust coefficient 5 % under what the speed commands assume, kappa +10 %."""
TUNED_FROM = {
    "rigid-body model": [],
    "nominal rich plant": [
        "plant.motor_time_constant=0.02",
        "plant.blade_flapping=true",
        "plant.rotor_drag=[0.0154, 0.0154, 0.0113]",
    ],
    "identified plant": ["tuning.plant_from='{ident}'"],
}
"""The plants tuned on, as --set overrides of tune-sf (with LOOP)."""
LOOP = ["simulation.dt=0.005", "simulation.duration=10.0"]
"""RK4 at 5 ms (tune-sf's 25 ms step is longer than a rich plant's motor lag allows), 10 s flights."""


def _toml(v) -> str:
    v = np.atleast_1d(v)
    return repr(float(v[0])) if v.size == 1 else "[" + ", ".join(repr(float(x)) for x in v) + "]"


def truth_sets() -> list[str]:
    return [f"plant.{k}={_toml(v)}" for k, v in TRUTH.items()]


def _true_log(scalar: str, start: float) -> float:
    """ln of a positive scalar's truth ('inertia_y' -> ln TRUTH['inertia'][1]); the sensors' truth is the preset's."""
    base, k = (scalar[:-2], "xyz".index(scalar[-1])) if scalar[-2:] in ("_x", "_y", "_z") else (scalar, 0)
    return float(np.log(np.atleast_1d(TRUTH[base])[k])) if base in TRUTH else float(np.log(abs(start)))


def z_scores(doc: dict) -> dict[str, float]:
    """(fit - truth) / SE of every identified scalar and every fixed ratio of an open direction."""
    z = {}
    for r in doc["parameters"]:
        if not r["identified"]:
            continue
        if r["relative_se"] is not None:
            z[r["name"]] = (np.log(r["value"]) - _true_log(r["name"], r["start"])) / r["relative_se"]
        else:  # a bias: the truth is the preset's (the sensors are not drawn)
            z[r["name"]] = (r["value"] - r["start"]) / r["standard_error"]
    for d in doc["open_directions"]:
        for c in d["fixed_combinations"]:
            rows = {r["name"]: r for r in doc["parameters"]}
            true = sum(a * _true_log(n, rows[n]["start"]) for n, a in c["terms"].items())
            z[c["name"]] = (c["log_value"] - true) / c["relative_se"]
    return z


def calibration(seeds: int, duration: float) -> dict:
    base = load(PRESET)
    per_seed, seconds = [], []
    for seed in range(seeds):
        sc = load(
            PRESET,
            [*truth_sets(), f"simulation.duration={duration}", f"sampling.seed={seed}", f"excitation.seed={seed}"],
        )
        t, cols = record_flight(sc)
        log = check_log({"t": t, **cols}, name=f"seed {seed}")
        t0 = time.perf_counter()
        ident = identify([log], FIT + FIT_SENSORS, base)
        seconds.append(time.perf_counter() - t0)
        z = z_scores(document(ident))
        per_seed.append(z)
        print(
            f"seed {seed}: {sum(abs(v) <= 2 for v in z.values())}/{len(z)} within 2 SE, max |z| "
            f"{max(abs(v) for v in z.values()):.2f} ({seconds[-1]:.1f} s)",
            flush=True,
        )
    names = list(per_seed[0])
    rows = []
    for n in names:
        zs = np.array([s[n] for s in per_seed if n in s])
        rows.append(
            {
                "quantity": n,
                "fits": int(zs.size),
                "within_2se": float(np.mean(np.abs(zs) <= 2)),
                "within_3se": float(np.mean(np.abs(zs) <= 3)),
                "mean_z": float(np.mean(zs)),
                "rms_z": float(np.sqrt(np.mean(zs**2))),
            }
        )
    every = np.array([v for s in per_seed for v in s.values()])
    return {
        "seeds": seeds,
        "duration_s": duration,
        "truth": TRUTH,
        "rows": rows,
        "within_2se": float(np.mean(np.abs(every) <= 2)),
        "within_3se": float(np.mean(np.abs(every) <= 3)),
        "fit_s_mean": float(np.mean(seconds)),
        "z": per_seed,
    }


def _jaxquad(*args) -> str:
    run = subprocess.run([sys.executable, "-m", "jaxquad", *map(str, args)], check=True, capture_output=True, text=True)
    return run.stdout


def _sets(items) -> list[str]:
    return [a for s in items for a in ("--set", s)]


def sim_to_real(folder: Path, tune_args: list[str]) -> dict:
    """The identification and the three tuning runs, each flown on the truth (module docstring)."""
    t0 = time.perf_counter()
    flight, held = folder / "flight.csv", folder / "held.csv"
    _jaxquad("simulate", PRESET, *_sets(truth_sets()), "--set", "simulation.duration=60.0", "--log", flight)
    _jaxquad(
        "simulate",
        PRESET,
        *_sets([*truth_sets(), "simulation.duration=20.0", "sampling.seed=7", "excitation.seed=7"]),
        "--log",
        held,
    )
    fit = ",".join(FIT + FIT_SENSORS)
    _jaxquad("identify", flight, "--fit", fit, "--holdout", held, "--out", folder / "ident")
    ident = json.loads((folder / "ident" / "identification.json").read_text())
    identify_s = time.perf_counter() - t0
    print(f"identified in {identify_s:.0f} s (logs and fit)", flush=True)
    out: dict = {"identification_s": identify_s, "holdout": ident["holdout"], "tunings": {}}
    truth = folder / "truth.toml"
    truth.write_text(
        'name = "truth"\nextends = "tune-sf"\n[plant]\n'
        + "".join(f"{k} = {_toml(v)}\n" for k, v in TRUTH.items())
        + "blade_flapping = true\n[simulation]\ndt = 0.005\nduration = 10.0\n"
    )
    for label, sets in TUNED_FROM.items():
        sets = [s.format(ident=folder / "ident" / "identified.toml") for s in sets]
        name = label.replace(" ", "-")
        t1 = time.perf_counter()
        _jaxquad("tune", "tune-sf", *_sets([*LOOP, *sets]), *tune_args, "--json", folder / f"{name}.json")
        tune_s = time.perf_counter() - t1
        _jaxquad("evaluate", folder / f"{name}.json", truth, "--json", folder / f"{name}-on-truth.json")
        ev = json.loads((folder / f"{name}-on-truth.json").read_text())["validation"]
        own = json.loads((folder / f"{name}.json").read_text())["validation"]
        out["tunings"][label] = {
            "tune_s": tune_s,
            "start_on_own": own["initial"]["objective"],
            "tuned_on_own": own["tuned"]["objective"],
            "start_on_truth": ev["scenario"]["objective"],
            "tuned_on_truth": ev["evaluated"]["objective"],
            "tuned_mean_position_error": ev["evaluated"]["mean_position_error"],
            "tuned_diverged": ev["evaluated"]["diverged"],
        }
        print(f"{label}: {out['tunings'][label]}", flush=True)
    return out


def figure(cal: dict, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxquad.app.plotting import save_figure

    names = [r["quantity"] for r in cal["rows"]]
    fig, ax = plt.subplots(figsize=(9, 0.32 * len(names) + 1.2))
    for i, n in enumerate(names):
        zs = [s[n] for s in cal["z"] if n in s]
        ax.plot(zs, np.full(len(zs), i), "o", ms=3, alpha=0.6, color="C0")
    ax.axvspan(-2, 2, color="0.9", zorder=0)
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_xlabel("(fit - truth) / standard error")
    ax.set_title(
        f"{cal['seeds']} noise seeds, {cal['duration_s']:g} s logs: {100 * cal['within_2se']:.0f} % within 2 SE"
    )
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def sim_to_real_figure(rows: list[dict], path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxquad.app.plotting import save_figure

    fig, ax = plt.subplots(figsize=(7, 3.2))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["tuned_on_own"] for r in rows], 0.4, label="on the plant tuned on")
    ax.bar(x + 0.2, [r["tuned_on_truth"] for r in rows], 0.4, label='on the "real" plant')
    ax.axhline(rows[0]["start_on_truth"], color="k", lw=0.8, ls="--", label='starting gains on the "real" plant')
    ax.set_xticks(x, [r["tuned_on"] for r in rows])
    ax.set_yscale("log")
    ax.set_ylabel("validation objective")
    ax.set_title("gains tuned on each plant, flown on the truth")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 seeds of 10 s, a 5-step tuning")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--skip-tuning", action="store_true", help="the calibration alone")
    ap.add_argument(
        "--skip-calibration", action="store_true", help="the sim-to-real part alone, keeping --out's calibration"
    )
    ap.add_argument("--out", default="benchmarks/results/identification.json")
    ap.add_argument("--plot", default="tuning/results", metavar="DIR", help="where the figures go (tracked)")
    args = ap.parse_args(argv)
    seeds, duration = (3, 10.0) if args.quick else (args.seeds, args.duration)
    tune_args = ["--method", "adam", "--steps", "5" if args.quick else "40"]
    doc: dict = {"benchmark": "identification", "preset": PRESET, "fit": list(FIT + FIT_SENSORS), "truth": TRUTH}
    os.makedirs(args.plot, exist_ok=True)
    if args.skip_calibration:
        with open(args.out) as fh:
            earlier = json.load(fh)
        doc |= {k: earlier[k] for k in ("seeds", "duration_s", "within_2se", "within_3se", "fit_s_mean", "calibration")}
        doc["figures"] = earlier["figures"][:1]
    else:
        cal = calibration(seeds, duration)
        doc |= {k: cal[k] for k in ("seeds", "duration_s", "within_2se", "within_3se", "fit_s_mean")}
        doc["calibration"] = cal["rows"]
        print("\n".join(table(cal["rows"])))
        print(
            f"all: {100 * cal['within_2se']:.1f} % within 2 SE, {100 * cal['within_3se']:.1f} % within 3 SE; "
            f"a fit {cal['fit_s_mean']:.1f} s"
        )
        doc["figures"] = [figure(cal, os.path.join(args.plot, "identification-calibration.png"))]
        write_results({"benchmark": "identification z", "z": cal["z"]}, args.out.replace(".json", "-z.json"))
    if not args.skip_tuning:
        with tempfile.TemporaryDirectory() as tmp:
            s2r = sim_to_real(Path(tmp), tune_args)
        doc["identification_s"] = s2r["identification_s"]
        doc["holdout"] = [
            {"signal": g, "nominal_rms": s2r["holdout"][0]["nominal_rms"][g], "identified_rms": r}
            for g, r in s2r["holdout"][0]["identified_rms"].items()
        ]
        doc["sim_to_real"] = [{"tuned_on": k, **v} for k, v in s2r["tunings"].items()]
        print("\n".join(table(doc["sim_to_real"])))
        doc["figures"].append(sim_to_real_figure(doc["sim_to_real"], os.path.join(args.plot, "sim-to-real.png")))
    write_results(doc, args.out)


if __name__ == "__main__":
    main()
