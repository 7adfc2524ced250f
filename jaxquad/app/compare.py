"""The saturation-variant comparison of Sec. 4.2: the PD saturated at once (4.11) beside P and D saturated separately
(4.12), on the thesis' scenarios and across a sweep of (k_rho, k_nu, k0) times a batch of initial conditions (the
sweep itself: jaxquad.studies.compare.sweep_comparison, importable from here too).

Each variant keeps its own k_inf (0.9 and 0.45 f_min / m, (4.14)/(4.15)); everything else is shared.
"""

from __future__ import annotations

import copy
from typing import Any

from jaxquad.app.presets import PRESETS
from jaxquad.app.report import run_scenario
from jaxquad.app.scenario import ScenarioError, build, load, read_toml
from jaxquad.app.schema import merge, resolve
from jaxquad.control.saturation import SATURATIONS
from jaxquad.studies.compare import sweep_comparison

THESIS_CASES = {"thesis-4.2": 10.0, "thesis-6.1": 1.0}
"""The thesis' two settings of k0 (Table 4.2 and Sec. 6.1), both from rest at the origin on (3.8)."""

DEFAULT_SWEEP = {
    "name": "compare-saturation",
    "gains": {"k0": 10.0},
    "simulation": {"solver": "rk4", "dt": 0.025, "output_dt": 0.05},
    "batch": {"size": 32, "seed": 0, "position": 0.5, "velocity": 0.2, "attitude": 0.3, "rate": 0.5},
    "sweep": {
        "kind": "grid",
        "chunk": 1024,
        "gains": {"k_rho": [1.0, 1.8, 3.0], "k_nu": [0.5, 1.0, 2.0], "k0": [1.0, 3.0, 10.0]},
    },
}
"""The built-in sweep: 27 gain points x 32 starts around rest at the origin, 30 s, RK4 at 25 ms."""


DEFAULT_OUTPUT_SWEEP = {
    "name": "compare-saturation-output",
    "base": "mambo-6.2-scaled",
    "simulation": {"duration": 30.0, "output_dt": 0.05},
    "batch": {"size": 16, "seed": 0, "position": 0.5, "velocity": 0.2, "attitude": 0.3, "rate": 0.5},
    "sweep": {
        "kind": "grid",
        "chunk": 1024,
        "gains": {"k_rho": [0.25, 0.5, 1.0], "k_nu": [0.5, 1.0, 2.0], "k0": [1.0, 3.0, 10.0]},
    },
}
"""Output feedback: mambo-6.2-scaled (the 5 ms loop, ideal sensors, forward Euler) over 27 gain points x 16 starts."""


def thesis_comparison(output: bool = False) -> list[dict]:
    """Both variants on thesis-4.2 (k0 = 10) and thesis-6.1 (k0 = 1), nominal start, the scenarios' own solver; with
    `output`, also on thesis-6.2 (output feedback, its default ROS2 at 5 ms)."""
    rows = []
    cases = THESIS_CASES | ({"thesis-6.2": 10.0} if output else {})
    for preset, k0 in cases.items():
        for saturation in SATURATIONS:
            run = run_scenario(load(preset, [f"controller.saturation='{saturation}'"]), keep_states=False)
            m = run.rollout.metrics
            rows.append(
                {
                    "scenario": preset,
                    "k0": k0,
                    "saturation": saturation,
                    "settling_time": float(m.settling_time[0]),
                    "mean_position_error": float(m.mean_position_error[0]),
                    "diverged": bool(m.diverged[0]),
                    "compile_s": run.compile_s,
                }
            )
    return rows


def comparison_scenarios(source: str | None) -> dict:
    """{saturation: the sweep scenario of that variant}, built (and so checked) before anything flies: `source` a
    TOML file with [sweep] and [batch], None DEFAULT_SWEEP, "output" DEFAULT_OUTPUT_SWEEP.

    Raises:
        ScenarioError: the file sets [controller] saturation or kinf_factor (each variant has its own), or a bad key.
    """
    raw = DEFAULT_SWEEP if source is None else DEFAULT_OUTPUT_SWEEP if source == "output" else read_toml(source)
    fixed = sorted(set(raw.get("controller", {})) & {"saturation", "kinf_factor"})
    if fixed:
        raise ScenarioError(
            f"{source} sets [controller] {' and '.join(fixed)}, which compare-saturation sets itself (each variant "
            "with its own default k_inf, (4.14)/(4.15)): remove it from the file"
        )
    scenarios = {saturation: _scenario(raw, saturation) for saturation in SATURATIONS}
    for scenario in scenarios.values():
        scenario.sweep()
    return scenarios


def _scenario(raw: dict, saturation: str):
    """The sweep scenario with the given saturation (and that variant's default k_inf); a "base" key names a preset
    whose sections the others extend."""
    raw = copy.deepcopy(raw)
    if "base" in raw:
        raw = merge(PRESETS[raw.pop("base")][1], raw)
    raw.setdefault("controller", {})["saturation"] = saturation
    raw["controller"].pop("kinf_factor", None)
    return build(resolve(raw), name=f"{raw.get('name', 'sweep')}-{saturation}")


def tuned_comparison(out: str, preset: str = "tune-sf", steps: int | None = None, progress: bool = True) -> list[dict]:
    """The fair comparison: each variant tuned by the preset's [tuning] (same batches, seeds and steps), then both
    validated on the same starts; one row per variant with its tuned gains and validation figures."""
    from jaxquad.studies.tuning import tune

    rows = []
    for saturation in SATURATIONS:
        scenario = load(preset, [f"controller.saturation='{saturation}'"])
        cfg = scenario.tuning({} if steps is None else {"steps": steps})
        result = tune(scenario, cfg, checkpoint=f"{out}/tuned-{saturation}.checkpoint.npz", progress=progress)
        rows.append(
            {
                "saturation": saturation,
                "tuned_gains": result.tuned_gains,
                **{
                    f"{when}_{k}": result.validation[when][k]
                    for when in ("initial", "tuned")
                    for k in ("objective", "mean_position_error", "settling_time", "diverged")
                },
                "compile_s": result.timing["compile_s"],
            }
        )
    return rows


def compare_saturation(
    source: str | None, out: str, output: bool = False, tuned: bool = False, say=print
) -> tuple[dict, dict]:
    """The whole comparison of `jaxquad compare-saturation`: the thesis' scenarios, the sweep of `source` (state
    feedback), with `output` the output-feedback sweep, with `tuned` each variant tuned first; tables go to `say`.
    Returns (the JSON document, {file name: Figure})."""
    from jaxquad.app.plotting import plot_saturation_comparison

    state = comparison_scenarios(source)
    output_scenarios = comparison_scenarios("output") if output else None
    thesis = thesis_comparison(output=output)
    say("the thesis' scenarios (the scenarios' own start and solver):")
    say(comparison_table(thesis))
    doc: dict[str, Any] = {"thesis": thesis, "sweep": sweep_comparison(state, f"{out}/state")}
    say("state feedback: " + wins_table(doc["sweep"]))
    figures = {"compare-saturation.png": plot_saturation_comparison(doc["sweep"])}
    if output:
        assert output_scenarios is not None  # built above whenever output is set
        doc["output_sweep"] = sweep_comparison(output_scenarios, f"{out}/output")
        say("output feedback (mambo-6.2-scaled, 5 ms): " + wins_table(doc["output_sweep"]))
        figures["compare-saturation-output.png"] = plot_saturation_comparison(doc["output_sweep"])
    if tuned:
        doc["tuned"] = tuned_comparison(out)
        say("each variant tuned first (tune-sf's [tuning]), then validated on the same starts:")
        say(tuned_table(doc["tuned"]))
        if output:
            doc["tuned_output"] = tuned_comparison(f"{out}/output", preset="tune-of")
            say("output feedback, each variant tuned first (tune-of's [tuning]), then validated on the same starts:")
            say(tuned_table(doc["tuned_output"]))
    compile_s = sum(r["compile_s"] for r in thesis) + doc["sweep"]["compile_s"]
    compile_s += doc.get("output_sweep", {}).get("compile_s", 0.0)
    compile_s += sum(r["compile_s"] for r in doc.get("tuned", []) + doc.get("tuned_output", []))
    doc["timing"] = {"compile_s": compile_s}
    return doc, figures


def tuned_table(rows: list[dict]) -> str:
    lines = [
        f"{'saturation':<10} {'objective':>20} {'mean error [m]':>20} {'settling [s]':>18} {'diverged':>9}",
        f"{'':<10} {'start -> tuned':>20} {'start -> tuned':>20} {'start -> tuned':>18}",
    ]
    for r in rows:
        lines.append(
            f"{r['saturation']:<10} {r['initial_objective']:>9.4f} -> {r['tuned_objective']:<7.4f} "
            f"{r['initial_mean_position_error']:>9.4f} -> {r['tuned_mean_position_error']:<7.4f} "
            f"{r['initial_settling_time']:>7.3f} -> {r['tuned_settling_time']:<7.3f} {r['tuned_diverged']:>9}"
        )
    return "\n".join(lines)


def comparison_table(thesis: list[dict]) -> str:
    lines = [f"{'scenario':<12} {'k0':>4} {'saturation':<10} {'settling [s]':>12} {'mean error [m]':>15}"]
    for r in thesis:
        lines.append(
            f"{r['scenario']:<12} {r['k0']:>4g} {r['saturation']:<10} {r['settling_time']:>12.4f} "
            f"{r['mean_position_error']:>15.5f}"
        )
    return "\n".join(lines)


def wins_table(doc: dict) -> str:
    w = doc["wins"]
    n = len(doc["points"])
    return (
        f"over {n} gain points x {doc['members']} starts: lower mean position error: "
        f"joint {w['error_winner']['joint']}, "
        f"separate {w['error_winner']['separate']}; shorter settling: joint {w['settling_winner']['joint']}, "
        f"separate {w['settling_winner']['separate']} (ties {w['settling_winner']['tie']})"
    )
