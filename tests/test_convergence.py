"""The convergence study: Haar-uniform attitudes, starts that have the errors they claim, the criterion against an
independent reading of simulated flights, resume, and the equilibria."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.app.cli import main
from jaxquad.app.report import run_scenario
from jaxquad.app.scenario import load
from jaxquad.control.base import ControlArgs
from jaxquad.core import so3
from jaxquad.model.sensors import exact_measurement
from jaxquad.studies import convergence as cv

SMALL = {"samples": 160, "chunk": 64, "seed": 3}
"""A study of 160 starts in three chunks of 64 (the last wraps round)."""
SHORT = ["simulation.duration=12.0", "simulation.dt=0.02", "simulation.output_dt=0.1"]
"""convergence-sf over 12 s at RK4 20 ms: every test here flies this program."""


def _short():
    return load("convergence-sf", SHORT)


@pytest.fixture(scope="module")
def study():
    sc = _short()
    return sc, cv.convergence(sc, SMALL, progress=False)


def test_haar_attitudes_are_uniform_on_so3():
    """Haar measure: the rotation angle has the CDF (theta - sin theta) / pi, and E[R] = 0."""
    n = 20000
    R = np.asarray(cv.haar(jax.random.PRNGKey(0), n))
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    theta = np.sort(np.asarray(jax.vmap(so3.rotation_angle)(jnp.asarray(R))))
    cdf = (theta - np.sin(theta)) / np.pi
    ks = np.max(np.abs(cdf - np.arange(1, n + 1) / n))
    assert ks < 1.63 / np.sqrt(n), ks  # the 1 % critical value of Kolmogorov-Smirnov
    # ... which a uniform ball in axis-angle coordinates fails
    ball = np.sort(np.pi * np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (n,))) ** (1 / 3))
    assert np.max(np.abs((ball - np.sin(ball)) / np.pi - np.arange(1, n + 1) / n)) > 10 * ks
    assert np.max(np.abs(R.mean(axis=0))) < 5 / np.sqrt(n)


@pytest.mark.parametrize("preset", ["convergence-sf", "convergence-of"])
def test_every_start_has_the_errors_it_claims(preset):
    """At t = 0 the controller's own R_e, omega_e and the position and velocity errors are the drawn ones; the first
    three starts are the rotations by pi about e1, e2, e3 with no other error."""
    sc = load(preset)
    spec = sc.convergence({"samples": 64})
    R_e, d_rho, d_v, omega_e, kind = cv.error_starts(spec)
    ctrl, p = sc.controller, sc.params

    def check(R_e, d_rho, d_v, omega_e):
        x = cv.plant_start(ctrl, p, R_e, d_rho, d_v, omega_e)
        y = exact_measurement(jnp.zeros(()), x)
        args = ControlArgs(p.gains, p.model, p.reference)
        err = ctrl.errors(args, y, ctrl.init(args, y))
        return err.R_e, err.omega_e, jnp.linalg.norm(err.rho_e), jnp.linalg.norm(err.nu_e)

    got_R, got_w, rho_e, nu_e = jax.jit(jax.vmap(check))(R_e, d_rho, d_v, omega_e)
    np.testing.assert_allclose(got_R, R_e, atol=1e-12)
    np.testing.assert_allclose(got_w, omega_e, atol=1e-12)
    np.testing.assert_allclose(rho_e, np.linalg.norm(d_rho, axis=1), atol=1e-12)
    np.testing.assert_allclose(nu_e, np.linalg.norm(d_v, axis=1), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(R_e[:3]), [np.diag(d) for d in ((1, -1, -1), (-1, 1, -1), (-1, -1, 1))])
    for offsets in (d_rho, d_v, omega_e):  # the equilibria and their neighbours have no other error
        assert np.all(np.asarray(offsets[:27]) == 0) and np.all(np.linalg.norm(offsets[27:], axis=1) > 0)
    assert list(kind[:27]) == [0, 1, 2] + [3] * 8 + [4] * 8 + [5] * 8 and set(kind[27:]) == {6, 7}
    flips = jnp.repeat(R_e[:3], 8, axis=0)
    off = np.asarray(jax.vmap(lambda F, R: so3.rotation_angle(F.T @ R))(flips, R_e[3:27]))
    np.testing.assert_allclose(off, spec.perturbation, rtol=1e-9)  # each neighbour 1e-3 rad from its equilibrium
    stratified = np.asarray(jax.vmap(so3.rotation_angle)(R_e[kind == 6]))
    np.testing.assert_allclose(stratified, np.linspace(0.0, np.pi, spec.n_stratified), atol=1e-7)


CRITERION = {"tolerance": 0.01, "relative_tolerance": 0.01, "attitude_tolerance": 1e-3, "window": 0.1}
"""The default criterion as docs/scenarios.md states it: inside max(0.01 m, 1 % of the initial position error) and
1e-3 rad from some time on, and that time in the first 90 % of the horizon."""


def _criterion(ts, position, angle, diverged):
    """The criterion read independently from a flight's series (numpy, sample by sample)."""
    band = max(CRITERION["tolerance"], CRITERION["relative_tolerance"] * position[0])
    inside = (position <= band) & (angle <= CRITERION["attitude_tolerance"])
    since = None
    for i in range(len(ts)):
        if inside[i:].all():
            since = ts[i]
            break
    converged = since is not None and since <= ts[-1] - CRITERION["window"] * (ts[-1] - ts[0]) and not diverged
    return ("diverged" if diverged else "converged" if converged else "undecided"), (since if converged else None)


def test_outcomes_agree_with_simulate_flying_each_start(study):
    """100 random starts of the study (and the three equilibria) flown one by one through the simulate command's
    pipeline (the plant state given as [initial], the run read back from its series): the same outcome and time to
    converge, and so the same counts."""
    sc, doc = study
    spec = sc.convergence(SMALL)
    assert {k: getattr(spec, k) for k in CRITERION} == CRITERION
    R_e, d_rho, d_v, omega_e, _ = cv.error_starts(spec)
    x0 = jax.jit(jax.vmap(lambda *a: cv.plant_start(sc.controller, sc.params, *a)))(R_e, d_rho, d_v, omega_e)
    s = doc["per_start"]
    subset = [0, 1, 2, *np.random.default_rng(1).choice(np.arange(3, spec.samples), 100, replace=False).tolist()]
    counts = dict.fromkeys(cv.OUTCOMES, 0)
    for i in subset:
        initial = [f"initial.{k}={np.asarray(getattr(x0, k)[i]).tolist()!r}" for k in ("rho", "nu", "R", "omega")]
        run = run_scenario(load("convergence-sf", SHORT + initial))
        r = run.rollout
        ts, position, angle = (np.asarray(a[0]) for a in (r.ts, r.series.position_error, r.series.angle_R_e))
        outcome, since = _criterion(ts, position, angle, bool(r.metrics.diverged[0]))
        assert outcome == cv.OUTCOMES[s["outcome"][i]], (i, outcome)
        counts[outcome] += 1
        assert (since is None and np.isnan(s["time_to_converge"][i])) or since == pytest.approx(
            s["time_to_converge"][i]
        )
        np.testing.assert_allclose(position[-1], s["final_position_error"][i], rtol=1e-9, atol=1e-12)
    assert counts == {o: int(np.sum(s["outcome"][subset] == k)) for k, o in enumerate(cv.OUTCOMES)}
    assert sum(doc["counts"].values()) == spec.samples and len([n for n in counts.values() if n]) >= 2  # not all alike


def test_the_equilibria_are_held_then_left(study):
    """The rotations by pi about e1 and e2 turn the thrust downwards: the position runs off, and the attitude is
    pulled off pi through the translational loop. About e3 (the thrust still up) the loop holds R_e at pi until
    rounding errors grow out of the unstable equilibrium. Every start 1e-3 rad from any of them leaves it."""
    sc, doc = study
    spec = sc.convergence(SMALL)
    e1, e2, e3 = doc["equilibria"]
    for e in (e1, e2):
        assert e["start"]["outcome"] != "converged" and e["start"]["max_position_error"] > 1.0
    assert e3["start"]["time_at_start_angle"] > 1.0
    near = doc["per_start"]["class"] >= 3
    near &= doc["per_start"]["class"] <= 5
    assert np.all(doc["per_start"]["final_angle"][near] < spec.attitude_tolerance)  # every neighbour leaves pi


def test_on_a_hover_the_equilibria_are_held_for_the_whole_horizon():
    """Hovering, R_r = I and nothing moves the attitude off pi: all three equilibria stay there exactly and none
    converges (about e1 and e2 the drone falls, upside down, past the divergence bound)."""
    sc = load("convergence-sf", [*SHORT, "trajectory.kind='hover'", "trajectory.position=[0.0, 0.0, -1.5]"])
    doc = cv.convergence(sc, {"samples": 28, "chunk": 28}, progress=False)
    for e in doc["equilibria"]:
        assert e["start"]["time_at_start_angle"] == 12.0 and e["start"]["final_angle"] == pytest.approx(
            np.pi, abs=1e-12
        )
        assert e["start"]["outcome"] != "converged"
    assert [e["start"]["outcome"] for e in doc["equilibria"]] == ["diverged", "diverged", "undecided"]


def test_a_resumed_study_gives_the_same_numbers(study, tmp_path):
    """Stopped after its first chunk (its progress file cut back to one of three), then resumed: the same document."""
    sc, doc = study
    spec = sc.convergence(SMALL)
    cv.run_convergence(sc, spec, str(tmp_path), progress=False)
    path = tmp_path / "progress.npz"
    with np.load(path) as z:
        saved = {k: z[k] for k in z.files}
    cut = {k: (v.copy() if v.ndim else v) for k, v in saved.items()}
    for k in cv.RESULTS:
        cut[k][SMALL["chunk"] :] = False if cut[k].dtype == bool else np.nan
    cut["chunks_done"] = np.asarray(1)
    np.savez(path, **cut)
    resumed = cv.run_convergence(sc, spec, str(tmp_path), resume=True, progress=False)
    assert resumed["timing"]["chunks_this_session"] == 2
    for k in cv.RESULTS:
        np.testing.assert_array_equal(resumed["per_start"][k], doc["per_start"][k])
    assert resumed["counts"] == doc["counts"]
    assert [w["index"] for w in resumed["worst"]] == [w["index"] for w in doc["worst"]]


def test_the_command_writes_its_json_csv_and_plot(study, tmp_path, capsys):
    """`jaxquad study convergence` on the same starts: the JSON holds the issue's keys and the same counts."""
    sc, doc = study
    argv = [
        "study",
        "convergence",
        "convergence-sf",
        "--samples",
        "160",
        "--seed",
        "3",
        "--out",
        str(tmp_path),
        "--horizon",
        "12",
        "--set",
        "convergence.chunk=64",
        *[a for kv in SHORT[1:] for a in ("--set", kv)],
    ]
    assert main(argv) == 0
    got = json.loads((tmp_path / "convergence.json").read_text())
    for key in (
        "samples",
        "criterion",
        "fractions",
        "time_to_converge",
        "by_attitude_angle",
        "by_position_error",
        "worst",
        "timing",
        "equilibria",
    ):
        assert key in got, key
    assert got["counts"] == doc["counts"] and got["samples"] == 160
    assert sum(b["samples"] for b in got["by_attitude_angle"]) == 160
    assert (tmp_path / "convergence.png").read_bytes()[:4] == b"\x89PNG"
    assert len((tmp_path / "starts.csv").read_text().splitlines()) == 161
    assert "pi about e3: held for" in capsys.readouterr().out  # on the circle, rounding grows out of it


def test_the_adversarial_search_only_climbs_and_its_gradient_is_right(study):
    """From the two worst starts that did not diverge: J never falls, the end is classed, and the gradient that the
    search climbs matches central differences of J along a random direction."""
    from jaxquad.studies.convergence import adversarial as adv_module

    sc, doc = study
    spec = sc.convergence(SMALL)
    adv = cv.adversarial_search(sc, spec, doc, 2, steps=3)
    for r in adv["searches"]:
        assert np.all(np.diff(r["J_history"]) >= 0) and r["end"]["J"] >= r["start"]["J"]
        assert r["failure_class"] in cv.FAILURE_CLASSES and r["nonfinite_gradients"] == 0
        assert (r["failure_class"] == "near an undesired equilibrium") == (r["distance_to_nearest"] <= adv_module.NEAR)
    idx = adv_module.worst_starts(doc, 2)
    assert [r["index"] for r in adv["searches"]] == idx.tolist()
    R_e, d_rho, d_v, omega_e, _ = cv.error_starts(spec)
    base = cv.convergence_base(sc, spec)
    start = adv_module.starts_of(base, *(a[idx] for a in (R_e, d_rho, d_v, omega_e)))
    radii = jnp.asarray([spec.position, spec.velocity, spec.rate])
    rng = np.random.default_rng(0)
    theta = {k: 0.01 * rng.standard_normal((2, 3)) for k in ("phi", "d_rho", "d_v", "d_omega")}
    d = {k: rng.standard_normal((2, 3)) for k in theta}
    J, _, g, _ = adv_module.start_outcome(base, start, radii, theta, None)
    h = 1e-6
    plus, minus = ({k: theta[k] + s * h * d[k] for k in theta} for s in (1, -1))
    J_plus, J_minus = (adv_module.start_outcome(base, start, radii, th, None)[0] for th in (plus, minus))
    fd = (np.asarray(J_plus) - np.asarray(J_minus)) / (2 * h)
    np.testing.assert_allclose(sum(np.sum(np.asarray(g[k]) * d[k], axis=1) for k in d), fd, rtol=1e-5)


def test_a_comparison_counts_every_start_once(study, tmp_path):
    """compare() of a study with itself changes nothing; with two starts' outcomes swapped, exactly those two, each
    in its transition; and a tune JSON's gains reach the scenario they are compared on."""
    sc, doc = study
    same = cv.compare(doc, doc, "itself")
    assert same["changed"] == 0 and same["time_difference"]["max"] == 0.0
    assert sum(sum(row.values()) for row in same["transitions"].values()) == doc["samples"]
    other = {**doc, "per_start": {k: v.copy() for k, v in doc["per_start"].items()}}
    o = other["per_start"]["outcome"]
    i, j = int(np.flatnonzero(o == 0)[0]), int(np.flatnonzero(o != 0)[0])
    o[i], o[j] = o[j], o[i]
    got = cv.compare(doc, other, "swapped")
    assert got["changed"] == 2 and {s["index"] for s in got["changed_starts"]} == {i, j}
    assert got["transitions"]["converged"][cv.OUTCOMES[o[i]]] == 1
    tuned = tmp_path / "tuned.json"
    tuned.write_text(
        json.dumps(
            {"scenario": {"controller": {"kind": "state"}}, "tuned_gains": {"k_rho": 2.5, "K_R": [1e-3, 2e-3, 3e-3]}}
        )
    )
    from jaxquad.app.scenario import load_with_gains

    five = cv.criterion_of(load("convergence-5ms"), sc.convergence(SMALL))  # the base's starts, the 5 ms bands
    assert (five.samples, five.seed, five.chunk, five.tolerance, five.attitude_tolerance) == (160, 3, 64, 0.05, 0.05)
    flown = load_with_gains("convergence-sf", SHORT, str(tuned))
    assert flown.resolved["gains"]["k_rho"] == 2.5 and flown.resolved["gains"]["K_R"] == [1e-3, 2e-3, 3e-3]
    assert flown.name == "convergence-sf with the gains of tuned.json"
