"""Gain schedules ([tuning] gain_schedule, jaxquad.control.schedule): the spline against scipy's, equal knots against
the constant gain, the feed-forward against finite differences of R_d along a flight, and bad schedules refused."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from jaxquad.app.scenario import load
from jaxquad.control.schedule import spline
from jaxquad.core import so3
from jaxquad.core.jets import flow_derivatives
from jaxquad.model.reference import minimal_rotation, reference_state
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.loop import control_args
from jaxquad.sim.rollout import rollout
from jaxquad.studies.tuning import draw_batch, make_objective

SCHEDULE = {"gains": ["k_rho", "k_nu", "k0"], "knots": 5}


@pytest.mark.parametrize("periodic", [True, False])
def test_the_spline_is_scipys_cubic_spline(periodic):
    """Periodic over span (K knots span/K apart, the first value repeated at span) or natural on [0, span] (K knots
    span/(K-1) apart): scipy.interpolate.CubicSpline with bc_type 'periodic' or 'natural', values and first two
    derivatives, to 1e-12."""
    y = np.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.25])
    span = 7.3
    if periodic:
        knots = np.linspace(0.0, span, y.size + 1)
        ref = CubicSpline(knots, np.append(y, y[0]), bc_type="periodic")
    else:
        ref = CubicSpline(np.linspace(0.0, span, y.size), y, bc_type="natural")
    x = np.linspace(0.01, span - 0.01, 97)
    f = lambda t: spline(jnp.asarray(y), t, jnp.asarray(span), periodic)  # noqa: E731
    d1 = jax.vmap(jax.grad(f))(jnp.asarray(x))
    d2 = jax.vmap(jax.grad(jax.grad(f)))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(jnp.asarray(x))), ref(x), atol=1e-12)
    np.testing.assert_allclose(np.asarray(d1), ref(x, 1), atol=1e-11)
    np.testing.assert_allclose(np.asarray(d2), ref(x, 2), atol=1e-10)
    if periodic:  # one period on, the same values
        np.testing.assert_allclose(np.asarray(jax.vmap(f)(jnp.asarray(x + span))), ref(x), atol=1e-12)


@pytest.fixture(scope="module")
def scheduled():
    sc = load("tune-sf", ["simulation.duration=4.0"])
    return sc, make_objective(sc, sc.tuning({"gain_schedule": SCHEDULE})), make_objective(sc, sc.tuning())


def test_equal_knots_fly_the_constant_gain(scheduled):
    """Every knot at c is the constant factor e^c: the batch flies the constant tune's theta = c to rounding (on this
    machine the objective within one ulp, the members' mean errors within 6e-17 m and their settling surrogates within
    5e-15: the schedule's gains carry their own, here zero, time derivatives through Appendix A's closed form, and XLA
    contracts the multiply-adds around those zero terms differently, so not every bit is kept)."""
    sc, obj, constant = scheduled
    batch = draw_batch(sc, sc.tuning(), 4, 0)
    c = {"k_rho": 0.3, "k_nu": -0.2, "k0": 0.1}
    a = jax.jit(lambda t, b: constant(t, b))(
        constant.gain_map.theta0() | {k: jnp.asarray(v) for k, v in c.items()}, batch
    )
    b = jax.jit(lambda t, b: obj(t, b))(obj.gain_map.theta0() | {k: jnp.full(5, v) for k, v in c.items()}, batch)
    np.testing.assert_allclose(float(b[0]), float(a[0]), rtol=1e-14)
    for k in ("mean_position_error", "settling_surrogate", "max_position_error"):
        np.testing.assert_allclose(np.asarray(b[1][k]), np.asarray(a[1][k]), rtol=1e-13, atol=1e-15)


def test_the_feed_forward_is_the_derivative_of_R_d_along_the_flight(scheduled):
    """With k_rho, k_nu, k0 changing over the circle's period (knots far from equal), omega_d of (4.21) is
    vee(R_d^T R_d') along the flown trajectory (nominal plant, exact measurements): Richardson-extrapolated central
    differences of R_d on 1 ms samples of an RK4 flight agree to 1e-6 rad/s (plain central differences converge as
    h^2: 5e-4 at 1 ms, 1.2e-4 at 0.5 ms), omega_d' with those of omega_d to 1e-4; without the gains' own time
    derivatives (the schedule frozen at each instant) the gap is more than 100 times larger."""
    sc, obj, _ = scheduled
    knots = {
        "k_rho": jnp.array([0.4, -0.3, 0.2, 0.0, -0.5]),
        "k_nu": jnp.array([-0.2, 0.3, 0.1, -0.4, 0.2]),
        "k0": jnp.array([0.5, -0.5, 0.3, 0.2, -0.1]),
    }
    gains = obj.gain_map(obj.gain_map.theta0() | knots)
    fine = load("tune-sf", ["simulation.duration=1.5", "simulation.dt=0.001", "simulation.output_dt=0.001"])
    params = dataclasses.replace(fine.params, gains=gains)  # with_gains keeps the loop's own pytree: no schedule
    loop = fine.loop
    run = jax.jit(lambda p: rollout(loop, p, fine.initial))(params)
    args = control_args(params)
    law = jax.jit(jax.vmap(lambda t, x: loop.controller.law(args, exact_measurement(t, x), None)))(run.ts, run.x)
    h = 1e-3
    R_d, omega_d, omega_d_dot = (np.asarray(a) for a in (law.R_d, law.omega_d, law.omega_d_dot))
    inner = slice(50, -50)  # from 0.05 s on, away from the start's transient and the ends

    def richardson(x):
        """(4 D(h) - D(2h)) / 3 of central differences: an O(h^4) derivative at samples 2 .. T-3."""
        return (4.0 * (x[3:-1] - x[1:-3]) / (2 * h) - (x[4:] - x[:-4]) / (4 * h)) / 3.0

    dR = richardson(R_d)
    fd = np.einsum("tji,tjk->tik", R_d[2:-2], dR)  # R_d^T R_d'
    fd = np.stack([fd[:, 2, 1], fd[:, 0, 2], fd[:, 1, 0]], axis=1)
    gap = np.max(np.abs(fd - omega_d[2:-2])[inner])
    assert gap < 1e-6
    np.testing.assert_allclose(richardson(omega_d)[inner], omega_d_dot[2:-2][inner], atol=1e-4)
    frozen = jax.jit(jax.vmap(lambda t, x: _frozen_omega_d(loop.controller, args, t, x)))(run.ts, run.x)
    assert np.max(np.abs(fd - np.asarray(frozen)[2:-2])[inner]) > 100 * gap
    nested = jax.jit(jax.vmap(lambda t, x: _nested_omega_d(loop.controller, args, t, x)))(run.ts, run.x)
    for closed, jvp in zip((omega_d, omega_d_dot), nested, strict=True):  # Appendix A's closed form: the jvps' numbers
        np.testing.assert_allclose(closed, np.asarray(jvp), rtol=0, atol=1e-12 * np.max(np.abs(closed)))


def _nested_omega_d(controller, args, t, x):
    """(omega_d, omega_d') by nested jvps of R_d = (3.11) of f_d along the error flow that carries the time (the
    scheduled gains move with it): the autodiff oracle of the law's closed form."""
    y = exact_measurement(t, x)
    ref = reference_state(args.reference.path, args.model, t)
    z, Q = controller.error_state(ref, y, scheduled=True), ref.R_r.T @ y.R
    R_d = lambda z_: minimal_rotation(controller.desired_direction(args, z_))  # noqa: E731
    R, dR, ddR = flow_derivatives(R_d, z, controller.error_flow(args, ref, Q, y.omega), 2)
    return so3.vee(R.T @ dR), so3.vee(R.T @ ddR)


def _frozen_omega_d(controller, args, t, x):
    """omega_d with the schedule's time fixed at t (its factors constant): what a law that ignored the gains' own
    time derivatives would feed forward."""
    g = args.gains
    frozen = dataclasses.replace(g.at(t), schedule=None)
    return controller.law(dataclasses.replace(args, gains=frozen), exact_measurement(t, x), None).omega_d


@pytest.mark.parametrize(
    "schedule, message",
    [
        ({"gains": ["k_rho"], "knots": 0}, r"knots = 0 must be an integer >= 1"),
        ({"gains": ["K_omega"], "knots": 4}, r"'K_omega' cannot be scheduled; choose among"),
        ({"gains": ["k_rho"], "knots": 4, "over": "space"}, r"over = 'space' is unknown"),
        ({"gains": ["k_rho"], "knot": 4}, r"unknown key\(s\) \['knot'\]"),
        ({"gains": "k_rho", "knots": 4}, r"gains = 'k_rho' must be a list of gain names"),
    ],
)
def test_bad_schedules_are_refused_by_name(schedule, message):
    with pytest.raises(ValueError, match=message):
        load("tune-sf", [f"tuning.gain_schedule={_toml(schedule)}"])


def test_schedules_need_what_they_schedule():
    with pytest.raises(ValueError, match=r"'k_rho' is not tuned: add it to \[tuning\] tune"):
        load("tune-sf", ["tuning.tune=['k_nu']", "tuning.gain_schedule={gains = ['k_rho'], knots = 3}"])
    with pytest.raises(ValueError, match=r"schedules one drone's state-feedback gains"):
        load("tune-of", ["tuning.gain_schedule={gains = ['k_rho'], knots = 3}"])
    hover = load({"trajectory": {"kind": "hover"}, "tuning": {"gain_schedule": {"gains": ["k_rho"], "knots": 3}}})
    with pytest.raises(ValueError, match=r"over = 'phase' needs a periodic path"):
        make_objective(hover, hover.tuning())


def _toml(d: dict) -> str:
    parts = []
    for k, v in d.items():
        value = repr(v).replace("'", '"') if not isinstance(v, list) else "[" + ", ".join(f'"{x}"' for x in v) + "]"
        parts.append(f"{k} = {value}")
    return "{" + ", ".join(parts) + "}"


def test_export_refuses_what_it_does_not_write_and_evaluate_flies_it(tmp_path):
    """export writes no estimator constants: a tune JSON with them is refused (rather than misreported), while
    evaluate flies them, and a gain schedule too."""
    import json

    from jaxquad.app.export import read_tune_json
    from jaxquad.app.scenario import load_with_gains
    from jaxquad.studies.tuning.gain_map import gain_table

    sc = load("mambo-6.1")
    base = {"scenario": sc.resolved | {"name": sc.name}, "tuned_gains": gain_table(sc.params.gains)}
    schedule = {"over": "phase", "periodic": True, "span_s": 2 * np.pi, "values": {"k_rho": [1.8, 2.0]}}
    estimator = {"initial": {"velocity_process_noise": 0.09}, "tuned": {"velocity_process_noise": 0.2}}
    for name, extra in (("schedule", {"gain_schedule": schedule}), ("estimator", {"estimator": estimator})):
        (tmp_path / f"{name}.json").write_text(json.dumps(base | extra))
    with pytest.raises(ValueError, match=r"which export does not write yet"):
        read_tune_json(str(tmp_path / "estimator.json"))
    gains = load_with_gains("mambo-6.1", [], str(tmp_path / "schedule.json")).params.gains
    np.testing.assert_allclose(float(gains.at(jnp.asarray(np.pi)).k_rho), 2.0, rtol=1e-14)  # the second knot
    flown = load_with_gains("mambo-6.1", [], str(tmp_path / "estimator.json"))
    assert flown.resolved["estimator"]["velocity_process_noise"] == 0.2


def test_a_tuned_schedule_flies_again_from_its_json(scheduled, tmp_path):
    """The tune JSON's gain_schedule (each gain's values at its knots) read back by evaluate and simulate --gains
    gives the gains the tuning flew at every instant, to rounding."""
    import json

    from jaxquad.app.scenario import load_with_gains
    from jaxquad.studies.tuning.gain_map import gain_table
    from jaxquad.studies.tuning.result import _schedule_table

    sc, obj, _ = scheduled
    theta = obj.gain_map.theta0() | {
        "k_rho": jnp.linspace(-0.3, 0.4, 5),
        "k_nu": jnp.asarray([0.1, -0.2, 0.3, 0.0, 0.2]),
        "k0": jnp.linspace(0.2, -0.1, 5),
    }
    gains = obj.gain_map(theta)
    doc = {
        "scenario": sc.resolved | {"name": sc.name},
        "tuned_gains": gain_table(gains),
        "gain_schedule": _schedule_table(obj, theta),
    }
    (tmp_path / "tune.json").write_text(json.dumps(doc))
    flown = load_with_gains("tune-sf", ["simulation.duration=4.0"], str(tmp_path / "tune.json")).params.gains
    for t in np.linspace(0.0, 7.0, 15):
        a, b = gains.at(jnp.asarray(t)), flown.at(jnp.asarray(t))
        for n in ("k_rho", "k_nu", "k0", "K_R", "K_omega"):
            np.testing.assert_allclose(np.asarray(getattr(b, n)), np.asarray(getattr(a, n)), rtol=1e-13)


def test_the_matlab_export_of_a_schedule_is_the_spline_of_the_log_knots(scheduled):
    """export --matlab writes each scheduled gain's knot table and NAME_at(t) = exp(csape(knot times, log values)):
    that recipe, rebuilt with scipy's CubicSpline of the same end conditions (periodic over the circle's period),
    is the gains the tuning flies (to 1e-12), and --toml refuses a schedule."""
    from jaxquad.app.export import gains_toml, matlab_script
    from jaxquad.studies.tuning.gain_map import gain_table
    from jaxquad.studies.tuning.result import _schedule_table

    sc, obj, _ = scheduled
    theta = obj.gain_map.theta0() | {"k_rho": jnp.linspace(-0.3, 0.4, 5), "k0": jnp.asarray([0.1, -0.2, 0.3, 0.0, 0.2])}
    gains = obj.gain_map(theta)
    sch = _schedule_table(obj, theta)
    doc = {"scenario": sc.resolved | {"name": sc.name}, "tuned_gains": gain_table(gains), "gain_schedule": sch}
    text = matlab_script(doc)
    assert "k_rho_pp = csape([k_rho_knot_t " in text and "'periodic');" in text and "k0_at = @(t)" in text
    span, knots = sch["span_s"], np.asarray(sch["knot_times_s"])
    for name in ("k_rho", "k0"):
        v = np.log(np.asarray(sch["values"][name]))
        S = CubicSpline(np.append(knots, span), np.append(v, v[0]), bc_type="periodic")
        for t in np.linspace(0.0, 2.5 * span, 11):
            flown = float(getattr(gains.at(jnp.asarray(t)), name))
            np.testing.assert_allclose(np.exp(S(t % span)), flown, rtol=1e-12)
    with pytest.raises(ValueError, match="no \\[gains\\] key holds"):
        gains_toml(doc)
