"""Every scenario key is declared once (jaxquad.core.keys): the field that holds it carries its default, type, unit,
meaning and check, and the defaults, the checks and docs/scenarios.md all come from that declaration."""

import dataclasses
import math

import pytest

from jaxquad.app import keys, schema
from jaxquad.app.schema import ScenarioError, resolve
from jaxquad.core.keys import Key
from jaxquad.model.initial_conditions import BatchSpec
from jaxquad.sim.settings import Sampling, Simulation
from jaxquad.studies.convergence.study import CONVERGENCE_DEFAULTS, CONVERGENCE_KEYS, ConvergenceSpec, convergence_spec
from jaxquad.studies.sweep import SWEEP_DEFAULTS, SWEEP_KEYS, TABLES, sweep_spec
from jaxquad.studies.tuning.config import TUNING_DEFAULTS, TUNING_KEYS, TuningConfig, tuning_config

TYPES = ("number", "integer", "boolean", "string", "list of strings", 'number or "start"', "table")
STATE = {"kind": "state", "integral": "none"}
OUTPUT = {"kind": "output", "integral": "none"}
FIELDS = [f for f in dataclasses.fields(TuningConfig) if f.name != "tuned"]


def test_every_tuning_field_declares_its_key():
    tuned = next(f for f in dataclasses.fields(TuningConfig) if f.name == "tuned")
    declared = {**tuned.metadata["keys"], **{f.name: f.metadata["key"] for f in FIELDS}}
    assert list(declared) == list(TUNING_KEYS) == ["tune", "freeze", *(f.name for f in FIELDS)]
    for name, k in declared.items():
        assert isinstance(k, Key), name
        assert k.doc.strip().endswith("."), name
        assert k.type in TYPES, name
        assert isinstance(k.unit, str), name
        assert callable(k.check), name


def test_tuning_defaults_are_the_fields_defaults():
    fields = {f.name: f.default for f in FIELDS}
    assert TUNING_DEFAULTS == {"tune": None, "freeze": [], **fields}
    assert list(TUNING_DEFAULTS) == ["tune", "freeze", *fields]
    cfg = tuning_config({}, STATE)  # the defaults pass their own checks and become the settings
    assert {name: getattr(cfg, name) for name in fields} == fields | {"method": "adam"}  # method: default_method
    assert all(type(getattr(cfg, f.name)) is type(f.default) for f in FIELDS if f.name != "method")


@pytest.mark.parametrize(
    "controller, section, formation, estimator, method",
    [
        (STATE, {}, False, False, "adam"),
        (OUTPUT, {}, False, False, "hybrid"),
        (OUTPUT, {}, False, True, "hybrid"),
        (STATE, {"mass": 0.1}, False, False, "cmaes"),
        (OUTPUT, {"wind": 1.0, "risk": "cvar"}, False, False, "cmaes"),
        (OUTPUT, {"risk": "worst"}, False, False, "adam"),
        (OUTPUT, {"resample": True}, False, False, "adam"),
        (OUTPUT, {}, True, False, "adam"),
        (OUTPUT, {"method": "cmaes"}, False, False, "cmaes"),
    ],
)
def test_the_default_method_is_cmaes_on_random_plants_hybrid_under_output_feedback_and_adam_elsewhere(
    controller, section, formation, estimator, method
):
    """estimator: the loop runs the Mambo's estimator (the 5 ms loop)."""
    assert tuning_config(section, controller, formation, estimator).method == method


def test_each_tuning_preset_gets_the_method_its_kind_of_problem_calls_for():
    from jaxquad import load

    assert {p: load(p).tuning().method for p in ("tune-sf", "tune-of", "tune-of-5ms", "tune-sf-robust")} == {
        "tune-sf": "adam",
        "tune-of": "hybrid",
        "tune-of-5ms": "hybrid",
        "tune-sf-robust": "cmaes",
    }


WRONG = "neither"
"""A value that no [tuning] key takes: every key's own check refuses it."""


@pytest.mark.parametrize("name", list(TUNING_KEYS))
def test_every_tuning_key_checks_its_value(name):
    with pytest.raises(ValueError, match=rf"^\[tuning\] {name}\b.*'neither'"):
        tuning_config({name: WRONG}, OUTPUT)


@pytest.mark.parametrize(
    "name,value,message",
    [
        ("tune", "k_rho", "[tuning] tune must be a list of gain names, got 'k_rho'"),
        ("freeze", [1], "[tuning] freeze must be a list of gain names, got [1]"),
        (
            "method",
            "sgd",
            "[tuning] method = 'sgd' is unknown; choose one of ('adam', 'cmaes', 'bo', 'random', 'lm', 'lbfgs', "
            "'hybrid', 'sep-cmaes', 'cmaes-grad') (--method)",
        ),
        ("objective", "x", "[tuning] objective = 'x' is unknown; choose one of ('surrogate', 'true')"),
        ("budget_rollouts", 0, "[tuning] budget_rollouts must be a positive integer (rollouts), got 0"),
        ("budget_seconds", math.inf, "[tuning] budget_seconds must be positive and finite (seconds), got inf"),
        ("population", 1, "[tuning] population must be an integer >= 2 (a search compares candidates), got 1"),
        ("box", 25.0, "[tuning] box = 25.0 lets a gain grow by exp(25.0); keep box <= 20"),
        ("box", 0.0, "[tuning] box must be positive and finite, got 0.0"),
        ("sigma", -1.0, "[tuning] sigma must be positive and finite, got -1.0"),
        ("steps", 0, "[tuning] steps must be a positive integer, got 0"),
        ("batch", 2.0, "[tuning] batch must be a positive integer, got 2.0"),
        ("validation_batch", True, "[tuning] validation_batch must be a positive integer, got True"),
        ("seed", -1, "[tuning] seed must be a non-negative integer, got -1"),
        ("validation_seed", 1.5, "[tuning] validation_seed must be a non-negative integer, got 1.5"),
        ("resample", 1, "[tuning] resample must be true or false, got 1"),
        ("learning_rate", math.nan, "[tuning] learning_rate must be positive and finite, got nan"),
        ("schedule", "linear", "[tuning] schedule = 'linear' is unknown; choose one of ('constant', 'cosine')"),
        ("clip_norm", 0, "[tuning] clip_norm must be positive and finite, got 0"),
        ("settling_weight", -0.1, "[tuning] settling_weight must be >= 0 and finite, got -0.1"),
        ("settling_width", 0.0, "[tuning] settling_width must be positive and finite, got 0.0"),
        ("divergence_penalty", math.inf, "[tuning] divergence_penalty must be >= 0 and finite, got inf"),
        ("checkpoint_every", 0, "[tuning] checkpoint_every must be a positive integer, got 0"),
        ("validate_every", -2, "[tuning] validate_every must be a positive integer, got -2"),
        ("position", math.nan, "[tuning] position must be >= 0 and finite, got nan"),
        ("velocity", -1.0, "[tuning] velocity must be >= 0 and finite, got -1.0"),
        ("attitude", -1.0, "[tuning] attitude must be >= 0 and finite, got -1.0"),
        ("rate", -1.0, "[tuning] rate must be >= 0 and finite, got -1.0"),
        ("estimator_attitude", -1.0, "[tuning] estimator_attitude must be >= 0 and finite, got -1.0"),
        ("estimator_rate", -1.0, "[tuning] estimator_rate must be >= 0 and finite, got -1.0"),
        ("mass", 1.0, "[tuning] mass is a relative spread and must be < 1 (a positive factor), got 1.0"),
        ("inertia", -0.1, "[tuning] inertia must be >= 0 and finite, got -0.1"),
        ("noise", 1.5, "[tuning] noise is a relative spread and must be < 1 (a positive factor), got 1.5"),
        ("drag", 1, "[tuning] drag is a relative spread and must be < 1 (a positive factor), got 1"),
        ("wind", -1.0, "[tuning] wind must be >= 0 and finite, got -1.0"),
        (
            "motor_time_constant",
            2.0,
            "[tuning] motor_time_constant is a relative spread and must be < 1 (a positive factor), got 2.0",
        ),
        ("turbulence", math.inf, "[tuning] turbulence must be >= 0 and finite, got inf"),
        ("formation_weight", -1.0, "[tuning] formation_weight must be >= 0 and finite, got -1.0"),
    ],
)
def test_a_bad_tuning_value_is_refused_in_todays_words(name, value, message):
    with pytest.raises(ValueError) as e:
        tuning_config({name: value}, OUTPUT)
    assert str(e.value) == message


def test_the_checks_across_tuning_keys_follow_each_keys_own():
    for section, controller, formation, match in [
        ({"seed": 3, "validation_seed": 3}, STATE, False, "seed and validation_seed are both 3"),
        ({"formation_weight": 0.5}, STATE, False, "formation_weight = 0.5 weighs a formation's error"),
        ({"mass": 0.1}, STATE, True, "mass = 0.1: a formation's drones keep their own plants"),
        ({"estimator_rate": 0.1}, STATE, False, "estimator_attitude and estimator_rate apply to output feedback only"),
        ({"objective": "true"}, STATE, False, "objective = 'true' has no gradient"),
        ({"method": "random", "resample": True}, STATE, False, "resample = true applies to adam"),
        ({"freeze": ["k_rho", "k_nu", "k0", "k", "K_omega", "K_R"]}, STATE, False, "nothing left to tune"),
    ]:
        with pytest.raises(ValueError, match=match):
            tuning_config(section, controller, formation)


def test_the_schema_takes_the_defaults_of_the_settings_it_builds():
    sim, sampling, batch = Simulation(), Sampling(), BatchSpec(size=1)
    assert schema.DEFAULTS["simulation"] == {
        k: getattr(sim, k) for k in ("duration", "rtol", "atol", "dt", "output_dt")
    }
    assert set(schema.DEFAULTS["simulation"]) | schema.OPTIONAL_KEYS["simulation"] == set(dataclasses.asdict(sim))
    assert schema.KIND_DEFAULTS["state"]["simulation"] == {"solver": sim.solver}
    assert schema.schema()["simulation"]["max_steps"] == {"": sim.max_steps}
    assert schema.SAMPLING_KEYS == {**dataclasses.asdict(sampling), "seed": 0}
    assert schema.BATCH_KEYS == {**dataclasses.asdict(batch), "size": None}


def test_the_docs_of_a_declared_section_are_its_declaration():
    assert {"simulation", "sampling", "batch", "wind", "tuning", "sweep", "convergence"} <= set(schema.DECLARED)
    assert schema.DECLARED["tuning"] == TUNING_KEYS
    text = keys.markdown()
    for section, declared in schema.DECLARED.items():
        for name, k in declared.items():
            assert keys.KEY_DOCS[section][name] == (k.type, k.unit, k.doc)
            assert f"| {k.unit} | {k.doc.replace('|', chr(92) + '|')} |" in text, (section, name)


@pytest.mark.parametrize(
    "wind,match",
    [
        ({"kind": "gale"}, r"^\[wind\] kind = 'gale' is unknown; choose one of \('none', 'constant', 'turbulence'\)$"),
        ({"kind": "constant", "velocity": [1.0, 0.0]}, r"^\[wind\] velocity must have shape \(3,\), got \(2,\)"),
        (
            {"kind": "constant", "velocity": [1.0, 0.0, math.inf]},
            r"^\[wind\] velocity must be finite, got \[1.0, 0.0, inf\]$",
        ),
        ({"velocity": [1.0, 0.0, 0.0]}, r"^\[wind\] velocity = \[1.0, 0.0, 0.0\] is given, but \[wind\] kind = 'none'"),
        ({"kind": "turbulence", "intensity": -1.0}, r"^\[wind\] intensity = -1.0 must be a number >= 0 \[m/s\]$"),
        ({"kind": "turbulence", "intensity": math.nan}, r"^\[wind\] intensity = nan must be a number >= 0 \[m/s\]$"),
        ({"kind": "turbulence", "length_scale": 0.0}, r"^\[wind\] length_scale = 0.0 must be a number > 0 \[m\]$"),
        ({"kind": "turbulence", "seed": True}, r"^\[wind\] seed = True must be an integer >= 0$"),
        ({"kind": "constant", "seed": 1}, r"^\[wind\] seed = 1 is given, but \[wind\] kind = 'constant'"),
    ],
)
def test_wind_values_are_checked_where_the_scenario_is_resolved(wind, match):
    with pytest.raises(ScenarioError, match=match):
        resolve({"wind": wind})


def test_turbulence_keys_are_filled_in_with_their_declared_defaults():
    assert resolve({"wind": {"kind": "turbulence"}})["wind"] == {
        "kind": "turbulence",
        "velocity": [0.0, 0.0, 0.0],
        "intensity": 0.5,
        "length_scale": 5.0,
        "seed": 0,
    }
    assert resolve({})["wind"] == {"kind": "none", "velocity": [0.0, 0.0, 0.0]}


def test_batch_spec_runs_its_fields_checks():
    for kwargs, message in [
        ({"size": 0}, "batch size must be a positive integer, got 0"),
        ({"size": 2, "seed": 1.5}, "batch seed must be an integer, got 1.5"),
        ({"size": 2, "rate": -0.1}, "batch rate is a spread and must be >= 0 and finite, got -0.1"),
    ]:
        with pytest.raises(ValueError) as e:
            BatchSpec(**kwargs)
        assert str(e.value) == message
    assert BatchSpec(size=2, position=1).position == 1.0 and type(BatchSpec(size=2, position=1).position) is float


CONVERGENCE_FIELDS = dataclasses.fields(ConvergenceSpec)


def test_every_convergence_field_declares_its_key_and_default():
    assert list(CONVERGENCE_KEYS) == [f.name for f in CONVERGENCE_FIELDS]
    assert CONVERGENCE_DEFAULTS == {f.name: f.default for f in CONVERGENCE_FIELDS}
    assert schema.DECLARED["convergence"] == CONVERGENCE_KEYS
    for name, k in CONVERGENCE_KEYS.items():
        assert k.doc.strip().endswith(".") and k.type in TYPES and callable(k.check), name
    spec = convergence_spec({})  # the defaults pass their own checks and become the settings
    assert all(type(getattr(spec, f.name)) is type(f.default) for f in CONVERGENCE_FIELDS)
    assert type(convergence_spec({"position": 2}).position) is float


@pytest.mark.parametrize(
    "section,message",
    [
        (
            {"samples": 27},
            "[convergence] samples must be an integer above 27 (the 27 starts at and near the undesired "
            "equilibria come first), got 27",
        ),
        ({"seed": True}, "[convergence] seed must be an integer, got True"),
        ({"position": math.inf}, "[convergence] position is a radius and must be >= 0 and finite, got inf"),
        ({"rate": -1}, "[convergence] rate is a radius and must be >= 0 and finite, got -1"),
        ({"stratified": 1.5}, "[convergence] stratified is a fraction of the samples, from 0 to 1, got 1.5"),
        ({"perturbation": 0.0}, "[convergence] perturbation must be a positive, finite number, got 0.0"),
        ({"perturbation": 0.6}, "[convergence] perturbation must be at most 0.5, got 0.6"),
        ({"tolerance": math.nan}, "[convergence] tolerance must be a positive, finite number, got nan"),
        ({"window": 2}, "[convergence] window must be at most 1.0, got 2"),
        ({"chunk": 1.0}, "[convergence] chunk must be a positive integer, got 1.0"),
        ({"chunk": 0, "window": 5, "samples": 3}, "[convergence] samples must be an integer above 27"),
        ({"sample": 3}, "unknown key(s) ['sample'] in [convergence]; allowed: "),
    ],
)
def test_a_bad_convergence_value_is_refused_in_todays_words(section, message):
    with pytest.raises(ValueError) as e:
        convergence_spec(section)
    assert str(e.value).startswith(message) and "\n" not in str(e.value)


def test_every_sweep_key_and_sub_table_is_declared():
    assert list(SWEEP_KEYS) == ["kind", "chunk", "points", "seed", "gains", "trajectory", "initial"]
    assert SWEEP_DEFAULTS == {"kind": "grid", "chunk": 4096, "points": 64, "seed": 0, **{t: {} for t in TABLES}}
    assert schema.DECLARED["sweep"] == {n: SWEEP_KEYS[n] for n in ("kind", "chunk", "points", "seed")}
    for table in TABLES:  # a sub-table's doc describes its section
        assert keys.SECTIONS[f"sweep.{table}"] == SWEEP_KEYS[table].doc
    assert f"## [sweep.gains]\n\n{SWEEP_KEYS['gains'].doc}\n" in keys.markdown()


@pytest.mark.parametrize(
    "section,message",
    [
        ({"kind": "latin"}, "[sweep] kind = 'latin' is unknown; choose one of ('grid', 'random')"),
        ({"chunk": 0}, "[sweep] chunk must be a positive integer, got 0"),
        ({"points": True}, "[sweep] points must be a positive integer, got True"),
        ({"seed": 1.5}, "[sweep] seed must be a non-negative integer, got 1.5"),
        ({"seed": -1}, "[sweep] seed must be a non-negative integer, got -1"),
        ({"gains": [1.0]}, "[sweep.gains] must be a table of names and values, got [1.0]"),
        ({"trajectory": 2, "initial": 3}, "[sweep.trajectory] must be a table of names and values, got 2"),
        ({"chunk": 0, "points": 0, "gains": 1}, "[sweep] chunk must be a positive integer, got 0"),
        (
            {"gains": {}},
            "[sweep.gains] is empty (and so are [sweep.trajectory] and [sweep.initial]): give at least one name "
            "and its values, e.g. k_rho = [1.0, 1.8]",
        ),
    ],
)
def test_a_bad_sweep_value_is_refused_in_one_line(section, message):
    with pytest.raises(ValueError) as e:
        sweep_spec({"gains": {"k_rho": [1.0]}, **section}, STATE)
    assert str(e.value) == message
