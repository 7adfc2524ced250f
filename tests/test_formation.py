"""Formations (jaxquad.control.formation): with no graph every drone is the single-drone loop on its offset path, in
continuous time (PID drones saturated per term) and in the 5 ms loop; the exact feed-forward is the time derivative of
R_d along the flight; coupling lowers the formation error of formation-distinct-4; the formation objective's gradient
in k_c; sweeps, the CLI's outputs and the bad inputs."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.app.cli import main
from jaxquad.app.scenario import ScenarioError, load
from jaxquad.control.base import ControlArgs
from jaxquad.control.formation import adjacency
from jaxquad.control.state_feedback import StateFeedback
from jaxquad.core.so3 import vee
from jaxquad.model.dynamics import PlantState
from jaxquad.model.reference import InfeasiblePathError, OffsetPath, circle, offset_path
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.batch import run_batch
from jaxquad.sim.rollout import make_loop, rollout
from jaxquad.sim.sampled import initial_carry
from jaxquad.sim.settings import LoopParams
from jaxquad.studies.sweep import sweep, with_gains
from jaxquad.studies.tuning import draw_batch, make_objective

RK4 = ["simulation.solver='rk4'", "simulation.dt=0.01", "simulation.output_dt=0.05"]


def drone(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def alone(scenario, i) -> tuple[LoopParams, PlantState]:
    """Drone i of a formation scenario as a drone alone: its own gains (no coupling), model, plant and offset path."""
    p = scenario.params
    gains = dataclasses.replace(drone(p.gains, i), k_c=None, k_cv=None)
    return LoopParams(
        gains=gains, plant=drone(p.plant, i), model=drone(p.model, i), reference=drone(p.reference, i)
    ), drone(scenario.initial, i)


def test_offsets_turn_with_the_reference_attitude():
    """rho_r,i = rho_r + R_r d with the base reference's own R_r (3.11); a zero offset is the base path bit for bit."""
    base = circle()
    d = jnp.array([0.3, -0.2, 0.1])
    from jaxquad.model.params import mambo
    from jaxquad.model.reference import reference_state

    ref = reference_state(base, mambo(), jnp.asarray(0.7))
    np.testing.assert_allclose(
        np.asarray(offset_path(base, d, 9.81).position(jnp.asarray(0.7))),
        np.asarray(ref.rho_r + ref.R_r @ d),
        rtol=0,
        atol=1e-15,
    )
    zero = OffsetPath(base=base, offset=jnp.zeros(3), g=jnp.asarray(9.81))
    assert np.array_equal(np.asarray(zero.position(jnp.asarray(0.7))), np.asarray(base.position(jnp.asarray(0.7))))


def test_adjacency_of_the_named_graphs_and_edges():
    np.testing.assert_array_equal(adjacency(4, "ring"), [[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]])
    np.testing.assert_array_equal(adjacency(3, "complete"), np.ones((3, 3)) - np.eye(3))
    np.testing.assert_array_equal(adjacency(3, "none"), np.zeros((3, 3)))
    np.testing.assert_array_equal(adjacency(3, edges=[[0, 2]]), [[0, 0, 1], [0, 0, 0], [1, 0, 0]])


def test_graph_none_is_every_drone_alone_in_continuous_time():
    """PID drones saturated per term (the formation's integral states per drone): with no graph each is its drone
    alone; the same drones coupled on a ring (the same program: the graph is an array leaf) fly."""
    over = [
        *RK4,
        "simulation.duration=3.0",
        "controller.saturation='separate'",
        "controller.integral='position'",
        "gains.k_int=0.3",
    ]
    sc = load("formation-distinct-4", [*over, "formation.graph='none'"])
    run = run_batch(*sc.rollout_arguments(sc.params, sc.initial_batch()), keep_states=True)
    assert run.controller_state.shape == (1, sc.simulation.n_outputs, 4, 3)  # (member, time, drone, xi)
    fly = jax.jit(lambda p, x: rollout(make_loop(sc.controller.drone, sc.simulation), p, x))
    for i in range(sc.controller.drones):
        r = fly(*alone(sc, i))
        np.testing.assert_allclose(np.asarray(run.x.rho[0, :, i]), np.asarray(r.x.rho), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(run.x.R[0, :, i]), np.asarray(r.x.R), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(run.series.f[0, :, i]), np.asarray(r.series.f), rtol=1e-12)
        np.testing.assert_allclose(
            np.asarray(run.controller_state[0, :, i]), np.asarray(r.controller_state), atol=1e-12
        )
    ring = load("formation-distinct-4", [*over, "formation.graph='ring'"])
    run = run_batch(*ring.rollout_arguments(ring.params, ring.initial_batch()))
    assert not np.any(np.asarray(run.metrics.diverged)) and float(run.formation.mean_formation_error[0]) > 0


def test_graph_none_is_every_drone_alone_in_the_5ms_loop_and_each_has_its_own_noise():
    """Mambo sensors and estimator per drone: without noise each drone is its single-drone sampled loop; with noise,
    the drones' estimation errors differ (each its own noise stream)."""
    over = [
        "simulation.duration=1.0",
        "simulation.output_dt=0.05",
        "sampling.sensors='mambo'",
        "formation.graph='none'",
    ]
    quiet = load("formation-3", [*over, "sampling.noise_scale=0.0"])
    run = run_batch(*quiet.rollout_arguments(quiet.params, quiet.initial_batch()), keep_states=True)
    single = make_loop(StateFeedback(), quiet.simulation, quiet.sampling, quiet.hardware)
    fly = jax.jit(lambda p, x, k: rollout(single, p, x, key=k))
    for i in range(3):
        r = fly(*alone(quiet, i), quiet.noise_keys()[0])
        np.testing.assert_allclose(np.asarray(run.x.rho[0, :, i]), np.asarray(r.x.rho), rtol=0, atol=1e-12)
    # At rest on the ground the three drones (same mass, level, z = 0) read the same without noise: only their own
    # noise streams tell their first readings apart.
    for scale, differ in ((0.0, False), (1.0, True)):
        sc = load("formation-3", [*over, f"sampling.noise_scale={scale}"])
        first = initial_carry(
            sc.controller, sc.sampling, sc.params, sc.hardware, sc.initial, sc.noise_keys()[0], fleet=sc.fleet
        ).pending
        for reading in (first.accel, first.gyro):
            r = np.asarray(reading)
            assert (
                (np.min(np.abs(r[0] - r[1])) > 0 and np.min(np.abs(r[1] - r[2])) > 0)
                if differ
                else np.array_equal(r[0], r[1])
            )


def test_the_exact_feedforward_is_the_derivative_of_R_d_along_the_formation_and_states_is_not():
    """Along a flight of formation-distinct-4 on its nominal plant (exact feed-forward), omega_d and omega_d' of each
    law against the derivatives of R_d and omega_d: central differences at h and 2h on the same samples,
    Richardson-extrapolated (error O(h^4)); relative to the largest |omega_d|, |omega_d'|. R_d is the same for both
    laws. Plain central differences at h = 0.5 ms leave 6e-6 and 4e-5 for the exact law (a quarter of that at h / 2:
    the O(h^2) truncation, as for the drones flown alone); the states law is off by 66 % and 24 % while the
    neighbours accelerate."""
    h = 5e-4
    sc = load(
        "formation-distinct-4",
        ["simulation.solver='rk4'", f"simulation.dt={h}", f"simulation.output_dt={h}", "simulation.duration=0.4"],
    )
    run = run_batch(*sc.rollout_arguments(sc.params, sc.initial_batch()), keep_states=True)
    p, k = sc.params, np.arange(20, 780, 40)
    rate = lambda X: (4 * (X[k + 1] - X[k - 1]) / (2 * h) - (X[k + 2] - X[k - 2]) / (4 * h)) / 3  # noqa: E731

    def errors(ctrl) -> tuple[float, float]:
        args = ControlArgs(p.gains, p.model, p.reference)
        terms = jax.jit(jax.vmap(lambda t, x: ctrl.law(args, exact_measurement(t, x), jnp.zeros((4, 0)))))(
            run.ts[0], drone(run.x, 0)
        )
        R_d, w, dw = np.asarray(terms.R_d), np.asarray(terms.omega_d), np.asarray(terms.omega_d_dot)
        w_fd = np.asarray(jax.vmap(jax.vmap(lambda a, b: vee(a.T @ b)))(R_d[k], rate(R_d)))
        return (
            float(np.max(np.abs(w[k] - w_fd)) / np.max(np.abs(w[k]))),
            float(np.max(np.abs(dw[k] - rate(w))) / np.max(np.abs(dw[k]))),
        )

    exact = errors(sc.controller)
    states = errors(dataclasses.replace(sc.controller, feedforward="states"))
    assert exact[0] < 1e-8 and exact[1] < 1e-7, exact
    assert states[0] > 0.1 and states[1] > 0.1, states


def test_coupling_lowers_the_formation_error_of_distinct_drones():
    coupled = load("formation-distinct-4")
    runs = {}
    for graph in ("complete", "none"):
        sc = load("formation-distinct-4", [f"formation.graph='{graph}'"])
        runs[graph] = run_batch(*sc.rollout_arguments(sc.params, sc.initial_batch()))
    c, n = runs["complete"], runs["none"]
    assert float(c.formation.mean_formation_error[0]) < 0.7 * float(n.formation.mean_formation_error[0])
    for r in (c, n):
        assert not np.any(np.asarray(r.metrics.diverged))
        assert np.all(np.asarray(r.metrics.final_position_error) < 1e-5)  # every drone converges
    assert float(c.formation.min_distance[0]) > coupled.resolved["formation"]["collision_distance"]
    assert float(c.formation.final_formation_error[0]) < 1e-8


def test_the_formation_objective_gradient_in_k_c_and_k_cv_matches_central_differences():
    """The formation objective is, per member, the mean over the drones of their J (trapezoid mean error + w times
    the settling surrogate) plus formation_weight times the time-averaged formation error, written out here in numpy
    from each member's own rollout; its gradient in the coupling gains matches central differences. Each member's
    mean_formation_error, which the validation reports, is the same time average."""
    from jaxquad.studies.tuning.objective import settling_surrogate

    sc = load("formation-distinct-4", [*RK4, "simulation.duration=2.0"])
    cfg = sc.tuning({"tune": ["k_c", "k_cv"], "formation_weight": 1.0, "batch": 2})
    objective, batch = make_objective(sc, cfg), draw_batch(sc, cfg, 2, 0)
    value_and_grad = jax.jit(jax.value_and_grad(lambda theta: objective(theta, batch), has_aux=True))  # one program
    theta = objective.gain_map.theta0()
    (J, members), grad = value_and_grad(theta)

    def average(ts, y):
        return np.trapezoid(np.asarray(y), np.asarray(ts), axis=0) / float(ts[-1] - ts[0])

    runs = run_batch(objective.loop, objective.params, batch.x0)  # each member's own rollout, in one program
    by_hand, formation = [], []
    for b in range(2):
        ts, e = runs.ts[b], runs.series.position_error[b]
        S = [float(settling_surrogate(ts, e[:, i], width=objective.settling_width)) for i in range(e.shape[1])]
        drones = average(ts, e) + cfg.settling_weight * np.asarray(S)
        formation.append(average(ts, runs.formation.formation_error[b]))
        by_hand.append(np.mean(drones) + cfg.formation_weight * formation[-1])
    assert e.shape[1] == 4 and min(formation) > 1e-3
    np.testing.assert_allclose(float(J), np.mean(by_hand), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(members["mean_formation_error"]), formation, rtol=1e-12)
    h = 1e-5
    for name in ("k_c", "k_cv"):
        up, down = (value_and_grad({**theta, name: theta[name] + s})[0][0] for s in (h, -h))
        assert np.isfinite(float(grad[name])) and abs(float(grad[name])) > 1e-4
        np.testing.assert_allclose(float(grad[name]), float((up - down) / (2 * h)), rtol=1e-6)


def test_a_swept_gain_sets_every_drones_value():
    gains = load("formation-distinct-4").params.gains
    out = with_gains(gains, ("k1", "k_c", "K_omega"), jnp.array([0.5, 3.0, 2.0]))
    np.testing.assert_array_equal(np.asarray(out.k[:, 0]), [0.5] * 4)
    np.testing.assert_array_equal(np.asarray(out.k[:, 1:]), np.asarray(gains.k[:, 1:]))
    np.testing.assert_array_equal(np.asarray(out.k_c), [3.0] * 4)
    np.testing.assert_allclose(np.asarray(out.K_omega), 2.0 * np.asarray(gains.K_omega), rtol=1e-15)  # each its own J


def test_a_sweep_over_k_c_reports_the_formation_columns():
    sc = load("formation-3", [*RK4, "simulation.duration=2.0"])
    doc = sweep(sc, {"gains": {"k_c": [0.5, 2.0]}}, progress=False)
    rows = doc["points"]
    assert [r["k_c"] for r in rows] == [0.5, 2.0]
    assert all(r["mean_formation_error_mean"] > 0 and r["min_distance_mean"] > 0 for r in rows)
    assert rows[1]["mean_formation_error_mean"] < rows[0]["mean_formation_error_mean"]


def test_simulate_writes_the_formation_section_its_plot_and_animation(tmp_path, capsys):
    out = tmp_path / "f3"
    rk4 = [a for o in RK4 for a in ("--set", o)]
    assert (
        main(
            [
                "simulate",
                "formation-3",
                *rk4,
                "--set",
                "simulation.duration=2.0",
                "--json",
                f"{out}.json",
                "--plot",
                f"{out}.png",
                "--animation",
                f"{out}.gif",
            ]
        )
        == 0
    )
    doc = json.loads(out.with_suffix(".json").read_text())
    f = doc["formation"]
    assert f["drones"] == 3 and f["graph"] == "ring" and f["feedforward"] == "exact"
    assert len(f["per_drone"]["mean_position_error"]) == 3 and len(f["formation_error"]) == len(doc["t"])
    assert f["min_distance"] > 0.5 and f["collisions"] == 0
    assert out.with_suffix(".png").stat().st_size > 0 and out.with_suffix(".gif").stat().st_size > 0
    assert "mean formation error" in capsys.readouterr().out


@pytest.mark.parametrize(
    "overrides, error, match",
    [
        (
            ["formation.offsets=[[0.0, 0.0, 0.0]]"],
            ScenarioError,
            r"offsets must list one \[dx, dy, dz\] per drone, 3 in all; got 1",
        ),
        (["formation.edges=[[0, 3]]", "formation.graph='ring'"], ScenarioError, "either graph or edges"),
        (["formation.graph='star'"], ScenarioError, "unknown graph 'star'"),
        (["formation.drones=1"], ScenarioError, r"drones = 1 must be an integer >= 2"),
        (["formation.feedforward='guess'"], ScenarioError, "feedforward = 'guess' is unknown"),
        (["formation.collision_distance=-1.0"], ScenarioError, "collision_distance = -1.0"),
        (["controller.kind='output'"], ScenarioError, "state feedback"),
        (["wind.kind='turbulence'"], ScenarioError, "turbulence"),
        (["plant.mass=0.07"], ScenarioError, r"\[plant\] mass is per drone"),
        (["gains.k_c=0.0"], ScenarioError, "gain k_c must be positive"),
        (["tuning.mass=0.1"], ScenarioError, "domain randomisation of formations"),
        (["sweep.trajectory.radius=[1.0, 2.0]"], ScenarioError, r"\[sweep.trajectory\] moves one drone's path"),
        (["convergence.samples=100"], ScenarioError, r"\[convergence\] studies one drone's closed loop"),
        (["model.inertia=[1.0, 2.0]"], ScenarioError, r"\[model\] inertia \(a formation's drones scale its diagonal\)"),
        (["model.mass=0.0"], ScenarioError, r"\[model\] mass = 0.0 must be a positive number"),
    ],
)
def test_bad_formations(overrides, error, match):
    with pytest.raises(error, match=match):
        load("formation-3", overrides)


def test_an_edge_to_a_missing_drone_and_bad_drone_tables():
    raw = load("formation-3").resolved
    edges = {**raw, "formation": {k: v for k, v in raw["formation"].items() if k not in ("graph", "drone")}}
    with pytest.raises(
        ScenarioError, match=r"edge \[0, 3\] names a drone that does not exist: the formation has drones 0 to 2"
    ):
        load({**edges, "formation": {**edges["formation"], "edges": [[0, 1], [0, 3]]}})
    with pytest.raises(ScenarioError, match=r"edges = 3 must be a list of pairs"):
        load({**edges, "formation": {**edges["formation"], "edges": 3}})
    with pytest.raises(ScenarioError, match=r"must be none or one table per drone, 3 in all; got 2 tables"):
        load({**edges, "formation": {**edges["formation"], "drone": [{}, {}]}})
    with pytest.raises(ScenarioError, match=r"\[\[formation.drone\]\] 1: mass = -0.05 must be a positive number"):
        load({**edges, "formation": {**edges["formation"], "drone": [{}, {"mass": -0.05}, {}]}})


def test_one_drone_work_refuses_a_formation(tmp_path):
    with pytest.raises(
        ValueError, match="--stiffness studies one drone's closed loop; formation-3 flies a formation of 3"
    ):
        main(["--debug", "simulate", "formation-3", "--stiffness"])
    with pytest.raises(ValueError, match="study sample-time studies one drone's closed loop"):
        main(["--debug", "study", "sample-time", "formation-3"])
    tune = tmp_path / "tune.json"
    tune.write_text(json.dumps({"scenario": load("formation-3").resolved, "tuned_gains": {"k_rho": [1.8, 1.8, 1.8]}}))
    with pytest.raises(ValueError, match="holds a formation's gains, one set per drone"):
        main(["--debug", "export", str(tune), "--toml", str(tmp_path / "g.toml")])


def test_coupling_keys_need_a_formation():
    with pytest.raises(ScenarioError, match=r"\[gains\] k_c couples a formation's drones: add a \[formation\] section"):
        load("thesis-6.1", ["gains.k_c=1.0"])
    with pytest.raises(ScenarioError, match="formation_weight = 1.0 weighs a formation's error"):
        load("thesis-6.1", ["tuning.formation_weight=1.0"])
    with pytest.raises(ScenarioError, match="'k_c' couples a formation's drones: it needs a \\[formation\\] section"):
        load("thesis-6.1", ["tuning.tune=['k_c']"])


def test_per_drone_tuning_gives_each_drone_its_own_parameters():
    """[tuning] per_drone: theta has the drone axis on every tuned name but the coupling gains (formation-distinct-16:
    16 drones), theta = 0 gives the starting gains exactly, and a step on drone 5's k_rho and k2 changes drone 5's
    gains alone (one factor otherwise moves all 16); without a formation it is refused."""
    from jaxquad.studies.tuning import GainMap

    sc = load("formation-distinct-16")
    cfg = sc.tuning({"per_drone": True})
    gm = GainMap(initial=sc.params.gains, tuned=cfg.tuned, drones=16, per_drone=True)
    theta = gm.theta0()
    assert theta["k_rho"].shape == (16,) and theta["K_omega"].shape == (16, 3) and theta["k_c"].shape == ()
    assert sum(np.size(v) for v in theta.values()) == 12 * 16 + 2  # k_rho, k_nu, k0, k (3), K_omega, K_R (3 each)
    same = gm(theta)
    for name in ("k_rho", "k", "K_omega", "k_c"):
        np.testing.assert_array_equal(np.asarray(getattr(same, name)), np.asarray(getattr(sc.params.gains, name)))
    step = theta | {"k_rho": theta["k_rho"].at[5].set(0.1), "k2": theta["k2"].at[5].set(-0.2)}
    moved = gm(step)
    dk_rho = np.asarray(moved.k_rho) / np.asarray(sc.params.gains.k_rho)
    dk = np.asarray(moved.k) / np.asarray(sc.params.gains.k)
    np.testing.assert_allclose(dk_rho, np.where(np.arange(16) == 5, np.exp(0.1), 1.0), rtol=1e-15)
    np.testing.assert_allclose(dk[:, 1], np.where(np.arange(16) == 5, np.exp(-0.2), 1.0), rtol=1e-15)
    np.testing.assert_array_equal(dk[:, [0, 2]], 1.0)
    shared = GainMap(initial=sc.params.gains, tuned=cfg.tuned, drones=16)
    assert shared.theta0()["k_rho"].shape == () and np.all(
        np.asarray(shared(shared.theta0() | {"k_rho": 0.1}).k_rho) / np.asarray(sc.params.gains.k_rho) > 1.1
    )
    with pytest.raises(ScenarioError, match=r"per_drone = true tunes each drone of a formation apart: it needs"):
        load("thesis-6.1", ["tuning.per_drone=true"])


def test_an_infeasible_drone_is_named():
    """On the lemniscate [a cos wt, (a/2) sin 2wt, -h] the base path crosses its centre at w t = pi/2 without
    acceleration, and R_r e3 = r, the thrust direction, bends there with r3'' = -|rho_r'''|^2 / g^2 = -17 a^2 w^6 / g^2.
    An offset d = (0, 0, dz) moves by dz r: its downward acceleration -dz r3'' exceeds g for dz < -g^3 / (17 a^2 w^6),
    -4.88 m at w = 1.5 rad/s. Drone 1 at dz = -8 m would have to fly upside down there (t = pi / 3 s); at -4 m every
    drone is feasible."""
    over = ["trajectory.kind='lemniscate'", "trajectory.rate=1.5"]
    load("formation-3", [*over, "formation.offsets=[[0.0, 0.0, 0.0], [0.0, 0.0, -4.0], [0.3, 0.0, 0.0]]"])
    with pytest.raises(
        InfeasiblePathError,
        match=r"drone 1 \(offset \[0.0, 0.0, -8.0\], mass 0.063 kg\): infeasible "
        r"path: r33 = -1 <= -1 at t = 1.0472 s",
    ):
        load("formation-3", [*over, "formation.offsets=[[0.0, 0.0, 0.0], [0.0, 0.0, -8.0], [0.3, 0.0, 0.0]]"])


def test_the_formation_error_is_the_mean_over_pairs_for_four_drones():
    """formation_metrics against a loop over the six pairs of four drones written out here: the mean over pairs
    of ||(rho_i - rho_j) - (rho_r,i - rho_r,j)|| (a sum, or one pair, would differ), its time average by the
    trapezoid rule, and the least distance between two drones."""
    from jaxquad.sim.metrics import formation_metrics

    rng = np.random.default_rng(4)
    ts = np.linspace(0.0, 2.0, 9)
    rho, rho_r = rng.normal(size=(9, 4, 3)), rng.normal(size=(9, 4, 3))
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    error = np.array(
        [
            np.mean([np.linalg.norm((r[i] - r[j]) - (q[i] - q[j])) for i, j in pairs])
            for r, q in zip(rho, rho_r, strict=True)
        ]
    )
    distance = np.array([min(np.linalg.norm(r[i] - r[j]) for i, j in pairs) for r in rho])
    m = formation_metrics(jnp.asarray(ts), jnp.asarray(rho), jnp.asarray(rho_r))
    np.testing.assert_allclose(m.formation_error, error, rtol=1e-13)
    np.testing.assert_allclose(m.mean_formation_error, np.trapezoid(error, ts) / 2.0, rtol=1e-13)
    assert float(m.min_distance) == pytest.approx(distance.min(), rel=1e-13)
    assert float(m.min_distance_time) == ts[np.argmin(distance)]
