"""Composition: a batch equals a loop of single runs, a second call does not compile, 1 and 2 devices agree."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.app.scenario import load
from jaxquad.core.parallel import batch_mesh, sharded_vmap
from jaxquad.sim.batch import simulate, simulate_batch
from jaxquad.sim.rollout import rollout
from jaxquad.sim.settings import Simulation

from .compiles import COMPILES

OVERRIDES = [
    "simulation.duration=2.0",
    "simulation.solver='rk4'",
    "simulation.dt=0.01",
    "simulation.output_dt=0.05",
    "batch.size=5",
    "batch.seed=7",
    "batch.position=0.5",
    "batch.velocity=0.3",
    "batch.attitude=0.4",
    "batch.rate=0.5",
]


@pytest.fixture(scope="module")
def scenario():
    return load("thesis-6.1", OVERRIDES)


def test_batch_equals_loop_of_single_runs(scenario):
    x0 = scenario.initial_batch()
    batch = simulate_batch(scenario.controller, scenario.simulation, scenario.params, x0, keep_states=True)
    for i in range(scenario.batch.size):
        xi = jax.tree.map(lambda a, i=i: a[i], x0)
        single = simulate(scenario.controller, scenario.simulation, scenario.params, xi)
        np.testing.assert_allclose(np.asarray(batch.x.rho[i]), np.asarray(single.x.rho), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(
            np.asarray(batch.series.error_measure[i]), np.asarray(single.series.error_measure), rtol=1e-12, atol=1e-14
        )
        np.testing.assert_allclose(
            float(batch.metrics.settling_time[i]), float(single.metrics.settling_time), rtol=1e-12
        )


def test_second_call_does_not_compile(scenario):
    x0 = scenario.initial_batch()
    args = (scenario.controller, scenario.simulation, scenario.params, x0)
    jax.block_until_ready(simulate_batch(*args))
    other = load("thesis-6.1", OVERRIDES + ["gains.k0=3.0", "batch.seed=8"])  # new numbers, same shapes
    x1 = other.initial_batch()
    before = COMPILES.count
    jax.block_until_ready(simulate_batch(other.controller, other.simulation, other.params, x1))
    jax.block_until_ready(simulate_batch(*args))
    assert COMPILES.count == before


def test_two_devices_give_identical_numbers(scenario):
    assert len(jax.devices()) >= 2, "conftest should expose 2 CPU devices"
    # Equal to round-off: each device runs its own compiled program (one chunk here, two chunks on one device), and
    # XLA fuses the two variants differently, which moves some results by 1-2 ulp.
    x0 = jax.tree.map(lambda a: a[:4], scenario.initial_batch())
    fn = lambda x: rollout(scenario.loop, scenario.params, x, keep_states=False)  # noqa: E731
    one = jax.jit(lambda x: sharded_vmap(fn, (x,), (0,), mesh=batch_mesh(jax.devices()[:1]), chunk=2))(x0)
    two = jax.jit(lambda x: sharded_vmap(fn, (x,), (0,), mesh=batch_mesh(jax.devices()[:2]), chunk=2))(x0)
    np.testing.assert_allclose(np.asarray(one.series.position_error), np.asarray(two.series.position_error), rtol=1e-13)
    np.testing.assert_allclose(
        np.asarray(one.metrics.mean_position_error), np.asarray(two.metrics.mean_position_error), rtol=1e-13
    )


def test_diverging_run_is_reported_not_raised(scenario):
    """A plant 10x heavier than the controller's model falls away (about 0.9 g): flagged as diverged, not raised."""
    bad = load("thesis-6.1", OVERRIDES + ["plant.mass=0.63", "simulation.duration=10.0"])
    assert float(bad.params.plant.m) == 0.63 and float(bad.params.model.m) == 0.063
    r = simulate_batch(bad.controller, bad.simulation, bad.params, bad.initial_batch())
    assert bool(jnp.all(r.metrics.diverged))
    assert bool(jnp.all(r.metrics.max_position_error > 100.0))


def test_simulation_settings_are_checked():
    with pytest.raises(ValueError, match="whole number of rk4 steps"):
        Simulation(solver="rk4", dt=0.003, output_dt=0.01)
    with pytest.raises(ValueError, match="unknown solver"):
        Simulation(solver="euler")
    with pytest.raises(ValueError, match="duration must be a positive, finite number"):
        Simulation(duration=-1.0)


def test_a_member_is_settled_or_diverged_never_both():
    """A run whose solver failed after its error had decayed into the 2 % band is diverged, not settled."""
    from jaxquad.sim.metrics import Series, summarize

    ts = jnp.linspace(0.0, 10.0, 101)
    e = jnp.exp(-ts)
    series = Series(
        **{
            name: e
            for name in (
                "position_error",
                "error_measure",
                "rho_e_norm",
                "nu_e_norm",
                "angle_R_e",
                "omega_e_norm",
                "f",
                "tau_norm",
            )
        },
        rotation_defect=jnp.zeros_like(ts),
        tau=jnp.zeros((ts.shape[0], 3)),
        position_offset=jnp.zeros((ts.shape[0], 3)),
        rotor_thrust=jnp.zeros((ts.shape[0], 4)),
        at_rotor_limit=jnp.zeros_like(ts),
    )
    ok, failed = summarize(ts, series, jnp.array(False), 100.0), summarize(ts, series, jnp.array(True), 100.0)
    assert (
        bool(ok.settled)
        and not bool(ok.diverged)
        and float(ok.settling_time) == pytest.approx(float(np.log(50.0)), abs=0.05)
    )
    assert bool(failed.diverged) and not bool(failed.settled) and float(failed.settling_time) == 10.0


def test_fixed_steps_advance_the_time_of_each_substep():
    """Three substeps of dt from t_out are taken at t_out, t_out + dt, t_out + 2 dt: with the step y <- y + dt t
    (forward Euler of y' = t) the result is y0 + dt (3 t_out + 3 dt), and the projection runs after every step."""
    from jaxquad.sim.integrators import fixed_steps

    dt, t_out = 0.25, 2.0
    step = lambda t, y, aux: y + dt * t * aux  # noqa: E731
    y = fixed_steps(step, jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(t_out), 3, dt, lambda y: y)
    assert float(y) == 1.0 + dt * (3 * t_out + 3 * dt)
    halved = fixed_steps(step, jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(t_out), 3, dt, lambda y: y / 2)
    expected = 1.0
    for j in range(3):
        expected = (expected + dt * (t_out + j * dt)) / 2
    assert float(halved) == pytest.approx(expected, rel=1e-15)


def test_metrics_of_a_known_series():
    """summarize on e(t) = exp(-t) over [0, 10] (1001 samples): the mean is (1 - e^-10) / 10 (trapezoidal error
    ~1e-6), the 2 % settling time ln 50 (linear interpolation between samples 0.01 apart), the final error e(10), the
    largest e(0) = 1; a run past the divergence bound is diverged and never settled. The effort by hand: f = 0.6 +
    0.1 sin(2 pi t) has RMS sqrt(0.36 + 0.005) over whole periods and peak 0.7; tau = (a sin, 0, -a) has RMS
    (a / sqrt 2, 0, a) and peak (a, 0, a); a rotor out of range at the 151 samples of [2, 3.5] s is 151 x 0.01 =
    1.51 s at a limit (the trapezoid of the indicator: each interior sample counts its 0.01 s). The offset
    e(t) = e0 cos(t) exp(-t / 2) passes zero and turns back at tan t = -1/2: overshoot -cos(t*) exp(-t*/2) = 0.2344."""
    import dataclasses

    from jaxquad.sim.metrics import Series, summarize

    ts = jnp.linspace(0.0, 10.0, 1001)
    e = jnp.exp(-ts)
    a = 2e-3
    e0 = jnp.array([0.3, -0.4, 1.2])
    limit = ((ts >= 2.0) & (ts <= 3.5)).astype(ts.dtype)
    s = Series(
        position_error=e,
        error_measure=2 * e,
        rho_e_norm=e,
        nu_e_norm=e,
        angle_R_e=0 * e,
        omega_e_norm=0 * e,
        f=0.6 + 0.1 * jnp.sin(2 * jnp.pi * ts),
        tau_norm=0 * e,
        rotation_defect=0 * e,
        tau=jnp.stack([a * jnp.sin(2 * jnp.pi * ts), 0 * ts, -a + 0 * ts], axis=1),
        position_offset=jnp.outer(jnp.cos(ts) * jnp.exp(-ts / 2), e0),
        rotor_thrust=jnp.stack([0.1 + 0.05 * limit, 0.1 + 0 * ts, 0.2 + 0 * ts, 0.1 + 0 * ts], axis=1),
        at_rotor_limit=limit,
    )
    m = summarize(ts, s, jnp.asarray(False), 100.0)
    t_star = np.pi - np.arctan(0.5)
    assert float(m.overshoot) == pytest.approx(-np.cos(t_star) * np.exp(-t_star / 2), rel=1e-4)
    assert float(m.rms_thrust) == pytest.approx(np.sqrt(0.36 + 0.005), rel=1e-6)
    assert float(m.peak_thrust) == pytest.approx(0.7, rel=1e-9)
    np.testing.assert_allclose(np.asarray(m.rms_torque), [a / np.sqrt(2), 0.0, a], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.peak_torque), [a, 0.0, a], rtol=1e-9)
    assert float(m.peak_rotor_thrust) == pytest.approx(0.2) and float(m.time_at_rotor_limits) == pytest.approx(1.51)
    assert float(m.mean_position_error) == pytest.approx((1 - np.exp(-10.0)) / 10.0, rel=1e-5)
    assert float(m.mean_error_measure) == pytest.approx(2 * (1 - np.exp(-10.0)) / 10.0, rel=1e-5)
    assert float(m.settling_time) == pytest.approx(np.log(50.0), abs=1e-4) and bool(m.settled)
    assert float(m.final_position_error) == float(e[-1]) and float(m.max_position_error) == 1.0
    assert not bool(m.diverged)
    far = summarize(ts, dataclasses.replace(s, position_error=e * 200.0), jnp.asarray(False), 100.0)
    assert bool(far.diverged) and not bool(far.settled) and float(far.settling_time) == 10.0
