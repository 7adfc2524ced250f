"""The [tuning] section of a scenario: which gains, the objective's weights, the method, its budget and the batches."""

from __future__ import annotations

import dataclasses
import math

from jaxquad.studies.problem import Section
from jaxquad.studies.tuning.gain_map import expand, tunable

METHODS = ("adam", "cmaes", "bo", "random")
"""'adam': gradient descent through the rollouts (loop.py); 'cmaes', 'bo', 'random': gradient-free search (search.py)."""

OBJECTIVES = ("surrogate", "true")
"""What a method minimises: the smooth settling surrogate, or the true 2 % settling time (gradient-free methods only)."""

SCHEDULES = ("constant", "cosine")
"""'constant': the learning rate throughout; 'cosine': cosine decay from it to a tenth of it over the run."""

TUNING_DEFAULTS = {
    "tune": None,
    "freeze": [],
    "method": "adam",
    "objective": "surrogate",
    "budget_rollouts": None,
    "budget_seconds": None,
    "population": 16,
    "box": 2.0,
    "sigma": 0.5,
    "steps": 60,
    "batch": 32,
    "validation_batch": 64,
    "seed": 0,
    "validation_seed": 1,
    "resample": False,
    "learning_rate": 0.05,
    "schedule": "cosine",
    "clip_norm": 1.0,
    "settling_weight": 0.01,
    "settling_width": 0.25,
    "divergence_penalty": 10.0,
    "checkpoint_every": 10,
    "validate_every": 10,
    "position": 0.5,
    "velocity": 0.2,
    "attitude": 0.3,
    "rate": 0.5,
    "estimator_attitude": 0.0,
    "estimator_rate": 0.0,
    "mass": 0.0,
    "inertia": 0.0,
    "noise": 0.0,
    "drag": 0.0,
    "wind": 0.0,
    "motor_time_constant": 0.0,
    "turbulence": 0.0,
    "formation_weight": 0.0,
}
"""Every [tuning] key with its default (tune = None: every tunable gain, gain_map.tunable)."""
PLANT_SPREADS = ("mass", "inertia", "noise", "drag", "wind", "motor_time_constant", "turbulence")
"""The [tuning] keys of domain randomisation: each member's plant (and sensor noise) drawn around the scenario's."""


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """A checked [tuning] section (TUNING_DEFAULTS documents the keys; the fields say what each does)."""

    tuned: tuple[str, ...]
    """The tuned names (tune, minus freeze), in TUNABLE order."""
    method: str
    """METHODS."""
    objective: str
    """OBJECTIVES: J's settling term is w times the surrogate, or w times the true settling time."""
    budget_rollouts: int | None
    """Stop before the iteration that would fly more training rollouts than this (None: steps decide)."""
    budget_seconds: float | None
    """Stop after the iteration that reaches this much training wall time [s], validation and compiling excluded
    (None: steps decide). A run it stops depends on the machine's speed, so it is not reproducible."""
    population: int
    """Candidates per iteration of cmaes and random (one batched rollout of population x batch members); the initial
    random design of bo."""
    box: float
    """The gradient-free search space: every theta entry in [-box, box], each gain within exp(+-box) of its start."""
    sigma: float
    """CMA-ES' initial step size, in theta."""
    steps: int
    """Iterations: adam steps, cmaes generations, random rounds, bo suggestions after the initial design."""
    batch: int
    """Training initial conditions per step."""
    validation_batch: int
    """Validation initial conditions (drawn with validation_seed, never trained on)."""
    seed: int
    """Seed of the training batch."""
    validation_seed: int
    """Seed of the validation batch; must differ from seed."""
    resample: bool
    """Draw a fresh training batch every step (seed and step number fix it) instead of one for the whole run (adam
    only: the gradient-free methods rank candidates on one batch)."""
    learning_rate: float
    """Adam's step size on theta (a relative change of each gain: gain_map)."""
    schedule: str
    """SCHEDULES."""
    clip_norm: float
    """Gradients are clipped to this global norm before adam (optax.clip_by_global_norm)."""
    settling_weight: float
    """w [m/s] in J = mean position error + w (settling surrogate)."""
    settling_width: float
    """Smoothing of the settling surrogate, in ln(e / band) (objective.settling_surrogate)."""
    divergence_penalty: float
    """J of a diverged member [m] (no gradient flows from it)."""
    checkpoint_every: int
    """Steps between checkpoints (and one at the end and on interruption)."""
    validate_every: int
    """Steps between validation evaluations (and at the start and the end)."""
    position: float
    """Initial position offsets: a ball of this radius around [initial] rho [m]."""
    velocity: float
    """Initial velocity offsets, a ball [m/s]."""
    attitude: float
    """Initial attitudes R exp(S(theta)) with ||theta|| up to this [rad]."""
    rate: float
    """Initial rate offsets, a ball [rad/s]."""
    estimator_attitude: float
    """Output feedback: R_hat(0) exp(S(theta)) with ||theta|| up to this [rad], beside the mismatch the position,
    velocity and attitude offsets already make."""
    estimator_rate: float
    """Output feedback: omega_hat(0) offsets, a ball [rad/s]."""
    mass: float
    """Domain randomisation: each member's plant mass m (1 + u), u uniform in [-mass, mass] (controller keeps m)."""
    inertia: float
    """Domain randomisation: each diagonal entry of the plant's J times (1 + u), u uniform in [-inertia, inertia]."""
    noise: float
    """Domain randomisation of the sampled-data loop with Mambo sensors: each member's accelerometer and gyro noise
    sigmas times (1 + u), u uniform in [-noise, noise] (the estimator keeps its nominal calibration)."""
    drag: float
    """Domain randomisation: each member's [plant] rotor_drag and body_drag times (1 + u), u uniform in [-drag, drag]."""
    wind: float
    """Domain randomisation: each member's wind is [wind] velocity plus a horizontal wind uniform in a disc of this
    radius [m/s]."""
    motor_time_constant: float
    """Domain randomisation: each member's [plant] motor_time_constant times (1 + u), u uniform in [-it, it]."""
    turbulence: float
    """Domain randomisation: each member's [wind] intensity times (1 + u), u uniform in [-it, it] (each member
    flies its own gusts in any case)."""
    formation_weight: float
    """A formation's J: the mean over its drones of theirs plus formation_weight times its time-averaged formation
    error (jaxquad.sim.metrics.FormationMetrics) [-]."""


def tuning_config(section: dict, controller: dict, formation: bool = False) -> TuningConfig:
    """A checked TuningConfig from a [tuning] table (missing keys take TUNING_DEFAULTS) under a resolved [controller],
    of a formation or one drone.

    Raises:
        ValueError: an unknown key, an unknown gain name, nothing left to tune, a non-positive learning rate, batch,
            step count or interval, a negative spread or weight, equal training and validation seeds.
    """
    unknown = sorted(set(section) - set(TUNING_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in [tuning]; allowed: {sorted(TUNING_DEFAULTS)}")
    v = {**TUNING_DEFAULTS, **section}
    for key in ("tune", "freeze"):
        if v[key] is not None and not (isinstance(v[key], list | tuple) and all(isinstance(n, str) for n in v[key])):
            raise ValueError(f"[tuning] {key} must be a list of gain names, got {v[key]!r}")
    tune = expand(tunable(controller, formation) if v["tune"] is None else v["tune"], controller, formation)
    freeze = expand(v["freeze"], controller, formation)
    tuned = tuple(n for n in tune if n not in freeze)
    if not tuned:
        raise ValueError(
            f"nothing left to tune: tune = {list(tune)} minus freeze = {list(freeze)} is empty; "
            f"tunable for controller kind {controller['kind']!r}: {list(tunable(controller, formation))}"
        )
    for key in ("steps", "batch", "validation_batch", "checkpoint_every", "validate_every"):
        if not (isinstance(v[key], int) and not isinstance(v[key], bool) and v[key] >= 1):
            raise ValueError(f"[tuning] {key} must be a positive integer, got {v[key]!r}")
    for key in ("seed", "validation_seed"):
        if not (isinstance(v[key], int) and not isinstance(v[key], bool) and v[key] >= 0):
            raise ValueError(f"[tuning] {key} must be a non-negative integer, got {v[key]!r}")
    if v["seed"] == v["validation_seed"]:
        raise ValueError(f"[tuning] seed and validation_seed are both {v['seed']}: validation needs its own draws")
    for key in ("learning_rate", "clip_norm", "settling_width", "box", "sigma"):
        if isinstance(v[key], bool) or not (isinstance(v[key], int | float) and 0 < v[key] < math.inf):
            raise ValueError(f"[tuning] {key} must be positive and finite, got {v[key]!r}")
    if v["formation_weight"] and not formation:
        raise ValueError(f"[tuning] formation_weight = {v['formation_weight']!r} weighs a formation's error: it needs "
                         "a [formation] section")  # fmt: skip
    if formation and any(v[k] for k in PLANT_SPREADS):
        spread = next(k for k in PLANT_SPREADS if v[k])
        raise ValueError(f"[tuning] {spread} = {v[spread]!r}: a formation's drones keep their own plants; domain "
                         "randomisation of formations is not supported, set it to 0")  # fmt: skip
    for key in ("settling_weight", "formation_weight", "divergence_penalty", "position", "velocity", "attitude", "rate",
                "estimator_attitude", "estimator_rate", *PLANT_SPREADS):  # fmt: skip
        if isinstance(v[key], bool) or not (isinstance(v[key], int | float) and 0 <= v[key] < math.inf):
            raise ValueError(f"[tuning] {key} must be >= 0 and finite, got {v[key]!r}")
    for key in ("mass", "inertia", "noise", "drag", "motor_time_constant", "turbulence"):
        if not v[key] < 1:
            raise ValueError(f"[tuning] {key} is a relative spread and must be < 1 (a positive factor), got {v[key]!r}")
    if controller["kind"] == "state" and (v["estimator_attitude"] or v["estimator_rate"]):
        raise ValueError("[tuning] estimator_attitude and estimator_rate apply to output feedback only")
    if v["method"] not in METHODS:
        raise ValueError(f"[tuning] method = {v['method']!r} is unknown; choose one of {METHODS} (--method)")
    if v["objective"] not in OBJECTIVES:
        raise ValueError(f"[tuning] objective = {v['objective']!r} is unknown; choose one of {OBJECTIVES}")
    if v["method"] == "adam" and v["objective"] == "true":
        raise ValueError("[tuning] objective = 'true' has no gradient (the settling time is piecewise constant in the "
                         "gains); adam needs 'surrogate', or choose method cmaes, bo or random")  # fmt: skip
    if v["method"] != "adam" and v["resample"] is True:
        raise ValueError(f"[tuning] resample = true applies to adam; method {v['method']!r} ranks its candidates on "
                         "one training batch: set resample = false")  # fmt: skip
    if v["budget_rollouts"] is not None and not (isinstance(v["budget_rollouts"], int)
                                                 and not isinstance(v["budget_rollouts"], bool)
                                                 and v["budget_rollouts"] >= 1):  # fmt: skip
        raise ValueError(f"[tuning] budget_rollouts must be a positive integer (rollouts), got {v['budget_rollouts']!r}")
    if v["budget_seconds"] is not None and (isinstance(v["budget_seconds"], bool) or not (
            isinstance(v["budget_seconds"], int | float) and 0 < v["budget_seconds"] < math.inf)):  # fmt: skip
        raise ValueError(f"[tuning] budget_seconds must be positive and finite (seconds), got {v['budget_seconds']!r}")
    if not (isinstance(v["population"], int) and not isinstance(v["population"], bool) and v["population"] >= 2):
        raise ValueError(f"[tuning] population must be an integer >= 2 (a search compares candidates), "
                         f"got {v['population']!r}")  # fmt: skip
    if not v["box"] <= 20:
        raise ValueError(f"[tuning] box = {v['box']!r} lets a gain grow by exp({v['box']}); keep box <= 20")
    if v["schedule"] not in SCHEDULES:
        raise ValueError(f"[tuning] schedule = {v['schedule']!r} is unknown; choose one of {SCHEDULES}")
    if not isinstance(v["resample"], bool):
        raise ValueError(f"[tuning] resample must be true or false, got {v['resample']!r}")
    fields = {f.name for f in dataclasses.fields(TuningConfig)} - {"tuned"}
    floats = {k for k in fields if isinstance(TUNING_DEFAULTS[k], float)} | {"budget_seconds"}
    return TuningConfig(tuned=tuned, **{k: (float(v[k]) if k in floats and v[k] is not None else v[k]) for k in fields})


SECTION = Section(defaults=TUNING_DEFAULTS,
                  check=lambda given, resolved: tuning_config(given, resolved["controller"], "formation" in resolved))
"""[tuning] as the configuration sees it (jaxquad.app.schema)."""
