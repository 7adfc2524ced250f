"""Tuned gains carried out of jaxquad: a MATLAB script for the Mambo's Simulink model, or a [gains] block for a
scenario file, from the JSON of `jaxquad tune`.

Names are the thesis' (Table 4.2, (4.32), Table 5.2, (5.26)): k_rho, k_nu, k0, k = [k1 k2 k3], the diagonal gains
as diag([...]) (K_omega, K_R, C_omega), L = [L1 L2 L3], c_R, c_omega, k_int with integral action, and kinf_factor
(k_inf = kinf_factor f_min / m, (4.14)). Every number is written with 17 significant digits, so that it reads back
to the same float64.
"""

from __future__ import annotations

import json

from jaxquad.core.errors import JaxquadError

DIAGONALS = ("K_omega", "K_R", "C_omega")
"""Gains that are diagonal matrices (kept as 3-vectors in jaxquad)."""


def read_tune_json(path: str) -> dict:
    """The JSON of `jaxquad tune`, its tuned gains checked as the [gains] of the scenario it was tuned on
    (checked_gains).

    Raises:
        JaxquadError: a file that cannot be read, is not such a JSON, or holds gains that scenario does not take
            (the message names the file and the key).
    """
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except (OSError, ValueError) as e:
        raise JaxquadError(f"{path} is not a readable JSON file ({type(e).__name__}: {e})") from None
    from jaxquad.app.scenario import missing_tables

    missing = missing_tables(doc)
    if missing:
        raise JaxquadError(
            f"{path} is not the JSON of `jaxquad tune` (it has no {' and no '.join(missing)} table): export reads "
            "a tune output"
        )
    if isinstance(doc["scenario"], dict) and "formation" in doc["scenario"]:
        raise JaxquadError(
            f"{path} holds a formation's gains, one set per drone: export writes one drone's; take each "
            "drone's from tuned_gains (per-drone lists) into its [[formation.drone]] gains"
        )
    if "estimator" in doc:
        raise JaxquadError(
            f"{path} holds tuned estimator constants (the JSON's estimator), which export does not write yet: its "
            "gains alone would misreport the run; export a tune of the gains alone"
        )
    checked_gains(doc, path)
    return doc


def checked_gains(doc: dict, path: str) -> None:
    """Check a tune JSON's tuned_gains as `jaxquad evaluate` does: as the [gains] of the scenario the JSON was tuned
    on (its `scenario`, with the same schema), every gain that scenario takes present.

    Raises:
        JaxquadError: a gain missing, unknown to the controller kind, misshapen, not finite or not positive.
    """
    from jaxquad.app.scenario import load

    scenario = {k: v for k, v in doc["scenario"].items() if k != "name"}
    gains, wanted = doc["tuned_gains"], scenario.get("gains", {})
    missing = [k for k in wanted if k not in gains]
    if missing:
        raise JaxquadError(
            f"{path}: tuned_gains has no {missing[0]}, which its {scenario.get('controller', {}).get('kind')!r} "
            f"controller needs; export writes every gain (take the file `jaxquad tune` wrote)"
        )
    try:
        load({**scenario, "gains": {**wanted, **gains}})
    except JaxquadError as e:
        raise JaxquadError(f"{path}: tuned_gains cannot be flown: {e}") from None


def _number(x: float) -> str:
    return f"{float(x):.17g}"


def _matlab_value(name: str, value) -> str:
    if isinstance(value, list):
        row = "[" + " ".join(_number(v) for v in value) + "]"
        return f"diag({row})" if name in DIAGONALS else row
    return _number(value)


def _summary_lines(doc: dict) -> list[str]:
    """What the gains were tuned on, and the validation figures before and after."""
    sc, cfg = doc["scenario"], doc.get("tuning", {})
    ctrl = sc["controller"]
    lines = [
        f"scenario: {sc.get('name', '(unnamed)')}; {ctrl['kind']} feedback, saturation {ctrl['saturation']}, "
        f"integral {ctrl.get('integral', 'none')}; trajectory {json.dumps(sc['trajectory'])}",
        f"tuned by {doc.get('method', 'adam')}: {', '.join(cfg.get('tuned', []) or doc['tuned_gains'])}; "
        f"validation on {cfg.get('validation_batch', '?')} held-out starts (seed {cfg.get('validation_seed', '?')})",
    ]
    v = doc.get("validation", {})
    for key in ("objective", "mean_position_error", "settling_time", "max_position_error", "diverged"):
        a, b = v.get("initial", {}).get(key), v.get("tuned", {}).get(key)
        if a is not None or b is not None:
            fmt = lambda x: "-" if x is None else f"{x:.6g}"  # noqa: E731
            lines.append(f"  {key}: {fmt(a)} at the starting gains, {fmt(b)} tuned")
    return lines


def matlab_script(doc: dict) -> str:
    """A MATLAB script assigning the tuned gains (and kinf_factor) under the thesis' names, with the scenario and
    the validation figures in comments."""
    lines = [
        "% Gains tuned by jaxquad (`jaxquad tune`), exported by `jaxquad export`.",
        "% Run this script before the Simulink model; the names follow the thesis (Table 4.2, (4.32), Table 5.2).",
        *(f"% {line}" for line in _summary_lines(doc)),
        "",
    ]
    for name, value in doc["tuned_gains"].items():
        lines.append(f"{name} = {_matlab_value(name, value)};")
    lines += _schedule_lines(doc)
    ctrl = doc["scenario"]["controller"]
    if "kinf_factor" in ctrl:
        lines.append(f"kinf_factor = {_number(ctrl['kinf_factor'])};  % k_inf = kinf_factor f_min / m (4.14)")
    if "integral_limit" in ctrl:
        lines.append(f"integral_limit = {_number(ctrl['integral_limit'])};  % anti-windup bound on xi [m s]")
    return "\n".join(lines) + "\n"


def _schedule_lines(doc: dict) -> list[str]:
    """A gain schedule as knot tables and, per gain, NAME_at(t): the gain at time t. The schedule is
    g(t) = exp(S(t)), S the cubic spline through the logarithms of the knot values (periodic over the path's period,
    or natural over the horizon: jaxquad.control.schedule), which csape (Curve Fitting Toolbox) builds with the same
    end conditions."""
    sch = doc.get("gain_schedule")
    if sch is None:
        return []
    span = _number(sch["span_s"])
    lines = [
        "",
        f"% Gain schedule over the {sch['over']} (span {span} s): NAME_at(t) is the gain at time t, the cubic spline",
        "% through log(NAME_knots) at NAME_knot_t, exponentiated; NAME above is the gain before its schedule.",
    ]
    for name, values in sch["values"].items():
        lines += [
            f"{name}_knot_t = [{' '.join(_number(t) for t in sch['knot_times_s'])}];",
            f"{name}_knots = [{' '.join(_number(v) for v in values)}];",
        ]
        if sch["periodic"]:
            lines += [
                f"{name}_pp = csape([{name}_knot_t {span}], log([{name}_knots {name}_knots(1)]), 'periodic');",
                f"{name}_at = @(t) exp(ppval({name}_pp, mod(t, {span})));",
            ]
        else:
            lines += [
                f"{name}_pp = csape({name}_knot_t, log({name}_knots), 'variational');",
                f"{name}_at = @(t) exp(ppval({name}_pp, min(max(t, 0), {span})));",
            ]
    return lines


def gains_toml(doc: dict) -> str:
    """A [gains] block of the tuned gains, for a scenario file (or `jaxquad evaluate`).

    Raises:
        JaxquadError: a tune with a gain schedule, which no [gains] key holds.
    """
    if "gain_schedule" in doc:
        raise JaxquadError(
            "the tune holds a gain schedule, which no [gains] key holds: write --matlab (its knot tables), or fly the "
            "tune JSON itself with `jaxquad evaluate` or `jaxquad simulate --gains`"
        )
    lines = [
        "# Gains tuned by jaxquad (`jaxquad tune`), exported by `jaxquad export`.",
        *(f"# {line}" for line in _summary_lines(doc)),
        "",
        "[gains]",
    ]
    for name, value in doc["tuned_gains"].items():
        text = "[" + ", ".join(_number(v) for v in value) + "]" if isinstance(value, list) else _number(value)
        lines.append(f"{name} = {text}")
    return "\n".join(lines) + "\n"
