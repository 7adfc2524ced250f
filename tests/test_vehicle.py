"""The vehicle description (jaxquad.model.vehicle, [vehicle]): the Mambo's rotors as before to the last bit, a mixer
by hand, the Crazyflie 2.1 preset flown and tuned, the continuous-time rotor limits, and bad [vehicle] values."""

import json

import numpy as np
import pytest

from jaxquad.app.cli import main
from jaxquad.app.report import run_scenario
from jaxquad.app.scenario import load
from jaxquad.model import rotors as mambo_constants
from jaxquad.model.propulsion import propulsion
from jaxquad.model.vehicle import CRAZYFLIE, MAMBO, vehicle


def test_the_mambo_vehicle_is_the_simulink_rotors_to_the_last_bit():
    """MAMBO's mixer, limits and rotor block equal the asbQuadcopter constants as jaxquad built them before [vehicle]
    (written out here): the Mambo presets fly the same numbers."""
    c = mambo_constants
    pos = c.ARM * np.sqrt(2.0) / 2.0 * np.asarray(c.LAYOUT)
    mixer = np.stack([np.ones(4), -pos[:, 1], pos[:, 0], c.TORQUE_TO_THRUST * np.asarray(c.DIRECTIONS)])
    r = MAMBO.rotors()
    np.testing.assert_array_equal(np.asarray(r.mixer), mixer)
    assert float(r.max_thrust) == c.COMMAND_RANGE[1] * c.COMMAND_TO_W2 * c.THRUST_COEFFICIENT
    assert float(r.smoothing) == 0.01 * c.MAX_THRUST
    p = propulsion(MAMBO, 0.02, True)
    assert float(p.min_thrust) == c.COMMAND_RANGE[0] * c.COMMAND_TO_W2 * c.THRUST_COEFFICIENT
    assert float(p.b) == c.THRUST_COEFFICIENT
    np.testing.assert_array_equal(np.asarray(p.positions)[:, :2], pos)
    assert load("thesis-6.1").vehicle == MAMBO and load("mambo-real-6.1").resolved["vehicle"]["name"] == "mambo"


def test_a_plus_layout_mixes_by_hand():
    """'+' layout, arm d, spin s: rotor (d, 0) pitches up by d T, (0, d) rolls left by -d T (torque -y T about x),
    and [f; tau] = M T for T = (1, 2, 3, 4) N is (10, -d (2 - 4), d (1 - 3), kappa (1 - 2 + 3 - 4))."""
    v = vehicle("crazyflie-2.1", layout="+", arm=0.05)
    T = np.array([1.0, 2.0, 3.0, 4.0])
    kappa = CRAZYFLIE.torque_to_thrust
    np.testing.assert_allclose(
        np.asarray(v.rotors().mixer) @ T, [10.0, -0.05 * (2 - 4), 0.05 * (1 - 3), kappa * (1 - 2 + 3 - 4)], rtol=1e-15
    )
    assert v.max_rotor_speed == pytest.approx(2500.0, rel=1e-12)


@pytest.mark.parametrize(
    "given, message",
    [
        ({"name": "phantom"}, r"\[vehicle\] name = 'phantom' is unknown; choose one of \['crazyflie-2.1', 'mambo'\]"),
        ({"arm": -0.1}, r"\[vehicle\] arm = -0.1 must be a positive, finite number"),
        ({"layout": "h"}, r"\[vehicle\] layout = 'h' is unknown; choose one of \('x', '\+'\)"),
        ({"spin": [1, 1, 1, -1]}, r"\[vehicle\] spin = .* must be four of \+1 and -1, two of each"),
        ({"min_rotor_thrust": 0.5}, r"min_rotor_thrust = 0.5 N must lie below max_rotor_thrust"),
        ({"motor_time_constant": -1.0}, r"\[vehicle\] motor_time_constant = -1.0 must be a finite number >= 0"),
        ({"rotors": 4}, r"unknown key\(s\) \['rotors'\] in \[vehicle\]"),
    ],
)
def test_bad_vehicle_values_are_refused_by_name(given, message):
    with pytest.raises(ValueError, match=message):
        load({"vehicle": given})


def test_flapping_needs_the_mambos_blades():
    with pytest.raises(ValueError, match="blade_flapping needs the blade constants .* not the crazyflie-2.1"):
        load({"vehicle": {"name": "crazyflie-2.1"}, "plant": {"blade_flapping": True}})


def test_rotor_limits_saturate_the_continuous_plant_and_the_metrics_count_the_time():
    """A 0.8 m climb from a start rolled 2.5 rad and pitched 0.5 rad, under k0 = 10: the Mambo's torque command asks
    more than 0.3266 N of a rotor, and less than 0 of another, at first. With [plant] rotor_limits the plant gets what
    the rotors give (the error shrinks more slowly); the effort metrics count the same time at a limit, peak, RMS
    thrust and overshoot as the series and states give by hand."""
    base = {
        "trajectory": {"kind": "hover", "position": [0.0, 0.0, -0.8]},
        "gains": {"k0": 10.0},
        "initial": {"euler": [2.5, 0.5, 0.0]},
        "simulation": {"duration": 3.0, "solver": "rk4", "dt": 0.005, "output_dt": 0.01},
    }
    runs = {}
    for limited in (False, True):
        sc = load(base | {"plant": {"rotor_limits": limited}})
        assert (sc.params.plant.propulsion is not None) == limited
        runs[limited] = run_scenario(sc, keep_states=True).rollout
    free, capped = runs[False], runs[True]
    T = np.asarray(free.series.rotor_thrust[0])
    out = np.any((T < 0) | (T > MAMBO.max_rotor_thrust), axis=1).astype(float)
    ts = np.asarray(free.ts[0])
    assert out.sum() > 5 and float(free.metrics.time_at_rotor_limits[0]) == pytest.approx(np.trapezoid(out, ts))
    assert float(free.metrics.peak_rotor_thrust[0]) == pytest.approx(T.max()) and T.max() > MAMBO.max_rotor_thrust
    assert float(capped.metrics.mean_position_error[0]) > float(free.metrics.mean_position_error[0])
    f = np.asarray(free.series.f[0])
    assert float(free.metrics.rms_thrust[0]) == pytest.approx(np.sqrt(np.trapezoid(f**2, ts) / ts[-1]), rel=1e-12)
    rho = np.asarray(free.x.rho[0]) - np.asarray(free.rho_r[0])
    over = max(0.0, np.max(-(rho @ rho[0]))) / (rho[0] @ rho[0])  # the climb's overshoot past the hover point
    assert float(free.metrics.overshoot[0]) == pytest.approx(over, rel=1e-12)


def test_the_crazyflie_preset_flies_and_tunes(tmp_path, capsys):
    """crazyflie-circle flies with its own gains and limits; tune-crazyflie runs (three steps) and reports the
    validation's effort beside the tracking figures."""
    out = tmp_path / "tune.json"
    assert (
        main(
            [
                "tune",
                "tune-crazyflie",
                "--steps",
                "3",
                "--batch",
                "2",
                "--set",
                "tuning.validation_batch=2",
                "--set",
                "simulation.duration=2.0",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    tuned = doc["validation"]["tuned"]
    assert tuned["diverged"] == 0 and 0 < tuned["peak_rotor_thrust"] < CRAZYFLIE.max_rotor_thrust
    assert len(tuned["rms_torque"]) == 3 and doc["scenario"]["vehicle"]["name"] == "crazyflie-2.1"
    assert "rms_thrust" in capsys.readouterr().out


# The end states of two Mambo presets over 0.5 s, recorded from the version before [vehicle] and [estimator] (commit
# 0a281b5, this machine's CPU): the 5 ms loop with the Mambo's sensors, noise, estimator and rotors, and the plant's
# rotor block with flapping and its motor lag under turbulence. On this machine they are equal bit for bit; the test
# allows 1e-13 (relative) for another CPU's XLA code.
RECORDED = {
    "mambo-6.1": (
        ["simulation.duration=0.5", "sampling.rotors=true"],
        [0.016972719101324706, 0.059447223290609676, -0.3666119405136049],
        [0.04200715359478329, 0.06713416743916414, -0.004322566094654967],
    ),
    "mambo-real-6.1": (
        ["simulation.duration=0.5"],
        [0.008284801326162054, 0.042236402481163, -0.335537394401742],
        [0.047168555768902526, 0.06257922999108345, -0.003901670661577558],
    ),
}


@pytest.mark.parametrize("name", sorted(RECORDED))
def test_the_mambo_presets_fly_as_before_the_vehicle_and_estimator_keys(name):
    sets, rho, omega = RECORDED[name]
    r = run_scenario(load(name, sets), keep_states=True).rollout
    np.testing.assert_allclose(np.asarray(r.x.rho)[0, -1], rho, rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(np.asarray(r.x.omega)[0, -1], omega, rtol=1e-13, atol=1e-16)


def test_estimator_keys_default_to_the_mambo_and_are_checked():
    """[estimator] is filled in with estimatorVars.m's values wherever the Mambo's estimator runs, absent elsewhere;
    a value replaces its constant in the built hardware; bad keys and values are refused by name."""
    from jaxquad.model.estimators import MAMBO_VALUES

    assert load("mambo-6.1").resolved["estimator"] == MAMBO_VALUES and "estimator" not in load("thesis-6.1").resolved
    hw = load("mambo-6.1", ["estimator.velocity_process_noise=0.2"]).hardware
    assert float(hw.estimator.velocity_process_noise) == 0.2 and float(hw.estimator.accel_weight) == 0.001
    for sets, message in (
        (["estimator.accel_weight=1.0"], r"\[estimator\] accel_weight = 1.0 must be in \(0, 1\)"),
        (["estimator.velocity_measurement_noise=-5.0"], r"velocity_measurement_noise = -5.0 must be a positive"),
        (["estimator.gain=1.0"], r"unknown key\(s\) \['gain'\] in \[estimator\]"),
    ):
        with pytest.raises(ValueError, match=message):
            load("mambo-6.1", sets)
    with pytest.raises(ValueError, match=r"only the sampled loop with \[sampling\] sensors = 'mambo' runs"):
        load("thesis-6.1", ["estimator.accel_weight=0.01"])
    with pytest.raises(ValueError, match=r"'accel_weight' is a constant of the Mambo's estimator: tuning it needs"):
        load("thesis-6.1", ["tuning.tune=['k_rho', 'accel_weight']"])


def test_the_estimator_map_keeps_its_constants_in_range():
    """theta = 0 gives the constants exactly; a covariance is c0 exp(theta); accel_weight stays in (0, 1] (to an ulp)
    however far theta goes, and the default tune list leaves the estimator alone."""
    from jaxquad.studies.tuning import make_objective

    sc = load("mambo-6.1")
    assert not set(sc.tuning().tuned) & {"accel_weight", "velocity_process_noise"}
    cfg = sc.tuning({"tune": ["k_rho", "accel_weight", "velocity_process_noise"]})
    gm = make_objective(sc, cfg).gain_map
    theta = gm.theta0()
    assert set(theta) == {"k_rho", "accel_weight", "velocity_process_noise"}
    same = gm.estimator_constants(theta)
    assert float(same.accel_weight) == 0.001 and float(same.velocity_process_noise) == 0.09
    for t in (-50.0, 50.0):
        c = gm.estimator_constants(theta | {"accel_weight": t, "velocity_process_noise": 2.0})
        assert 0.0 < float(c.accel_weight) <= 1.0 + 1e-15 and float(c.velocity_process_noise) == pytest.approx(
            0.09 * np.exp(2)
        )
