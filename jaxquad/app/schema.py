"""The scenario schema: every section and key a scenario may hold, its default (by controller and trajectory kind
where it depends on them), and resolve(), which fills in the defaults and checks every key, giving plain values only
(the "resolved scenario" that every JSON output records). [simulation], [sampling] and [batch] are declared key by key
by the settings they build (Simulation, Sampling, BatchSpec: jaxquad.core.keys), [wind] here (WIND_KEYS); the
sections a study reads ([tuning], [sweep]) are the studies' own: each declares its keys, defaults and check
(jaxquad.studies.problem.Section), and the schema only lists them (STUDY_SECTIONS)."""

from __future__ import annotations

import copy
import dataclasses
import inspect
from typing import Any

import numpy as np

from jaxquad.control.formation import FEEDFORWARDS, adjacency
from jaxquad.control.integral import DEFAULT_INTEGRAL_LIMIT, INTEGRALS, check_integral
from jaxquad.control.output_feedback import NUHAT_INPUTS, THESIS_DIRECTIONS, THESIS_OUTPUT_GAINS, TORQUES
from jaxquad.control.saturation import DEFAULT_KINF_FACTOR, SATURATIONS
from jaxquad.control.state_feedback import ATTITUDE_4_32, thesis_gain_values
from jaxquad.core.errors import JaxquadError
from jaxquad.core.keys import MISSING, Key, check, choice, declared, defaults, is_integer, is_number, rule
from jaxquad.model.estimators import MAMBO_VALUES as MAMBO_ESTIMATOR
from jaxquad.model.initial_conditions import BatchSpec
from jaxquad.model.params import MAMBO_THESIS, MODEL_SOURCES
from jaxquad.model.reference import circle, hover, lemniscate
from jaxquad.model.vehicle import VEHICLES, Vehicle, vehicle
from jaxquad.sim.excitation import excitation
from jaxquad.sim.settings import Sampling, Simulation, plant_steps
from jaxquad.studies import convergence, sweep
from jaxquad.studies.problem import Section
from jaxquad.studies.tuning import config as tuning


class ScenarioError(JaxquadError):
    """A scenario file or preset that cannot be run: the message names the key and the fix."""


def _defaults(path_function, rename: dict[str, str] | None = None) -> dict[str, Any]:
    """A path function's keyword defaults as [trajectory] keys (tuples as lists), keys renamed by `rename`."""
    rename = rename or {}
    out = {}
    for name, p in inspect.signature(path_function).parameters.items():
        out[rename.get(name, name)] = list(p.default) if isinstance(p.default, tuple) else p.default
    return out


TRAJECTORY_KINDS = {
    "circle": _defaults(circle),
    "hover": _defaults(hover, {"point": "position"}),
    "lemniscate": _defaults(lemniscate),
}
"""[trajectory] keys and defaults by kind: those of jaxquad.model.reference's path functions."""

CONTROLLER_KINDS = ("state", "output")
"""'state': Section 4 (measures the full state); 'output': Section 5 (measures rho, R, omega)."""

SIMULATION = defaults(declared(Simulation))
"""[simulation] keys and defaults, as jaxquad.sim.settings.Simulation declares them."""


def _three(name: str, value) -> None:
    """A Check: value is 3 finite numbers (checked_vector)."""
    checked_vector(name, value, (3,))


WIND_KINDS = ("none", "constant", "turbulence")
"""[wind] kind: still air, a constant wind of [wind] velocity, or Dryden gusts about it."""
WIND_KEYS = {
    "kind": Key(
        default="none",
        type="string",
        check=choice(WIND_KINDS),
        doc='"none" (still air), "constant" (the wind of velocity) or "turbulence" (Dryden gusts about velocity).',
    ),
    "velocity": Key(
        default=[0.0, 0.0, 0.0],
        type="3 numbers",
        unit="m/s",
        doc="The (mean) wind in the inertial NED frame.",
        check=_three,
    ),
}
"""The [wind] keys of every kind (filled in throughout)."""
TURBULENCE_KEYS = {
    "intensity": Key(
        default=0.5,
        unit="m/s",
        check=rule(lambda v: is_number(v) and 0 <= v < float("inf"), "{key} = {value!r} must be a number >= 0 [m/s]"),
        doc='kind = "turbulence": sigma, the standard deviation of each gust component (default 0.5).',
    ),
    "length_scale": Key(
        default=5.0,
        unit="m",
        check=rule(lambda v: is_number(v) and 0 < v < float("inf"), "{key} = {value!r} must be a number > 0 [m]"),
        doc='kind = "turbulence": the Dryden length scale L (default 5).',
    ),
    "seed": Key(
        default=0,
        type="integer",
        check=rule(lambda v: is_integer(v) and v >= 0, "{key} = {value!r} must be an integer >= 0"),
        doc='kind = "turbulence": the seed of the gusts '
        "(default 0; every member of a batch flies the same gusts, a tuning batch draws its own per member).",
    ),
}
"""[wind] keys of kind = "turbulence" (filled in only there): sigma, L and the seed of the gusts."""
TURBULENCE_DEFAULTS = defaults(TURBULENCE_KEYS)

DEFAULTS: dict[str, dict[str, Any]] = {
    "trajectory": {"kind": "circle"},
    "controller": {"kind": "state", "saturation": "joint", "integral": "none"},
    "gains": {},
    "initial": {"rho": [0.0, 0.0, 0.0], "nu": [0.0, 0.0, 0.0], "omega": [0.0, 0.0, 0.0]},
    "simulation": {k: SIMULATION[k] for k in ("duration", "rtol", "atol", "dt", "output_dt")},
    "model": {"source": "thesis"},
    "plant": {},
    "wind": defaults(WIND_KEYS),
    "vehicle": {"name": "mambo"},
}
"""Every section and key a scenario may hold, with its default ([batch] is optional and has its own keys; [gains],
the solver and some [controller] and [initial] keys depend on the controller kind: KIND_DEFAULTS). The keys of
[simulation] filled in are those listed; the others are filled in by Simulation itself (OPTIONAL_KEYS)."""

KIND_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    "state": {
        "gains": thesis_gain_values(MAMBO_THESIS["J"]),  # Table 4.2 with (4.32) for the thesis' J
        "controller": {},
        "simulation": {"solver": SIMULATION["solver"]},
    },
    "output": {
        "gains": dict(THESIS_OUTPUT_GAINS),  # Table 5.2 and (5.26)
        "controller": {
            "torque": "thesis",
            "nuhat_input": "u",
            "directions": [list(v) for v in THESIS_DIRECTIONS],
            "loop": "full",
        },
        # The thesis gains are stiff (docs/model.md section 9.7): ROS2 at 5 ms is within 1e-4 relative of the reference
        # on thesis-6.2, 28 times faster than kvaerno5 for one flight and 85 times batched (benchmarks/rollout.py).
        "simulation": {"solver": "ros2"},
    },
}

ESTIMATOR_KEYS = ("rho_e_hat", "nu_e_hat", "z", "R_hat", "omega_hat")
"""[initial] keys of the output-feedback estimator (5.25b)/(5.25c); by default the estimator starts at zero
translational estimates, R_hat = R_r(0)^T R(0) and omega_hat = omega(0) - R(0)^T R_r(0) omega_r(0)."""

LOOPS = ("full", "altitude")
"""[controller] loop of the output-feedback kind: 'full', plant (3.24) and the whole controller; 'altitude', the reduced
error system (4.6) with (5.3) and (5.5) of Sec. 5.2, from [initial] rho_e and nu_e (by default those of the drone's
initial state)."""

OPTIONAL_KEYS = {
    "controller": {"kinf_factor", "integral_limit"},
    "gains": {"k_int"},
    "initial": {"R", "euler"},
    "model": {"mass", "inertia", "gravity"},
    "plant": {
        "source",
        "mass",
        "inertia",
        "gravity",
        "rotor_drag",
        "body_drag",
        "motor_time_constant",
        "blade_flapping",
        "rotor_limits",
        "thrust_coefficient",
        "torque_to_thrust",
    },
    "wind": set(TURBULENCE_KEYS),
    "simulation": set(SIMULATION) - set(DEFAULTS["simulation"]),
    "vehicle": {f.name for f in dataclasses.fields(Vehicle)} - {"name", "source"},
}
SAMPLING_OWN = {
    "seed": Key(default=0, type="integer", doc="Seed of the noise streams, one jax.random key per batch member."),
    "plant_dt": Key(default=MISSING, unit="s", doc="Plant step, a divisor of Ts (instead of plant_substeps)."),
}
"""[sampling] keys beside Sampling's: the seed of the noise streams (the scenario's), and plant_dt (absent unless
given: resolve turns it into plant_substeps)."""
EXCITATION_KEYS: dict[str, Any] = {
    "thrust": 0.0,
    "torque": [0.0, 0.0, 0.0],
    "band": [0.2, 5.0],
    "components": 16,
    "seed": 0,
}
"""[excitation] (optional, with [sampling]; filled in where present): an identification experiment's multisines on
the commands (jaxquad.sim.excitation): RMS thrust [N] and torques [N m], their band [Hz], components and phase seed."""
SAMPLING_KEYS = defaults(declared(Sampling)) | {"seed": SAMPLING_OWN["seed"].default}
"""[sampling] (optional; present, the run is the sampled-data flight loop of jaxquad.sim.sampled): the keys filled in
and their defaults, Sampling's and the seed."""
BATCH_KEYS = defaults(declared(BatchSpec))
"""[batch]: size (required: None), seed, and the spreads of the initial conditions drawn around [initial], as
BatchSpec declares them."""

FORMATION_KEYS = {
    "drones": None,
    "offsets": None,
    "graph": "complete",
    "edges": None,
    "feedforward": "exact",
    "collision_distance": 0.2,
    "drone": None,
}
"""[formation] (optional; present, the scenario flies N drones: jaxquad.control.formation): drones N (required),
offsets (N x 3, required) in the reference's body frame [m], graph 'none' | 'ring' | 'complete' or edges [[i, j], ...],
feedforward 'exact' | 'states', collision_distance [m], and [[formation.drone]] tables (none, or one per drone)."""
DRONE_KEYS = ("source", "mass", "inertia", "gains", "rho", "nu")
"""[[formation.drone]]: the drone's Mambo parameter source and mass [kg] and inertia diagonal [kg m^2] (default: the
nominal inertia scaled by the mass), gains over [gains], and its start rho [m], nu [m/s] (default [initial] +
offset)."""
COUPLING_GAINS = {"k_c": 1.0, "k_cv": 1.0}
"""[gains] of a formation's coupling (jaxquad.control.coupling), filled in only with [formation]."""

STUDY_SECTIONS: dict[str, Section] = {
    "tuning": tuning.SECTION,
    "sweep": sweep.SECTION,
    "convergence": convergence.SECTION,
}
"""The optional sections that studies read, each as its study declares it."""

DECLARED: dict[str, dict[str, Key]] = {
    "simulation": declared(Simulation),
    "wind": WIND_KEYS | TURBULENCE_KEYS,
    "batch": declared(BatchSpec),
    "sampling": declared(Sampling) | SAMPLING_OWN,
    **{
        section: {name: k for name, k in study.keys.items() if not isinstance(k.default, dict)}
        for section, study in STUDY_SECTIONS.items()
        if study.keys
    },
}
"""The sections declared key by key (jaxquad.core.keys): the source of their keys' documentation (jaxquad.app.keys),
but for the studies' sub-tables (SUBTABLES)."""
SUBTABLES: dict[str, Key] = {
    f"{section}.{name}": k
    for section, study in STUDY_SECTIONS.items()
    for name, k in study.keys.items()
    if isinstance(k.default, dict)
}
"""A study's keys whose default is a table ([sweep] gains), by the section each makes ("sweep.gains"): the source of
that section's description."""

NO_DEFAULT = "(none)"
"""schema()'s default of a key that is absent unless given (an optional key, or a required one: [batch] size)."""


def schema() -> dict[str, dict[str, dict[str, Any]]]:
    """Every key a scenario accepts: {section: {key: {variant: default}}}, from the same tables resolve() checks
    against. variant is "" where the default holds throughout, else the controller kind ("state", "output") or the
    trajectory kind it belongs to. Top-level keys are in section "" and sub-tables of [sweep] in "sweep.NAME"."""
    out: dict[str, dict[str, dict[str, Any]]] = {
        "": {key: {"": NO_DEFAULT} for key in ("name", "description", "extends")}  # extends: read_toml's
    }

    def add(section, key, default, variant=""):
        out.setdefault(section, {}).setdefault(key, {})[variant] = default

    add("trajectory", "kind", DEFAULTS["trajectory"]["kind"])
    for kind, keys in TRAJECTORY_KINDS.items():
        for key, default in keys.items():
            add("trajectory", key, default, kind)
    for section in ("controller", "gains", "initial", "simulation", "model", "plant", "wind", "vehicle"):
        for key, default in DEFAULTS[section].items():
            add(section, key, default)
        for kind in CONTROLLER_KINDS:
            for key, default in KIND_DEFAULTS[kind].get(section, {}).items():
                add(section, key, default, kind)
    for section, optional in OPTIONAL_KEYS.items():
        for key in sorted(optional):
            if key not in out.get(section, {}):
                add(section, key, SIMULATION.get(key, NO_DEFAULT) if section == "simulation" else NO_DEFAULT)
    for key in (*ESTIMATOR_KEYS, "rho_e", "nu_e"):
        add("initial", key, NO_DEFAULT, "output")
    for key, default in BATCH_KEYS.items():
        add("batch", key, NO_DEFAULT if default is None else default)
    for key, default in SAMPLING_KEYS.items():
        add("sampling", key, default)
    add("sampling", "plant_dt", NO_DEFAULT)
    for key, default in MAMBO_ESTIMATOR.items():
        add("estimator", key, default)
    for key, default in EXCITATION_KEYS.items():
        add("excitation", key, default)
    for key, default in FORMATION_KEYS.items():
        if key != "drone":
            add("formation", key, NO_DEFAULT if default is None else default)
    for key in DRONE_KEYS:
        add("formation.drone", key, NO_DEFAULT)
    for key, default in COUPLING_GAINS.items():
        add("gains", key, default, "formation")
    for section, study in STUDY_SECTIONS.items():
        for key, default in study.defaults.items():
            if isinstance(default, dict):
                out.setdefault(f"{section}.{key}", {})
            else:
                add(section, key, NO_DEFAULT if default is None else default)
        for table, by_variant in study.names().items():
            for variant, names in by_variant.items():
                for name in names:
                    add(f"{section}.{table}", name, NO_DEFAULT, variant)
    return out


def merge(base: dict, over: dict) -> dict:
    """base with over laid on it, table by table (nested tables merged, everything else replaced); copies."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _check_keys(section: str, given: dict, allowed: set[str], note: str = "") -> None:
    unknown = sorted(set(given) - allowed)
    if unknown:
        raise ScenarioError(f"unknown key(s) {unknown} in [{section}]{note}; allowed: {sorted(allowed)}")


def _checked(keys: dict[str, Key], section: str, values: dict) -> None:
    """Each declared key's own check (jaxquad.core.keys.check) on the section's values, as a ScenarioError."""
    try:
        check(keys, f"[{section}]", values)
    except ValueError as e:
        raise ScenarioError(str(e)) from None


def _check_wind(wind: dict) -> None:
    """[wind]: each key's check; the turbulence keys go with kind = "turbulence" only (filled in there), a velocity
    with kind = "constant" or "turbulence"."""
    _checked(WIND_KEYS, "wind", wind)
    if wind["kind"] == "turbulence":
        for key, default in TURBULENCE_DEFAULTS.items():
            wind.setdefault(key, default)
        _checked(TURBULENCE_KEYS, "wind", wind)
        return
    for key in TURBULENCE_KEYS:
        if key in wind:
            raise ScenarioError(
                f"[wind] {key} = {wind[key]!r} is given, but [wind] kind = {wind['kind']!r}: set kind = "
                "'turbulence', or drop it (on a preset that has gusts, keep its kind and set "
                "wind.intensity = 0.0 for none)"
            )
    if wind["kind"] == "none" and np.any(np.asarray(wind["velocity"], dtype=np.float64)):
        raise ScenarioError(
            f"[wind] velocity = {wind['velocity']!r} is given, but [wind] kind = 'none': set kind = 'constant'"
        )


def _check_integral(ctrl: dict, gains: dict) -> None:
    """[controller] integral and integral_limit, and [gains] k_int, which go together (integral_limit filled in)."""
    if ctrl["integral"] not in INTEGRALS:
        raise ScenarioError(f"[controller] integral = {ctrl['integral']!r} is unknown; choose one of {INTEGRALS}")
    if ctrl["integral"] == "none":
        for section, key, values in (("controller", "integral_limit", ctrl), ("gains", "k_int", gains)):
            if key in values:
                raise ScenarioError(
                    f"[{section}] {key} = {values[key]!r} is given, but [controller] integral = 'none': "
                    f"set integral = 'altitude' or 'position', or drop {key}"
                )
        return
    if ctrl.get("loop") == "altitude":
        raise ScenarioError(
            f"[controller] integral = {ctrl['integral']!r}: the reduced error system of loop = "
            "'altitude' (Sec. 5.2) has no integral; fly loop = 'full' or set integral = 'none'"
        )
    ctrl.setdefault("integral_limit", DEFAULT_INTEGRAL_LIMIT)
    try:
        check_integral(ctrl["integral"], ctrl["integral_limit"])
    except ValueError as e:
        raise ScenarioError(f"[controller] {e}") from None
    if "k_int" not in gains:
        raise ScenarioError(
            f"[controller] integral = {ctrl['integral']!r} needs the integral gain: add [gains] k_int "
            "(e.g. k_int = 0.3)"
        )


def checked_vector(where: str, value, shape) -> np.ndarray:
    """value as float64 numbers of the shape, every one finite, or a ScenarioError naming where (e.g. "[initial]
    rho")."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(f"{where} must be numbers of shape {shape}, got {value!r}") from None
    if a.shape != tuple(shape):
        raise ScenarioError(f"{where} must have shape {tuple(shape)}, got {a.shape} ({value!r})")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(f"{where} must be finite, got {value!r}")
    return a


def _check_mass(where: str, m) -> None:
    """A ScenarioError unless m is a finite positive number (a formation's mass, [kg])."""
    if not (isinstance(m, int | float) and not isinstance(m, bool) and 0 < m < float("inf")):
        raise ScenarioError(f"{where} = {m!r} must be a positive number [kg]")


def _resolve_formation(raw: dict, out: dict) -> dict:
    """[formation] checked, and every drone's numbers filled in: its mass, inertia (the nominal one scaled by the
    mass unless given), gains ([gains], with (4.32)'s K_omega = 30 J, K_R = 70 J on the drone's own inertia unless
    [gains] gives them, and the drone's own over them) and start ([initial] moved by the drone's offset)."""
    f = raw["formation"]
    if not isinstance(f, dict):
        raise ScenarioError(f"[formation] must be a table, got {f!r}")
    _check_keys("formation", f, set(FORMATION_KEYS))
    if out["controller"]["kind"] != "state":
        raise ScenarioError(
            "[formation] flies every drone under state feedback (Sec. 4): set [controller] kind = 'state'"
        )
    if out["wind"]["kind"] == "turbulence":
        raise ScenarioError(
            "[formation] with [wind] kind = 'turbulence' is not supported (the drones would share one "
            "gust history); fly kind = 'constant' or 'none'"
        )
    for key in ("source", "mass", "inertia", "gravity"):
        if key in out["plant"]:
            raise ScenarioError(
                f"[plant] {key} is per drone in a formation: give it under [[formation.drone]] "
                "(mass, inertia, source), or leave [plant] to the drag and the rotors"
            )
    n = f.get("drones")
    if not isinstance(n, int) or isinstance(n, bool) or n < 2:
        raise ScenarioError(f"[formation] drones = {n!r} must be an integer >= 2 (the number of drones)")
    offsets = f.get("offsets")
    if not isinstance(offsets, list) or len(offsets) != n:
        got = f"{len(offsets)} offsets" if isinstance(offsets, list) else repr(offsets)
        raise ScenarioError(f"[formation] offsets must list one [dx, dy, dz] per drone, {n} in all; got {got}")
    offsets = [checked_vector(f"[formation] offsets[{i}]", d, (3,)).tolist() for i, d in enumerate(offsets)]
    res: dict[str, Any] = {"drones": n, "offsets": offsets}
    if "edges" in f and "graph" in f:
        raise ScenarioError("[formation] give either graph or edges, not both")
    try:
        if "edges" in f:
            adjacency(n, edges=f["edges"])
            res["edges"] = [list(e) for e in f["edges"]]
        else:
            res["graph"] = f.get("graph", FORMATION_KEYS["graph"])
            adjacency(n, graph=res["graph"])
    except ValueError as e:
        raise ScenarioError(f"[formation] {e}") from None
    res["feedforward"] = f.get("feedforward", FORMATION_KEYS["feedforward"])
    if res["feedforward"] not in FEEDFORWARDS:
        raise ScenarioError(
            f"[formation] feedforward = {res['feedforward']!r} is unknown; choose one of {FEEDFORWARDS}"
        )
    d = f.get("collision_distance", FORMATION_KEYS["collision_distance"])
    if not (isinstance(d, int | float) and not isinstance(d, bool) and 0 <= d < float("inf")):
        raise ScenarioError(f"[formation] collision_distance = {d!r} must be a number >= 0 [m]")
    res["collision_distance"] = d
    drones = f.get("drone", [])
    if not isinstance(drones, list) or len(drones) not in (0, n) or not all(isinstance(t, dict) for t in drones):
        got = f"{len(drones)} tables" if isinstance(drones, list) else repr(drones)
        raise ScenarioError(f"[[formation.drone]] must be none or one table per drone, {n} in all; got {got}")
    given_gains = raw.get("gains", {})
    allowed_gains = set(out["gains"])
    if "convergence" in raw:
        raise ScenarioError(
            "[convergence] studies one drone's closed loop; a formation has none: drop [convergence] or [formation]"
        )
    m0 = out["model"].get("mass", _source(out["model"])["m"])
    _check_mass("[model] mass", m0)
    J0 = _model_inertia(out["model"], "[model] inertia (a formation's drones scale its diagonal)")
    res["drone"] = []
    for i in range(n):
        t = drones[i] if drones else {}
        where = f"[[formation.drone]] {i}"
        _check_keys(f"formation.drone {i}", t, set(DRONE_KEYS))
        if "source" in t:
            if t["source"] not in MODEL_SOURCES:
                raise ScenarioError(
                    f"{where}: source = {t['source']!r} is unknown; choose one of {sorted(MODEL_SOURCES)}"
                )
            src = MODEL_SOURCES[t["source"]]
            m_base, J_base = src["m"], list(src["J"])
        else:
            m_base, J_base = m0, J0
        m = t.get("mass", m_base)
        _check_mass(f"{where}: mass", m)
        J = (
            checked_vector(f"{where}: inertia", t["inertia"], (3,)).tolist()
            if "inertia" in t
            else [j * m / m_base for j in J_base]
        )
        gains = dict(out["gains"]) | _attitude_gains(J, given_gains)
        own = t.get("gains", {})
        if not isinstance(own, dict):
            raise ScenarioError(f"{where}: gains must be a table of gains, got {own!r}")
        _check_keys(f"formation.drone {i}: gains", own, allowed_gains)
        gains |= own
        ini = out["initial"]
        rho = (
            checked_vector(f"{where}: rho", t["rho"], (3,)).tolist()
            if "rho" in t
            else [
                a + b
                for a, b in zip(checked_vector("[initial] rho", ini["rho"], (3,)).tolist(), offsets[i], strict=True)
            ]
        )
        nu = checked_vector(f"{where}: nu", t.get("nu", ini["nu"]), (3,)).tolist()
        res["drone"].append(
            {
                **({"source": t["source"]} if "source" in t else {}),
                "mass": m,
                "inertia": J,
                "gains": gains,
                "rho": rho,
                "nu": nu,
            }
        )
    return res


def _source(model: dict) -> dict[str, Any]:
    """The numbers of [model]'s source (checked)."""
    if model["source"] not in MODEL_SOURCES:
        raise ScenarioError(f"[model] source = {model['source']!r} is unknown; choose one of {sorted(MODEL_SOURCES)}")
    return MODEL_SOURCES[model["source"]]


def _model_inertia(model: dict, where: str) -> list[float]:
    """The inertia diagonal the controller knows: [model] inertia, else its source's (checked; `where` names it)."""
    return checked_vector(where, model.get("inertia", list(_source(model)["J"])), (3,)).tolist()


def _resolve_estimator(given, sampling: dict | None) -> dict | None:
    """[estimator]: the Mambo estimator's constants (jaxquad.model.estimators.MAMBO_VALUES with the given keys over
    them), filled in wherever the loop runs that estimator ([sampling] sensors = "mambo"), else None.

    Raises:
        ScenarioError: [estimator] without the Mambo's sensors, an unknown key, or a value that is not a positive
            finite number (accel_weight: in (0, 1)).
    """
    mambo = sampling is not None and sampling["sensors"] == "mambo"
    if given is None:
        return dict(MAMBO_ESTIMATOR) if mambo else None
    if not isinstance(given, dict):
        raise ScenarioError(f"[estimator] must be a table, got {given!r}")
    if not mambo:
        raise ScenarioError(
            "[estimator] sets the Mambo estimator's constants, and only the sampled loop with [sampling] sensors = "
            "'mambo' runs that estimator: add it, or drop [estimator]"
        )
    _check_keys("estimator", given, set(MAMBO_ESTIMATOR))
    for key, value in given.items():
        top = 1.0 if key == "accel_weight" else float("inf")
        if not (isinstance(value, int | float) and not isinstance(value, bool) and 0 < value < top):
            what = "in (0, 1)" if key == "accel_weight" else "a positive, finite number (a noise covariance)"
            raise ScenarioError(f"[estimator] {key} = {value!r} must be {what}")
    return dict(MAMBO_ESTIMATOR) | {k: float(v) for k, v in given.items()}


def _resolve_excitation(raw: dict, out: dict) -> dict:
    """[excitation]: EXCITATION_KEYS with the given keys over them, checked by jaxquad.sim.excitation.excitation.

    Raises:
        ScenarioError: [excitation] without [sampling] (the multisines enter the flight software) or with
            [formation], an unknown key, or a value the multisines refuse.
    """
    given = raw["excitation"]
    if not isinstance(given, dict):
        raise ScenarioError(f"[excitation] must be a table, got {given!r}")
    if "sampling" not in out:
        raise ScenarioError(
            "[excitation] adds its multisines in the flight software of the sampled loop: add a [sampling] section"
        )
    if "formation" in raw:
        raise ScenarioError("[excitation] excites one drone's flight; drop it, or [formation]")
    _check_keys("excitation", given, set(EXCITATION_KEYS))
    values = EXCITATION_KEYS | given
    if not isinstance(values["seed"], int) or isinstance(values["seed"], bool):
        raise ScenarioError(f"[excitation] seed = {values['seed']!r} must be an integer")
    try:
        excitation(**values)
    except (TypeError, ValueError) as e:
        raise ScenarioError(f"[{str(e).replace('excitation ', 'excitation] ', 1)}") from None
    return copy.deepcopy(values)


def _resolve_vehicle(given: dict) -> dict:
    """[vehicle]: the named preset (jaxquad.model.vehicle.VEHICLES) with the keys given over it, every key filled in
    and checked (Vehicle's own checks)."""
    name = given.get("name", DEFAULTS["vehicle"]["name"])
    if name not in VEHICLES:
        raise ScenarioError(f"[vehicle] name = {name!r} is unknown; choose one of {sorted(VEHICLES)}")
    _check_keys("vehicle", given, {"name"} | OPTIONAL_KEYS["vehicle"])
    try:
        v = vehicle(name, **{k: tuple(x) if isinstance(x, list) else x for k, x in given.items() if k != "name"})
    except JaxquadError as e:
        raise ScenarioError(str(e)) from None
    return v.table()


def _attitude_gains(J: list[float], given: dict) -> dict[str, list[float]]:
    """(4.32)'s K_omega = 30 J and K_R = 70 J on the inertia diagonal J, those of them that [gains] (given) does not
    name; the thesis' J gives Table 4.2's values bit for bit."""
    return {key: [ATTITUDE_4_32[key] * j for j in J] for key in ("K_omega", "K_R") if key not in given}


def resolve(raw: dict) -> dict:
    """Fill in defaults and check every key; returns plain values only (TOML/JSON-compatible)."""
    if not isinstance(raw, dict):
        raise ScenarioError(f"a scenario is a table of sections, got {type(raw).__name__}")
    _check_keys(
        "scenario",
        raw,
        set(DEFAULTS)
        | {"batch", "sampling", "estimator", "excitation", "formation", *STUDY_SECTIONS, "name", "description"},
    )
    out = merge(DEFAULTS, {k: v for k, v in raw.items() if k in DEFAULTS})
    for section, given in raw.items():
        if section in DEFAULTS and not isinstance(given, dict):
            raise ScenarioError(f"[{section}] must be a table, got {given!r}")
    out["vehicle"] = _resolve_vehicle(raw.get("vehicle", {}))
    if "source" not in raw.get("model", {}):  # the vehicle's nominal mass and inertia
        out["model"]["source"] = VEHICLES[out["vehicle"]["name"]].source
    traj = out["trajectory"]
    kind = traj.get("kind")
    if kind not in TRAJECTORY_KINDS:
        raise ScenarioError(f"[trajectory] kind = {kind!r} is unknown; choose one of {sorted(TRAJECTORY_KINDS)}")
    _check_keys("trajectory", traj, {"kind"} | set(TRAJECTORY_KINDS[kind]))
    out["trajectory"] = {"kind": kind} | merge(TRAJECTORY_KINDS[kind], traj)
    ctrl = out["controller"]
    kind = ctrl["kind"]
    if kind not in CONTROLLER_KINDS:
        raise ScenarioError(f"[controller] kind = {kind!r} is unknown; choose one of {CONTROLLER_KINDS}")
    for section, kind_defaults in KIND_DEFAULTS[kind].items():
        out[section] = merge(kind_defaults, out[section])
    ctrl = out["controller"]
    allowed = {
        "controller": set(DEFAULTS["controller"])
        | set(KIND_DEFAULTS[kind]["controller"])
        | OPTIONAL_KEYS["controller"],
        "gains": set(KIND_DEFAULTS[kind]["gains"])
        | OPTIONAL_KEYS["gains"]
        | (set(COUPLING_GAINS) if "formation" in raw else set()),
        "initial": set(DEFAULTS["initial"])
        | OPTIONAL_KEYS["initial"]
        | ({*ESTIMATOR_KEYS, "rho_e", "nu_e"} if kind == "output" else set()),
    }
    coupling = sorted(set(COUPLING_GAINS) & set(out["gains"]))
    if coupling and "formation" not in raw:
        raise ScenarioError(
            f"[gains] {coupling[0]} couples a formation's drones: add a [formation] section, or drop it"
        )
    for section in ("controller", "gains", "initial", "simulation", "model", "plant", "wind"):
        keys = allowed.get(section, set(DEFAULTS[section]) | OPTIONAL_KEYS.get(section, set()))
        _check_keys(section, out[section], keys, f" for controller kind {kind!r}" if section in allowed else "")
    if ctrl["saturation"] not in SATURATIONS:
        raise ScenarioError(f"[controller] saturation = {ctrl['saturation']!r} is unknown; choose one of {SATURATIONS}")
    if kind == "output":
        for key, choices in (("torque", TORQUES), ("nuhat_input", NUHAT_INPUTS), ("loop", LOOPS)):
            if ctrl[key] not in choices:
                raise ScenarioError(f"[controller] {key} = {ctrl[key]!r} is unknown; choose one of {choices}")
    ctrl.setdefault("kinf_factor", DEFAULT_KINF_FACTOR[ctrl["saturation"]])
    if "formation" in raw:
        out["gains"] = COUPLING_GAINS | out["gains"]  # each drone's K_omega, K_R follow its own J (_resolve_formation)
    elif kind == "state":
        out["gains"] |= _attitude_gains(_model_inertia(out["model"], "[model] inertia"), raw.get("gains", {}))
    _check_integral(ctrl, out["gains"])
    _check_wind(out["wind"])
    ini = out["initial"]
    if "R" in ini and "euler" in ini:
        raise ScenarioError("[initial] give either R (3x3) or euler = [roll, pitch, yaw], not both")
    if "batch" in raw:
        b = raw["batch"]
        if not isinstance(b, dict):
            raise ScenarioError(f"[batch] must be a table, got {b!r}")
        _check_keys("batch", b, set(BATCH_KEYS))
        if "size" not in b:
            raise ScenarioError("[batch] needs size = the number of initial conditions")
        out["batch"] = {**BATCH_KEYS, **b}
    if "sampling" in raw:
        smp = raw["sampling"]
        if not isinstance(smp, dict):
            raise ScenarioError(f"[sampling] must be a table, got {smp!r}")
        _check_keys("sampling", smp, set(SAMPLING_KEYS) | set(SAMPLING_OWN))
        if "plant_dt" in smp and "plant_substeps" in smp:
            raise ScenarioError("[sampling] give either plant_substeps or plant_dt, not both")
        out["sampling"] = {**SAMPLING_KEYS, **smp}
        if "plant_dt" in smp:
            try:
                out["sampling"]["plant_substeps"] = plant_steps(out["sampling"]["Ts"], smp["plant_dt"])
            except (TypeError, ValueError) as e:
                raise ScenarioError(f"[sampling] {e}") from None
    estimator = _resolve_estimator(raw.get("estimator"), out.get("sampling"))
    if estimator is not None:
        out["estimator"] = estimator
    if "excitation" in raw:
        out["excitation"] = _resolve_excitation(raw, out)
    if "formation" in raw:
        out["formation"] = _resolve_formation(raw, out)
    for section, study in STUDY_SECTIONS.items():
        if section not in raw:
            continue
        if not isinstance(raw[section], dict):
            raise ScenarioError(f"[{section}] must be a table, got {raw[section]!r}")
        given = copy.deepcopy(raw[section])
        try:
            study.check(given, out)
        except ValueError as e:
            raise ScenarioError(str(e)) from None
        out[section] = {**copy.deepcopy(study.defaults), **given} if study.fill_defaults else given
    for key in ("name", "description"):
        if key in raw:
            out[key] = raw[key]
    return out
