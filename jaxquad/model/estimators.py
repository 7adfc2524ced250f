"""The Mambo's state estimator (Sec. 3.6): IMU prefilters, the complementary filter (3.23) and three Kalman filters,
run once per sample on the sensor readings. It turns readings into the Measurement a controller takes.

Constants: asbQuadcopter's tasks/estimatorVars.m (docs/model.md section 8). The filter coefficients are those
MATLAB designs from the stated specifications; tests/test_sensors.py recomputes them with scipy.signal.
Readings of the Simulink model that the parameter list leaves open are marked "reading" in the docstrings.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.linalg import small_inverse
from jaxquad.core.so3 import from_euler, to_euler
from jaxquad.model.dynamics import E3
from jaxquad.model.sensors import Measurement, SensorModel, SensorReadings

Array = jax.Array

ACCEL_FIR = (
    (
        0.02640772492323808,
        0.14053136276241623,
        0.33306091231434565,
        0.33306091231434565,
        0.14053136276241623,
        0.02640772492323808,
    ),
    (1.0,),
)
"""designfilt('lowpassfir', 'FilterOrder', 5, 'CutoffFrequency', 0.1): Hamming-window FIR (scipy firwin(6, 0.1))."""
GYRO_CHEBY2 = (
    (
        0.28212412246252067,
        1.2725392917168599,
        2.4208439774454447,
        2.4208439774454438,
        1.2725392917168596,
        0.2821241224625206,
    ),
    (1.0, 2.2287149173647673, 2.5244618916938624, 1.5772531712757025, 0.5410224068298176, 0.07956239608550092),
)
"""cheby2(5, 40, 0.8): the gyro prefilter."""
ALTITUDE_BUTTER = (
    (3.7568380197512637e-06, 1.1270514059253792e-05, 1.1270514059253792e-05, 3.7568380197512637e-06),
    (1.0, -2.9371707284498907, 2.8762997234793315, -0.939098940325283),
)
"""butter(3, 0.01): the sonar's low-pass, against which its outliers are gated."""
SONAR_GATE = 0.4
"""deltaSonarToFilteredThreshold [m]: a sonar reading this far from its low-passed value is an outlier."""

ACCEL_GATE = 0.002
"""gyroAngleUpdateAccThreshold: the accelerometer corrects roll and pitch only if | |a| - g | < 0.002 g."""
FLOW_MIN_ALTITUDE = 0.4
"""opticalFlowZMax = -0.4 m: the optical flow updates the velocity only above 0.4 m."""
ACCEL_INPUT_GAIN = 0.2
"""accelerationInputGain: the velocity filter's input is 0.2 times the measured horizontal acceleration."""


class EstimatorConstants(eqx.Module):
    """The estimator's tunable constants ([estimator] keys; defaults MAMBO_ESTIMATOR, estimatorVars.m): the
    complementary filter's accelerometer weight and the Kalman filters' noise covariances (each a scalar times the
    identity of its block)."""

    accel_weight: Array
    """w of (3.23) in (0, 1) [-]."""
    altitude_process_noise: Array
    """Q of the altitude filter (the vertical acceleration's) [(m/s^2)^2]."""
    altitude_measurement_noise: Array
    """R of the altitude filter (sonar or barometer) [m^2]."""
    velocity_process_noise: Array
    """Q of the horizontal velocity filter, per axis [(m/s^2)^2]."""
    velocity_measurement_noise: Array
    """R of the horizontal velocity filter (optical flow), per axis [(m/s)^2]."""
    position_process_noise: Array
    """Q of the horizontal position filter, per axis (its noise enters through G = 0.1 I) [(m/s)^2]."""
    position_measurement_noise: Array
    """R of the horizontal position filter, per axis (unused: its vision update is off in the Mambo model) [m^2]."""


def estimator_constants(**values: float) -> EstimatorConstants:
    """EstimatorConstants of float64 scalars."""
    return EstimatorConstants(**{k: jnp.asarray(float(v)) for k, v in values.items()})


MAMBO_VALUES = {
    "accel_weight": 0.001,
    "altitude_process_noise": 0.0005,
    "altitude_measurement_noise": 0.1,
    "velocity_process_noise": 0.09,
    "velocity_measurement_noise": 5.0,
    "position_process_noise": 0.001,
    "position_measurement_noise": 0.3,
}
"""estimatorVars.m's values: gyroAngleUpdateAccWeight and the Kalman filters' Q and R."""


def mambo_estimator() -> EstimatorConstants:
    """The Mambo's estimator constants (MAMBO_VALUES)."""
    return estimator_constants(**MAMBO_VALUES)


class Filter(eqx.Module):
    """A linear filter b(z)/a(z), a[0] = 1, in direct form II transposed, applied channel by channel."""

    b: Array
    a: Array

    def steady_state(self, x: Array) -> Array:
        """The state (order, channels) in which a constant input x gives the constant output (sum b / sum a) x."""
        b, a = self._padded()
        y = x * jnp.sum(b) / jnp.sum(a)
        terms = b[1:, None] * x[None] - a[1:, None] * y[None]  # (order, channels)
        return jnp.cumsum(terms[::-1], axis=0)[::-1]

    def step(self, z: Array, x: Array) -> tuple[Array, Array]:
        """(y, z'): one sample through the filter."""
        b, a = self._padded()
        y = b[0] * x + z[0]
        shifted = jnp.concatenate([z[1:], jnp.zeros_like(z[:1])])
        return y, shifted + b[1:, None] * x[None] - a[1:, None] * y[None]

    def _padded(self) -> tuple[Array, Array]:
        n = max(self.b.shape[0], self.a.shape[0])
        return jnp.pad(self.b, (0, n - self.b.shape[0])), jnp.pad(self.a, (0, n - self.a.shape[0]))


def make_filter(ba) -> Filter:
    b, a = (np.asarray(v, dtype=np.float64) for v in ba)
    return Filter(b=jnp.asarray(b / a[0]), a=jnp.asarray(a / a[0]))


class KalmanFilter(eqx.Module):
    """x+ = A x + B u + G w, y = C x + v, E ww^T = Q, E vv^T = R: the discrete Kalman filter in current-estimator form
    (Simulink's ctrlSharedLib block): the output at sample n is x[n|n], the state carried is x[n+1|n], P[n+1|n]."""

    A: Array
    B: Array
    C: Array
    G: Array
    Q: Array
    R: Array

    def step(self, x: Array, P: Array, u: Array, y: Array, enabled: Array) -> tuple[Array, Array, Array]:
        """(x[n|n], x[n+1|n], P[n+1|n]) from the prediction x[n|n-1], P[n|n-1]; without `enabled`, no update."""
        M = jnp.where(enabled, self.innovation_gain(P), 0.0)
        x_now = x + M @ (y - self.C @ x)
        return x_now, self.A @ x_now + self.B @ u, self.covariance_step(P, M)

    def innovation_gain(self, P: Array) -> Array:
        """M = P C^T (C P C^T + R)^-1 for a predicted covariance P (P, R symmetric)."""
        return (small_inverse(self.C @ P @ self.C.T + self.R) @ (self.C @ P)).T

    def covariance_step(self, P: Array, M: Array) -> Array:
        """P[n+1|n] = A (P - M C P) A^T + G Q G^T: the Riccati recursion for the gain M used at sample n."""
        return self.A @ (P - M @ self.C @ P) @ self.A.T + self.G @ self.Q @ self.G.T


def mambo_kalman_filters(Ts: float | Array, c: EstimatorConstants | None = None) -> dict[str, KalmanFilter]:
    """estimatorVars.m: altitude (z, z') from sonar/pressure, horizontal velocity from optical flow and horizontal
    position (its vision update is off in the Mambo model, so it integrates the velocity); noise covariances from c
    (default the Mambo's)."""
    c = mambo_estimator() if c is None else c
    Ts = jnp.asarray(Ts)
    f = lambda v: jnp.asarray(v, dtype=Ts.dtype)  # noqa: E731
    one, zero = jnp.ones_like(Ts), jnp.zeros_like(Ts)
    I1, I2 = jnp.ones((1, 1), dtype=Ts.dtype), jnp.eye(2, dtype=Ts.dtype)
    return {
        "altitude": KalmanFilter(
            A=jnp.stack([jnp.stack([one, Ts]), jnp.stack([zero, one])]),
            B=jnp.stack([zero, Ts])[:, None],
            C=f([[1, 0]]),
            G=f([[0], [1]]),
            Q=c.altitude_process_noise * I1,
            R=c.altitude_measurement_noise * I1,
        ),
        "velocity": KalmanFilter(
            A=I2, B=Ts * I2, C=I2, G=I2, Q=c.velocity_process_noise * I2, R=c.velocity_measurement_noise * I2
        ),
        "position": KalmanFilter(
            A=I2,
            B=Ts * I2,
            C=I2,
            G=0.1 * I2,
            Q=c.position_process_noise * I2,
            R=c.position_measurement_noise * I2,
        ),
    }


KF_P0 = 10.0
"""Initial covariance of every Kalman filter (P0 = 10 I)."""


def euler_rates(euler: Array, omega: Array) -> Array:
    """(2.5) with cos(phi)/cos(theta) in the last row (docs/model.md section 9.1): (phi', theta', psi') from the body
    rate."""
    phi, theta = euler[0], euler[1]
    sf, cf, tt, ct = jnp.sin(phi), jnp.cos(phi), jnp.tan(theta), jnp.cos(theta)
    p, q, r = omega
    return jnp.stack([p + sf * tt * q + cf * tt * r, cf * q - sf * r, (sf * q + cf * r) / ct])


def accel_tilt(a: Array) -> Array:
    """(roll, pitch) of a body at rest whose accelerometer reads a = -g R^T e3."""
    return jnp.stack([jnp.arctan2(-a[1], -a[2]), jnp.arctan2(a[0], jnp.sqrt(a[1] ** 2 + a[2] ** 2))])


def complementary_filter(
    euler: Array,
    gyro: Array,
    accel: Array,
    Ts: float | Array,
    g: float | Array,
    weight: float | Array = MAMBO_VALUES["accel_weight"],
) -> tuple[Array, Array]:
    """(3.23): integrate the Euler rates of the gyro over Ts; where | |a| - g | < ACCEL_GATE g, blend roll and pitch
    with the accelerometer's tilt, weight w (EstimatorConstants.accel_weight, the Mambo's 0.001). Returns (euler',
    whether the accelerometer was used)."""
    predicted = euler + Ts * euler_rates(euler, gyro)
    use = jnp.abs(jnp.linalg.norm(accel) - g) < ACCEL_GATE * g
    w = jnp.where(use, weight, 0.0)
    tilt = (1.0 - w) * predicted[:2] + w * accel_tilt(accel)
    return jnp.concatenate([tilt, predicted[2:]]), use


class MamboEstimatorState(eqx.Module):
    """What the estimator carries from one sample to the next."""

    accel_filter: Array
    gyro_filter: Array
    sonar_filter: Array
    euler: Array
    """Roll, pitch, yaw of the complementary filter [rad]."""
    altitude: Array
    """Predicted (z, z') of the altitude filter, NED [m, m/s]."""
    altitude_P: Array
    velocity: Array
    """Predicted (x', y') [m/s]."""
    velocity_P: Array
    position: Array
    """Predicted (x, y) [m]."""
    position_P: Array


class MamboEstimator(eqx.Module):
    """The estimator chain; `calibration` is what it believes of the sensors (it undoes their scale and bias)."""

    calibration: SensorModel
    Ts: Array
    """Sample time [s] (an array, so that a study may vmap over it)."""
    constants: EstimatorConstants = eqx.field(default_factory=mambo_estimator)
    """The filter weight and noise covariances ([estimator])."""
    g: float = eqx.field(static=True, default=9.81)

    def init(self, readings: SensorReadings, rho: Array, R: Array) -> MamboEstimatorState:
        """Start at rest, with the filters settled on the first readings; position and attitude from take-off."""
        accel, gyro = self.imu(readings)
        rho = jnp.asarray(rho)
        P0 = lambda n: KF_P0 * jnp.eye(n, dtype=rho.dtype)  # noqa: E731
        return MamboEstimatorState(
            accel_filter=make_filter(ACCEL_FIR).steady_state(accel),
            gyro_filter=make_filter(GYRO_CHEBY2).steady_state(gyro),
            sonar_filter=make_filter(ALTITUDE_BUTTER).steady_state(readings.sonar[None]),
            euler=to_euler(R),
            altitude=jnp.stack([rho[2], jnp.zeros_like(rho[2])]),
            altitude_P=P0(2),
            velocity=jnp.zeros(2, rho.dtype),
            velocity_P=P0(2),
            position=rho[:2],
            position_P=P0(2),
        )

    def settled(self, s: MamboEstimatorState, samples: int = 4000) -> MamboEstimatorState:
        """s with the altitude and velocity covariances run `samples` Riccati steps with every update taken (their
        steady state; the position filter, never updated, keeps its P)."""
        kf = mambo_kalman_filters(self.Ts, self.constants)

        def settle(f: KalmanFilter, P):
            return jax.lax.fori_loop(0, samples, lambda i, P: f.covariance_step(P, f.innovation_gain(P)), P)

        return eqx.tree_at(
            lambda e: (e.altitude_P, e.velocity_P),
            s,
            (settle(kf["altitude"], s.altitude_P), settle(kf["velocity"], s.velocity_P)),
        )

    def imu(self, readings: SensorReadings) -> tuple[Array, Array]:
        """The IMU readings with the calibrated bias removed and the scale factors undone (inverseIMUGain)."""
        cal = self.calibration
        return (readings.accel - cal.accel_bias) / cal.accel_scale, (readings.gyro - cal.gyro_bias) / cal.gyro_scale

    def update(
        self, s: MamboEstimatorState, readings: SensorReadings, t: Array
    ) -> tuple[Measurement, MamboEstimatorState]:
        """One sample: prefilters, attitude, altitude, velocity, position; returns what the controller measures."""
        cal, Ts = self.calibration, self.Ts
        kf = mambo_kalman_filters(Ts, self.constants)
        accel_raw, gyro_raw = self.imu(readings)
        accel, accel_z = make_filter(ACCEL_FIR).step(s.accel_filter, accel_raw)
        omega, gyro_z = make_filter(GYRO_CHEBY2).step(s.gyro_filter, gyro_raw)
        sonar, sonar_z = make_filter(ALTITUDE_BUTTER).step(s.sonar_filter, readings.sonar[None])
        euler, _ = complementary_filter(s.euler, omega, accel, Ts, self.g, self.constants.accel_weight)
        R = from_euler(*euler)
        # Inertial acceleration from the specific force: R a + g e3 (zero at rest).
        a_inertial = R @ accel + self.g * E3.astype(accel.dtype)
        # Altitude (reading): the sonar while it reads above its floor and within SONAR_GATE of its low-passed value,
        # the barometer otherwise; the low-passed signals serve the gate, the filter takes the raw readings.
        z_pressure = (readings.pressure - cal.pressure_bias) / cal.pressure_gain
        sonar_valid = (readings.sonar > cal.sonar_min) & (jnp.abs(readings.sonar - sonar[0]) < SONAR_GATE)
        z_meas = jnp.where(sonar_valid, -readings.sonar, z_pressure)
        altitude_now, altitude, altitude_P = kf["altitude"].step(
            s.altitude, s.altitude_P, a_inertial[2:], z_meas[None], jnp.asarray(True)
        )
        # Horizontal velocity (reading): the flow as body velocity, rotated to the inertial frame, above 0.4 m only;
        # the input is accelerationInputGain times the horizontal acceleration.
        flow_velocity = (R @ (readings.flow / cal.flow_gain))[:2]
        above = -altitude_now[0] > FLOW_MIN_ALTITUDE
        velocity_now, velocity, velocity_P = kf["velocity"].step(
            s.velocity, s.velocity_P, ACCEL_INPUT_GAIN * a_inertial[:2], flow_velocity, above
        )
        position_now, position, position_P = kf["position"].step(
            s.position, s.position_P, velocity_now, s.position, jnp.asarray(False)
        )
        rho = jnp.concatenate([position_now, altitude_now[:1]])
        rho_dot = jnp.concatenate([velocity_now, altitude_now[1:]])
        y = Measurement(t=t, rho=rho, nu=R.T @ rho_dot, R=R, omega=omega)  # nu from (3.1), as in Sec. 4
        return y, MamboEstimatorState(
            accel_filter=accel_z,
            gyro_filter=gyro_z,
            sonar_filter=sonar_z,
            euler=euler,
            altitude=altitude,
            altitude_P=altitude_P,
            velocity=velocity,
            velocity_P=velocity_P,
            position=position,
            position_P=position_P,
        )
