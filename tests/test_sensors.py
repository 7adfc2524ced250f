"""The Mambo's sensors, estimator and rotors against the parameter table, scipy and closed-form values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from jaxquad.core.linalg import small_inverse
from jaxquad.core.so3 import exp, from_euler, to_euler
from jaxquad.model.dynamics import E3, PlantState
from jaxquad.model.estimators import (
    ACCEL_FIR,
    ALTITUDE_BUTTER,
    GYRO_CHEBY2,
    MAMBO_VALUES,
    accel_tilt,
    complementary_filter,
    euler_rates,
    make_filter,
    mambo_kalman_filters,
)
from jaxquad.model.params import mambo
from jaxquad.model.rotors import MAX_THRUST, TORQUE_TO_THRUST, apply_rotors, make_rotors
from jaxquad.model.sensors import mambo_sensors, read_sensors, sensor_model, specific_force
from jaxquad.model.vehicle import MAMBO, vehicle

PLANT = mambo()
T0 = jnp.zeros(())
"""The time of a reading (it matters only in a turbulent wind)."""
TS = 0.005


def state(rho=(0.3, -0.2, -1.2), nu=(0.4, -0.3, 0.2), R=None, omega=(0.5, -0.7, 0.2)):
    R = exp(jnp.array([0.1, -0.2, 0.3])) if R is None else R
    return PlantState(rho=jnp.array(rho), nu=jnp.array(nu), R=jnp.asarray(R), omega=jnp.array(omega))


def noiseless(Ts=TS):
    return sensor_model(Ts, noise_scale=0.0)


def test_filter_coefficients_are_matlab_designs():
    """designfilt lowpassfir order 5 cutoff 0.1 (Hamming window), cheby2(5, 40, 0.8), butter(3, 0.01)."""
    np.testing.assert_allclose(ACCEL_FIR[0], scipy.signal.firwin(6, 0.1), rtol=1e-14)
    for (b, a), design in (
        (GYRO_CHEBY2, scipy.signal.cheby2(5, 40, 0.8)),
        (ALTITUDE_BUTTER, scipy.signal.butter(3, 0.01)),
    ):
        np.testing.assert_allclose(b, design[0], rtol=1e-12)
        np.testing.assert_allclose(a, design[1], rtol=1e-12)


@pytest.mark.parametrize("ba", [ACCEL_FIR, GYRO_CHEBY2, ALTITUDE_BUTTER], ids=["fir", "cheby2", "butter"])
def test_filter_matches_lfilter_from_steady_state(ba):
    filt = make_filter(ba)
    x = np.random.default_rng(0).normal(size=(200, 2)) + np.array([3.0, -1.0])
    z0 = filt.steady_state(jnp.asarray(x[0]))
    _, ys = jax.lax.scan(lambda z, xi: filt.step(z, xi)[::-1], z0, jnp.asarray(x))
    zi = scipy.signal.lfilter_zi(*ba)
    expected = np.stack([scipy.signal.lfilter(*ba, x[:, j], zi=zi * x[0, j])[0] for j in range(2)], -1)
    np.testing.assert_allclose(np.asarray(ys), expected, rtol=1e-10, atol=1e-10)


def test_specific_force_is_thrust_over_mass():
    """A drag-free multirotor's accelerometer reads only its thrust: A_b - g = -(f/m) e3 (3.20)."""
    a = specific_force(PLANT, state(), jnp.asarray(0.7), jnp.array([1e-4, -2e-4, 3e-5]))
    np.testing.assert_allclose(np.asarray(a), -0.7 / 0.063 * np.asarray(E3), atol=1e-13)


def test_imu_scale_bias_and_saturation_match_the_table():
    s = noiseless()
    np.testing.assert_allclose(np.asarray(s.accel_scale), [1.00596, 1.00383, 0.99454])
    np.testing.assert_allclose(np.asarray(s.accel_bias), [0.09, -0.06, -9.473 + 9.81], atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.gyro_scale), [0.99861, 1.00644, 0.99997])
    np.testing.assert_allclose(np.asarray(s.gyro_bias), [-0.0095, -0.0075, 0.0015])
    x = state()
    r = read_sensors(s, PLANT, T0, x, jnp.asarray(0.5), jnp.zeros(3), jax.random.key(0))
    np.testing.assert_allclose(
        np.asarray(r.accel), np.asarray(s.accel_scale) * [0, 0, -0.5 / 0.063] + np.asarray(s.accel_bias)
    )
    np.testing.assert_allclose(np.asarray(r.gyro), np.asarray(s.gyro_scale * x.omega + s.gyro_bias))
    fast = read_sensors(
        s, PLANT, T0, state(omega=(20.0, -15.0, 0.1)), jnp.asarray(4.0), jnp.zeros(3), jax.random.key(0)
    )
    assert fast.gyro[0] == 10.0 and fast.gyro[1] == -10.0  # gyroLimits +-10 rad/s
    assert fast.accel[2] == -50.0  # accLimits +-50 m/s^2: 4 N / 0.063 kg = 63 m/s^2


def test_optical_flow_sonar_and_pressure():
    s = noiseless()
    x = state()
    r = read_sensors(s, PLANT, T0, x, jnp.asarray(0.6), jnp.zeros(3), jax.random.key(0))
    h = 1.2
    np.testing.assert_allclose(np.asarray(r.flow), [0.4 + 0.8 * (-0.7) * h, -0.3 - 0.8 * 0.5 * h, 0.2])
    assert float(r.sonar) == pytest.approx(1.2)
    assert float(r.pressure) == pytest.approx(9.81 * 1.225 * -1.2 + 101270.95)
    low = read_sensors(s, PLANT, T0, state(rho=(0.0, 0.0, -0.1)), jnp.asarray(0.6), jnp.zeros(3), jax.random.key(0))
    assert float(low.sonar) == 0.44  # altSensorMin


def test_noise_sigma_per_sample_and_statistics():
    """sigma = sqrt(P / Ts); 20000 samples have that standard deviation and the noise-free mean."""
    s = mambo_sensors(TS)
    np.testing.assert_allclose(np.asarray(s.accel_sigma), [0.209, 0.193, 0.273], rtol=5e-3)
    np.testing.assert_allclose(np.asarray(s.gyro_sigma), [1.46e-3, 1.61e-3, 1.54e-3], rtol=5e-3)
    x = state()
    keys = jax.random.split(jax.random.key(1), 20000)
    r = jax.vmap(lambda k: read_sensors(s, PLANT, T0, x, jnp.asarray(0.6), jnp.zeros(3), k))(keys)
    clean = read_sensors(noiseless(), PLANT, T0, x, jnp.asarray(0.6), jnp.zeros(3), keys[0])
    n = keys.shape[0]
    for got, mean, sigma in ((r.accel, clean.accel, s.accel_sigma), (r.gyro, clean.gyro, s.gyro_sigma)):
        got, sigma = np.asarray(got), np.asarray(sigma)
        assert np.all(np.abs(got.mean(0) - np.asarray(mean)) < 4 * sigma / np.sqrt(n))
        np.testing.assert_allclose(got.std(0), sigma, rtol=0.03)  # sampling error of a std: 1/sqrt(2n) = 0.5 %


def test_negative_sigma_is_refused():
    with pytest.raises(ValueError, match="noise sigma accel_sigma must be >= 0"):
        sensor_model(TS, accel_sigma=[-0.1, 0.2, 0.2])
    with pytest.raises(ValueError, match="noise_scale"):
        sensor_model(TS, noise_scale=-1.0)
    sensor_model(TS, accel_sigma=0.0)  # noise-free is allowed; a zero scale or limit is not
    with pytest.raises(ValueError, match=r"sensor constant gyro_limit must be positive, got \[0.0, 0.0, 0.0\]"):
        sensor_model(TS, gyro_limit=0.0)


@pytest.mark.parametrize("name", ["altitude", "velocity", "position"])
def test_kalman_steady_state_gain_is_the_riccati_solution(name):
    """The filter's gain after its covariance recursion from P0 equals the one of scipy's discrete Riccati solution."""
    kf = mambo_kalman_filters(TS)[name]
    P = jax.lax.fori_loop(
        0, 20000, lambda i, P: kf.covariance_step(P, kf.innovation_gain(P)), 10.0 * jnp.eye(kf.A.shape[0])
    )
    A, C, G, Q, R = (np.asarray(m) for m in (kf.A, kf.C, kf.G, kf.Q, kf.R))
    P_are = scipy.linalg.solve_discrete_are(A.T, C.T, G @ Q @ G.T, R)
    M_are = P_are @ C.T @ np.linalg.inv(C @ P_are @ C.T + R)
    np.testing.assert_allclose(np.asarray(kf.innovation_gain(P)), M_are, rtol=1e-7)


def test_complementary_filter_recovers_a_static_tilt():
    """At rest on a tilted surface the accelerometer reads -g R^T e3, whose tilt accel_tilt recovers exactly. With
    the gyro at 0 each sample is tilt' = (1 - w) tilt + w tilt_acc (3.23), so from level after N samples roll and
    pitch are exactly tilt_acc (1 - (1 - w)^N), w = 0.001 (gyroAngleUpdateAccWeight); yaw stays."""
    tilt = jnp.array([0.12, -0.07, 0.3])
    a = -9.81 * from_euler(*tilt).T @ E3
    np.testing.assert_allclose(np.asarray(accel_tilt(a)), np.asarray(tilt[:2]), rtol=1e-14)
    assert MAMBO_VALUES["accel_weight"] == 0.001

    def step(euler, _):
        return complementary_filter(euler, jnp.zeros(3), a, TS, 9.81)[0], None

    N = 1000  # (1 - w)^N = 0.368: a weight of 2 w would give 0.135
    euler, _ = jax.lax.scan(step, jnp.array([0.0, 0.0, 0.3]), None, length=N)
    expected = np.asarray(tilt[:2]) * (1.0 - (1.0 - MAMBO_VALUES["accel_weight"]) ** N)
    np.testing.assert_allclose(np.asarray(euler[:2]), expected, rtol=1e-12)
    assert float(euler[2]) == 0.3  # the accelerometer says nothing of yaw
    # Outside the gate (| |a| - g | >= 0.002 g) the accelerometer is ignored: the tilt stays where it is.
    held = complementary_filter(jnp.array([0.01, 0.02, 0.3]), jnp.zeros(3), 1.01 * a, TS, 9.81)
    np.testing.assert_array_equal(np.asarray(held[0]), [0.01, 0.02, 0.3])
    assert not bool(held[1])


def test_euler_rates_are_the_derivative_of_the_euler_angles():
    """(2.5): the rates euler_rates gives equal central differences of to_euler along R' = R S(omega), at random
    attitudes and rates (roll, pitch and yaw all nonzero)."""
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(5):
        angles, omega = rng.uniform(-0.6, 0.6, size=3), rng.normal(size=3)
        R = from_euler(*jnp.asarray(angles))
        at = lambda s, R=R, omega=omega: np.asarray(to_euler(R @ exp(jnp.asarray(s * omega))))  # noqa: E731
        fd = (at(h) - at(-h)) / (2 * h)
        np.testing.assert_allclose(
            np.asarray(euler_rates(jnp.asarray(angles), jnp.asarray(omega))), fd, rtol=1e-7, atol=1e-9
        )


def test_kalman_filter_constants_are_estimatorvars():
    """estimatorVars.m's noise constants (G, Q, R) of the three filters, by value: the Riccati test holds whatever
    they are, and the position filter's R is unused in flight (its vision update is off)."""
    kf = mambo_kalman_filters(TS)
    for name, G, Q, R in (
        ("altitude", [[0.0], [1.0]], [[0.0005]], [[0.1]]),
        ("velocity", np.eye(2), 0.09 * np.eye(2), 5 * np.eye(2)),
        ("position", 0.1 * np.eye(2), 0.001 * np.eye(2), 0.3 * np.eye(2)),
    ):
        for got, want in ((kf[name].G, G), (kf[name].Q, Q), (kf[name].R, R)):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=name)


def test_gyro_saturates_at_the_simulink_limit():
    """sensorsVars' gyroLimits = [-10, 10] rad/s: the Mambo's gyro limit, by value."""
    np.testing.assert_array_equal(np.asarray(mambo_sensors(TS).gyro_limit), [10.0, 10.0, 10.0])


@pytest.mark.parametrize("n", [1, 2, 3])
def test_small_inverse_is_the_inverse(n):
    """The filters' closed-form inverse (1 x 1, 2 x 2; Gauss-Jordan above) against numpy's, on a symmetric positive
    definite matrix like an innovation covariance and on a non-symmetric one."""
    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, n))
    for S in (A @ A.T + 0.1 * np.eye(n), A + 3.0 * np.eye(n)):
        np.testing.assert_allclose(np.asarray(small_inverse(jnp.asarray(S))), np.linalg.inv(S), rtol=1e-13, atol=1e-14)


def test_rotor_constants_and_mixing():
    assert MAX_THRUST == pytest.approx(0.3266, rel=1e-3)
    for bad in ({"arm": 0.0}, {"max_rotor_thrust": 0.0}):  # each must be > 0, 0 included
        with pytest.raises(ValueError, match="must be a positive"):
            vehicle("mambo", **bad)
    with pytest.raises(ValueError, match="must be positive"):
        make_rotors(MAMBO.positions, MAMBO.spin, TORQUE_TO_THRUST, MAX_THRUST, smoothing_fraction=0.0)
    # Each rotor sits ARM = 0.0624 m from the centre: its thrust's roll and pitch arms (-y_i, x_i) have that length.
    np.testing.assert_allclose(np.linalg.norm(np.asarray(MAMBO.rotors().mixer)[1:3], axis=0), 0.0624, rtol=1e-15)
    assert TORQUE_TO_THRUST == pytest.approx(2.41e-3, rel=2e-3)
    rotors = MAMBO.rotors()
    T = np.linalg.solve(np.asarray(rotors.mixer), [0.063 * 9.81, 0, 0, 0])
    np.testing.assert_allclose(T, 0.063 * 9.81 / 4)  # hover: four equal thrusts of 0.1545 N
    f, tau, out = apply_rotors(rotors, jnp.asarray(0.7), jnp.array([2e-3, -1e-3, 1e-4]))
    assert not out and float(f) == pytest.approx(0.7, abs=1e-12)
    np.testing.assert_allclose(np.asarray(tau), [2e-3, -1e-3, 1e-4], atol=1e-12)
    f, tau, out = apply_rotors(rotors, jnp.asarray(0.63), jnp.array([0.0, 0.0, 2e-3]))  # yaw beyond what rotors give
    assert out and float(tau[2]) < 2e-3
    T_delivered = np.linalg.solve(np.asarray(rotors.mixer), np.concatenate([[float(f)], np.asarray(tau)]))
    assert np.all(T_delivered > -1e-3 * MAX_THRUST) and np.all(T_delivered < MAX_THRUST * 1.001)


def test_every_kalman_filter_starts_at_p0_10_identity():
    """estimatorVars.m's P0 = 10 of the three filters, as the estimator's start holds it (the Riccati test above
    converges from any P0, so it cannot see this), and the first altitude gain it gives: P0 C^T (C P0 C^T + R)^-1
    with P0 = 10 I, written out."""
    from jaxquad.model.estimators import MamboEstimator

    sensors = noiseless()
    x = state()
    readings = read_sensors(sensors, PLANT, T0, x, jnp.asarray(0.6), jnp.zeros(3), jax.random.PRNGKey(0))
    s = MamboEstimator(calibration=sensors, Ts=jnp.asarray(TS)).init(readings, x.rho, x.R)
    for P in (s.altitude_P, s.velocity_P, s.position_P):
        np.testing.assert_array_equal(np.asarray(P), 10.0 * np.eye(2))
    kf = mambo_kalman_filters(TS)["altitude"]
    C, R = np.asarray(kf.C), np.asarray(kf.R)
    expected = 10.0 * C.T @ np.linalg.inv(C @ (10.0 * np.eye(2)) @ C.T + R)
    np.testing.assert_allclose(np.asarray(kf.innovation_gain(s.altitude_P)), expected, rtol=1e-14)
