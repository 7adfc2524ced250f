"""Scenario files (TOML) and the built-in presets named after the thesis: one schema, checked key by key.

A scenario resolves to plain Python/NumPy values first (the "resolved scenario", written back into every JSON
output), and then to the pytrees the simulator runs on.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import tomllib
from pathlib import Path as FilePath
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.analysis.error_systems import AltitudeErrorState
from jaxquad.control.output_feedback import (
    NUHAT_INPUTS,
    THESIS_DIRECTIONS,
    TORQUES,
    EstimatorState,
    OutputFeedback,
    output_feedback_gains,
)
from jaxquad.control.saturation import DEFAULT_KINF_FACTOR, SATURATIONS
from jaxquad.control.state_feedback import StateFeedback, state_feedback_gains
from jaxquad.core import so3
from jaxquad.model.dynamics import PlantState
from jaxquad.model.initial_conditions import SPREADS, BatchSpec, sample_initial_states
from jaxquad.model.params import MAMBO_SIMULINK, MAMBO_THESIS, QuadrotorModel, make_model
from jaxquad.model.reference import Reference, circle, hover, lemniscate, make_reference, reference_state
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.batch import run_batch
from jaxquad.sim.loop import Loop
from jaxquad.sim.rollout import make_loop
from jaxquad.sim.settings import Hardware, LoopParams, Sampling, Simulation, mambo_hardware, plant_steps
from jaxquad.studies.sweep import SWEEP_DEFAULTS, TRAJECTORY_PARAMETERS, SweepSpec, sweep_spec
from jaxquad.studies.tuning.config import TUNING_DEFAULTS, TuningConfig, tuning_config
from jaxquad.studies.tuning.gain_map import TUNABLE


class ScenarioError(ValueError):
    """A scenario file or preset that cannot be run: the message names the key and the fix."""


TRAJECTORY_KINDS = {
    "circle": {"center": [0.0, 0.0], "radius": 1.0, "rate": 1.0, "altitude": 1.5, "z_amplitude": 1.0, "z_sign": -1.0},
    "hover": {"position": [0.0, 0.0, -1.0]},
    "lemniscate": {"center": [0.0, 0.0], "radius": 1.0, "rate": 0.5, "altitude": 1.5, "z_sign": -1.0},
}

_J_THESIS = np.asarray(MAMBO_THESIS["J"])

CONTROLLER_KINDS = ("state", "output")
"""'state': Section 4 (measures the full state); 'output': Section 5 (measures rho, R, omega)."""

DEFAULTS: dict[str, dict[str, Any]] = {
    "trajectory": {"kind": "circle"},
    "controller": {"kind": "state", "saturation": "joint"},
    "gains": {},
    "initial": {"rho": [0.0, 0.0, 0.0], "nu": [0.0, 0.0, 0.0], "omega": [0.0, 0.0, 0.0]},
    "simulation": {"duration": 30.0, "rtol": 1e-8, "atol": 1e-10, "dt": 0.005, "output_dt": 0.01},
    "model": {"source": "thesis"},
    "plant": {},
}
"""Every section and key a scenario may hold, with its default ([batch] is optional and has its own keys; [gains],
the solver and some [controller] and [initial] keys depend on the controller kind: KIND_DEFAULTS)."""

KIND_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    "state": {
        # Table 4.2 with (4.32): K_omega = 30 J, K_R = 70 J for the thesis' J.
        "gains": {
            "k_rho": 1.8, "k_nu": 1.0, "k0": 10.0, "k": [0.9, 1.0, 1.1],
            "K_omega": (30.0 * _J_THESIS).tolist(), "K_R": (70.0 * _J_THESIS).tolist(),
        },  # fmt: skip
        "controller": {},
        "simulation": {"solver": "dopri5"},
    },
    "output": {
        # Table 5.2 and (5.26).
        "gains": {
            "k_rho": 0.5, "k_nu": 1.0, "k0": 10.0, "L": [1.0, 1.0, 3.0], "k": [2.0, 3.0, 4.0],
            "K_omega": [1.0, 1.0, 1.0], "C_omega": [1.0, 1.0, 1.0], "c_R": 1.0, "c_omega": 2.0,
        },  # fmt: skip
        "controller": {
            "torque": "thesis", "nuhat_input": "u", "directions": [list(v) for v in THESIS_DIRECTIONS], "loop": "full",
        },  # fmt: skip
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
    "controller": {"kinf_factor"},
    "initial": {"R", "euler"},
    "model": {"mass", "inertia", "gravity"},
    "plant": {"source", "mass", "inertia", "gravity"},
    "simulation": {"solver", "max_steps", "divergence_bound", "escape_bound", "checkpoint_steps", "jacobian_dt",
                   "stiff_states"},
}
SAMPLING_KEYS = {
    "Ts": 0.005, "plant_substeps": 4, "controller_integrator": "euler", "sensors": "ideal", "rotors": False,
    "noise_scale": 1.0, "seed": 0,
}  # fmt: skip
"""[sampling] (optional; present, the run is the sampled-data flight loop of jaxquad.sampled): Ts [s], plant_substeps
(or plant_dt [s], a divisor of Ts), controller_integrator 'euler' | 'rk4' | 'exact', sensors 'ideal' | 'mambo', rotors,
noise_scale (factor on the Mambo's noise sigmas) and seed (of the per-member noise streams)."""
BATCH_KEYS = {"size": None, "seed": 0, "position": 0.0, "velocity": 0.0, "attitude": 0.0, "rate": 0.0}
"""[batch]: size (required), seed, and the spreads of the initial conditions drawn around [initial]: position [m] and
velocity [m/s] in balls, attitude R exp(S(theta)) with ||theta|| up to it [rad], rate [rad/s] in a ball."""

_R_HAT_5_25C = [[0.995, 0.0, 0.101], [0.0, 1.0, 0.0], [-0.101, 0.0, 0.995]]
"""(5.25c) as printed: not orthonormal (column norm 1.000113), so the presets start from its projection onto SO(3)."""
_THESIS_OUTPUT_INITIAL = {"R_hat": so3.project(_R_HAT_5_25C).tolist(), "omega_hat": [-0.1, 0.2, 0.05]}

PRESETS: dict[str, tuple[str, dict]] = {
    "thesis-4.2": ("Table 4.2 gains (k0 = 10), PD saturated at once, (3.8) from rest at the origin", {"gains": {"k0": 10.0}}),
    "thesis-4.2-separate": ("as thesis-4.2, P and D saturated separately (4.12)",
                            {"gains": {"k0": 10.0}, "controller": {"saturation": "separate"}}),
    "thesis-6.1": ("Section 6.1: k0 = 1, PD saturated at once, (3.8) from rest at the origin", {"gains": {"k0": 1.0}}),
    "thesis-6.1-separate": ("as thesis-6.1, P and D saturated separately (4.12)",
                            {"gains": {"k0": 1.0}, "controller": {"saturation": "separate"}}),
    "thesis-5.2": ("Section 5.2: the reduced altitude error system (4.6) with (5.3), (5.5) from Table 5.1",
                   {"controller": {"kind": "output", "loop": "altitude"},
                    "initial": {"rho_e": [0.84, 0.0, 1.59], "nu_e": [-0.10, 0.0, 0.99]}}),
    "thesis-5.3": ("Section 5.3: the output-feedback attitude controller/observer from (5.25) over 10 s (Fig. 5.3)",
                   {"controller": {"kind": "output"}, "initial": _THESIS_OUTPUT_INITIAL, "simulation": {"duration": 10.0}}),
    "thesis-6.2": ("Section 6.2: output feedback, Table 5.2 and (5.26), (3.8) from (5.25) with R_hat(0) projected",
                   {"controller": {"kind": "output"}, "initial": _THESIS_OUTPUT_INITIAL}),
    "thesis-6.2-exact": ("as thesis-6.2 with the torque (5.22) + Delta, so that (5.16), (5.21b) and (B.2) hold exactly",
                         {"controller": {"kind": "output", "torque": "exact"}, "initial": _THESIS_OUTPUT_INITIAL}),
    "thesis-6.2-actual": ("as thesis-6.2 with the observer input of (A.8) instead of u (5.5b)",
                          {"controller": {"kind": "output", "nuhat_input": "actual"}, "initial": _THESIS_OUTPUT_INITIAL}),
    "mambo-6.1": ("thesis-6.1 in the Mambo's 5 ms flight loop: its sensors (one sample late), estimator and rotors "
                  "(Fig. 6.1's Simulink run)",
                  {"gains": {"k0": 1.0}, "sampling": {"sensors": "mambo", "rotors": True}}),
    "mambo-6.2": ("thesis-6.2 at Ts = 5 ms with forward Euler, ideal sensors: the thesis' diverging Simulink run",
                  {"controller": {"kind": "output"}, "initial": _THESIS_OUTPUT_INITIAL, "sampling": {}}),
    "mambo-6.2-scaled": ("as mambo-6.2 with the attitude gains scaled with J (K_omega = C_omega = 30 J, k = 1.8e-3 "
                         "(2, 3, 4), c_R = 100): stable at 5 ms",
                         {"controller": {"kind": "output"}, "initial": _THESIS_OUTPUT_INITIAL, "sampling": {},
                          "gains": {"K_omega": (30.0 * _J_THESIS).tolist(), "C_omega": (30.0 * _J_THESIS).tolist(),
                                    "k": [3.6e-3, 5.4e-3, 7.2e-3], "c_R": 100.0}}),
    "tune-of-5ms": ("tune the output-feedback gains in the Mambo's 5 ms loop (its sensors, estimator and rotors) "
                    "from mambo-6.2-scaled's gains, 10 s flights (the thesis gains diverge at 5 ms: mambo-6.2)",
                    {"controller": {"kind": "output"}, "initial": _THESIS_OUTPUT_INITIAL,
                     "sampling": {"sensors": "mambo", "rotors": True},
                     "gains": {"K_omega": (30.0 * _J_THESIS).tolist(), "C_omega": (30.0 * _J_THESIS).tolist(),
                               "k": [3.6e-3, 5.4e-3, 7.2e-3], "c_R": 100.0},
                     "simulation": {"duration": 10.0, "output_dt": 0.05},
                     "tuning": {"batch": 16, "validation_batch": 32, "steps": 40}}),
    "tune-of": ("tune the output-feedback gains from Table 5.2 and (5.26) in continuous time (ROS2 at 10 ms), 10 s "
                "flights from starts around (5.25)",
                {"controller": {"kind": "output"}, "initial": _THESIS_OUTPUT_INITIAL,
                 "simulation": {"duration": 10.0, "dt": 0.01, "output_dt": 0.05},
                 "tuning": {"batch": 16, "validation_batch": 32, "steps": 40}}),
    "tune-sf": ("tune the state-feedback gains from Table 4.2 (k0 = 10) on (3.8), starts around rest at the origin "
                "(RK4 at 25 ms; `jaxquad tune`)",
                {"gains": {"k0": 10.0}, "simulation": {"solver": "rk4", "dt": 0.025, "output_dt": 0.05}, "tuning": {}}),
}  # fmt: skip
"""Built-in scenarios: (description, the keys that differ from DEFAULTS)."""


NO_DEFAULT = "(none)"
"""schema()'s default of a key that is absent unless given (an optional key, or a required one: [batch] size)."""


def schema() -> dict[str, dict[str, dict[str, Any]]]:
    """Every key a scenario accepts: {section: {key: {variant: default}}}, from the same tables resolve() checks
    against. variant is "" where the default holds throughout, else the controller kind ("state", "output") or the
    trajectory kind it belongs to. Top-level keys are in section "" and sub-tables of [sweep] in "sweep.NAME"."""
    out: dict[str, dict[str, dict[str, Any]]] = {"": {"name": {"": NO_DEFAULT}, "description": {"": NO_DEFAULT}}}

    def add(section, key, default, variant=""):
        out.setdefault(section, {}).setdefault(key, {})[variant] = default

    add("trajectory", "kind", DEFAULTS["trajectory"]["kind"])
    for kind, keys in TRAJECTORY_KINDS.items():
        for key, default in keys.items():
            add("trajectory", key, default, kind)
    for section in ("controller", "gains", "initial", "simulation", "model", "plant"):
        for key, default in DEFAULTS[section].items():
            add(section, key, default)
        for kind in CONTROLLER_KINDS:
            for key, default in KIND_DEFAULTS[kind].get(section, {}).items():
                add(section, key, default, kind)
    sim_defaults = {f.name: f.default for f in dataclasses.fields(Simulation)}
    for section, keys in OPTIONAL_KEYS.items():
        for key in sorted(keys):
            if key not in out.get(section, {}):
                add(section, key, sim_defaults.get(key, NO_DEFAULT) if section == "simulation" else NO_DEFAULT)
    for key in (*ESTIMATOR_KEYS, "rho_e", "nu_e"):
        add("initial", key, NO_DEFAULT, "output")
    for key, default in BATCH_KEYS.items():
        add("batch", key, NO_DEFAULT if default is None else default)
    for key, default in SAMPLING_KEYS.items():
        add("sampling", key, default)
    add("sampling", "plant_dt", NO_DEFAULT)
    for key, default in TUNING_DEFAULTS.items():
        add("tuning", key, NO_DEFAULT if default is None else default)
    for key, default in SWEEP_DEFAULTS.items():
        if isinstance(default, dict):
            out.setdefault(f"sweep.{key}", {})
        else:
            add("sweep", key, default)
    for kind in CONTROLLER_KINDS:
        for name in TUNABLE[kind]:
            add("sweep.gains", name, NO_DEFAULT, kind)
    for kind, names in TRAJECTORY_PARAMETERS.items():
        for name in names:
            add("sweep.trajectory", name, NO_DEFAULT, kind)
    for name in SPREADS:
        add("sweep.initial", name, NO_DEFAULT)
    return out


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A resolved, checked scenario: everything a rollout needs."""

    name: str
    resolved: dict
    """The scenario as plain values with every default filled in (what a JSON output records)."""
    controller: StateFeedback | OutputFeedback
    params: LoopParams
    initial: PlantState
    controller_initial: EstimatorState | None
    """The output-feedback estimator at t = 0 (None for state feedback)."""
    altitude_initial: AltitudeErrorState | None
    """The reduced altitude system's start, for [controller] loop = 'altitude' (None otherwise)."""
    simulation: Simulation
    batch: BatchSpec | None
    sampling: Sampling | None = None
    """The sampled-data loop of [sampling] (None: continuous time)."""
    hardware: Hardware | None = None
    """Sensors, estimator calibration and rotors of the sampled-data loop."""

    def sweep(self, section: dict | None = None) -> SweepSpec:
        """The [sweep] section checked: section (a dict of [sweep] keys) if given, else the scenario's own.

        Raises:
            ScenarioError: no [sweep] section, or a bad key or value in it.
        """
        r = self.resolved
        if section is None:
            if "sweep" not in r:
                raise ScenarioError(f"{self.name} has no [sweep] section: add one with [sweep.gains] (see `jaxquad sweep -h`)")
            section = r["sweep"]
        try:
            section = _plain(section)
            return sweep_spec(section, r["controller"]["kind"], r["trajectory"]["kind"], batch="batch" in r)
        except ValueError as e:
            raise ScenarioError(str(e)) from None

    @property
    def loop(self) -> Loop:
        """The closed loop: the sampled-data loop with [sampling], else the continuous-time one (make_loop)."""
        return make_loop(self.controller, self.simulation, self.sampling, self.hardware)

    def rollout_program(self, params: LoopParams, x0: PlantState, keys: jax.Array | None = None):
        """(the jitted batch function, its positional arguments) that fly the batch x0 with params on this loop
        (jaxquad.sim.batch.run_batch; noise keys by default from noise_keys where the loop has noise). It takes
        keep_states, c0 and observer by keyword."""
        if self.sampling is not None and keys is None:
            keys = self.noise_keys()
        return run_batch, (self.loop, params, x0, keys)

    def noise_keys(self) -> jax.Array:
        """One noise key per batch member, from [sampling] seed."""
        n = 1 if self.batch is None else self.batch.size
        return jax.random.split(jax.random.key(self.resolved["sampling"]["seed"]), n)

    def tuning(self, overrides: dict | None = None) -> TuningConfig:
        """The [tuning] section (TUNING_DEFAULTS where absent), with overrides (e.g. from the command line) over it.

        Raises:
            ScenarioError: a bad [tuning] key or value (the message names it).
        """
        section = {**self.resolved.get("tuning", {}), **_plain(overrides or {})}
        try:
            cfg = tuning_config(section, self.resolved["controller"]["kind"])
        except ValueError as e:
            raise ScenarioError(str(e)) from None
        if cfg.noise and (self.sampling is None or self.sampling.sensors != "mambo"):
            raise ScenarioError(f"[tuning] noise = {cfg.noise} randomises sensor noise: it needs [sampling] sensors = "
                                f"'mambo'")  # fmt: skip
        return cfg

    def initial_batch(self) -> PlantState:
        """The batch of initial states drawn around [initial] (a batch of one without [batch])."""
        if self.batch is None:
            return jax.tree.map(lambda a: a[None], self.initial)
        return sample_initial_states(self.initial, self.batch)

    def controller_initial_batch(self) -> EstimatorState | None:
        """The estimator start, the same for every member of the batch (None for state feedback)."""
        if self.controller_initial is None:
            return None
        n = 1 if self.batch is None else self.batch.size
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), self.controller_initial)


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


def _vector(section: str, key: str, value, shape) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(f"[{section}] {key} must be numbers of shape {shape}, got {value!r}") from None
    if a.shape != tuple(shape):
        raise ScenarioError(f"[{section}] {key} must have shape {tuple(shape)}, got {a.shape} ({value!r})")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(f"[{section}] {key} must be finite, got {value!r}")
    return a


def resolve(raw: dict) -> dict:
    """Fill in defaults and check every key; returns plain values only (TOML/JSON-compatible)."""
    if not isinstance(raw, dict):
        raise ScenarioError(f"a scenario is a table of sections, got {type(raw).__name__}")
    _check_keys("scenario", raw, set(DEFAULTS) | {"batch", "tuning", "sampling", "sweep", "name", "description"})
    out = merge(DEFAULTS, {k: v for k, v in raw.items() if k in DEFAULTS})
    for section, given in raw.items():
        if section in DEFAULTS and not isinstance(given, dict):
            raise ScenarioError(f"[{section}] must be a table, got {given!r}")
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
    for section, defaults in KIND_DEFAULTS[kind].items():
        out[section] = merge(defaults, out[section])
    ctrl = out["controller"]
    allowed = {
        "controller": set(DEFAULTS["controller"]) | set(KIND_DEFAULTS[kind]["controller"]) | OPTIONAL_KEYS["controller"],
        "gains": set(KIND_DEFAULTS[kind]["gains"]),
        "initial": set(DEFAULTS["initial"]) | OPTIONAL_KEYS["initial"]
        | ({*ESTIMATOR_KEYS, "rho_e", "nu_e"} if kind == "output" else set()),
    }
    for section in ("controller", "gains", "initial", "simulation", "model", "plant"):
        keys = allowed.get(section, set(DEFAULTS[section]) | OPTIONAL_KEYS.get(section, set()))
        _check_keys(section, out[section], keys, f" for controller kind {kind!r}" if section in allowed else "")
    if ctrl["saturation"] not in SATURATIONS:
        raise ScenarioError(f"[controller] saturation = {ctrl['saturation']!r} is unknown; choose one of {SATURATIONS}")
    if kind == "output":
        for key, choices in (("torque", TORQUES), ("nuhat_input", NUHAT_INPUTS), ("loop", LOOPS)):
            if ctrl[key] not in choices:
                raise ScenarioError(f"[controller] {key} = {ctrl[key]!r} is unknown; choose one of {choices}")
    ctrl.setdefault("kinf_factor", DEFAULT_KINF_FACTOR[ctrl["saturation"]])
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
        _check_keys("sampling", smp, set(SAMPLING_KEYS) | {"plant_dt"})
        if "plant_dt" in smp and "plant_substeps" in smp:
            raise ScenarioError("[sampling] give either plant_substeps or plant_dt, not both")
        out["sampling"] = {**SAMPLING_KEYS, **smp}
        if "plant_dt" in smp:
            try:
                out["sampling"]["plant_substeps"] = plant_steps(out["sampling"]["Ts"], smp["plant_dt"])
            except (TypeError, ValueError) as e:
                raise ScenarioError(f"[sampling] {e}") from None
    if "tuning" in raw:
        if not isinstance(raw["tuning"], dict):
            raise ScenarioError(f"[tuning] must be a table, got {raw['tuning']!r}")
        out["tuning"] = {**copy.deepcopy(TUNING_DEFAULTS), **raw["tuning"]}
        try:
            tuning_config(out["tuning"], kind)
        except ValueError as e:
            raise ScenarioError(str(e)) from None
    if "sweep" in raw:
        if not isinstance(raw["sweep"], dict):
            raise ScenarioError(f"[sweep] must be a table, got {raw['sweep']!r}")
        try:
            sweep_spec(raw["sweep"], kind, out["trajectory"]["kind"], batch="batch" in raw)
        except ValueError as e:
            raise ScenarioError(str(e)) from None
        out["sweep"] = copy.deepcopy(raw["sweep"])
    for key in ("name", "description"):
        if key in raw:
            out[key] = raw[key]
    return out


def _model(section: str, spec: dict, base: dict) -> tuple[QuadrotorModel, dict]:
    """The model of [model] or [plant], and its numbers (a [plant] without source starts from the nominal model)."""
    source = spec.get("source", "thesis")
    presets = {"thesis": MAMBO_THESIS, "simulink": MAMBO_SIMULINK}
    if source not in presets:
        raise ScenarioError(f"[{section}] source = {source!r} is unknown; choose one of {sorted(presets)}")
    vals = dict(presets[source]) if "source" in spec else dict(base)
    for key, name in (("mass", "m"), ("inertia", "J"), ("gravity", "g")):
        if key in spec:
            vals[name] = spec[key]
    try:
        return make_model(**vals), vals
    except ValueError as e:
        raise ScenarioError(f"[{section}] {e}") from None


def _initial_state(ini: dict) -> PlantState:
    rho = _vector("initial", "rho", ini["rho"], (3,))
    nu = _vector("initial", "nu", ini["nu"], (3,))
    omega = _vector("initial", "omega", ini["omega"], (3,))
    if "euler" in ini:
        e = _vector("initial", "euler", ini["euler"], (3,))
        R = np.asarray(so3.from_euler(*(jnp.asarray(v) for v in e)))
    else:
        R = ini.get("R", np.eye(3).tolist())
        try:
            R = so3.check_rotation(R, name="[initial] R")
        except ValueError as err:
            raise ScenarioError(str(err)) from None
    return PlantState(rho=jnp.asarray(rho), nu=jnp.asarray(nu), R=jnp.asarray(R), omega=jnp.asarray(omega))


def _controller_initial(controller, params: LoopParams, x0: PlantState, ini: dict):
    """The output-feedback estimator at t = 0: controller.init's defaults with the [initial] estimator keys over them;
    None for state feedback."""
    if not isinstance(controller, OutputFeedback):
        return None
    c0 = controller.init(params.gains, params.model, params.reference, exact_measurement(jnp.zeros(()), x0))
    given = {}
    for key in ESTIMATOR_KEYS:
        if key in ini:
            if key == "R_hat":
                try:
                    given[key] = jnp.asarray(so3.check_rotation(ini[key], name="[initial] R_hat"))
                except ValueError as err:
                    raise ScenarioError(str(err)) from None
            else:
                given[key] = jnp.asarray(_vector("initial", key, ini[key], (3,)))
    return EstimatorState(**{k: given.get(k, getattr(c0, k)) for k in ESTIMATOR_KEYS})


def _altitude_initial(params: LoopParams, x0: PlantState, c0: EstimatorState, resolved: dict) -> AltitudeErrorState:
    """[initial] rho_e, nu_e (default: (4.4) at the drone's initial state) and the estimator's translational start."""
    ini = resolved["initial"]
    ref = reference_state(params.reference.path, params.model, jnp.zeros(()))
    default = {"rho_e": ref.R_r.T @ (ref.rho_r - x0.rho), "nu_e": ref.R_r.T @ (ref.rho_r_dot - x0.R @ x0.nu)}
    e = {k: jnp.asarray(_vector("initial", k, ini[k], (3,))) if k in ini else default[k] for k in default}
    return AltitudeErrorState(rho_e=e["rho_e"], nu_e=e["nu_e"], rho_e_hat=c0.rho_e_hat, nu_e_hat=c0.nu_e_hat, z=c0.z)


def _path(traj: dict):
    kind = traj["kind"]
    args = {k: v for k, v in traj.items() if k != "kind"}
    if "center" in args:
        _vector("trajectory", "center", args["center"], (2,))
    if kind == "hover":
        return hover(_vector("trajectory", "position", args["position"], (3,)))
    return (circle if kind == "circle" else lemniscate)(**args)


def build(resolved: dict, name: str = "scenario") -> Scenario:
    """The pytrees and settings of a resolved scenario.

    Raises:
        ScenarioError: a value that cannot be used (the message names it); InfeasiblePathError for a path that
            needs f_r <= 0 or upside-down flight.
    """
    try:
        sim = Simulation(**resolved["simulation"])
    except (TypeError, ValueError) as e:
        raise ScenarioError(f"[simulation] {e}") from None
    if sim.stiff_states != "all":
        known = {f.name for f in dataclasses.fields(PlantState)} | {f.name for f in dataclasses.fields(EstimatorState)}
        unknown = sorted(set(sim.stiff_states) - known)
        if unknown:
            raise ScenarioError(f"[simulation] stiff_states: unknown state name(s) {unknown}; choose among "
                                f"{sorted(known)}, or give \"all\"")  # fmt: skip
    model, nominal = _model("model", resolved["model"], MAMBO_THESIS)
    plant, _ = _model("plant", resolved["plant"], nominal)
    g = resolved["gains"]
    ctrl = resolved["controller"]
    try:
        if ctrl["kind"] == "state":
            controller = StateFeedback(saturation=ctrl["saturation"])
            gains = state_feedback_gains(kinf_factor=ctrl["kinf_factor"], **g)
        else:
            controller = OutputFeedback(torque=ctrl["torque"], nuhat_input=ctrl["nuhat_input"], directions=ctrl["directions"],
                                        saturation=ctrl["saturation"])  # fmt: skip
            gains = output_feedback_gains(kinf_factor=ctrl["kinf_factor"], **g)
        path = _path(resolved["trajectory"])
    except (ValueError, TypeError) as e:
        raise ScenarioError(f"[gains]/[controller]/[trajectory]: {e}") from None
    reference: Reference = make_reference(path, model, sim.duration)
    params = LoopParams(gains=gains, plant=plant, model=model, reference=reference)
    initial = _initial_state(resolved["initial"])
    batch = None
    if "batch" in resolved:
        try:
            batch = BatchSpec(**resolved["batch"])
        except ValueError as e:  # BatchSpec's checks, named as the section: "batch size ..." -> "[batch] size ..."
            raise ScenarioError("[batch] " + str(e).removeprefix("batch ")) from None
    c0 = _controller_initial(controller, params, initial, resolved["initial"])
    sampling = hardware = None
    if "sampling" in resolved:
        smp = {k: v for k, v in resolved["sampling"].items() if k not in ("seed", "plant_dt")}
        if not isinstance(resolved["sampling"]["seed"], int):
            raise ScenarioError(f"[sampling] seed must be an integer, got {resolved['sampling']['seed']!r}")
        try:
            sampling = Sampling(**smp)
            for interval in ("output_dt", "duration"):
                sampling.samples_per(getattr(sim, interval), f"[simulation] {interval}")
        except (TypeError, ValueError) as e:
            raise ScenarioError(f"[sampling] {e}") from None
        hardware = mambo_hardware(sampling)
    return Scenario(
        name=name,
        resolved=resolved,
        controller=controller,
        params=params,
        initial=initial,
        controller_initial=c0,
        altitude_initial=_altitude_initial(params, initial, c0, resolved) if ctrl.get("loop") == "altitude" else None,
        simulation=sim,
        batch=batch,
        sampling=sampling,
        hardware=hardware,
    )


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ScenarioError(f"--set takes section.key=value, got {item!r}")
    key, value = item.split("=", 1)
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value  # a bare word: a string
    return key.strip().split("."), parsed


def _plain(value):
    """A dict scenario's values as TOML would give them: arrays and tuples as lists, NumPy/JAX scalars as numbers."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray | jax.Array | np.generic):
        return np.asarray(value).tolist()
    return value


def load(source: str | dict, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """A preset by name, a TOML file by path, or a dict with a TOML file's sections and keys (the same checks and
    defaults), with optional 'section.key=value' overrides (TOML values).

    Raises:
        ScenarioError: an unknown preset or file, a TOML syntax error, or any bad key or value.
    """
    if isinstance(source, dict):
        raw = _plain(source)
        name = raw.get("name", "scenario")
    elif not isinstance(source, str | os.PathLike):
        raise ScenarioError(f"a scenario is a preset name, a TOML file path or a dict of sections, got "
                            f"{type(source).__name__}")  # fmt: skip
    elif source in PRESETS:
        raw, name = copy.deepcopy(PRESETS[source][1]), source
    else:
        path = FilePath(source)
        if not path.is_file():
            raise ScenarioError(
                f"{source!r} is neither a preset nor a file; presets: {sorted(PRESETS)} (see `jaxquad presets`)"
            )
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(f"{source}: {e}") from None
        except UnicodeDecodeError as e:
            raise ScenarioError(f"{source} is not a text file (byte {e.start}: {e.reason}): a scenario file is TOML "
                                f"text in UTF-8") from None  # fmt: skip
        name = raw.get("name", path.stem)
    for item in overrides:
        keys, value = _parse_override(item)
        node = raw
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ScenarioError(f"--set {item!r}: {k} is not a section")
        node[keys[-1]] = value
    return build(resolve(raw), name=name)
