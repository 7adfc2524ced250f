"""`jaxquad identify`: the plant fitted to flight logs, its standard errors and open directions, the held-out
prediction error against the starting plant's, and the outputs (identified.toml, identification.json,
residuals.png) (docs/identification.md)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.identification import fit as F
from jaxquad.identification.fisher import Uncertainty, describe, uncertainty
from jaxquad.identification.log import FlightLog, read_log
from jaxquad.identification.parameters import (
    PARAMETERS,
    PlantSpec,
    component_names,
    plant_spec,
    positive_components,
)
from jaxquad.model.sensors import mambo_sensors

DEFAULT_WINDOW = 0.5
"""The prediction windows' length [s]."""


@dataclasses.dataclass(frozen=True)
class Identification:
    """A fit and everything reported of it."""

    spec: PlantSpec
    model: F.Model
    result: F.FitResult
    names: list[str]
    uncertainty: Uncertainty
    logs: list[FlightLog]
    data: F.Windows
    """The windows of the fitted logs."""
    window: int
    """Samples per window."""
    holdout: list[dict]
    seconds: dict


def identify(
    logs: list[FlightLog],
    fit_names,
    scenario,
    signals=None,
    window: float = DEFAULT_WINDOW,
    holdout: list[FlightLog] | None = None,
    progress=None,
) -> Identification:
    """Fit `fit_names` of the scenario's plant to `logs` (module docstring); `holdout` logs are predicted by the
    identified and the starting plant, each with its windows' starts fitted.

    Raises:
        JaxquadError: logs of different sample times, a signal no log has, a window of fewer than two samples, and
            every check of the parts (parameter names, log lengths).
    """
    t_all = time.perf_counter()
    all_logs = logs + list(holdout or [])
    dts = {round(log.dt, 9) for log in all_logs}
    if len(dts) > 1:
        raise JaxquadError(f"the logs have different sample times {sorted(dts)} s; resample them to one rate")
    dt = all_logs[0].dt
    motors = all("motors" in log.groups for log in all_logs)
    if not motors and not all("wrench" in log.groups for log in all_logs):
        raise JaxquadError("the logs give different commands: give motor_1..4 in all of them, or f, tau_* in all")
    have = set.intersection(*(set(log.groups) for log in all_logs))
    if signals is None:
        signals = tuple(g for g in F.DEFAULT_SIGNALS if g in have)
    else:
        signals = tuple(dict.fromkeys(s.strip() for s in signals if s.strip()))
        for g in signals:
            if g not in F.SIGNALS:
                raise JaxquadError(f"--signals {g!r} is unknown; choose from {', '.join(F.SIGNALS)}")
            if g not in have:
                raise JaxquadError(f"--signals {g}: not every log has the {g} columns")
    if not signals:
        raise JaxquadError(f"the logs measure none of {', '.join(F.DEFAULT_SIGNALS)}: name what to fit with --signals")
    L = int(round(window / dt))
    if L < 2:
        raise JaxquadError(f"--window {window:g} s is less than two samples of {dt:g} s; lengthen it")
    sensors = scenario.hardware.sensors if scenario.hardware is not None else mambo_sensors(dt)
    spec = plant_spec(scenario.params.plant, scenario.vehicle, sensors, list(fit_names))
    substeps = scenario.sampling.plant_substeps if scenario.sampling is not None else 4
    model = F.Model(spec=spec, signals=signals, motors=motors, dt=dt, substeps=substeps)
    data = F.windows(logs, L, signals, spec, motors, model.history)
    result = F.fit(model, data, progress=progress)
    names = component_names(spec.names)
    unc = uncertainty(result.fisher, names, result.u, positive_components(spec.names))
    held = []
    for log in holdout or []:
        d = F.windows([log], L, signals, spec, motors, model.history)
        nominal = F.fit(model, d, sigma=result.sigma, u0=spec.u0(), fixed=True)
        fitted = F.fit(model, d, sigma=result.sigma, u0=result.u, fixed=True)
        held.append(
            {
                "log": log.name,
                "nominal_rms": {g: nominal.rms[g].tolist() for g in signals},
                "identified_rms": {g: fitted.rms[g].tolist() for g in signals},
            }
        )
    seconds = {"total": time.perf_counter() - t_all, **result.seconds}
    return Identification(
        spec=spec,
        model=model,
        result=result,
        names=names,
        uncertainty=unc,
        logs=logs,
        data=data,
        window=L,
        holdout=held,
        seconds=seconds,
    )


def parameter_table(ident: Identification) -> list[dict]:
    """A row per fitted scalar: what it is, start and fitted value, standard error (also relative for a positive
    parameter)."""
    spec, unc = ident.spec, ident.uncertainty
    fitted, start = spec.values(jnp.asarray(ident.result.u)), spec.values(jnp.asarray(spec.u0()))
    rows: list[dict] = []
    for n in spec.names:
        p = PARAMETERS[n]
        for k in range(p.size):
            i = len(rows)
            value, se = float(fitted[n][k]), unc.standard_error[i]
            rows.append(
                {
                    "name": ident.names[i],
                    "meaning": p.doc,
                    "unit": p.unit,
                    "start": float(start[n][k]),
                    "value": value,
                    "standard_error": None if np.isnan(se) else float(se * (value if p.positive else p.typical)),
                    "relative_se": None if np.isnan(se) or not p.positive else float(se),
                    "identified": not bool(np.isnan(se)),
                }
            )
    return rows


def _error_text(row: dict) -> str:
    """A row's standard error as printed: relative for a positive parameter, else in its unit."""
    if row["relative_se"] is not None:
        return f"{100 * row['relative_se']:.2g} %"
    return f"{row['standard_error']:.3g}"


def summary(ident: Identification) -> str:
    """The printed report."""
    res = ident.result
    lines = [
        f"fitted {len(ident.names)} parameters to {len(ident.logs)} log(s) "
        f"({sum(len(log.t) for log in ident.logs)} rows, {F.start_size(ident.spec)} start states in each of "
        f"{res.eta.shape[0]} windows) with {', '.join(ident.model.signals)}: {res.iterations} iterations"
        + ("" if res.converged else " (stopped at the iteration limit)"),
        f"{'parameter':<24}{'start':>14}{'fitted':>14}{'std. error':>14}",
    ]
    for r in parameter_table(ident):
        se = _error_text(r) if r["identified"] else "not alone"
        lines.append(f"{r['name']:<24}{r['start']:>14.6g}{r['value']:>14.6g}{se:>14}")
    for d in ident.uncertainty.open_directions:
        lines.append("warning: " + describe(d))
    lines.append(
        "noise sigma (estimated): " + "; ".join(f"{g} {', '.join(f'{s:.3g}' for s in v)}" for g, v in res.sigma.items())
    )
    for h in ident.holdout:
        lines.append(f"held-out {h['log']}: RMS prediction error, starting plant -> identified")
        for g in ident.model.signals:
            a, b = np.asarray(h["nominal_rms"][g]), np.asarray(h["identified_rms"][g])
            lines.append(f"  {g:<10} {', '.join(f'{x:.4g}' for x in a)} -> {', '.join(f'{x:.4g}' for x in b)}")
    s = ident.seconds
    lines.append(
        f"time: {s['total']:.1f} s ({s['compile']:.1f} s compiling, {s['jacobians']:.1f} s Jacobians, "
        f"{s['solves']:.1f} s steps and their costs)"
    )
    return "\n".join(lines)


def document(ident: Identification) -> dict:
    """identification.json."""
    unc, res = ident.uncertainty, ident.result
    return {
        "logs": [log.name for log in ident.logs],
        "skipped_rows": {log.name: log.skipped for log in ident.logs},
        "signals": list(ident.model.signals),
        "commands": "motors" if ident.model.motors else "wrench",
        "window_samples": ident.window,
        "windows": int(ident.result.eta.shape[0]),
        "parameters": parameter_table(ident),
        "correlation": {
            "names": ident.names,
            "matrix": [[None if np.isnan(x) else float(x) for x in row] for row in unc.correlation],
        },
        "covariance": {
            "names": ident.names,
            "matrix": unc.covariance.tolist(),
            "coordinates": "u: the logarithm of a positive parameter, a bias over its typical scale",
        },
        "open_directions": unc.open_directions,
        "noise_sigma": {g: v.tolist() for g, v in res.sigma.items()},
        "fit_rms": {g: v.tolist() for g, v in res.rms.items()},
        "holdout": ident.holdout,
        "iterations": res.iterations,
        "converged": res.converged,
        "seconds": ident.seconds,
    }


def plant_toml(ident: Identification) -> str:
    """identified.toml: the [plant] block at the fitted values (the rotors' own coefficients among them), the standard
    errors in comments; `[tuning] plant_from` reads it, and a scenario can copy it."""
    spec, res = ident.spec, ident.result
    v = {k: np.asarray(a) for k, a in spec.values(jnp.asarray(res.u)).items()}
    table = {r["name"]: r for r in parameter_table(ident)}

    def note(name):
        rows = [r for n, r in table.items() if n == name or n.startswith(name + "_")]
        if not rows:
            return "  # not fitted: the starting plant's"
        if not all(r["identified"] for r in rows):
            return "  # not identified alone (identification.json: open_directions)"
        return "  # +- " + ", ".join(_error_text(r) for r in rows)

    def fmt(a):
        a = np.asarray(a).reshape(-1)
        return repr(float(a[0])) if a.size == 1 else "[" + ", ".join(repr(float(x)) for x in a) + "]"

    flapping = spec.base.propulsion is not None and spec.base.propulsion.flapping is not None
    lines = [
        f"# jaxquad identify: fitted to {', '.join(log.name for log in ident.logs)}",
        "# thrust_coefficient and torque_to_thrust are the rotors' own; the speed commands keep [vehicle]'s",
        "[plant]",
        f"mass = {fmt(v['mass'])}{note('mass')}",
        f"inertia = {fmt(v['inertia'])}{note('inertia')}",
        f"motor_time_constant = {fmt(v['motor_time_constant'] if spec.lag else 0.0)}{note('motor_time_constant')}",
        f"rotor_drag = {fmt(v['rotor_drag'])}{note('rotor_drag')}",
        f"body_drag = {fmt(v['body_drag'])}{note('body_drag')}",
        f"blade_flapping = {'true' if flapping else 'false'}",
        "rotor_limits = true",
        f"thrust_coefficient = {fmt(v['thrust_coefficient'])}{note('thrust_coefficient')}",
        f"torque_to_thrust = {fmt(v['torque_to_thrust'])}{note('torque_to_thrust')}",
    ]
    if "command_delay" in spec.names:  # no scenario key: the loop's own delay is its sample
        error = note("command_delay").removeprefix("  # ")
        lines.append(f"# command_delay = {fmt(v['command_delay'])} s ({error}): the commands' delay to the rotors")
    return "\n".join(lines) + "\n"


def write_outputs(ident: Identification, out: str) -> list[Path]:
    """identified.toml, identification.json and residuals.png into `out`."""
    from jaxquad.app import plotting
    from jaxquad.core.files import write_json, write_text

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / "identified.toml", folder / "identification.json"]
    write_text(plant_toml(ident), written[0])
    write_json(document(ident), written[1])
    written.append(Path(plotting.save_figure(residual_figure(ident), str(folder / "residuals.png"), dpi=110)))
    return written


def residual_figure(ident: Identification):
    """Each signal's prediction error over the first log, channel by channel, with its noise sigma."""
    import matplotlib.pyplot as plt

    model, res, data = ident.model, ident.result, ident.data
    first = np.flatnonzero(np.asarray(data.log) == 0)
    t = np.asarray(data.t0)[first, None] + model.dt * (1 + np.arange(ident.window))[None]
    errors = {g: e[first] for g, e in res.errors.items()}
    fig, axes = plt.subplots(len(model.signals), 1, figsize=(9, 2.1 * len(model.signals)), sharex=True, squeeze=False)
    for ax, g in zip(axes[:, 0], model.signals, strict=True):
        e = np.asarray(errors[g])
        for c in range(e.shape[-1]):
            ax.plot(t.ravel(), e[..., c].ravel(), lw=0.6, label=f"{c}")
        s = res.sigma[g].max()
        ax.axhspan(-2 * s, 2 * s, color="0.85", zorder=0)
        ax.set_ylabel(g)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(f"prediction error on {ident.logs[0].name} (band: 2 sigma)")
    fig.tight_layout()
    return fig


def read_logs(paths) -> list[FlightLog]:
    """The CSV logs at `paths` (jaxquad.identification.log)."""
    return [read_log(p) for p in paths]
