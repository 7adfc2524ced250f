"""jaxquad identify: the log format and its refusals, and the fit on logs simulated here from plants whose truth the
tests draw (a fixed seed): recovery within its standard errors, the directions a log does not excite, and held-out
prediction against the starting plant's."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxquad.app.identify import identify, parameter_table
from jaxquad.app.scenario import load
from jaxquad.core.errors import JaxquadError
from jaxquad.identification.log import UNITS, check_log, read_log, write_log
from jaxquad.identification.recording import POSE_NOISE, record_flight

PRESET = "mambo-real-excited"
FIT = "mass,inertia,thrust_coefficient,torque_to_thrust,motor_time_constant,rotor_drag,gyro_bias,accel_bias"


def _truth(seed: int) -> dict[str, np.ndarray]:
    """Plant parameters drawn around the preset's: each within +-15 % (the thrust coefficient +-10 %)."""
    rng = np.random.default_rng(seed)
    base = load(PRESET)
    J = np.diag(np.asarray(base.params.plant.J))
    return {
        "mass": 0.063 * rng.uniform(0.85, 1.15),
        "inertia": J * rng.uniform(0.85, 1.15, 3),
        "motor_time_constant": 0.02 * rng.uniform(0.85, 1.15),
        "rotor_drag": np.array([0.0154, 0.0154, 0.0113]) * rng.uniform(0.85, 1.15, 3),
        "thrust_coefficient": base.vehicle.thrust_coefficient * rng.uniform(0.9, 1.1),
        "torque_to_thrust": base.vehicle.torque_to_thrust * rng.uniform(0.85, 1.15),
    }


def _sets(truth: dict, *extra: str) -> list[str]:
    def toml(v):
        v = np.atleast_1d(v)
        return repr(float(v[0])) if v.size == 1 else "[" + ", ".join(repr(float(x)) for x in v) + "]"

    return [*(f"plant.{k}={toml(v)}" for k, v in truth.items()), *extra]  # the commands keep [vehicle]'s b, kappa


def _env() -> dict:
    """XLA's default optimisation for the commands (tests/conftest.py): their flights and fits outweigh their
    compiles."""
    from tests.conftest import TEST_OPTIMIZATION

    return {**os.environ, "XLA_FLAGS": os.environ["XLA_FLAGS"].replace(TEST_OPTIMIZATION, "").strip()}


def _jaxquad(*args) -> None:
    subprocess.run([sys.executable, "-m", "jaxquad", *map(str, args)], check=True, capture_output=True, env=_env())


def _log(folder, name: str, sets: list[str], command: bool = False):
    """A flight log of PRESET with sets: recorded here, as `jaxquad simulate --log` records it (command: by that
    command, in a process of its own, which also flies and reports the scenario first)."""
    path = folder / f"{name}.csv"
    if command:
        _jaxquad("simulate", PRESET, *(a for s in sets for a in ("--set", s)), "--log", path)
    else:
        write_log(path, *record_flight(load(PRESET, sets)))
    return path


def _identify(folder, logs, *extra) -> dict:
    _jaxquad("identify", *logs, "--fit", FIT, "--scenario", PRESET, "--out", folder / "out", *extra)
    return json.loads((folder / "out" / "identification.json").read_text())


@pytest.fixture(scope="module")
def truth():
    return _truth(42)


@pytest.fixture(scope="module")
def recovery_folder(tmp_path_factory, truth):
    """A 30 s excited flight of the drawn plant, fitted from the preset's nominal plant by `jaxquad identify` (its
    outputs in out/), a second flight held out."""
    folder = tmp_path_factory.mktemp("recovery")
    fitted = _log(folder, "flight", _sets(truth))
    held = _log(folder, "held", _sets(truth, "sampling.seed=7", "excitation.seed=7", "simulation.duration=10.0"))
    _identify(folder, [fitted], "--holdout", held)
    return folder


@pytest.fixture(scope="module")
def recovery(recovery_folder):
    """identification.json of recovery_folder's fit."""
    return json.loads((recovery_folder / "out" / "identification.json").read_text())


def _name(scalar: str) -> tuple[str, int]:
    """(parameter, component) of a scalar's name: 'inertia_y' -> ('inertia', 1)."""
    if scalar[-2:] in ("_x", "_y", "_z"):
        return scalar[:-2], "xyz".index(scalar[-1])
    return scalar, 0


def _true(truth: dict, scalar: str, start: float) -> float:
    base, k = _name(scalar)
    return float(np.atleast_1d(truth[base])[k]) if base in truth else start  # the sensors: the preset's


def test_recovery_within_three_standard_errors(recovery, truth):
    rows = {r["name"]: r for r in recovery["parameters"]}
    far = 0
    for name, row in rows.items():
        if row["identified"]:
            true = _true(truth, name, row["start"])
            assert abs(row["value"] - true) <= 3 * row["standard_error"], (row, true)
            if abs(row["start"] - true) > 5 * row["standard_error"]:  # the fit went most of the way from its start
                assert abs(row["value"] - true) < abs(row["start"] - true) / 5, row
                far += 1
    # under rotor-speed commands only ratios to the mass reach the sensors: one open direction, along m, J, b, D
    (open_,) = recovery["open_directions"]
    assert {"mass", "thrust_coefficient", "inertia_x", "inertia_y", "inertia_z"} <= set(open_["entries"])
    names = set()
    for c in open_["fixed_combinations"]:
        top, bottom = c["name"].split(" / ")
        true = _true(truth, top, rows[top]["start"]) / _true(truth, bottom, rows[bottom]["start"])
        start = rows[top]["start"] / rows[bottom]["start"]
        assert abs(np.log(c["value"] / true)) <= 3 * c["relative_se"], (c, true)
        if abs(np.log(start / true)) > 5 * c["relative_se"]:
            assert abs(np.log(c["value"] / true)) < abs(np.log(start / true)) / 5, c
            far += 1
        names.add(c["name"])
    assert "thrust_coefficient / mass" in names and "inertia_z / mass" in names
    assert far >= 5  # of the 9 plant quantities, those whose draw put the start more than 5 errors off
    assert recovery["converged"]


def test_noise_estimates_match_the_simulated_sensors(recovery):
    from jaxquad.model.sensors import mambo_sensors

    s = mambo_sensors(0.005)
    sigma = recovery["noise_sigma"]
    np.testing.assert_allclose(sigma["gyro"], np.asarray(s.gyro_sigma), rtol=0.1)
    np.testing.assert_allclose(sigma["accel"], np.asarray(s.accel_sigma), rtol=0.1)
    np.testing.assert_allclose(sigma["position"], POSE_NOISE[0], rtol=0.1)


def test_the_identified_plant_predicts_a_held_out_flight_better(recovery):
    (held,) = recovery["holdout"]
    for g in recovery["signals"]:
        nominal, fitted = np.asarray(held["nominal_rms"][g]), np.asarray(held["identified_rms"][g])
        # per signal, over its channels (a channel at the noise floor, such as accel_y here, moves by 1e-4 either way)
        assert np.sqrt(np.mean(fitted**2)) < 0.9 * np.sqrt(np.mean(nominal**2)), (g, nominal, fitted)
    # the rates and the specific force carry the plant: there the starting plant's error is several times the noise
    for g in ("gyro", "accel"):
        assert np.max(np.asarray(held["nominal_rms"][g]) / np.asarray(held["identified_rms"][g])) > 2.0


def test_a_hover_without_yaw_leaves_the_drag_and_the_yaw_axis_open(tmp_path, truth):
    """Hovering without yaw torque: no air speed (drag), no yaw motion (J_zz, kappa)."""
    hover = _log(
        tmp_path,
        "hover",
        _sets(truth, "simulation.duration=8.0", "excitation.torque=[2e-4, 2e-4, 0.0]", 'trajectory.kind="hover"'),
        command=True,
    )
    doc = _identify(tmp_path, [hover])
    loose = {n for d in doc["open_directions"] for n in d["entries"]}
    assert {"rotor_drag_x", "rotor_drag_y", "rotor_drag_z"} <= loose
    assert "inertia_z" in loose or "torque_to_thrust" in loose
    rows = {r["name"]: r for r in doc["parameters"]}
    assert rows["motor_time_constant"]["identified"]  # the thrust's multisine still shows the lag


def _columns(n: int = 400, dt: float = 0.005) -> dict:
    t = np.arange(n) * dt
    cols = {"t": t, **{f"motor_{i}": np.full(n, 1900.0) for i in range(1, 5)}}
    cols |= {c: np.zeros(n) for c in ("x", "y", "z", "roll", "pitch", "yaw", "gyro_x", "gyro_y", "gyro_z")}
    cols |= {"accel_x": np.zeros(n), "accel_y": np.zeros(n), "accel_z": np.full(n, -9.81)}
    return cols


def test_a_written_log_reads_back_with_its_units(tmp_path):
    cols = _columns()
    path = write_log(tmp_path / "a.csv", cols["t"], {k: v for k, v in cols.items() if k != "t"})
    header = path.read_text().splitlines()[0].split(",")
    assert header[0] == "t [s]" and f"gyro_x [{UNITS['gyro_x']}]" in header
    log = read_log(path)
    assert log.groups == ("motors", "position", "attitude", "gyro", "accel")
    assert log.dt == pytest.approx(0.005) and log.skipped == 0 and log.segments == ((0, 400),)


def test_nan_rows_are_skipped_counted_and_split_the_log():
    cols = _columns()
    cols["gyro_x"][[100, 101, 250]] = np.nan
    log = check_log(cols)
    assert log.skipped == 3 and log.segments == ((0, 100), (100, 248), (248, 397))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c: c["t"].__setitem__(5, c["t"][4]), "time repeats at t = 0.02"),
        (lambda c: c["t"].__setitem__(5, 0.0), "time goes back"),
        (lambda c: c["t"].__setitem__(slice(200, None), c["t"][200:] + 0.001), "sample time varies"),
        (lambda c: c.__setitem__("t", c["t"] * 1000.0), "milliseconds"),
        (lambda c: c.pop("motor_3"), "motor_3 missing"),
        (lambda c: [c.pop(f"motor_{i}") for i in range(1, 5)], "no commands"),
        (lambda c: c.__setitem__("thrust", c["t"]), "unknown column 'thrust'"),
        (lambda c: c.__setitem__("roll", np.full(400, 12.0)), "look like degrees"),
        (lambda c: c.__setitem__("gyro_z", np.full(400, 90.0)), "look like deg/s"),
        (lambda c: c.__setitem__("accel_z", np.full(400, -1.0)), "units of g"),
        (lambda c: [c.__setitem__(k, np.full(400, np.nan)) for k in ("x",)], "fewer than two rows"),
    ],
)
def test_a_bad_log_is_refused_with_the_fix(change, message):
    cols = _columns()
    change(cols)
    with pytest.raises(JaxquadError, match=message):
        check_log(cols)


def test_a_bad_file_is_refused(tmp_path):
    cols = _columns(50)
    good = write_log(tmp_path / "g.csv", cols["t"], {k: v for k, v in cols.items() if k != "t"})
    text = good.read_text()
    (tmp_path / "deg.csv").write_text(text.replace("gyro_x [rad/s]", "gyro_x [deg/s]"))
    with pytest.raises(JaxquadError, match=r"gyro_x is in \[deg/s\]; jaxquad reads it in \[rad/s\]"):
        read_log(tmp_path / "deg.csv")
    (tmp_path / "word.csv").write_text(text.replace("\n0,", "\nzero,", 1))
    with pytest.raises(JaxquadError, match="row 2, column t: 'zero' is not a number"):
        read_log(tmp_path / "word.csv")
    with pytest.raises(JaxquadError, match="no such file"):
        read_log(tmp_path / "none.csv")
    short = read_log(good)  # 50 rows at 5 ms: 0.25 s, less than a 0.5 s window
    with pytest.raises(JaxquadError, match="a window needs 101 rows"):
        identify([short], ["mass"], load(PRESET))


def test_an_open_direction_forms_ratios_of_positive_parameters_only():
    """A direction along log m, log b and a bias' linear coordinate: b / m is fixed, and the bias enters no ratio."""
    from jaxquad.identification.fisher import uncertainty

    J = 100.0 * np.array([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0]])  # (1, 1, 1) / sqrt 3 moves nothing
    u = np.array([np.log(0.063), np.log(4.7e-8), 3.37])
    unc = uncertainty(J.T @ J, ["mass", "thrust_coefficient", "accel_bias_z"], u, np.array([True, True, False]))
    (open_,) = unc.open_directions
    assert set(open_["entries"]) == {"mass", "thrust_coefficient", "accel_bias_z"}
    (ratio,) = open_["fixed_combinations"]
    assert ratio["name"] == "thrust_coefficient / mass"
    assert ratio["value"] == pytest.approx(4.7e-8 / 0.063, rel=1e-12)
    # log b - log m = -(J's first row) . u / 100: a measurement of unit noise, scaled; its error is 1 / 100
    assert ratio["relative_se"] == pytest.approx(0.01, rel=1e-9)
    assert np.all(np.isnan(unc.standard_error))


IDENTIFIED = {
    "mass": 0.07,
    "inertia": [6.0e-5, 7.5e-5, 1.1e-4],
    "motor_time_constant": 0.03,
    "rotor_drag": [0.02, 0.02, 0.015],
    "blade_flapping": False,
    "rotor_limits": True,
    "thrust_coefficient": 4.5e-8,
    "torque_to_thrust": 0.0026,
}
PRIOR_NAMES = ["mass", "inertia_x", "inertia_z", "thrust_coefficient", "motor_time_constant", "gyro_bias_x"]


def _identified(folder, covariance=None):
    """An identify output folder: identified.toml of IDENTIFIED and, given a covariance, identification.json."""
    folder.mkdir(parents=True, exist_ok=True)
    text = "[plant]\n" + "".join(
        f"{k} = {str(v).lower() if isinstance(v, bool) else v}\n" for k, v in IDENTIFIED.items()
    )
    (folder / "identified.toml").write_text(text)
    if covariance is not None:
        doc = {"covariance": {"names": PRIOR_NAMES, "matrix": np.asarray(covariance).tolist()}}
        (folder / "identification.json").write_text(json.dumps(doc))
    return folder / "identified.toml"


def test_plant_from_tunes_on_the_identified_plant_drawn_by_its_covariance(tmp_path):
    """[tuning] plant_from: identified.toml's [plant] replaces the scenario's, a path in a file is read from the
    file's folder, and the members' log-parameters have the fit's covariance times plant_sigmas^2 (the sensors'
    entries left out); their sample covariance is checked entry by entry against its own sampling error."""
    from jaxquad.studies.tuning.batches import draw_batch

    A = np.random.default_rng(5).normal(size=(6, 6))
    C = 0.03**2 * (A @ A.T / 6 + 0.2 * np.eye(6))
    _identified(tmp_path / "ident", C)
    (tmp_path / "runs").mkdir()
    scenario_file = tmp_path / "runs" / "s.toml"
    scenario_file.write_text(
        'extends = "tune-sf"\n[simulation]\ndt = 0.005\n[tuning]\nplant_from = "../ident/identified.toml"\n'
        "plant_sigmas = 2.0\n"
    )
    sc = load(str(scenario_file))
    plant = sc.params.plant
    assert float(plant.m) == 0.07 and float(plant.propulsion.b) == 4.5e-8
    assert float(plant.propulsion.b_command) == sc.vehicle.thrust_coefficient  # the commands keep the vehicle's
    assert sc.plant_prior.names == tuple(PRIOR_NAMES[:-1])
    cfg = sc.tuning()
    assert cfg.method == "cmaes"  # a randomised plant
    N = 4000
    drawn = draw_batch(sc, cfg, N, seed=3).plant
    logs = np.stack(
        [
            np.log(np.asarray(drawn.m) / 0.07),
            np.log(np.asarray(drawn.J[:, 0, 0]) / 6.0e-5),
            np.log(np.asarray(drawn.J[:, 2, 2]) / 1.1e-4),
            np.log(np.asarray(drawn.propulsion.b) / 4.5e-8),
            np.log(np.asarray(drawn.propulsion.time_constant) / 0.03),
        ],
        axis=1,
    )
    np.testing.assert_allclose(np.asarray(drawn.J[:, 1, 1]), 7.5e-5, rtol=1e-14)  # not fitted: not drawn
    want = 4.0 * C[:5, :5]
    err = np.sqrt((np.outer(np.diag(want), np.diag(want)) + want**2) / N)
    assert np.all(np.abs(np.cov(logs.T) - want) <= 5 * err)
    assert np.all(np.abs(logs.mean(axis=0)) <= 5 * np.sqrt(np.diag(want) / N))
    # plant_sigmas = 0: the identified plant for every member, and no covariance needed
    alone = load(str(scenario_file), ["tuning.plant_sigmas=0.0"])
    assert alone.plant_prior is None and draw_batch(alone, alone.tuning(), 4, seed=3).plant is None


@pytest.mark.parametrize(
    "sets, message",
    [
        (["tuning.plant_from='nowhere/identified.toml'"], "is not a file"),
        (["tuning.plant_from='{bare}'"], "identification.json is missing"),
        (["tuning.plant_from='{full}'", "tuning.mass=0.2"], "set mass to 0"),
    ],
)
def test_plant_from_refusals_name_the_value_and_the_fix(tmp_path, sets, message):
    bare = _identified(tmp_path / "bare")
    full = _identified(tmp_path / "full", 1e-4 * np.eye(6))
    sets = [s.format(bare=bare, full=full) for s in sets]
    with pytest.raises(JaxquadError, match=message):
        load("tune-sf", ["simulation.dt=0.005", *sets]).tuning()


def test_identify_writes_a_plant_that_plant_from_reads(recovery_folder):
    doc = json.loads((recovery_folder / "out" / "identification.json").read_text())
    rows = {r["name"]: r for r in doc["parameters"]}
    path = recovery_folder / "out" / "identified.toml"
    sc = load("tune-sf", ["simulation.dt=0.005", f"tuning.plant_from='{path}'"])
    p = sc.params.plant
    assert float(p.m) == pytest.approx(rows["mass"]["value"], rel=1e-14)
    assert float(p.propulsion.b) == pytest.approx(rows["thrust_coefficient"]["value"], rel=1e-14)
    assert float(p.propulsion.time_constant) == pytest.approx(rows["motor_time_constant"]["value"], rel=1e-14)
    # the prior's spread is the fit's: the mass moves along the open direction only through the fixed directions
    se = dict(zip(sc.plant_prior.names, sc.plant_prior.standard_errors, strict=True))
    assert se["motor_time_constant"] == pytest.approx(rows["motor_time_constant"]["relative_se"], rel=1e-9)


def test_a_command_delay_is_fitted(recovery_folder, truth):
    """The recovery flight's first 5 s with its motor columns moved two rows earlier: the rotors act on each logged
    command two samples (10 ms) late. A fit of command_delay finds it within 3 standard errors and to a fifth of a
    sample, with the motor lag still within 3 of its truth."""
    log = read_log(recovery_folder / "flight.csv")
    n = 1000
    cols = {k: v[:n] for k, v in log.columns.items()}
    for i in range(1, 5):
        cols[f"motor_{i}"] = log.columns[f"motor_{i}"][2 : n + 2]
    late = check_log({"t": log.t[:n], **cols}, name="late")
    ident = identify([late], [*FIT.split(","), "command_delay"], load(PRESET))
    rows = {r["name"]: r for r in parameter_table(ident)}
    d = rows["command_delay"]
    assert abs(d["value"] - 0.01) <= 3 * d["standard_error"] and d["standard_error"] < 1e-3, d
    lag = rows["motor_time_constant"]
    assert abs(lag["value"] - truth["motor_time_constant"]) <= 3 * lag["standard_error"], lag


def test_a_mat_file_reads_as_its_columns(tmp_path):
    import scipy.io

    cols = _columns()
    scipy.io.savemat(tmp_path / "a.mat", {**cols, "notes": "flown indoors"})  # other variables are ignored
    log = read_log(tmp_path / "a.mat")
    assert log.groups == ("motors", "position", "attitude", "gyro", "accel") and log.name == "a"
    np.testing.assert_array_equal(log.columns["accel_z"], cols["accel_z"])


@pytest.mark.parametrize(
    "variables, message",
    [
        ({"time": np.arange(10.0), "rpm": np.ones(10)}, r"none of its variables \['rpm', 'time'\]"),
        (None, "not a MAT-file"),
        ("matrix", "must be a numeric vector"),
        ("short", "differ in length"),
    ],
)
def test_bad_mat_files_are_refused_naming_what_was_found(tmp_path, variables, message):
    import scipy.io

    path = tmp_path / "b.mat"
    cols = _columns()
    if variables is None:
        path.write_text("t,motor_1\n0,1\n")
    elif variables == "matrix":
        scipy.io.savemat(path, {**cols, "gyro_x": np.ones((400, 2))})
    elif variables == "short":
        scipy.io.savemat(path, {**cols, "gyro_x": np.zeros(399)})
    else:
        scipy.io.savemat(path, variables)
    with pytest.raises(JaxquadError, match=message):
        read_log(path)


def test_tune_plant_from_reads_the_identified_plant(tmp_path, capsys):
    """`tune --plant-from` is [tuning] plant_from: a path that is no file is refused before any work, naming it."""
    from jaxquad.app.cli import main

    assert main(["tune", "tune-sf", "--plant-from", str(tmp_path / "none" / "identified.toml")]) == 2
    err = capsys.readouterr().err
    assert "[tuning] plant_from" in err and "none/identified.toml" in err and "is not a file" in err
