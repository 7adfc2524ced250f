"""The Parrot Mambo's sensors (3.18)-(3.22), sonar and pressure, sampled once per flight-control step Ts.

Values: MathWorks' asbQuadcopter model files, as listed in docs/model.md section 8. Noise convention: a noise
power P (Simulink's Band-Limited White Noise) gives independent samples of standard deviation sqrt(P / Ts) per
sample (docs/model.md section 7: "noise per sample").
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model.dynamics import E3, PlantState, plant_vector_field
from jaxquad.model.params import QuadrotorModel

Array = jax.Array

ACCEL_NOISE_POWER = 0.8 * np.array([0.0165195073635001, 0.0152648883285633, 0.0215786550496705]) ** 2
"""noiseWeights[0:3] * base^2 [(m/s^2)^2 s] (tasks/sensorsVars.m)."""
GYRO_NOISE_POWER = 0.025 * np.array([0.000652733165165932, 0.000721701528439517, 0.000690781425279554]) ** 2
"""noiseWeights[3:6] * base^2 [(rad/s)^2 s]."""
SENSOR_CALIBRATION = (0.09, -0.06, -9.4730, -0.0095, -0.0075, 0.0015, 101270.95)
"""sensorCalibration.mat: the accelerometer at rest (m/s^2), the gyro bias (rad/s), the pressure at take-off (Pa)."""


class Measurement(eqx.Module):
    """What a controller measures at time t: the rigid-body state as its sensors (or estimators) report it."""

    t: Array
    """Time stamp [s]."""
    rho: Array
    """Position, NED (3,) [m]."""
    nu: Array
    """Body velocity (3,) [m/s] (the output-feedback controller never reads it)."""
    R: Array
    """Body-to-inertial rotation (3, 3)."""
    omega: Array
    """Body rate (3,) [rad/s]."""


def exact_measurement(t: Array, x: PlantState) -> Measurement:
    """The ideal sensor: the controller measures the plant state exactly."""
    return Measurement(t=t, rho=x.rho, nu=x.nu, R=x.R, omega=x.omega)


class SensorModel(eqx.Module):
    """Constants of the Mambo's sensor suite; every field an array, so a batch may vary them."""

    accel_scale: Array
    """diag of A_SFCC (3.18) [-]."""
    accel_bias: Array
    """A_bias (3.18) [m/s^2]."""
    accel_limit: Array
    """Saturation |A_meas| <= limit [m/s^2]."""
    accel_sigma: Array
    """Per-sample noise standard deviation [m/s^2]."""
    gyro_scale: Array
    """diag of omega_SFCC (3.21) [-]."""
    gyro_bias: Array
    """omega_bias (3.21) [rad/s]."""
    gyro_limit: Array
    """Saturation [rad/s]."""
    gyro_sigma: Array
    """Per-sample noise standard deviation [rad/s]."""
    flow_gain: Array
    """velocityToOpticalFlowGain (3.22) [-] (1 for the Mambo)."""
    flow_rotation_gain: Array
    """The 0.8 of the crude rotational flow term u + 0.8 q h, v - 0.8 p h [-]."""
    sonar_min: Array
    """The sonar's floor, altSensorMin [m]."""
    pressure_gain: Array
    """altToPrsGain = g * 1.225 [Pa/m]: prs = gain * z_NED + bias."""
    pressure_bias: Array
    """altToPrsBias [Pa], the pressure at take-off."""

    def noise_scaled(self, factor) -> SensorModel:
        """This model with the accelerometer and gyro noise sigmas times factor."""
        return eqx.tree_at(
            lambda s: (s.accel_sigma, s.gyro_sigma), self, (self.accel_sigma * factor, self.gyro_sigma * factor)
        )


def mambo_sensors(Ts: float = 0.005) -> SensorModel:
    """The Mambo's sensors at sample time Ts [s] (the noise sigmas scale as 1/sqrt(Ts))."""
    if not Ts > 0:
        raise JaxquadError(f"sample time Ts must be positive, got {Ts}")
    cal = SENSOR_CALIBRATION
    g = 9.81
    f64 = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))  # noqa: E731
    return SensorModel(
        accel_scale=f64([1.00596, 1.00383, 0.99454]),
        accel_bias=f64([cal[0], cal[1], cal[2] + g]),
        accel_limit=f64([50.0, 50.0, 50.0]),
        accel_sigma=f64(np.sqrt(ACCEL_NOISE_POWER / Ts)),
        gyro_scale=f64([0.99861, 1.00644, 0.99997]),
        gyro_bias=f64(cal[3:6]),
        gyro_limit=f64([10.0, 10.0, 10.0]),
        gyro_sigma=f64(np.sqrt(GYRO_NOISE_POWER / Ts)),
        flow_gain=f64(1.0),
        flow_rotation_gain=f64(0.8),
        sonar_min=f64(0.44),
        pressure_gain=f64(g * 1.225),
        pressure_bias=f64(cal[6]),
    )


def sensor_model(Ts: float = 0.005, *, noise_scale: float = 1.0, **overrides) -> SensorModel:
    """mambo_sensors(Ts) with the noise sigmas times noise_scale and any field replaced by keyword.

    Raises:
        JaxquadError: a negative sigma or noise_scale, a non-positive scale factor or limit, or an unknown field.
    """
    if not noise_scale >= 0:
        raise JaxquadError(f"noise_scale must be >= 0, got {noise_scale}")
    base = mambo_sensors(Ts).noise_scaled(noise_scale)
    fields = {f: getattr(base, f) for f in SensorModel.__dataclass_fields__}
    for key, value in overrides.items():
        if key not in fields:
            raise JaxquadError(f"unknown sensor constant {key!r}; choose from {sorted(fields)}")
        a = np.asarray(value, dtype=np.float64)
        if a.shape not in ((), tuple(fields[key].shape)):
            raise JaxquadError(f"sensor constant {key} must have shape {tuple(fields[key].shape)}, got {a.shape}")
        fields[key] = jnp.broadcast_to(jnp.asarray(a), fields[key].shape)
    for key in ("accel_sigma", "gyro_sigma"):
        if np.any(np.asarray(fields[key]) < 0):
            raise JaxquadError(f"noise sigma {key} must be >= 0, got {np.asarray(fields[key]).tolist()}")
    for key in ("accel_scale", "gyro_scale", "accel_limit", "gyro_limit", "pressure_gain"):
        if np.any(np.asarray(fields[key]) <= 0):
            raise JaxquadError(f"sensor constant {key} must be positive, got {np.asarray(fields[key]).tolist()}")
    return SensorModel(**fields)


class SensorReadings(eqx.Module):
    """One sample of every sensor."""

    accel: Array
    """Accelerometer (3.18) in body axes [m/s^2] (reads -g R^T e3 at rest)."""
    gyro: Array
    """Gyroscope (3.21) [rad/s]."""
    flow: Array
    """Optical flow (3.22), body axes [m/s] (times flow_gain)."""
    sonar: Array
    """Sonar altitude max(-z, sonar_min) [m]."""
    pressure: Array
    """Barometer gain * z + bias [Pa]."""


def specific_force(
    plant: QuadrotorModel, x: PlantState, f: Array, tau: Array, t: Array | None = None, w_c: Array | None = None
) -> Array:
    """(3.20) A_b - g in body axes: the body-axes inertial acceleration nu' + omega x nu minus R^T g e3 [m/s^2] (t:
    the time, needed in a turbulent wind only; w_c: rotor speed commands in place of (f, tau), plant_vector_field)."""
    dx = plant_vector_field(plant, x, f, tau, t, w_c)
    return dx.nu + jnp.cross(x.omega, x.nu) - plant.g * (x.R.T @ E3.astype(x.nu.dtype))


def read_sensors(
    sensors: SensorModel, plant: QuadrotorModel, t: Array, x: PlantState, f: Array, tau: Array, key: Array
) -> SensorReadings:
    """Every sensor at time t and state x under the thrust f and torque tau acting on the plant; `key` draws this
    sample's noise.

    (3.18) A_meas = sat(A_SFCC (A_b - g) + A_bias + noise); (3.21) omega_meas = sat(omega_SFCC omega + omega_bias +
    noise); (3.22) flow = gain [u + 0.8 q h, v - 0.8 p h, w] with h = -z; sonar max(h, floor); pressure gain z + bias.
    """
    ka, kg = jax.random.split(key)
    dtype = x.nu.dtype
    accel = sensors.accel_scale * specific_force(plant, x, f, tau, t) + sensors.accel_bias
    accel = accel + sensors.accel_sigma * jax.random.normal(ka, (3,), dtype)
    gyro = sensors.gyro_scale * x.omega + sensors.gyro_bias + sensors.gyro_sigma * jax.random.normal(kg, (3,), dtype)
    h = -x.rho[2]
    p, q = x.omega[0], x.omega[1]
    c = sensors.flow_rotation_gain
    flow = sensors.flow_gain * jnp.stack([x.nu[0] + c * q * h, x.nu[1] - c * p * h, x.nu[2]])
    return SensorReadings(
        accel=jnp.clip(accel, -sensors.accel_limit, sensors.accel_limit),
        gyro=jnp.clip(gyro, -sensors.gyro_limit, sensors.gyro_limit),
        flow=flow,
        sonar=jnp.maximum(h, sensors.sonar_min),
        pressure=sensors.pressure_gain * x.rho[2] + sensors.pressure_bias,
    )
