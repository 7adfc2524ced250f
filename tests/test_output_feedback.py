"""The output-feedback controller of Section 5 against the independent reference (scipy Radau, no JAX), its
estimators, its Lyapunov functions and the Delta inconsistency of (5.19b)/(5.22) (docs/model.md sections 5 and 9)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad import load, simulate, so3
from jaxquad.analysis.lyapunov import diagnostics
from jaxquad.control.base import ControlArgs
from jaxquad.control.output_feedback import OutputFeedback
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.continuous import closed_loop_field

from .compiles import COMPILES
from .draws import random_plant_state, relative_gap

VARIANTS = {  # preset -> reference run
    "thesis-6.2": "of_circle",
    "thesis-6.2-exact": "of_circle_exact",
    "thesis-6.2-actual": "of_circle_nuhat_actual_A8",
}


@pytest.fixture(scope="module")
def runs():
    """The three variants over 30 s: one compiled program (the variants are array leaves of the controller), with the
    adaptive implicit kvaerno5 at rtol 1e-8 so that states compare with the reference to 2e-6 (the default ROS2 at 5 ms:
    tests/test_rosenbrock.py)."""
    out = {}
    for preset in VARIANTS:
        s = load(preset, ["simulation.solver='kvaerno5'"])
        before = COMPILES.count
        r = jax.block_until_ready(
            simulate(s.controller, s.simulation, s.params, s.initial, c0=s.controller_initial, observer=diagnostics)
        )
        out[preset] = (s, r, COMPILES.count - before)
    return out


def _at(run, t):
    return int(round(t / 0.01))


@pytest.mark.parametrize("preset", VARIANTS)
def test_thesis_6_2_matches_the_reference(runs, thesis_reference, preset):
    ref = thesis_reference["runs"][VARIANTS[preset]]
    _, r, _ = runs[preset]
    m = r.metrics
    assert not bool(m.diverged)
    assert float(m.mean_position_error) == pytest.approx(ref["mean_pos_err"], rel=1e-5)
    assert float(m.settling_time) == pytest.approx(ref["settling_time_2pct"], abs=2e-3)
    s = ref["samples"]
    for i, t in enumerate(s["t"]):
        j = _at(r, t)
        np.testing.assert_allclose(r.x.rho[j], s["rho"][i], atol=2e-6)
        np.testing.assert_allclose(r.x.R[j].ravel(), s["R"][i], atol=2e-6)
        np.testing.assert_allclose(r.controller_state.R_hat[j].ravel(), s["R_hat"][i], atol=2e-6)
        np.testing.assert_allclose(r.controller_state.z[j], s["z"][i], atol=2e-6)
        assert float(r.diagnostics["V_5_9"][j]) == pytest.approx(s["V59"][i], rel=1e-4, abs=1e-10)
        assert float(r.diagnostics["B_1"][j]) == pytest.approx(s["Vdot_B1"][i], rel=1e-4, abs=1e-10)
        assert float(r.diagnostics["V_5_27"][j]) == pytest.approx(s["V527"][i], rel=1e-3, abs=1e-12)
        assert float(r.diagnostics["B_2"][j]) == pytest.approx(s["Vdot_B2"][i], rel=1e-3, abs=1e-12)
    assert float(m.max_rotation_defect) < 1e-8


def test_the_estimates_converge_to_what_they_estimate(runs, thesis_reference):
    """rho_e_hat -> rho_e, nu_e_hat -> nu_e, R_hat -> R_r^T R, omega_hat -> omega - R^T R_r omega_r (Fig. 6.3)."""
    _, r, _ = runs["thesis-6.2"]
    s = thesis_reference["runs"]["of_circle"]["samples"]
    d = r.diagnostics
    pairs = [
        ("rho_e_tilde_norm", "rho_e_tilde_norm"),
        ("nu_e_tilde_norm", "nu_e_tilde_norm"),
        ("angle_R_tilde", "logRt"),
        ("omega_tilde_norm", "omega_t_norm"),
    ]
    for ours, theirs in pairs:  # both solvers run at rtol 1e-8: near the floor, differences of 1e-8 absolute remain
        for i, t in enumerate(s["t"]):
            assert float(d[ours][_at(r, t)]) == pytest.approx(s[theirs][i], rel=1e-3, abs=1e-7), (ours, t)
        assert float(d[ours][-1]) < 1e-4 * float(d[ours][0]), ours
    # The estimate of Q is a rotation throughout.
    assert float(jnp.max(so3.orthonormality_defect(r.controller_state.R_hat))) < 1e-8


def test_the_literal_torque_stalls_and_the_exact_one_converges(runs, thesis_reference):
    """docs/model.md section 9.5: with the literal (5.22) the attitude error stalls near 3e-6 rad; with Delta added it
    keeps falling, and (B.2) is then the exact derivative of (5.27) along the loop."""
    literal, exact = runs["thesis-6.2"][1], runs["thesis-6.2-exact"][1]
    assert 1e-6 < float(literal.series.angle_R_e[-1]) < 1e-5
    # About 1e-11 (the reference: 1.4e-11); below the solver's atol = 1e-10 only the order of magnitude is meaningful.
    assert float(exact.series.angle_R_e[-1]) < 1e-10
    assert float(exact.series.angle_R_e[-1]) > 0.1 * thesis_reference["runs"]["of_circle_exact"]["samples"]["logRe"][-1]
    gap = lambda r: np.abs(np.asarray(r.diagnostics["dV_5_27"] - r.diagnostics["B_2"]))  # noqa: E731
    scale = lambda r: np.abs(np.asarray(r.diagnostics["B_2"]))  # noqa: E731
    assert np.all(gap(exact) <= 1e-7 * scale(exact) + 1e-15)
    # Without Delta the two differ: the test above can fail.
    assert np.max(gap(literal) / (scale(literal) + 1e-15)) > 1e-2


def test_lyapunov_monotonicity_matches_the_reference(runs, thesis_reference):
    from jaxquad.analysis.lyapunov import monotonicity

    _, r, _ = runs["thesis-6.2"]
    ref = thesis_reference["runs"]["of_circle"]
    m59 = monotonicity(r.ts, r.diagnostics["V_5_9"])
    assert not m59["above_floor"]["monotone_nonincreasing"]
    assert m59["above_floor"]["first_increase_t"] == pytest.approx(
        ref["lyapunov_5_9"]["above_floor"]["first_increase_t"], abs=0.011
    )
    m527 = monotonicity(r.ts, r.diagnostics["V_5_27"])
    assert m527["above_floor"]["monotone_nonincreasing"]
    assert m527["V_min"] == pytest.approx(ref["lyapunov_5_27"]["V_min"], rel=0.05)
    assert m527["t_V_min"] == pytest.approx(ref["lyapunov_5_27"]["t_V_min"], abs=0.05)


@pytest.mark.parametrize("torque", ["thesis", "exact"])
def test_observer_error_dynamics_and_delta(torque):
    """J omega_tilde' = delta_omega (5.21b) exactly with the exact torque; with the literal one the residual is
    Delta (docs/model.md section 9.5), by jax.jvp along the closed loop at the thesis' initial state."""
    s = load("thesis-6.2", [f"controller.torque={torque!r}".replace("'", '"')])
    ctrl, p = s.controller, s.params
    field = closed_loop_field(ctrl, p)
    y0 = (s.initial, s.controller_initial)

    def omega_tilde(t, y):
        return ctrl.law(ControlArgs(p.gains, p.model, p.reference), exact_measurement(t, y[0]), y[1]).omega_tilde

    t0 = jnp.asarray(0.5)
    _, d = jax.jvp(omega_tilde, (t0, y0), (jnp.ones(()), field(t0, y0)))
    terms = ctrl.law(ControlArgs(p.gains, p.model, p.reference), exact_measurement(t0, y0[0]), y0[1])
    residual = p.model.J @ d - terms.delta_omega
    delta = terms.tau - terms.tau_observer if torque == "exact" else None
    if torque == "exact":
        np.testing.assert_allclose(residual, 0.0, atol=1e-12 * float(jnp.linalg.norm(terms.delta_omega)))
        assert float(jnp.linalg.norm(delta)) > 1e-7  # Delta is not negligible at this state
    else:
        assert float(jnp.linalg.norm(residual)) > 1e-7


def test_the_controller_never_reads_the_velocity():
    s = load("thesis-6.2")
    p, c0 = s.params, s.controller_initial
    y = exact_measurement(jnp.asarray(0.3), s.initial)
    blind = type(y)(t=y.t, rho=y.rho, nu=jnp.full(3, jnp.nan), R=y.R, omega=y.omega)
    f, tau, dc = s.controller(ControlArgs(p.gains, p.model, p.reference), y, c0)
    f2, tau2, dc2 = s.controller(ControlArgs(p.gains, p.model, p.reference), blind, c0)
    assert np.isfinite(float(f2)) and np.all(np.isfinite(tau2))
    np.testing.assert_array_equal(tau, tau2)
    for a, b in zip(jax.tree.leaves(dc), jax.tree.leaves(dc2), strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_variants_share_one_compiled_program(runs):
    assert isinstance(runs["thesis-6.2"][0].controller, OutputFeedback)
    assert [runs[p][2] for p in ("thesis-6.2-exact", "thesis-6.2-actual")] == [0, 0]


def test_separately_saturated_output_feedback_pd():
    """saturation = 'separate' gives u = -sigma(k_rho rho_e_hat) - sigma(k_nu nu_e_hat) with k_inf = 0.45 f_min / m,
    the (4.12) form, where the default keeps the joint (5.3)."""
    from jaxquad import load

    joint, separate = load("thesis-6.2"), load("thesis-6.2", ["controller.saturation='separate'"])
    assert float(separate.params.gains.kinf_factor) == 0.45 and float(joint.params.gains.kinf_factor) == 0.9
    rho, nu = jnp.array([0.3, -1.2, 0.5]), jnp.array([-0.4, 0.2, 2.0])
    for sc in (joint, separate):
        g, ref = sc.params.gains, sc.params.reference
        kinf = float(g.kinf_factor) * float(ref.f_min) / float(sc.params.model.m)

        def sig(e, g=g, kinf=kinf):
            return float(g.k0) * kinf * np.asarray(e) / np.sqrt(kinf**2 + float(g.k0) ** 2 * np.dot(e, e))

        expected = (
            -sig(float(g.k_rho) * rho) - sig(float(g.k_nu) * nu)
            if sc is separate
            else -sig(float(g.k_rho) * rho + float(g.k_nu) * nu)
        )
        u = sc.controller.virtual_control(ControlArgs(g, sc.params.model, ref), rho, nu)
        np.testing.assert_allclose(np.asarray(u), expected, rtol=1e-14, atol=1e-15)  # entries O(1): round-off


def test_two_directions_that_are_not_parallel_are_enough():
    """(5.20a) needs two directions that are not parallel, not three independent ones: a rank-2 set is accepted, a
    rank-1 set refused."""
    from jaxquad.control.output_feedback import OutputFeedback

    OutputFeedback(directions=[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    with pytest.raises(ValueError, match="all parallel"):
        OutputFeedback(directions=[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])


def test_the_translational_observer_is_5_5_with_distinct_L1_L2_L3():
    """(5.5a)-(5.5c) written out with numpy, against translational_filter, at a random filter state with
    L = (1.3, 2.1, 5.0): every gain distinct, so that swapping two of them shows (the thesis' L = (1, 1, 3) cannot)."""
    import equinox as eqx

    from jaxquad.control.output_feedback import THESIS_OUTPUT_GAINS, FilterState, output_feedback_gains

    s = load("thesis-6.2")
    L = np.array([1.3, 2.1, 5.0])
    gains = output_feedback_gains(**{**THESIS_OUTPUT_GAINS, "L": L.tolist()}, kinf_factor=0.9)
    args = ControlArgs(gains, s.params.model, s.params.reference)
    rng = np.random.default_rng(11)
    v = {name: rng.normal(size=3) for name in ("rho_e_hat", "nu_e_hat", "z", "rho_e", "omega_r")}
    q3 = rng.normal(size=3)
    fs = FilterState(
        **{k: jnp.asarray(x) for k, x in v.items()},
        q3=jnp.asarray(q3 / np.linalg.norm(q3)),
        f_r=jnp.asarray(0.6),
        f_r_dot=jnp.asarray(0.1),
    )
    ctrl = eqx.tree_at(lambda c: c.actual_nuhat_input, s.controller, jnp.asarray(False))  # (5.5b) with u
    rho_dot, nu_dot, z_dot = ctrl.translational_filter(args, fs, fs.omega_r)
    u = np.asarray(ctrl.virtual_control(args, fs.rho_e_hat, fs.nu_e_hat))
    S = lambda w, x: np.cross(w, x)  # noqa: E731  S(w) x
    w = v["omega_r"]
    np.testing.assert_allclose(rho_dot, -S(w, v["rho_e_hat"]) + v["nu_e_hat"] + L[0] * v["z"], rtol=1e-13)
    np.testing.assert_allclose(nu_dot, -S(w, v["nu_e_hat"]) + u + L[1] * v["z"], rtol=1e-13)
    np.testing.assert_allclose(
        z_dot, -S(w, v["z"]) - (L[0] + L[2]) * v["z"] + (L[0] + L[2]) * (v["rho_e"] - v["rho_e_hat"]), rtol=1e-13
    )


@pytest.mark.parametrize("overrides", [[], ["controller.saturation='separate'"], ["controller.nuhat_input='actual'"]])
def test_the_closed_form_chain_equals_nested_jvps(overrides):
    """The law's closed-form chain along (5.5) (jaxquad.control.chain) against its autodiff oracle at 32 random
    states and estimates: u, f and f_d by nested jvps of desired_direction along filter_flow (the path integral
    action takes), R_d's jets by nested jvps through the nine entries of (3.11), omega_d = vee(R_d^T R_d'),
    omega_d' = vee(R_d^T R_d''): equal to 1e-12 (relative), for each saturation and each nu_e_hat input."""
    from jaxquad.control.output_feedback import FilterState
    from jaxquad.core.jets import flow_derivatives
    from jaxquad.model.reference import minimal_rotation, reference_state

    s = load("thesis-6.2", overrides)
    p, ctrl = s.params, s.controller
    args = ControlArgs(p.gains, p.model, p.reference)
    rng = np.random.default_rng(11)
    c0 = s.controller_initial

    def draw():
        x = random_plant_state(rng)
        c = jax.tree.map(lambda a: a + 0.3 * rng.normal(size=a.shape) if a.shape == (3,) else a, c0)
        return jnp.asarray(rng.uniform(0.0, 30.0)), x, c

    def both(t, x, c):
        y = exact_measurement(t, x)
        ref = reference_state(p.reference.path, p.model, t)
        Q = ref.R_r.T @ y.R
        st = FilterState(
            rho_e_hat=c.rho_e_hat,
            nu_e_hat=c.nu_e_hat,
            z=c.z,
            rho_e=ref.position_error(y.rho),
            q3=Q[:, 2],
            omega_r=ref.omega_r,
            f_r=ref.f_r,
            f_r_dot=ref.f_r_dot,
        )
        flow = ctrl.filter_flow(args, ref, Q, y.omega)
        u, F = ctrl._thrust_vector(args, st)
        Rd, dRd, ddRd = flow_derivatives(lambda s_: minimal_rotation(ctrl.desired_direction(args, s_)), st, flow, 2)
        oracle = dict(u=u, f=jnp.linalg.norm(F), R_d=Rd, omega_d=so3.vee(Rd.T @ dRd), omega_d_dot=so3.vee(Rd.T @ ddRd))
        law = ctrl.law(args, y, c)
        return {k: getattr(law, k) for k in oracle}, oracle

    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    law, oracle = jax.jit(jax.vmap(both))(*(stack(list(v)) for v in zip(*[draw() for _ in range(32)], strict=True)))
    assert float(jnp.max(jnp.abs(oracle["omega_d_dot"]))) > 1.0  # the draws exercise the second derivative
    for key, want in oracle.items():
        rel = relative_gap(law[key], want)
        assert rel < 1e-12, f"{key}: the closed form and the nested jvps differ by {rel:.3g} (relative)"
