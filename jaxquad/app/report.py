"""Run a scenario with compile and run time measured apart, and report it as a table and as JSON."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.analysis.lyapunov import monotonicity, observer_for
from jaxquad.app.formation_report import formation_rows, formation_section
from jaxquad.app.scenario import Scenario
from jaxquad.control.base import TrackingErrors
from jaxquad.core.programs import ProgramTiming, compile_program
from jaxquad.model.dynamics import PlantState
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.batch import batch_rollout
from jaxquad.sim.loop import Loop, control_args
from jaxquad.sim.metrics import over_survivors, pooled
from jaxquad.sim.rollout import Rollout
from jaxquad.sim.settings import LoopParams
from jaxquad.studies.problem import check_problem


@dataclasses.dataclass
class ScenarioRun:
    """What run_scenario returns: the scenario's batch flown, and the time it took."""

    scenario: Scenario
    """The scenario flown."""
    rollout: Rollout
    """Batched rollout (leading axis: batch member; a single run is a batch of one): ts (B, T), a series (B, T)."""
    initial_errors: TrackingErrors
    """The tracking errors at t = 0 from the nominal start ([initial])."""
    compile_s: float
    """Everything before the first result [s]: trace, lower and compile, or load a saved program and compile."""
    run_s: float
    """The compiled program's run [s]."""
    program: ProgramTiming | None = None
    """Where compile_s went, and whether the program was loaded from the program folder."""

    @property
    def batch_size(self) -> int:
        """B, the members flown."""
        return int(self.rollout.metrics.diverged.shape[0])


def run_scenario(scenario: Scenario, keep_states: bool = True, program_folder: str | None = None) -> ScenarioRun:
    """Compile, then run, the scenario's batch (a batch of one without [batch]).

    program_folder: where lowered programs are kept across processes (jaxquad.core.programs); a later process that
    flies the same program (any values, same shapes and settings) loads it instead of tracing it. None: trace here.
    """
    check_problem(scenario, "run_scenario")
    compiled = compile_program(
        *scenario_program(scenario, keep_states), program_folder, dtype=scenario.simulation.dtype
    )
    t0 = time.perf_counter()
    rollout, errors = compiled()
    run_s = time.perf_counter() - t0
    return ScenarioRun(
        scenario=scenario,
        rollout=rollout,
        initial_errors=errors,
        compile_s=compiled.timing.compile_s,
        run_s=run_s,
        program=compiled.timing,
    )


def scenario_program(scenario: Scenario, keep_states: bool) -> tuple[Callable, tuple, dict]:
    """(fly, its arguments, its keyword arguments) for the scenario's batch: the program run_scenario compiles."""
    args = (
        *scenario.rollout_arguments(scenario.params, scenario.initial_batch()),
        scenario.controller_initial_batch(),
        scenario.initial,
        scenario.controller_initial,
    )
    return fly, args, {"keep_states": keep_states, "observer": observer_for(scenario.controller)}


def fly(
    loop: Loop,
    params: LoopParams,
    x0: PlantState,
    keys,
    c0,
    initial: PlantState,
    c_initial,
    keep_states: bool,
    observer,
) -> tuple[Rollout, TrackingErrors]:
    """The program of run_scenario: the batch's rollouts (jaxquad.sim.batch.batch_rollout), and the tracking errors
    at t = 0 from the nominal start (initial, with controller state c_initial or the controller's own init)."""
    rollout = batch_rollout(loop, params, x0, keys=keys, c0=c0, keep_states=keep_states, observer=observer)
    y = exact_measurement(jnp.zeros((), initial.rho.dtype), initial)
    args = control_args(params)
    c = loop.controller.init(args, y) if c_initial is None else c_initial
    return rollout, loop.controller.errors(args, y, c)


METRIC_KEYS = (
    "mean_position_error",
    "settling_time",
    "final_position_error",
    "max_position_error",
    "xy_drift",
    "mean_error_measure",
    "max_rotation_defect",
    "overshoot",
    "rms_thrust",
    "peak_thrust",
    "peak_rotor_thrust",
    "time_at_rotor_limits",
)
"""The scalar metrics a batch_metrics table holds (jaxquad.sim.metrics.Metrics)."""
AXIS_METRIC_KEYS = ("rms_torque", "peak_torque")
"""The per-axis metrics, each [x, y, z]."""


def _finite_or_none(x: float):
    return x if math.isfinite(x) else None


def batch_metrics(rollout: Rollout) -> dict:
    """Batch means of the metrics over the members that did not diverge (the settling time's over those that
    settled; None where none did; the per-axis torques as [x, y, z]), with the per-member lists beside them (a
    member's settling time None where it did not settle; a formation's drones pooled per member:
    jaxquad.sim.metrics.pooled)."""
    m = rollout.metrics if rollout.formation is None else pooled(rollout.metrics)
    ok = ~np.asarray(m.diverged)
    settled = np.asarray(m.settled) & ok
    out: dict = {}
    for k in METRIC_KEYS:
        mean = over_survivors(getattr(m, k), ~settled if k == "settling_time" else m.diverged)
        out[k] = None if mean is None else _finite_or_none(mean)
    for k in AXIS_METRIC_KEYS:
        v = np.asarray(getattr(m, k), dtype=np.float64)
        out[k] = [_finite_or_none(float(x)) for x in np.mean(v[ok], axis=0)] if ok.any() else None
    out["settled"] = int(np.sum(settled))
    out["diverged"] = int(np.sum(~ok))
    out["per_member"] = {
        k: [_finite_or_none(float(x)) for x in np.asarray(getattr(m, k), dtype=np.float64)] for k in METRIC_KEYS
    } | {
        k: [[_finite_or_none(float(x)) for x in row] for row in np.asarray(getattr(m, k), dtype=np.float64)]
        for k in AXIS_METRIC_KEYS
    }
    times = out["per_member"]["settling_time"]
    out["per_member"]["settling_time"] = [t if s else None for t, s in zip(times, settled, strict=True)]
    out["per_member"]["settled"] = np.asarray(m.settled).tolist()
    out["per_member"]["diverged"] = np.asarray(m.diverged).tolist()
    return out


def to_json(run: ScenarioRun) -> dict:
    """The JSON document of `jaxquad simulate --json` (keys are a contract: extend, never rename)."""
    r = run.rollout
    formation = r.formation is not None
    ok = ~np.asarray(r.metrics.diverged if not formation else pooled(r.metrics).diverged)
    members = ok if ok.any() else np.ones_like(ok)
    # a formation's series are the means over its drones
    drones_mean = (lambda a: np.mean(np.asarray(a), axis=-1)) if formation else np.asarray  # noqa: E731
    series = lambda a: [_finite_or_none(float(x)) for x in np.mean(drones_mean(a)[members], axis=0)]  # noqa: E731
    sim = run.scenario.simulation
    B = run.batch_size
    doc = {
        "scenario": run.scenario.resolved | {"name": run.scenario.name},
        "t": np.asarray(r.ts[0]).tolist(),
        "position_error": series(r.series.position_error),
        "error_measure": series(r.series.error_measure),
        "metrics": batch_metrics(r),
        "initial_errors": {
            k: np.asarray(getattr(run.initial_errors, k)).tolist() for k in ("rho_e", "nu_e", "R_e", "omega_e")
        },
        "timing": {
            "compile_s": run.compile_s,
            "run_s": run.run_s,
            "sim_seconds_per_wall_second": B * sim.duration / run.run_s,
            "batch_size": B,
            "devices": len(jax.devices()),
            "solver": sim.solver if run.scenario.sampling is None else "sampled",
            "solver_steps_max": int(np.max(np.asarray(r.num_steps))),
        },
    }
    if run.program is not None:
        doc["timing"] |= {"program": run.program.as_dict()}
    if formation:
        doc["formation"] = formation_section(r, run.scenario.resolved)
    if r.rotor_saturation is not None:
        doc["metrics"]["rotor_saturated_fraction"] = np.asarray(r.rotor_saturation).tolist()
    if r.diagnostics:
        doc["diagnostics"] = {k: series(v) for k, v in r.diagnostics.items()}
        doc["lyapunov"] = lyapunov_summary(r)
    return doc


def lyapunov_summary(r: Rollout) -> dict:
    """For each Lyapunov function V_* of the rollout: the monotonicity summary of the first member, the number of
    members along which it never increases (above its floor), and the largest gap between the autodiff dV/dt and the
    controller's claimed derivative (B.1 beside V_5_9, B.2 beside V_5_27)."""
    claimed = {"V_5_9": "B_1", "V_5_27": "B_2"}
    out = {}
    ts = np.asarray(r.ts[0])
    for name in (k for k in r.diagnostics if k.startswith("V_")):
        V = np.asarray(r.diagnostics[name])
        per = [monotonicity(ts, v) for v in V]
        entry = per[0] | {"members_monotone_above_floor": sum(p["above_floor"]["monotone_nonincreasing"] for p in per)}
        if claimed.get(name) in r.diagnostics and "d" + name in r.diagnostics:  # dV_*: continuous time only
            gap = np.abs(np.asarray(r.diagnostics["d" + name]) - np.asarray(r.diagnostics[claimed[name]]))
            entry[f"max_abs_dV_minus_{claimed[name]}"] = _finite_or_none(float(np.max(gap)))
        out[name] = entry
    return out


def altitude_document(scenario: Scenario) -> dict:
    """Run the reduced altitude system of a [controller] loop = 'altitude' scenario; its JSON document (the keys of
    to_json where they apply: position_error is ||rho_e||, and there is no attitude)."""
    from jaxquad.analysis.error_systems import simulate_altitude_error

    sim, p, s0 = scenario.simulation, scenario.params, scenario.altitude_initial
    assert s0 is not None, "altitude_document needs a [controller] loop = 'altitude' scenario"
    args = (p.gains, p.model, p.reference, s0, sim.ts, sim.rtol, sim.atol)
    t0 = time.perf_counter()
    compiled = simulate_altitude_error.lower(*args).compile()  # type: ignore[attr-defined]  # equinox's _JitWrapper has .lower
    t1 = time.perf_counter()
    run = jax.block_until_ready(compiled(*args))
    t2 = time.perf_counter()
    norm = lambda a: np.linalg.norm(np.asarray(a), axis=-1)  # noqa: E731
    rho_n = norm(run.states.rho_e)
    ts = np.asarray(run.ts)
    lyap = monotonicity(ts, run.V) | {"max_abs_dV_minus_B_1": float(np.max(np.abs(np.asarray(run.dV - run.B1))))}
    return {
        "scenario": scenario.resolved | {"name": scenario.name},
        "t": ts.tolist(),
        "position_error": rho_n.tolist(),
        "metrics": {
            "mean_position_error": float(run.mean_rho_e_norm),
            "settling_time": float(run.settling_time),
            "final_position_error": float(rho_n[-1]),
            "max_position_error": float(rho_n.max()),
            "mean_nu_e_norm": float(run.mean_nu_e_norm),
            "settled": int(rho_n[-1] <= 0.02 * rho_n[0]),
            "diverged": 0,
        },
        "initial_errors": {"rho_e": np.asarray(s0.rho_e).tolist(), "nu_e": np.asarray(s0.nu_e).tolist()},
        "diagnostics": {
            "V_5_9": np.asarray(run.V).tolist(),
            "dV_5_9": np.asarray(run.dV).tolist(),
            "B_1": np.asarray(run.B1).tolist(),
            "nu_e_norm": norm(run.states.nu_e).tolist(),
            "rho_e_hat_norm": norm(run.states.rho_e_hat).tolist(),
            "nu_e_hat_norm": norm(run.states.nu_e_hat).tolist(),
        },
        "lyapunov": {"V_5_9": lyap},
        "timing": {
            "compile_s": t1 - t0,
            "run_s": t2 - t1,
            "batch_size": 1,
            "solver": "dopri5 (the reduced system is not stiff)",
        },
    }


def altitude_summary(doc: dict) -> str:
    """A plain-text table of an altitude_document."""
    m, v = doc["metrics"], doc["lyapunov"]["V_5_9"]
    a = v["above_floor"]
    rows = [
        ("scenario", doc["scenario"]["name"]),
        ("system", "reduced altitude error system (4.6) with (5.3), (5.5)"),
        ("mean ||rho_e||", _fmt(m["mean_position_error"], "m")),
        ("mean ||nu_e||", _fmt(m["mean_nu_e_norm"], "m/s")),
        ("settling time (2 %)", _fmt(m["settling_time"], "s")),
        ("final ||rho_e||", _fmt(m["final_position_error"], "m")),
        (
            "V_5_9",
            f"{v['V0']:.4g} -> {v['V_end']:.3g}, " + ("monotone" if a["monotone_nonincreasing"] else "not monotone"),
        ),
        ("max |dV/dt - (B.1)|", f"{v['max_abs_dV_minus_B_1']:.3g}"),
        ("compile / run", f"{doc['timing']['compile_s']:.2f} s / {doc['timing']['run_s']:.3f} s"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def summary_table(doc: dict) -> str:
    """A plain-text table of a to_json document."""
    m, t = doc["metrics"], doc["timing"]
    name = doc["scenario"]["name"]
    rows = [
        ("scenario", name),
        ("controller", _controller_line(doc["scenario"]["controller"])),
        ("batch size", f"{t['batch_size']} ({m['diverged']} diverged, {m['settled']} settled)"),
        ("mean position error", _fmt(m["mean_position_error"], "m")),
        ("settling time (2 %)", _settling(m, t["batch_size"])),
        ("final position error", _fmt(m["final_position_error"], "m")),
        ("largest position error", _fmt(m["max_position_error"], "m")),
        ("mean error measure (4.3)", _fmt(m["mean_error_measure"], "")),
        ("largest ||R^T R - I||", _fmt(m["max_rotation_defect"], "")),
        *_effort_rows(m, doc["scenario"]["vehicle"]),
        ("solver", f"{t['solver']}, {t['solver_steps_max']} steps"),
        ("compile / run", f"{t['compile_s']:.2f} s{_program_line(t.get('program'))} / {t['run_s']:.3f} s"),
        ("simulated s per wall s", f"{t['sim_seconds_per_wall_second']:.0f}"),
    ]
    if "formation" in doc:
        rows[3:3] = formation_rows(doc)
    for name, v in doc.get("lyapunov", {}).items():
        a = v["above_floor"]
        trend = "monotone" if a["monotone_nonincreasing"] else f"rises first at t = {a['first_increase_t']:.4g} s"
        rows.append(
            (
                f"{name} (above floor)",
                f"{v['V0']:.4g} -> {v['V_end']:.3g}, {trend}, min {v['V_min']:.3g} at {v['t_V_min']:.4g} s",
            )
        )
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _effort_rows(m: dict, vehicle: dict) -> list[tuple[str, str]]:
    """The overshoot and effort lines of a summary: RMS and peak thrust and torques, and the rotors against the
    vehicle's limit."""
    if m["rms_thrust"] is None:
        return []
    axes = lambda v: "(" + ", ".join(f"{x:.3g}" for x in v) + ") N m"  # noqa: E731
    return [
        ("overshoot", f"{100.0 * m['overshoot']:.3g} % of the start's offset"),
        ("thrust RMS / peak", f"{m['rms_thrust']:.4g} / {m['peak_thrust']:.4g} N"),
        ("torque RMS (x, y, z)", axes(m["rms_torque"])),
        ("torque peak (x, y, z)", axes(m["peak_torque"])),
        (
            "rotor thrust peak",
            f"{m['peak_rotor_thrust']:.4g} N of {vehicle['max_rotor_thrust']:.4g} N ({vehicle['name']}); "
            f"{m['time_at_rotor_limits']:.3g} s at a limit",
        ),
    ]


def _program_line(p: dict | None) -> str:
    if p is None:
        return ""
    if p["program"] == "loaded":
        return f" (saved program loaded in {p['load_s']:.2f} s, its executable in {p['xla_compile_s']:.2f} s)"
    return f" (traced in {p['trace_s']:.2f} s, compiled in {p['xla_compile_s']:.2f} s; program cache: {p['cache']})"


def _controller_line(c: dict) -> str:
    if c["kind"] == "output":
        return f"output feedback, torque {c['torque']}, nu_e_hat input {c['nuhat_input']}"
    return f"state feedback, saturation {c['saturation']}"


def _settling(m: dict, members: int) -> str:
    """The settling time of a batch_metrics table as a summary states it: over the members that settled."""
    if m["settling_time"] is None:
        return f"not settled (none of {members} within 2 % by the end)"
    return _fmt(m["settling_time"], "s") + ("" if m["settled"] == members else f" (mean of the {m['settled']} settled)")


def _fmt(x, unit: str) -> str:
    return "n/a" if x is None else f"{x:.6g} {unit}".rstrip()
