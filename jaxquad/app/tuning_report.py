"""A tuning run as tables (starting gains beside tuned gains, validation before and after, and on the nominal
rigid-body plant where the run's plants differ from it) and as JSON."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from jaxquad.app.scenario import Scenario, load
from jaxquad.sim.settings import LoopParams
from jaxquad.studies.tuning.batches import draw_batch
from jaxquad.studies.tuning.config import PLANT_SPREADS, TuningConfig
from jaxquad.studies.tuning.evaluation import evaluate_gains
from jaxquad.studies.tuning.objective import REPORTED_METRICS, make_objective
from jaxquad.studies.tuning.result import TuningResult

VALIDATION_KEYS = (
    "objective",
    "objective_cvar",
    "objective_worst",
    "true_objective",
    "mean_position_error",
    "settling_time",
    "max_position_error",
    "diverged",
    *REPORTED_METRICS,
)
"""The rows of the validation tables (the effort metrics and a formation's error where the document has them)."""
NOMINAL_SPREADS = tuple(k for k in PLANT_SPREADS if k != "noise")
"""The [tuning] spreads of the plant (the sensor noise is the loop's, and stays)."""


def nominal_scenario(scenario: Scenario, cfg: TuningConfig) -> tuple[Scenario, TuningConfig] | None:
    """The scenario on the nominal rigid-body plant (no [plant]: the controller's model flies; still air) with cfg's
    plant spreads at 0; None where its plants are that already."""
    r = scenario.resolved
    if not r["plant"] and r["wind"]["kind"] == "none" and not any(getattr(cfg, k) for k in NOMINAL_SPREADS):
        return None
    raw = {k: v for k, v in r.items() if k not in ("plant", "wind", "tuning")} | {
        "name": f"{scenario.name}, nominal plant"
    }
    spreads: dict[str, Any] = {k: 0.0 for k in NOMINAL_SPREADS}
    return load(raw), dataclasses.replace(cfg, **spreads)


def nominal_validation(
    scenario: Scenario, cfg: TuningConfig, result: TuningResult, program_folder: str | None = None
) -> dict | None:
    """{initial, tuned}: the validation figures of the starting and the tuned gains on the nominal rigid-body plant
    (nominal_scenario; the same validation starts), or None where the run's plants are nominal."""
    nominal = nominal_scenario(scenario, cfg)
    if nominal is None:
        return None
    base, cfg0 = nominal
    gains = make_objective(base, cfg0).gain_map(result.theta)
    tuned = dataclasses.replace(base, params=dataclasses.replace(base.params, gains=gains))
    return evaluate_gains({"initial": base, "tuned": tuned}, cfg0, program_folder)["validation"]


def to_json(result: TuningResult, scenario: Scenario, cfg: TuningConfig) -> dict:
    """The run as JSON: the method, initial_gains, tuned_gains, validation {initial, tuned}, history, the
    per-evaluation records, the proposals' feasibility and NaN counts, the budget spent, and what produced them: the
    scenario without its [tuning] section, and the tuning settings once, as run (overrides applied)."""
    return {
        "method": result.method,
        "scenario": {k: v for k, v in scenario.resolved.items() if k != "tuning"} | {"name": scenario.name},
        "tuning": dataclasses.asdict(cfg),
        "initial_gains": result.initial_gains,
        "tuned_gains": result.tuned_gains,
        **({} if result.estimator is None else {"estimator": result.estimator}),
        **({} if result.gain_schedule is None else {"gain_schedule": result.gain_schedule}),
        "validation": result.validation,
        "history": result.history,
        "skipped_updates": result.skipped_updates,
        "per_member": result.per_member,
        "timing": result.timing,
        "evaluations": result.evaluations,
        "proposals": result.proposals,
        "budget": result.budget,
        "best_step": result.selection["best_step"],
        "validations": result.selection["validations"],
        "selection": result.selection,
    }


def _fmt(v) -> str:
    """A gain or figure for a table: a list (a diagonal, or a formation's per-drone values) in brackets."""
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)


FLOORS = {"xy_drift": 1e-3}
"""Below these (in the metric's unit) both values are rounding, and no relative change is shown: a continuous-time
loop's x-y drift of 1e-8 m growing to 7e-8 m is not +380 %."""


def _comparable(a, b, key: str = "") -> bool:
    """Whether a relative change from a to b means something: two numbers, a positive and not below a thousandth of
    b (an overshoot of 5e-8 growing to 6e-3 is a change from nothing, not of 12,000,000 %), and not both below the
    metric's floor (FLOORS)."""
    if not (isinstance(a, float) and isinstance(b, float)) or max(abs(a), abs(b)) < FLOORS.get(key, 0.0):
        return False
    return a > 0 and a >= 1e-3 * abs(b)


def gains_table(doc: dict) -> str:
    """Starting gains beside tuned gains, one row per gain."""
    rows = [("gain", "start", "tuned")] + [
        (k, _fmt(v), _fmt(doc["tuned_gains"][k])) for k, v in doc["initial_gains"].items()
    ]
    if "gain_schedule" in doc:  # a scheduled gain's range over its knots
        for n, v in doc["gain_schedule"]["values"].items():
            rows.append((f"{n} schedule", "", f"{min(v):.4g} to {max(v):.4g} over {len(v)} knots"))
    if "estimator" in doc:  # the estimator's tuned constants, [estimator] keys
        e = doc["estimator"]
        rows += [(f"estimator.{k}", _fmt(v), _fmt(e["tuned"][k])) for k, v in e["initial"].items()]
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join(f"{a:<{w[0]}}  {b:>{w[1]}}  {c:>{w[2]}}" for a, b, c in rows)


def validation_table(doc: dict, key: str = "validation") -> str:
    """The validation batch's figures at the starting and at the tuned gains, and the relative change (key
    "nominal_validation": those on the nominal rigid-body plant)."""
    v = doc[key]
    rows = [("validation" if key == "validation" else "nominal plant", "start", "tuned", "change")]
    for k in VALIDATION_KEYS:
        if k not in v["initial"]:
            continue
        a, b = v["initial"][k], v["tuned"][k]
        change = f"{100.0 * (b - a) / a:+.1f} %" if _comparable(a, b, k) else "-"
        rows.append((k, _fmt(a), _fmt(b), change))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join(f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}  {r[3]:>{w[3]}}" for r in rows)


def evaluation_table(doc: dict) -> str:
    """`jaxquad evaluate`: the scenario's gains beside the evaluated ones, then their validation figures and the
    relative change."""
    g, v = doc["gains"], doc["validation"]
    rows = [("gain", "scenario", "evaluated")]
    rows += [(k, _fmt(a), _fmt(g["evaluated"].get(k))) for k, a in g["scenario"].items()]
    rows += [("", "", ""), ("validation", "scenario", "evaluated")]
    for k in VALIDATION_KEYS:
        if k not in v["scenario"]:
            continue
        a, b = v["scenario"][k], v["evaluated"][k]
        change = f" ({100.0 * (b - a) / a:+.1f} %)" if _comparable(a, b, k) else ""
        rows.append((k, _fmt(a), _fmt(b) + change))
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join(f"{a:<{w[0]}}  {b:>{w[1]}}  {c:>{w[2]}}".rstrip() for a, b, c in rows)


def comparison_flights(scenario: Scenario, cfg: TuningConfig, result: TuningResult, members: int = 4) -> dict:
    """The first validation members flown (on the scenario's own plant, without the [tuning] spreads) with the starting
    and with the tuned gains, states kept:
    {"ts", "rho_r", "start": {"rho", "position_error"}, "tuned": {...}} as arrays, for the before/after plots."""
    batch = draw_batch(scenario, cfg, min(members, cfg.validation_batch), cfg.validation_seed)
    gain_map = make_objective(scenario, cfg).gain_map
    out: dict = {}
    for label, theta in (("start", gain_map.theta0()), ("tuned", result.theta)):
        params = LoopParams(
            gains=gain_map(theta),
            plant=scenario.params.plant,
            model=scenario.params.model,
            reference=scenario.params.reference,
        )
        fn, args = scenario.rollout_program(params, batch.x0, batch.keys)
        run = jax.device_get(fn(*args, keep_states=True, c0=batch.c0))
        out["ts"], out["rho_r"] = np.asarray(run.ts[0]), np.asarray(run.rho_r[0])
        out[label] = {"rho": np.asarray(run.x.rho), "position_error": np.asarray(run.series.position_error)}
    return out
