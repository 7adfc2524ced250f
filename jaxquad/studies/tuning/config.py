"""The [tuning] section of a scenario: which gains, the objective's weights, the method, its budget and the batches.
TuningConfig declares every key (jaxquad.core.keys): its default, type, unit, meaning and check."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from jaxquad.core.errors import JaxquadError
from jaxquad.core.keys import (
    Key,
    boolean,
    check,
    choice,
    declared,
    defaults,
    derived,
    every,
    is_integer,
    is_number,
    key,
    non_negative,
    non_negative_integer,
    positive,
    positive_integer,
    relative_spread,
    rule,
)
from jaxquad.studies.problem import Section
from jaxquad.studies.tuning.gain_map import expand, tunable

METHODS = ("adam", "cmaes", "bo", "random", "lm", "lbfgs", "hybrid", "sep-cmaes", "cmaes-grad")
"""'adam': gradient descent through the rollouts (adam.py); 'cmaes', 'sep-cmaes', 'bo', 'random': gradient-free
search (search.py); 'lm': Levenberg-Marquardt on the objective's residuals (lm.py); 'lbfgs': L-BFGS with a line search
(lbfgs.py); 'hybrid': CMA-ES, then lm from its best candidates (hybrid.py); 'cmaes-grad': CMA-ES with a gradient
step injected into each generation (injection.py)."""
GRADIENT_METHODS = ("adam", "lm", "lbfgs", "hybrid", "cmaes-grad")
"""The methods that follow the objective's derivatives through the rollouts."""

OBJECTIVES = ("surrogate", "true")
"""What a method minimises: the smooth settling surrogate, or the true 2 % settling time (gradient-free methods
only)."""

RISKS = ("mean", "cvar", "worst")
"""How a batch's member objectives J_i are summed up into what a method minimises and the run selects by: their mean,
their CVaR at risk_alpha (the mean of the worst risk_alpha share of the members, risk_measure), or their largest."""

SELECTIONS = ("best", "last")
"""Which gains a run returns: the best validated set, or the last iterate."""

SCHEDULES = ("constant", "cosine")
"""'constant': the learning rate throughout; 'cosine': cosine decay from it to a tenth of it over the run."""

PLANT_SPREADS = ("mass", "inertia", "noise", "drag", "wind", "motor_time_constant", "turbulence")
"""The [tuning] keys of domain randomisation: each member's plant (and sensor noise) drawn around the scenario's."""

_names = rule(
    lambda v: v is None or isinstance(v, list | tuple) and all(isinstance(n, str) for n in v),
    "{key} must be a list of gain names, got {value!r}",
)


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """A checked [tuning] section: each field declares its key (tuned: the keys tune and freeze)."""

    tuned: tuple[str, ...] = derived(
        tune=Key(
            default=None,
            type="list of strings",
            check=_names,
            doc='Gains to tune (default: every tunable gain of the kind; the groups "L" and "k" expand), and '
            "[estimator] keys where the loop runs the Mambo's estimator (only when named).",
        ),
        freeze=Key(default=[], type="list of strings", check=_names, doc="Gains left as they are."),
    )
    """The tuned names (tune, minus freeze), in TUNABLE order."""
    method: str = key(
        None,
        type="string",
        check=rule(
            lambda v: v is None or v in METHODS,
            "{key} = {value!r} is unknown; choose one of " + str(METHODS) + " (--method)",
        ),
        doc='Default: by the problem (default_method): "cmaes" on randomised plants, "hybrid" for one drone under '
        'output feedback (with risk = "mean"), "adam" elsewhere. '
        '"adam" (gradient descent through the rollouts) | "lm" (Levenberg-Marquardt on the residuals) | "lbfgs" '
        '(L-BFGS, line search) | "hybrid" (cmaes, then lm from its best candidates) | "cmaes" | "sep-cmaes" (CMA-ES '
        'with a diagonal covariance, for hundreds of gains) | "cmaes-grad" (cmaes with a gradient step injected into '
        'each generation) | "bo" (Bayesian optimisation) | "random".',
    )
    objective: str = key(
        "surrogate",
        type="string",
        check=choice(OBJECTIVES),
        doc='"surrogate" (w times the smooth settling surrogate) | "true" (w times the true 2 % '
        "settling time; gradient-free methods only).",
    )
    budget_rollouts: int | None = key(
        None,
        type="integer",
        check=rule(
            lambda v: v is None or is_integer(v) and v >= 1,
            "{key} must be a positive integer (rollouts), got {value!r}",
        ),
        doc="Stop before the iteration that would fly more training rollouts than this (default: none, steps decide).",
    )
    budget_seconds: float | None = key(
        None,
        unit="s",
        check=rule(
            lambda v: v is None or is_number(v) and 0 < v < math.inf,
            "{key} must be positive and finite (seconds), got {value!r}",
        ),
        doc="Stop after the iteration that reaches this much training time, validation and compiling excluded "
        "(default: none); it depends on the machine's speed, so a run it stops is not reproducible.",
    )
    population: int = key(
        16,
        type="integer",
        check=rule(
            lambda v: is_integer(v) and v >= 2,
            "{key} must be an integer >= 2 (a search compares candidates), got {value!r}",
        ),
        doc="cmaes, random: candidates per step, flown as one batch; bo: its initial design.",
    )
    box: float = key(
        2.0,
        check=every(
            positive, rule(lambda v: v <= 20, "{key} = {value!r} lets a gain grow by exp({value}); keep box <= 20")
        ),
        doc="Gradient-free search space: theta = ln(gain / starting gain) in [-box, box], box <= 20.",
    )
    sigma: float = key(0.5, check=positive, doc="CMA-ES' initial step size in theta.")
    search_share: float = key(
        0.3,
        check=rule(
            lambda v: is_number(v) and 0 < v < 1,
            "{key} = {value!r} must be in (0, 1): the share of the budget hybrid searches with CMA-ES before lm",
        ),
        doc="hybrid: the share of the budget (of steps, budget_rollouts or budget_seconds, whichever is furthest "
        "along) searched by CMA-ES before lm polishes its best candidates.",
    )
    polish: int = key(
        2,
        type="integer",
        check=positive_integer,
        doc="hybrid: CMA-ES' best candidates that lm polishes, side by side in one program (at most population).",
    )
    steps: int = key(
        60,
        type="integer",
        check=positive_integer,
        doc="Iterations: adam steps, cmaes generations, random rounds, bo suggestions.",
    )
    batch: int = key(32, type="integer", check=positive_integer, doc="Training initial conditions per step.")
    validation_batch: int = key(
        64,
        type="integer",
        check=positive_integer,
        doc="Validation initial conditions (drawn with validation_seed), never trained on.",
    )
    seed: int = key(
        0, type="integer", check=non_negative_integer, doc="Seed of the training batch and of a gradient-free search."
    )
    validation_seed: int = key(
        1, type="integer", check=non_negative_integer, doc="Seed of the validation batch; must differ from seed."
    )
    resample: bool = key(
        False,
        type="boolean",
        check=boolean,
        doc="A fresh training batch every step (fixed by seed and step); adam and lm only (the other methods "
        "compare their points on one batch).",
    )
    learning_rate: float = key(0.05, check=positive, doc="Adam's step on theta = ln(gain / starting gain).")
    schedule: str = key(
        "cosine", type="string", check=choice(SCHEDULES), doc='"cosine" (decay to a tenth) | "constant".'
    )
    gain_schedule: dict | None = key(
        None,
        type="table",
        check=rule(lambda v: v is None or isinstance(v, dict), "{key} must be a table, got {value!r}"),
        doc='{gains = ["k_rho", "k_nu", "k0"], knots = K, over = "phase" | "time"}: each named gain times exp of a '
        "cubic spline through K knots (theta), periodic over the path's period or natural over the horizon "
        "(jaxquad.control.schedule); state feedback, one drone.",
    )
    clip_norm: float = key(1.0, check=positive, doc="optax.clip_by_global_norm before adam.")
    settling_weight: float = key(0.01, unit="m/s", check=non_negative, doc="w in J = mean ||rho - rho_r|| + w S.")
    settling_width: float = key(0.25, check=positive, doc="Smoothing of the settling surrogate S, in ln(e / band).")
    divergence_penalty: float = key(
        10.0, unit="m", check=non_negative, doc="J of a diverged member (no gradient flows from it)."
    )
    checkpoint_every: int = key(
        10,
        type="integer",
        check=positive_integer,
        doc="Steps between checkpoints (and one at the end and on interruption).",
    )
    validate_every: int = key(
        10,
        type="integer",
        check=positive_integer,
        doc="Steps between validation evaluations (and at the start and the end).",
    )
    select: str = key(
        "best",
        type="string",
        check=choice(SELECTIONS),
        doc='"best": the validated gain set whose validation figure (by risk) is least, never worse than the '
        "start's (the JSON's best_step says which) | \"last\": the last iterate.",
    )
    max_error: float | str | None = key(
        None,
        type='number or "start"',
        unit="m",
        check=rule(
            lambda v: v is None or v == "start" or is_number(v) and 0 < v < math.inf,
            '{key} = {value!r} must be a positive number of metres or "start" (the start\'s largest validation '
            "error), or absent for no bound",
        ),
        doc='select = "best": keep only validated sets whose largest validation position error is at most this '
        '(or "start": the start\'s), so that no member strays further than it did (default: no bound).',
    )
    risk: str = key(
        "mean",
        type="string",
        check=choice(RISKS),
        doc='What a method minimises and the run selects by, of the members\' J: "mean" | "cvar" (the mean '
        'of the worst risk_alpha share) | "worst" (the largest).',
    )
    risk_alpha: float = key(
        0.1,
        check=rule(
            lambda v: is_number(v) and 0 < v <= 1,
            "{key} = {value!r} must be in (0, 1]: the share of the worst members whose mean CVaR is (1 is the mean)",
        ),
        doc="The share of the members, the worst first, whose mean J is the CVaR (reported beside the mean "
        "whatever risk is).",
    )
    patience: int | None = key(
        None,
        type="integer",
        check=rule(
            lambda v: v is None or is_integer(v) and v >= 1,
            "{key} = {value!r} must be an integer >= 1 (validations without improvement before the run "
            "stops), or absent for no early stop",
        ),
        doc="Stop once this many validations in a row have not improved on the best (default: none).",
    )
    position: float = key(0.5, unit="m", check=non_negative, doc="Initial conditions around [initial]: position ball.")
    velocity: float = key(0.2, unit="m/s", check=non_negative, doc="Velocity ball.")
    attitude: float = key(0.3, unit="rad", check=non_negative, doc="R exp(S(theta)), ||theta|| up to it.")
    rate: float = key(0.5, unit="rad/s", check=non_negative, doc="Rate ball.")
    estimator_attitude: float = key(
        0.0,
        unit="rad",
        check=non_negative,
        doc="Output feedback: R_hat(0) exp(S(theta)) beyond the mismatch the offsets already make.",
    )
    estimator_rate: float = key(0.0, unit="rad/s", check=non_negative, doc="Output feedback: omega_hat(0) ball.")
    mass: float = key(
        0.0,
        check=relative_spread,
        doc="Domain randomisation of the plant: m (1 + u), u in [-mass, mass]; the controller keeps its model.",
    )
    inertia: float = key(0.0, check=relative_spread, doc="Each J_ii (1 + u), u in [-inertia, inertia].")
    noise: float = key(
        0.0,
        check=relative_spread,
        doc='[sampling] sensors = "mambo": accelerometer and gyro noise sigmas (1 + u) per member, u in '
        "[-noise, noise] (the estimator keeps its calibration).",
    )
    drag: float = key(
        0.0,
        check=relative_spread,
        doc="Each member's [plant] rotor_drag and body_drag times (1 + u), u in [-drag, drag]; needs a drag.",
    )
    wind: float = key(
        0.0,
        unit="m/s",
        check=non_negative,
        doc="Each member's wind: [wind] velocity plus a horizontal wind uniform in a disc of this "
        "radius; needs a drag.",
    )
    motor_time_constant: float = key(
        0.0,
        check=relative_spread,
        doc="Each member's [plant] motor_time_constant times (1 + u), u in [-it, it]; needs a motor lag.",
    )
    turbulence: float = key(
        0.0,
        check=relative_spread,
        doc="Each member's [wind] intensity times (1 + u), u in [-it, it]; needs [wind] kind = "
        '"turbulence" (each member flies its own gusts in any case).',
    )
    plant_from: str | None = key(
        None,
        type="string",
        check=rule(
            lambda v: v is None or isinstance(v, str) and v.endswith(".toml"),
            "{key} = {value!r} must name the identified.toml of `jaxquad identify --out DIR`",
        ),
        doc="An identified plant (DIR/identified.toml of `jaxquad identify`; in a file, relative to its folder): its "
        "[plant] keys replace the scenario's, and each member's plant is drawn from the fit's covariance "
        "(identification.json beside it) instead of the relative spreads (docs/identification.md).",
    )
    plant_sigmas: float = key(
        1.0,
        check=non_negative,
        doc="With plant_from: the draws' spread in the fit's standard errors (0: every member the identified plant).",
    )
    formation_weight: float = key(
        0.0,
        check=non_negative,
        doc="A formation's J: the mean of its drones' J plus formation_weight times its "
        "time-averaged formation error; needs [formation].",
    )
    per_drone: bool = key(
        False,
        type="boolean",
        check=boolean,
        doc="A formation: tune each drone's gains apart (the tuned names times N parameters, the coupling gains "
        "shared) instead of one factor on every drone's; needs [formation].",
    )


TUNING_KEYS = declared(TuningConfig)
"""Every [tuning] key, as TuningConfig declares it."""
TUNING_DEFAULTS = defaults(TUNING_KEYS)
"""Every [tuning] key with its default (tune = None: every tunable gain, gain_map.tunable)."""


def default_method(controller: dict, formation: bool, section: dict) -> str:
    """[tuning] method where a section names none (docs/tuning.md, "Which tuner"), by where each won at equal
    wall time: "cmaes" on randomised plants (lm over-fits the training plants); "hybrid" for one drone under output
    feedback with risk = "mean" (lm alone ends in the basin its start leads to, on tune-of and in the 5 ms loop alike,
    where hybrid's search finds a better one first); "adam" elsewhere (state feedback on its own plant, where every
    method reached the same objective and adam's steps are the cheapest; formations; the other risks); adam too with
    resample, which only adam and lm take."""
    if section["resample"]:
        return "adam"
    if any(section[k] for k in PLANT_SPREADS) or section["plant_from"] and section["plant_sigmas"]:
        return "cmaes"
    lm_applies = not formation and section["risk"] == "mean"
    return "hybrid" if controller["kind"] == "output" and lm_applies else "adam"


def tuning_config(section: dict, controller: dict, formation: bool = False, estimator: bool = False) -> TuningConfig:
    """A checked TuningConfig from a [tuning] table (missing keys take TUNING_DEFAULTS) under a resolved [controller],
    of a formation or one drone, whose loop runs the Mambo's estimator or not: each key's own check, then those across
    keys.

    Raises:
        JaxquadError: an unknown key, a value its key refuses (TuningConfig), an unknown gain name, nothing left to
            tune, equal training and validation seeds, or keys that do not go together (the message names them).
    """
    unknown = sorted(set(section) - set(TUNING_DEFAULTS))
    if unknown:
        raise JaxquadError(f"unknown key(s) {unknown} in [tuning]; allowed: {sorted(TUNING_DEFAULTS)}")
    v = {**TUNING_DEFAULTS, **section}
    check(TUNING_KEYS, "[tuning]", v)
    if v["method"] is None:
        v["method"] = default_method(controller, formation, v)
    tune = expand(tunable(controller, formation) if v["tune"] is None else v["tune"], controller, formation, estimator)
    freeze = expand(v["freeze"], controller, formation, estimator)
    tuned = tuple(n for n in tune if n not in freeze)
    if not tuned:
        raise JaxquadError(
            f"nothing left to tune: tune = {list(tune)} minus freeze = {list(freeze)} is empty; "
            f"tunable for controller kind {controller['kind']!r}: {list(tunable(controller, formation))}"
        )
    if v["gain_schedule"] is not None:
        _check_gain_schedule(v["gain_schedule"], tuned, controller, formation)
    if v["seed"] == v["validation_seed"]:
        raise JaxquadError(f"[tuning] seed and validation_seed are both {v['seed']}: validation needs its own draws")
    if v["formation_weight"] and not formation:
        raise JaxquadError(
            f"[tuning] formation_weight = {v['formation_weight']!r} weighs a formation's error: it needs "
            "a [formation] section"
        )
    if v["per_drone"] and not formation:
        raise JaxquadError(
            "[tuning] per_drone = true tunes each drone of a formation apart: it needs a [formation] section "
            "(one drone has one gain set already)"
        )
    if formation and any(v[k] for k in PLANT_SPREADS):
        spread = next(k for k in PLANT_SPREADS if v[k])
        raise JaxquadError(
            f"[tuning] {spread} = {v[spread]!r}: a formation's drones keep their own plants; domain "
            "randomisation of formations is not supported, set it to 0"
        )
    if v["plant_from"] is not None:
        if formation:
            raise JaxquadError(
                f"[tuning] plant_from = {v['plant_from']!r}: a formation's drones keep their own plants; identify "
                "and tune one drone"
            )
        fixed = [k for k in ("mass", "inertia", "drag", "motor_time_constant") if v[k]]
        if fixed:
            raise JaxquadError(
                f"[tuning] plant_from spreads the identified plant by its standard errors: set {', '.join(fixed)} "
                "to 0 (plant_sigmas scales the spread)"
            )
    if controller["kind"] == "state" and (v["estimator_attitude"] or v["estimator_rate"]):
        raise JaxquadError("[tuning] estimator_attitude and estimator_rate apply to output feedback only")
    if v["method"] in GRADIENT_METHODS and v["objective"] == "true":
        raise JaxquadError(
            "[tuning] objective = 'true' has no gradient (the settling time is piecewise constant in the "
            f"gains); {v['method']} needs 'surrogate', or choose method cmaes, sep-cmaes, bo or random"
        )
    if v["method"] not in ("adam", "lm") and v["resample"]:
        raise JaxquadError(
            f"[tuning] resample = true applies to adam and lm; method {v['method']!r} compares its points on "
            "one training batch: set resample = false"
        )
    if v["method"] in ("lm", "hybrid") and (v["risk"] != "mean" or formation):
        why = f"risk = {v['risk']!r} is no sum of squares" if v["risk"] != "mean" else "a formation's J is not"
        raise JaxquadError(
            f"[tuning] method = {v['method']!r} needs the objective as a sum of squares of residuals, and {why} "
            "(lm has the residual form of one drone's mean J): choose risk = 'mean', or method lbfgs, adam or cmaes"
        )
    if v["max_error"] is not None and v["select"] != "best":
        raise JaxquadError(
            f"[tuning] max_error = {v['max_error']!r} bounds the validated sets select = 'best' chooses from; "
            f"select = {v['select']!r} returns the last iterate: set select = 'best' or leave max_error out"
        )
    if v["method"] == "hybrid" and v["polish"] > v["population"]:
        raise JaxquadError(
            f"[tuning] polish = {v['polish']} is more than population = {v['population']}: hybrid polishes "
            "candidates of CMA-ES' generations; set polish <= population"
        )
    fields = [f.name for f in dataclasses.fields(TuningConfig) if f.name != "tuned"]
    values: dict[str, Any] = {
        k: float(v[k]) if TUNING_KEYS[k].type == "number" and v[k] is not None else v[k] for k in fields
    }
    return TuningConfig(tuned=tuned, **values)


SCHEDULABLE = ("k_rho", "k_nu", "k0", "k_int")
"""The gains a [tuning] gain_schedule may schedule: the translational law's scalars (4.11)-(4.13)."""


def _check_gain_schedule(spec: dict, tuned: tuple[str, ...], controller: dict, formation: bool) -> None:
    """[tuning] gain_schedule: known keys, gains among the tuned SCHEDULABLE, knots an integer >= 1, over a choice.

    Raises:
        JaxquadError: the first key that is wrong (the message names it and the fix).
    """
    unknown = sorted(set(spec) - {"gains", "knots", "over"})
    if unknown:
        raise JaxquadError(f"[tuning] gain_schedule: unknown key(s) {unknown}; allowed: gains, knots, over")
    if controller["kind"] != "state" or formation:
        raise JaxquadError("[tuning] gain_schedule schedules one drone's state-feedback gains: drop it here")
    gains, knots, over = spec.get("gains"), spec.get("knots"), spec.get("over", "phase")
    if not (isinstance(gains, list) and gains and all(isinstance(g, str) for g in gains)):
        raise JaxquadError(f"[tuning] gain_schedule gains = {gains!r} must be a list of gain names, e.g. ['k_rho']")
    for g in gains:
        if g not in SCHEDULABLE:
            raise JaxquadError(f"[tuning] gain_schedule: {g!r} cannot be scheduled; choose among {SCHEDULABLE}")
        if g not in tuned:
            raise JaxquadError(f"[tuning] gain_schedule: {g!r} is not tuned: add it to [tuning] tune")
    if not (isinstance(knots, int) and not isinstance(knots, bool) and knots >= 1):
        raise JaxquadError(f"[tuning] gain_schedule knots = {knots!r} must be an integer >= 1 (1: a constant)")
    if over not in ("phase", "time"):
        raise JaxquadError(f"[tuning] gain_schedule over = {over!r} is unknown; choose one of ('phase', 'time')")


SECTION = Section(
    defaults=TUNING_DEFAULTS,
    keys=TUNING_KEYS,
    check=lambda given, resolved: tuning_config(
        given, resolved["controller"], "formation" in resolved, "estimator" in resolved
    ),
)
"""[tuning] as the configuration sees it (jaxquad.app.schema)."""
