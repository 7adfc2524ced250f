"""The autodiff derivative chains equal Appendix A's closed forms (A.1)-(A.6), (A.13)-(A.19), (4.22), (4.30)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.control.base import ControlArgs
from jaxquad.control.state_feedback import StateFeedback, state_feedback_gains
from jaxquad.core import so3
from jaxquad.core.jets import flow_derivatives, time_derivatives
from jaxquad.model.dynamics import thrust_direction_and_magnitude
from jaxquad.model.params import mambo
from jaxquad.model.reference import Circle, Reference, minimal_rotation, reference_state, thrust_min
from jaxquad.model.sensors import Measurement

from . import appendix_a
from .draws import random_plant_state, relative_gap

N = 100


def random_cases(seed, saturation):
    """N random states, circle paths and gains (kept feasible: f_r e3 + m u has a positive third entry)."""
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < N:
        path = dict(
            cx=rng.normal(),
            cy=rng.normal(),
            a=rng.uniform(0.2, 2.0),
            w=rng.uniform(0.3, 1.5),
            h=rng.uniform(0.5, 3.0),
            b=rng.uniform(0.0, 1.0),
            zs=rng.choice([-1.0, 1.0]),
        )
        gains = dict(
            k_rho=rng.uniform(0.3, 3.0),
            k_nu=rng.uniform(0.3, 3.0),
            k0=rng.uniform(0.5, 10.0),
            kinf_factor=rng.uniform(0.1, 0.9) * (0.5 if saturation == "separate" else 1.0),
        )
        state = dict(
            t=rng.uniform(0, 30),
            rho=rng.normal(size=3),
            nu=0.5 * rng.normal(size=3),
            R=np.asarray(so3.exp(jnp.asarray(rng.normal(size=3) * 0.5))),
            omega=0.5 * rng.normal(size=3),
        )
        cases.append((path, gains, state))
    return cases


def autodiff_chain(saturation, path, gains, f_min, y):
    """The same quantities as appendix_a.chain, by jax.jvp through jaxquad's own functions."""
    model = mambo()
    ctrl = StateFeedback(saturation)
    reference = Reference(path=path, f_min=f_min, horizon=30.0)  # t is drawn from [0, 30] s
    ref = reference_state(path, model, y.t)
    r, r1, r2 = time_derivatives(
        lambda t: thrust_direction_and_magnitude(model, time_derivatives(path.position, t, 2)[2])[0], y.t, 2
    )
    z = ctrl.error_state(ref, y)
    args = ControlArgs(gains, model, reference)
    flow = ctrl.error_flow(args, ref, ref.R_r.T @ y.R, y.omega)
    thrust = lambda z_: ctrl.thrust_vector(args, z_.rho_e, z_.nu_e, z_.f_r)  # noqa: E731
    u, u1, u2 = flow_derivatives(lambda z_: thrust(z_)[0], z, flow, 2)
    f, f1 = flow_derivatives(lambda z_: jnp.linalg.norm(thrust(z_)[1]), z, flow, 1)
    f_d, f_d1, f_d2 = flow_derivatives(lambda z_: thrust(z_)[1] / jnp.linalg.norm(thrust(z_)[1]), z, flow, 2)
    rho_e, rho_e1, rho_e2 = flow_derivatives(lambda z_: z_.rho_e, z, flow, 2)
    nu_e, nu_e1, nu_e2 = flow_derivatives(lambda z_: z_.nu_e, z, flow, 2)
    terms = ctrl.law(ControlArgs(gains, model, reference), y)
    return dict(
        r=r,
        r1=r1,
        r2=r2,
        f_r=ref.f_r,
        f_r1=ref.f_r_dot,
        f_r2=ref.f_r_ddot,
        R_r=ref.R_r,
        omega_r=ref.omega_r,
        omega_r1=ref.omega_r_dot,
        rho_e=rho_e,
        nu_e=nu_e,
        rho_e1=rho_e1,
        nu_e1=nu_e1,
        rho_e2=rho_e2,
        nu_e2=nu_e2,
        u=u,
        u1=u1,
        u2=u2,
        f=f,
        f1=f1,
        f_d=f_d,
        f_d1=f_d1,
        f_d2=f_d2,
        R_d=terms.R_d,
        omega_d=terms.omega_d,
        omega_d1=terms.omega_d_dot,
    )


@pytest.mark.parametrize("saturation", ["joint", "separate"])
def test_autodiff_reproduces_appendix_a(saturation):
    model = mambo()
    m, g = float(model.m), float(model.g)
    cases = random_cases(0 if saturation == "joint" else 1, saturation)
    paths, gains, ys, f_mins, hand = [], [], [], [], []
    for p, gn, st in cases:
        path = Circle(jnp.array([p["cx"], p["cy"]]), *(jnp.asarray(p[k]) for k in ("a", "w", "h", "b", "zs")))
        f_min = float(thrust_min(path, model, 30.0))
        gains.append(state_feedback_gains(k=(1.0, 1.0, 1.0), K_omega=(1.0, 1.0, 1.0), K_R=(1.0, 1.0, 1.0), **gn))
        paths.append(path)
        f_mins.append(f_min)
        ys.append(
            Measurement(
                t=jnp.asarray(st["t"]),
                rho=jnp.asarray(st["rho"]),
                nu=jnp.asarray(st["nu"]),
                R=jnp.asarray(st["R"]),
                omega=jnp.asarray(st["omega"]),
            )
        )
        kinf = gn["kinf_factor"] * f_min / m
        jet = appendix_a.circle_jet(st["t"], p["cx"], p["cy"], p["a"], p["w"], p["h"], p["b"], p["zs"])
        hand.append(
            appendix_a.chain(
                jet,
                m,
                g,
                st["rho"],
                st["nu"],
                st["R"],
                st["omega"],
                gn["k_rho"],
                gn["k_nu"],
                gn["k0"],
                kinf,
                saturation,
            )
        )
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    auto = jax.jit(jax.vmap(lambda p, gn, fm, y: autodiff_chain(saturation, p, gn, fm, y)))(
        stack(paths), stack(gains), jnp.asarray(f_mins), stack(ys)
    )
    for key in hand[0]:
        rel = relative_gap(auto[key], np.stack([c[key] for c in hand]))
        assert rel < 1e-12, f"{key}: autodiff and Appendix A differ by {rel:.3g} (relative)"


@pytest.mark.parametrize(
    "saturation, integral", [("joint", "none"), ("separate", "none"), ("joint", "position"), ("separate", "altitude")]
)
def test_the_closed_form_chain_equals_nested_jvps(saturation, integral):
    """The law's closed-form chain (jaxquad.control.chain) against its autodiff oracle on the random cases, with and
    without integral action (xi drawn growing and shrinking, k_int = 0.7): u, f and f_d by nested jvps of
    desired_direction along error_flow (the path a formation's coupling takes), R_d's jets by nested jvps through the
    nine entries of (3.11), and omega_d = vee(R_d^T R_d'), omega_d' = vee(R_d^T R_d''): equal to 1e-12 (relative)."""
    model = mambo()
    ctrl = StateFeedback(saturation, integral=integral, integral_limit=5.0)
    k_int = None if integral == "none" else 0.7

    def both(path, gains, f_min, y, xi):
        args = ControlArgs(gains, model, Reference(path=path, f_min=f_min, horizon=30.0))
        ref = reference_state(path, model, y.t)
        xi = ctrl.integral_state(xi)
        z, Q = ctrl.error_state(ref, y, xi), ref.R_r.T @ y.R
        flow = ctrl.error_flow(args, ref, Q, y.omega)
        u, F = ctrl.thrust_at(args, z)
        Rd, dRd, ddRd = flow_derivatives(lambda z_: minimal_rotation(ctrl.desired_direction(args, z_)), z, flow, 2)
        oracle = dict(u=u, f=jnp.linalg.norm(F), f_d=ctrl.desired_direction(args, z), R_d=Rd)
        oracle |= dict(omega_d=so3.vee(Rd.T @ dRd), omega_d_dot=so3.vee(Rd.T @ ddRd))
        law = ctrl.law(args, y, xi)
        return {k: getattr(law, k) for k in oracle}, oracle

    cases = random_cases(2 if saturation == "joint" else 3, saturation)
    paths, gains, f_mins, ys = [], [], [], []
    for p, gn, st in cases:
        path = Circle(jnp.array([p["cx"], p["cy"]]), *(jnp.asarray(p[k]) for k in ("a", "w", "h", "b", "zs")))
        paths.append(path)
        f_mins.append(float(thrust_min(path, model, 30.0)))
        unit = (1.0, 1.0, 1.0)
        gains.append(state_feedback_gains(k=unit, K_omega=unit, K_R=unit, k_int=k_int, **gn))
        ys.append(Measurement(**{k: jnp.asarray(v) for k, v in st.items()}))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    xi = jnp.asarray(np.random.default_rng(4).uniform(-4.0, 4.0, (N, 3)))
    law, oracle = jax.jit(jax.vmap(both))(stack(paths), stack(gains), jnp.asarray(f_mins), stack(ys), xi)
    assert float(jnp.max(jnp.abs(oracle["omega_d_dot"]))) > 1.0  # the cases exercise the second derivative
    for key, want in oracle.items():
        rel = relative_gap(law[key], want)
        assert rel < 1e-12, f"{key}: the closed form and the nested jvps differ by {rel:.3g} (relative)"


def test_plant_coordinate_chain_agrees_for_any_omega_dot():
    """omega_d, omega_d' by jvp of R_d(t, rho, nu, R, omega) along the nominal plant (3.24), with any omega', equal the
    controller's error-coordinate chain: f_d'' depends on omega but never on omega' (no algebraic loop with tau)."""
    from jaxquad.model.dynamics import PlantState, plant_vector_field
    from jaxquad.model.reference import circle, make_reference

    model = mambo()
    ctrl = StateFeedback()
    reference = make_reference(circle(), model, 30.0)
    gains = state_feedback_gains(1.8, 1.0, 10.0, 0.9, (0.9, 1.0, 1.1), (1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    y = Measurement(
        t=jnp.asarray(1.3),
        rho=jnp.array([0.1, -0.2, -1.0]),
        nu=jnp.array([0.3, 0.1, -0.2]),
        R=so3.exp(jnp.array([0.1, -0.2, 0.3])),
        omega=jnp.array([0.2, -0.1, 0.4]),
    )

    def error_state(y_):
        return ctrl.error_state(reference_state(reference.path, model, y_.t), y_)

    def R_d(y_):
        return minimal_rotation(ctrl.desired_direction(ControlArgs(gains, model, reference), error_state(y_)))

    def rates(omega_dot):
        def flow(y_):
            z = error_state(y_)
            f = jnp.linalg.norm(ctrl.thrust_vector(ControlArgs(gains, model, reference), z.rho_e, z.nu_e, z.f_r)[1])
            dx = plant_vector_field(model, PlantState(y_.rho, y_.nu, y_.R, y_.omega), f, jnp.zeros(3))
            return Measurement(t=jnp.ones(()), rho=dx.rho, nu=dx.nu, R=dx.R, omega=omega_dot)

        Rd, dRd, ddRd = jax.jit(lambda y_: flow_derivatives(R_d, y_, flow, 2))(y)
        return so3.vee(Rd.T @ dRd), so3.vee(Rd.T @ ddRd)

    terms = ctrl.law(ControlArgs(gains, model, reference), y)
    for omega_dot in (jnp.zeros(3), jnp.array([5.0, -3.0, 2.0])):
        w, wd = rates(omega_dot)
        np.testing.assert_allclose(w, terms.omega_d, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(wd, terms.omega_d_dot, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(  # where a law takes the jvp chain: output feedback with integral action
    "preset, overrides", [("thesis-6.2", ["controller.integral='position'", "gains.k_int=0.5"])]
)
def test_taylor_mode_reproduces_the_nested_jvp_chains(preset, overrides, monkeypatch):
    """The whole control law (reference to 4th order, omega_d chain to 2nd) with every chain by Taylor mode
    (jax.experimental.jet) instead of nested jax.jvp, at random states with omega != 0: the same to 1e-12."""
    from jaxquad import load
    from jaxquad.control import chain, state_feedback
    from jaxquad.core import jets
    from jaxquad.model import reference
    from jaxquad.model.sensors import exact_measurement

    s = load(preset, overrides)
    p = s.params
    rng = np.random.default_rng(7)
    c0 = s.controller_initial
    if c0 is None:
        c0 = s.controller.init(ControlArgs(p.gains, p.model, p.reference), exact_measurement(jnp.zeros(()), s.initial))

    def draw():
        x = random_plant_state(rng)
        c = jax.tree.map(
            lambda a: (
                so3.exp(jnp.asarray(0.3 * rng.normal(size=3))) @ a
                if a.shape == (3, 3)
                else a + 0.2 * rng.normal(size=a.shape)
            ),
            c0,
        )
        return jnp.asarray(rng.uniform(0.0, 30.0)), x, c

    cases = [draw() for _ in range(16)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    t, x, c = stack([cs[0] for cs in cases]), stack([cs[1] for cs in cases]), stack([cs[2] for cs in cases])

    def law(t_, x_, c_):
        return s.controller.law(ControlArgs(p.gains, p.model, p.reference), exact_measurement(t_, x_), c_)

    nested = jax.jit(jax.vmap(law))(t, x, c)
    calls = []

    def counted(fn):
        return lambda *a: calls.append(fn.__name__) or fn(*a)

    for module in (reference, state_feedback, chain):
        for name, taylor in (
            ("flow_derivatives", jets.taylor_flow_derivatives),
            ("time_derivatives", jets.taylor_time_derivatives),
        ):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, counted(taylor))
    taylor = jax.jit(jax.vmap(law))(t, x, c)  # a new jit of a new vmap: traced again, with Taylor mode
    assert {"taylor_flow_derivatives", "taylor_time_derivatives"} <= set(calls), "the Taylor-mode chains were traced"
    leaves, tree = jax.tree_util.tree_flatten_with_path(nested)
    assert jax.tree.structure(taylor) == tree
    for (path, a), b in zip(leaves, jax.tree.leaves(taylor), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert np.max(np.abs(a - b) / np.maximum(np.abs(a), 1.0)) < 1e-12, jax.tree_util.keystr(path)
