"""docs/benchmarks.md from benchmarks/results.json: every figure of the last `run_all.py` run, with when, where, on
how many devices, in which dtype and at which batch size it was measured, and the ratios to the peers of that run.

    python benchmarks/report.py [--results benchmarks/results.json] [--out docs/benchmarks.md] [--check]

Nothing here is typed by hand: rerun run_all.py, then this script (or `python docs/generate.py`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results.json")
OUT = os.path.join(HERE, "..", "docs", "benchmarks.md")

TITLES = {
    "rollout": "Closed-loop rollouts against scipy (`rollout.py`)",
    "tuning": "The tuning step (`tuning.py`)",
    "gradients": "Gradients through the tuning rollouts: cost and quality against the horizon (`gradients.py`)",
    "sampled": "The 5 ms sampled-data loop (`sampled.py`)",
    "sweep": "Sweep throughput (`sweep.py`)",
    "rotorpy": "RotorPy, the peer simulator (`rotorpy_peer.py`)",
    "compile": "Compile time and time to first result (`compile.py`)",
    "jets": "Derivative chains: nested jvp against Taylor mode (`jets.py`)",
    "convergence": "The convergence study (`convergence.py`)",
    "tuners": "The tuners side by side (`tuners.py`)",
    "formation": "Formations (`formation.py`)",
    "identification": "Identification: calibration of the standard errors, and tuning on the identified plant "
    "(`identification.py`)",
    "field": "The closed-loop vector field, part by part (`field.py`)",
    "ladder": "The scaling ladder: gradient methods against CMA-ES and sep-CMA-ES as d grows (`ladder.py`)",
    "parametrization": "What a larger θ buys: schedules, each drone's gains, the estimator (`parametrization.py`)",
}
PROVENANCE = ("date", "machine", "device", "device_count", "jax")
"""What common.provenance() adds to every document."""


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if v != v or v in (float("inf"), float("-inf")):
            return str(v)
        if abs(v) >= 1000:
            return f"{v:,.0f}"
        return f"{v:.4g}"
    if isinstance(v, list | dict):
        return json.dumps(v)
    return str(v).replace("|", "\\|")


def table(rows: list[dict]) -> list[str]:
    """A markdown table of dict rows, one column per key (in order of first appearance)."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    right = [all(isinstance(r.get(c), int | float) or r.get(c) is None for r in rows) for c in cols]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---:" if a else "---" for a in right) + "|"]
    lines += ["| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |" for r in rows]
    return lines


def provenance(doc: dict) -> str:
    got = {k: doc.get(k) for k in PROVENANCE}
    software = (
        f"JAX {got['jax']}" if got["jax"] else f"torch {doc['torch']}" if doc.get("torch") else "software unrecorded"
    )
    return (
        f"Measured {got['date'] or 'on an unrecorded date'} on {got['machine'] or 'an unrecorded machine'}: "
        f"{got['device'] or '?'} ({got['device_count'] or '?'} devices), {software}."
    )


def tuner_verdicts(doc: dict) -> list[str]:
    """What the tuners' benchmark shows, in sentences: per preset and budget, whether the default method's claim
    holds, and which method is best there (a document of the earlier design, adam's time against 3 times it for
    CMA-ES: whether adam reaches CMA-ES' final objective in a third of its time)."""
    if "budgets_s" in doc:
        return _budget_verdicts(doc)
    lines = []
    for c in doc.get("claims", []):
        k, n = c["adam_reaches_cmaes_final_in_a_third_of_its_time"], c["seeds"]
        verdict = "does" if k == n else "does not" if k == 0 else f"does in {k} of {n} seeds (not in the others)"
        rows = [r for r in doc.get("summary", []) if r["preset"] == c["preset"]]
        at_T = min(rows, key=lambda r: r["objective_at_adam_time_mean"])
        final = min(rows, key=lambda r: r["final_objective_mean"])
        true = min(rows, key=lambda r: r["final_true_objective_mean"])
        lines.append(
            f"* **{c['preset']}**: adam {verdict} reach CMA-ES' final objective in a third of CMA-ES' training time "
            f"(adam {c['adam_final_mean']:.4g} after {c['adam_train_s_mean']:.0f} s; "
            f"CMA-ES {c['cmaes_final_mean']:.4g} "
            f"after {c['cmaes_train_s_mean']:.0f} s; means over {n} seeds). At adam's training time the best is "
            f"{at_T['method']} ({at_T['objective_at_adam_time_mean']:.4g}); "
            f"at the end of each budget, {final['method']} "
            f"({final['final_objective_mean']:.4g}); on the true objective, {true['method']} "
            f"({true['final_true_objective_mean']:.4g}). Infeasible proposals: "
            f"{sum(r['infeasible'] for r in rows)}; NaN objectives: {sum(r['nan'] for r in rows)}."
        )
    if lines:
        lines += [
            "",
            "The curves, validation objective against training time and rollouts with the seeds' range: "
            "[tuning/results/tuners.png](../tuning/results/tuners.png).",
            "",
        ]
    return lines


def _time_to_target(t: float | None, from_reading: bool, within: bool, budget_s: float) -> str:
    """One seed's time to a speed claim's target: its seconds, "never", or, for a seed read without its curve,
    whether its reading at the budget was at the target."""
    if from_reading:
        return f"{'at most' if within else 'more than'} {budget_s:g} s (its curve gone)"
    return "never" if t is None else f"{t:.0f} s"


def _claim_figure(k: str, v, claim: dict) -> str:
    """One figure of a tuners claim: a mean, a seeds' range (min to max) or the seconds each seed took to a target
    (a seed without its curve: whether it reached it within the budget, from its reading there)."""
    if k.endswith("_range"):
        return f"{k.removesuffix('_range')} range {v[0]:.4g} to {v[1]:.4g}"
    if k.endswith("_to_target"):
        method = k.removesuffix("_s_to_target")
        read = claim.get(f"{method}_from_reading", [False] * len(v))
        within = claim.get(f"{method}_within", [None] * len(v))
        times = ", ".join(_time_to_target(t, r, w, claim["budget_s"]) for t, r, w in zip(v, read, within, strict=True))
        return f"{method} reached it after {times}"
    return f"{k.removesuffix('_mean')} {v:.4g}"


def _budget_verdicts(doc: dict) -> list[str]:
    """tuner_verdicts of a document of equal budgets (benchmarks/tuners.py)."""
    lines = []
    for c in doc.get("claims", []):
        shown = [(k, v) for k, v in c.items() if k.endswith(("_mean", "_range", "_to_target"))]
        figures = "; ".join(_claim_figure(k, v, c) for k, v in shown)
        rows = [r for r in doc.get("summary", []) if r["preset"] == c["preset"] and r["budget_s"] == c["budget_s"]]
        key = "objective_mean" if c["counting"] == "training time" else "with_compile_mean"
        best = min(rows, key=lambda r: r[key]) if rows else None
        lines.append(
            f"* **{c['preset']}**, {c['budget_s']:g} s of {c['counting']}: {c['claim']}: "
            f"{'holds' if c['holds'] else 'does not hold'} ({figures}; {c['seeds']} seeds)"
            + (f"; the best there is {best['method']} ({best[key]:.4g})." if best else ".")
        )
    worse = sum(r["worse_than_start"] for r in doc.get("summary", []) if r["budget_s"] == max(doc["budgets_s"]))
    if lines:
        lines += [
            "",
            f"Runs that returned gains worse on validation than the start's: {worse}. The curves, the incumbent's "
            "validation objective against training time and rollouts with the seeds' range: "
            "[tuning/results/tuners.png](../tuning/results/tuners.png).",
            "",
        ]
    return lines


def section(name: str, doc: dict) -> list[str]:
    """One benchmark's document: its provenance, its settings, then each list of rows as a table."""
    lines = [f"## {TITLES.get(name, name)}", "", provenance(doc), ""]
    if name == "tuners":
        lines += tuner_verdicts(doc)
    settings = {
        k: v
        for k, v in doc.items()
        if k not in PROVENANCE and not (isinstance(v, list) and v and isinstance(v[0], dict))
    }
    if settings:
        lines += ["Settings: " + "; ".join(f"{k} = {_fmt(v)}" for k, v in settings.items()) + ".", ""]
    for key, value in doc.items():
        if isinstance(value, list) and value and isinstance(value[0], dict):
            lines += [f"`{key}`:", "", *table(value), ""]
    return lines


def key_figures(results: dict) -> dict[str, float]:
    """The figures compared from run to run, by label: jaxquad's rates and compile times, the tuning step, the cost
    of a gradient, the sampled loop and the sweeps."""
    bench, out = results.get("benchmarks", {}), {}
    for r in bench.get("rollout", {}).get("rows", []):
        if r["peer"].startswith("jaxquad"):
            loop = "output" if "output" in r["peer"] else "state"
            label = f"rollout {loop} {r['mode']} {r['dtype']} B={r['batch']} {r['duration_s']:g} s"
            out[f"{label}: sim s / wall s"] = r["sim_s_per_wall_s"]
            out[f"{label}: compile s"] = r["compile_s"]
    for r in bench.get("tuning", {}).get("rows", []):
        loop = "" if r.get("scenario", "tune-sf") == "tune-sf" else f" {r['scenario']}"
        label = (
            f"tuning step{loop} B={r['batch']} {r['horizon_s']:g} s{'' if r['checkpoint_steps'] else ' no checkpoint'}"
        )
        out[f"{label}: step s"] = r["step_s"]
        out[f"{label}: value_and_grad / forward"] = r["grad_over_forward"]
        out[f"{label}: step compile s"] = r["step_compile_s"]
    for r in bench.get("gradients", {}).get("cost", []):
        label = f"gradients {r['preset']} B={r['batch']} {r['horizon_s']:g} s"
        out[f"{label}: value_and_grad s per member"] = r["value_and_grad_s_per_member"]
        out[f"{label}: value_and_grad / forward"] = r["value_and_grad_over_forward"]
    for r in bench.get("sampled", {}).get("throughput", []):
        plant = "" if r.get("plant", "rigid") == "rigid" else f", {r['plant']} plant"
        label = f"sampled {r['sensors']} sensors{plant} B={r['batch']}"
        out[f"{label}: sim s / wall s"] = r["sim_seconds_per_wall_second"]
        out[f"{label}: compile s"] = r["compile_s"]
    for r in bench.get("sweep", {}).get("rows", []):
        out[f"sweep chunk {r['chunk']}: rollouts per hour"] = r["rollouts_per_hour"]
    for r in bench.get("convergence", {}).get("rows", []):
        out[f"{r['what']}: starts per s"] = r["starts_per_s"]
    for r in bench.get("formation", {}).get("rows", []):
        label = f"{r['peer']} {r['solver']} {r['feedforward']} B={r['batch']}"
        out[f"{label}: sim s / wall s"] = r["sim_s_per_wall_s"]
        out[f"{label}: compile s"] = r["compile_s"]
    for r in bench.get("compile", {}).get("rows", []):
        out[f"{r['program']}: trace + lower + compile s"] = r["total_s"]
        out[f"{r['program']}: StableHLO ops"] = r["stablehlo_ops"]
        out[f"{r['program']}: command warm s"] = r.get("command_warm_s")
    return {k: v for k, v in out.items() if isinstance(v, int | float)}


def against_previous(results: dict) -> list[str]:
    """A table of this run's key figures beside those of the run it replaced (run_all.py keeps them as "previous")."""
    previous = results.get("previous")
    if not previous:
        return []
    now, before = key_figures(results), previous["figures"]
    rows = [
        {"figure": k, "previous": before[k], "this run": v, "this / previous": v / before[k] if before[k] else None}
        for k, v in now.items()
        if k in before
    ]
    return [
        "## Against the previous run",
        "",
        f"This run beside the one it replaced ({previous.get('date') or 'undated'})"
        + (f"; what changed in between: {previous['note']}" if previous.get("note") else "")
        + ". Rates are better when higher, seconds when lower; identical runs here differ by up to 2x.",
        "",
        *table(rows),
        "",
    ]


def markdown(results: dict) -> str:
    lines = [
        "# Benchmarks",
        "",
        "Generated by `python benchmarks/report.py` from `benchmarks/results.json`, which "
        "`python benchmarks/run_all.py --peers` writes; nothing here is copied by hand. Timings on a shared machine "
        "vary by up to 2x between identical runs: every run time is the best of repeats, compile time is reported "
        "apart, and ratios are only taken between figures of the same run. `sim_s_per_wall_s` is simulated seconds "
        "per wall-clock second over the whole batch; `rel_error_vs_thesis` is member 0's mean position error against "
        "the independent reference values (tests/data/thesis_reference.json). What each script measures: "
        "[benchmarks/README.md](../benchmarks/README.md).",
        "",
        provenance(results)
        + (" A quick (smoke-test) run: these figures are not representative." if results.get("quick") else ""),
        "",
    ]
    if results.get("comparison"):
        lines += [
            "## All simulators side by side",
            "",
            "The state-feedback loop on a circle, each rate with its ratio to RotorPy's best batched rate in the "
            "same run (the work per simulated second differs: RotorPy also models rotor speeds and "
            "aerodynamics; the steps differ, see each row's mode).",
            "",
            *table(results["comparison"]),
            "",
        ]
    lines += against_previous(results)
    for name, doc in results.get("benchmarks", {}).items():
        lines += section(name, doc)
    return "\n".join(lines).rstrip() + "\n"


def _pick(rows: list[dict], **match) -> dict | None:
    """The first row whose keys equal match's values."""
    return next((r for r in rows if all(r.get(k) == v for k, v in match.items())), None)


def headline(results: dict) -> str:
    """The README's headline figures (a bullet list), each linked to docs/benchmarks.md, from the same run."""
    bench = results.get("benchmarks", {})
    rows = bench.get("rollout", {}).get("rows", [])
    link = "([docs/benchmarks.md](docs/benchmarks.md))"
    lines = []
    dopri = _pick(rows, peer="jaxquad", mode="dopri5", dtype="float64", batch=1)
    rk4 = _pick(rows, peer="jaxquad", mode="rk4", dtype="float64", batch=1024)
    ros2 = _pick(rows, peer="jaxquad (output)", mode="ros2", batch=1024)
    if dopri and rk4 and ros2:
        lines.append(
            f"* Accuracy: the mean position error of the thesis' Sec. 6.1 flight is within "
            f"{dopri['rel_error_vs_thesis']:.1e} (relative) of the independent reference with dopri5, "
            f"{rk4['rel_error_vs_thesis']:.1e} with RK4 at 25 ms; Sec. 6.2's output feedback within "
            f"{ros2['rel_error_vs_thesis']:.1e} with ROS2 at 5 ms {link}."
        )
    if rk4:
        rotorpy = _pick(results.get("comparison", []), peer="jaxquad", mode="rk4", dtype="float64", batch=1024)
        ratio = rotorpy and rotorpy.get("ratio_to_rotorpy_best")
        lines.append(
            f"* Throughput, state feedback, RK4 in float64 at B = 1,024: {rk4['sim_s_per_wall_s']:,.0f} "
            f"simulated seconds per wall second, {rk4['speedup_vs_scipy']:,.0f} times scipy's RK45 on the "
            f"same vector field"
            + (f" and {ratio:.0f} times RotorPy's best batched rate per simulated second" if ratio else "")
            + f" {link}."
        )
    if ros2:
        lines.append(
            f"* The stiff output-feedback loop, ROS2 at B = 1,024: {ros2['sim_s_per_wall_s']:,.0f} simulated "
            f"seconds per wall second, {ros2['speedup_vs_scipy_radau']:,.0f} times scipy's Radau {link}."
        )
    sweeps = bench.get("sweep", {}).get("rows", [])
    if sweeps:
        best = max(sweeps, key=lambda r: r["rollouts_per_hour"])
        lines.append(
            f"* Sweeps: {best['rollouts_per_hour'] / 1e6:.1f} million 30-s rollouts an hour in chunks of "
            f"{best['chunk']:,} {link}."
        )
    study = _pick(bench.get("convergence", {}).get("rows", []), what="study convergence convergence-sf")
    if study and study["horizon_s"] == 30.0:
        lines.append(
            f"* The convergence study: {study['starts']:,} thirty-second starts of the state-feedback loop in "
            f"{(study['compile_s'] + study['run_s']) / 60:.1f} minutes, compile included "
            f"({study['starts_per_s']:,.0f} starts per second) {link}."
        )
    formations = bench.get("formation", {}).get("rows", [])
    flock = _pick(formations, peer="jaxquad formation", solver="rk4", feedforward="exact", batch=256)
    alone = _pick(formations, peer="jaxquad, drones alone", solver="rk4", batch=1024)
    if flock and alone:
        lines.append(
            f"* Formations: 256 formations of four distinct coupled drones over 30 s, RK4 at 10 ms, "
            f"{flock['sim_s_per_wall_s']:,.0f} formation-seconds per wall second "
            f"({flock['drone_sim_s_per_wall_s']:,.0f} "
            f"drone-seconds; the same 1,024 drones flown alone: {alone['sim_s_per_wall_s']:,.0f}) {link}."
        )
    tuners = bench.get("tuners", {})
    verdict = next((line for line in tuner_verdicts(tuners) if line.startswith("* **tune-sf**")), None)
    if verdict and not results.get("quick"):
        if "budgets_s" in tuners:  # the claims at the largest budget, compile counted
            b = max(tuners["budgets_s"])
            at = [c for c in tuners["claims"] if c["budget_s"] == b and c["counting"] == "training and compile time"]
            mean = lambda c: c[next(k for k in c if k.endswith("_mean"))]  # noqa: E731  (the default's, first)
            each = "; ".join(
                f"{c['preset']}: {c['claim'].split(' at or below')[0]} {mean(c):.4g} against {c['cmaes_mean']:.4g}"
                for c in at
            )
            lines.append(
                f"* Tuners at {b:g} s of training and compile time, {min(c['seeds'] for c in at)} seed(s): the "
                f"default method at or below CMA-ES on {sum(c['holds'] for c in at)} of {len(at)} presets ({each}) "
                f"{link}."
            )
        else:
            lines.append(verdict.split(". At adam")[0].replace("* **tune-sf**:", "* Tuners, tune-sf:") + f" {link}.")
    if lines:
        lines.append(f"* {provenance(results)}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", default=RESULTS)
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--check", action="store_true", help="exit 1 if --out differs from what --results gives")
    args = ap.parse_args(argv)
    with open(args.results) as fh:
        text = markdown(json.load(fh))
    if args.check:
        current = open(args.out).read() if os.path.exists(args.out) else ""
        if current != text:
            print(f"{args.out} is out of date: run python benchmarks/report.py", file=sys.stderr)
            return 1
        return 0
    with open(args.out, "w") as fh:
        fh.write(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
