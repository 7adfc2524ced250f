"""Scenario files (TOML) and the built-in presets named after the thesis: one schema, checked key by key.

A scenario resolves to plain Python/NumPy values first (the "resolved scenario", written back into every JSON
output), and then to the pytrees the simulator runs on.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from pathlib import Path as FilePath
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import so3
from .controllers.saturation import DEFAULT_KINF_FACTOR, SATURATIONS
from .controllers.state_feedback import StateFeedback, state_feedback_gains
from .dynamics import PlantState
from .params import MAMBO_SIMULINK, MAMBO_THESIS, QuadrotorModel, make_model
from .reference import Reference, circle, hover, lemniscate, make_reference
from .simulate import LoopParams, Simulation


class ScenarioError(ValueError):
    """A scenario file or preset that cannot be run: the message names the key and the fix."""


TRAJECTORY_KINDS = {
    "circle": {"center": [0.0, 0.0], "radius": 1.0, "rate": 1.0, "altitude": 1.5, "z_amplitude": 1.0, "z_sign": -1.0},
    "hover": {"position": [0.0, 0.0, -1.0]},
    "lemniscate": {"center": [0.0, 0.0], "radius": 1.0, "rate": 0.5, "altitude": 1.5, "z_sign": -1.0},
}

_J_THESIS = np.asarray(MAMBO_THESIS["J"])

DEFAULTS: dict[str, dict[str, Any]] = {
    "trajectory": {"kind": "circle"},
    "controller": {"kind": "state", "saturation": "joint"},
    # Table 4.2 with (4.32): K_omega = 30 J, K_R = 70 J for the thesis' J.
    "gains": {
        "k_rho": 1.8, "k_nu": 1.0, "k0": 10.0, "k": [0.9, 1.0, 1.1],
        "K_omega": (30.0 * _J_THESIS).tolist(), "K_R": (70.0 * _J_THESIS).tolist(),
    },  # fmt: skip
    "initial": {"rho": [0.0, 0.0, 0.0], "nu": [0.0, 0.0, 0.0], "omega": [0.0, 0.0, 0.0]},
    "simulation": {"duration": 30.0, "solver": "dopri5", "rtol": 1e-8, "atol": 1e-10, "dt": 0.005, "output_dt": 0.01},
    "model": {"source": "thesis"},
    "plant": {},
}
"""Every section and key a scenario may hold, with its default ([batch] is optional and has its own keys)."""

OPTIONAL_KEYS = {
    "controller": {"kinf_factor"},
    "initial": {"R", "euler"},
    "model": {"mass", "inertia", "gravity"},
    "plant": {"source", "mass", "inertia", "gravity"},
}
BATCH_KEYS = {"size": None, "seed": 0, "position": 0.0, "velocity": 0.0, "attitude": 0.0, "rate": 0.0}
"""[batch]: size (required), seed, and the spreads of the initial conditions drawn around [initial]: position [m] and
velocity [m/s] in balls, attitude R exp(S(theta)) with ||theta|| up to it [rad], rate [rad/s] in a ball."""

PRESETS: dict[str, tuple[str, dict]] = {
    "thesis-4.2": ("Table 4.2 gains (k0 = 10), PD saturated at once, (3.8) from rest at the origin", {"gains": {"k0": 10.0}}),
    "thesis-4.2-separate": ("as thesis-4.2, P and D saturated separately (4.12)",
                            {"gains": {"k0": 10.0}, "controller": {"saturation": "separate"}}),
    "thesis-6.1": ("Section 6.1: k0 = 1, PD saturated at once, (3.8) from rest at the origin", {"gains": {"k0": 1.0}}),
    "thesis-6.1-separate": ("as thesis-6.1, P and D saturated separately (4.12)",
                            {"gains": {"k0": 1.0}, "controller": {"saturation": "separate"}}),
}  # fmt: skip
"""Built-in scenarios: (description, the keys that differ from DEFAULTS)."""


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    size: int
    seed: int
    position: float
    velocity: float
    attitude: float
    rate: float


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A resolved, checked scenario: everything a rollout needs."""

    name: str
    resolved: dict
    """The scenario as plain values with every default filled in (what a JSON output records)."""
    controller: StateFeedback
    params: LoopParams
    initial: PlantState
    simulation: Simulation
    batch: BatchSpec | None

    def initial_batch(self) -> PlantState:
        """The batch of initial states drawn around [initial] (a batch of one without [batch])."""
        if self.batch is None:
            return jax.tree.map(lambda a: a[None], self.initial)
        return sample_initial_states(self.initial, self.batch)


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _check_keys(section: str, given: dict, allowed: set[str]) -> None:
    unknown = sorted(set(given) - allowed)
    if unknown:
        raise ScenarioError(f"unknown key(s) {unknown} in [{section}]; allowed: {sorted(allowed)}")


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
    _check_keys("scenario", raw, set(DEFAULTS) | {"batch", "name", "description"})
    out = _merge(DEFAULTS, {k: v for k, v in raw.items() if k in DEFAULTS})
    for section, given in raw.items():
        if section in DEFAULTS and not isinstance(given, dict):
            raise ScenarioError(f"[{section}] must be a table, got {given!r}")
    traj = out["trajectory"]
    kind = traj.get("kind")
    if kind not in TRAJECTORY_KINDS:
        raise ScenarioError(f"[trajectory] kind = {kind!r} is unknown; choose one of {sorted(TRAJECTORY_KINDS)}")
    _check_keys("trajectory", traj, {"kind"} | set(TRAJECTORY_KINDS[kind]))
    out["trajectory"] = {"kind": kind} | _merge(TRAJECTORY_KINDS[kind], traj)
    for section in ("controller", "gains", "initial", "simulation", "model", "plant"):
        _check_keys(section, out[section], set(DEFAULTS[section]) | OPTIONAL_KEYS.get(section, set()))
    ctrl = out["controller"]
    if ctrl["kind"] != "state":
        raise ScenarioError(f"[controller] kind = {ctrl['kind']!r} is not available; choose 'state'")
    if ctrl["saturation"] not in SATURATIONS:
        raise ScenarioError(f"[controller] saturation = {ctrl['saturation']!r} is unknown; choose one of {SATURATIONS}")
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
    model, nominal = _model("model", resolved["model"], MAMBO_THESIS)
    plant, _ = _model("plant", resolved["plant"], nominal)
    g = resolved["gains"]
    ctrl = resolved["controller"]
    try:
        gains = state_feedback_gains(
            k_rho=g["k_rho"], k_nu=g["k_nu"], k0=g["k0"], kinf_factor=ctrl["kinf_factor"], k=g["k"],
            K_omega=g["K_omega"], K_R=g["K_R"],
        )  # fmt: skip
        path = _path(resolved["trajectory"])
    except ValueError as e:
        raise ScenarioError(f"[gains]/[controller]/[trajectory]: {e}") from None
    reference: Reference = make_reference(path, model, sim.duration)
    batch = None
    if "batch" in resolved:
        b = resolved["batch"]
        size = b["size"]
        if not isinstance(size, int) or size < 1:
            raise ScenarioError(f"[batch] size must be a positive integer, got {size!r}")
        for key in ("position", "velocity", "attitude", "rate"):
            if not (isinstance(b[key], int | float) and b[key] >= 0):
                raise ScenarioError(f"[batch] {key} is a spread and must be >= 0, got {b[key]!r}")
        batch = BatchSpec(size=size, seed=int(b["seed"]), **{k: float(b[k]) for k in ("position", "velocity", "attitude", "rate")})
    return Scenario(
        name=name,
        resolved=resolved,
        controller=StateFeedback(saturation=ctrl["saturation"]),
        params=LoopParams(gains=gains, plant=plant, model=model, reference=reference),
        initial=_initial_state(resolved["initial"]),
        simulation=sim,
        batch=batch,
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


def load(source: str, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """A preset by name or a TOML file by path, with optional 'section.key=value' overrides (TOML values).

    Raises:
        ScenarioError: an unknown preset or file, a TOML syntax error, or any bad key or value.
    """
    if source in PRESETS:
        raw, name = copy.deepcopy(PRESETS[source][1]), source
    else:
        path = FilePath(source)
        if not path.is_file():
            raise ScenarioError(
                f"{source!r} is neither a preset nor a file; presets: {sorted(PRESETS)} (see `jaxquad presets`)"
            )
        try:
            raw = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(f"{source}: {e}") from None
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


def _ball(key, n: int, radius: float, dtype) -> jax.Array:
    """n points uniform in the 3-D ball of the given radius."""
    k1, k2 = jax.random.split(key)
    d = jax.random.normal(k1, (n, 3), dtype)
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    r = radius * jax.random.uniform(k2, (n, 1), dtype) ** (1.0 / 3.0)
    return d * r


def sample_initial_states(nominal: PlantState, spec: BatchSpec) -> PlantState:
    """spec.size initial states around nominal: rho + ball, nu + ball, R exp(S(theta)) with ||theta|| <= attitude,
    omega + ball; reproducible from spec.seed."""
    keys = jax.random.split(jax.random.PRNGKey(spec.seed), 4)
    n, dt = spec.size, nominal.rho.dtype
    theta = _ball(keys[2], n, spec.attitude, dt)
    return PlantState(
        rho=nominal.rho[None] + _ball(keys[0], n, spec.position, dt),
        nu=nominal.nu[None] + _ball(keys[1], n, spec.velocity, dt),
        R=nominal.R[None] @ so3.exp(theta),
        omega=nominal.omega[None] + _ball(keys[3], n, spec.rate, dt),
    )
