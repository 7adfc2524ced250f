"""Reference dynamics (3.7)-(3.16): autodiff jets against hand derivatives, omega_r, R_r on SO(3), feasibility."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.core import so3
from jaxquad.core.jets import time_derivatives
from jaxquad.model.params import make_model, mambo
from jaxquad.model.reference import (
    InfeasiblePathError,
    UserPath,
    check_feasible,
    circle,
    hover,
    lemniscate,
    make_reference,
    minimal_rotation,
    minimal_rotation_rates,
    reference_kinematics,
    reference_state,
    reference_torque,
)

from . import appendix_a

TS = jnp.linspace(0.0, 30.0, 37)


def test_circle_jet_equals_hand_derivatives():
    p = dict(cx=0.3, cy=-0.7, a=1.3, w=0.8, h=2.0, b=0.6, zs=-1.0)
    path = circle(
        center=(p["cx"], p["cy"]), radius=p["a"], rate=p["w"], altitude=p["h"], z_amplitude=p["b"], z_sign=p["zs"]
    )
    for t in np.asarray(TS):
        auto = time_derivatives(path.position, jnp.asarray(t), 4)
        hand = appendix_a.circle_jet(t, *p.values())
        for a, h in zip(auto, hand, strict=True):
            np.testing.assert_allclose(np.asarray(a), h, rtol=1e-13, atol=1e-14)


def test_lemniscate_jet_equals_hand_derivatives():
    """[cx + a cos(w t), cy + (a/2) sin(2 w t), z_sign h]: the k-th derivative of cos(w t) is w^k cos(w t + k pi/2)."""
    cx, cy, a, w, h, zs = 0.4, -0.3, 1.7, 0.6, 2.2, -1.0
    path = lemniscate(center=(cx, cy), radius=a, rate=w, altitude=h, z_sign=zs)
    for t in np.asarray(TS):
        auto = time_derivatives(path.position, jnp.asarray(t), 4)
        for k, got in enumerate(auto):
            hand = [
                a * w**k * np.cos(w * t + k * np.pi / 2) + (cx if k == 0 else 0.0),
                0.5 * a * (2 * w) ** k * np.sin(2 * w * t + k * np.pi / 2) + (cy if k == 0 else 0.0),
                zs * h if k == 0 else 0.0,
            ]
            np.testing.assert_allclose(np.asarray(got), hand, rtol=1e-13, atol=1e-14)
    assert float(path.position(jnp.zeros(()))[2]) == -2.2  # NED: 2.2 m above the origin


@pytest.mark.parametrize("path", [circle(), circle(z_sign=1.0), lemniscate(), circle(rate=1.7, radius=0.5)])
def test_omega_r_is_3_14_and_vee_of_R_r_dot(path):
    model = mambo()
    state = lambda s: reference_state(path, model, s)  # noqa: E731

    @jax.jit
    @jax.vmap
    def at(t):
        ref = state(t)
        R_r, dR_r = jax.jvp(lambda s: state(s).R_r, (t,), (jnp.ones(()),))
        d_omega = jax.jvp(lambda s: state(s).omega_r, (t,), (jnp.ones(()),))[1]
        r_jet = time_derivatives(lambda s: state(s).R_r[:, 2], t, 2)
        p2 = time_derivatives(path.position, t, 2)[2]
        return ref, R_r, dR_r, d_omega, r_jet, p2, reference_torque(model, ref)

    ref, R_r, dR_r, d_omega, (r, r1, r2), p2, tau = jax.tree.map(np.asarray, at(TS))
    S = np.einsum("tji,tjk->tik", R_r, dR_r)
    np.testing.assert_allclose(S + np.swapaxes(S, 1, 2), 0.0, atol=1e-14)  # R_r^T R_r' is skew
    np.testing.assert_allclose(np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], 1), ref.omega_r, atol=1e-13)  # (3.13)
    hand = [appendix_a.minimal_rotation_rate(*v) for v in zip(r, r1, r2, strict=True)]
    np.testing.assert_allclose(ref.omega_r, [h[0] for h in hand], atol=1e-13)  # (3.14)
    np.testing.assert_allclose(ref.omega_r_dot, [h[1] for h in hand], atol=1e-12)  # (3.15)
    np.testing.assert_allclose(ref.omega_r_dot, d_omega, atol=1e-12)
    np.testing.assert_allclose(np.asarray(so3.orthonormality_defect(jnp.asarray(R_r))), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(R_r), 1.0, atol=1e-15)
    # (3.9): rho_r'' = g e3 - R_r (f_r/m) e3, and (3.16).
    g, m, J = float(model.g), float(model.m), np.asarray(model.J)
    np.testing.assert_allclose(p2, g * np.eye(3)[2] - R_r[:, :, 2] * ref.f_r[:, None] / m, atol=1e-13)
    np.testing.assert_allclose(tau, ref.omega_r_dot @ J.T - np.cross(ref.omega_r @ J.T, ref.omega_r), atol=1e-18)


def test_minimal_rotation_rates_equal_nested_jvps_through_R():
    """(3.14), (3.15) in closed form against their autodiff oracle, vee(R^T R') and vee(R^T R'') by nested jvps
    through the nine entries of R(b(t)) = (3.11), on 200 random unit-vector jets b = F/|F| (tilts up to 80 degrees)."""
    rng = np.random.default_rng(3)
    F0 = rng.normal(size=(200, 3)) * [1.0, 1.0, 0.3] + [0.0, 0.0, 1.0]
    F0[:, 2] = np.maximum(F0[:, 2], 0.18 * np.linalg.norm(F0[:, :2], axis=1))
    F1, F2 = rng.normal(size=(200, 3)) * 3.0, rng.normal(size=(200, 3)) * 10.0

    @jax.jit
    @jax.vmap
    def both(F0, F1, F2):
        b_of = lambda t: (lambda F: F / jnp.linalg.norm(F))(F0 + t * F1 + 0.5 * t * t * F2)  # noqa: E731
        b, b1, b2 = time_derivatives(b_of, jnp.zeros(()), 2)
        R, dR, ddR = time_derivatives(lambda t: minimal_rotation(b_of(t)), jnp.zeros(()), 2)
        return minimal_rotation_rates(b, b1, b2), (so3.vee(R.T @ dR), so3.vee(R.T @ ddR))

    (omega, omega_dot), (oracle, oracle_dot) = both(*map(jnp.asarray, (F0, F1, F2)))
    assert float(jnp.max(jnp.abs(oracle_dot))) > 10.0  # the draws exercise the second derivative
    np.testing.assert_allclose(omega, oracle, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(oracle))))
    np.testing.assert_allclose(omega_dot, oracle_dot, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(oracle_dot))))


def test_reference_state_at_t0_matches_reference_values(thesis_reference):
    model = mambo()
    for conv, zs in (("convention_thesis_3_8", -1.0), ("convention_table_4_1", 1.0)):
        c = thesis_reference["initial_errors"][conv]
        ref = reference_state(circle(z_sign=zs), model, jnp.zeros(()))
        np.testing.assert_allclose(np.asarray(ref.rho_r), c["rho_r0"], atol=1e-15)
        np.testing.assert_allclose(np.asarray(ref.R_r), c["R_r0"], atol=1e-15)
        np.testing.assert_allclose(np.asarray(ref.omega_r), c["omega_r0"], atol=1e-15)
        np.testing.assert_allclose(float(ref.f_r), c["f_r0"], rtol=1e-15)


def test_f_min_and_k_inf():
    model = mambo()
    ref = make_reference(circle(), model, 30.0)
    np.testing.assert_allclose(float(ref.f_min), 0.558594039441883, rtol=1e-14)  # docs/model.md section 3
    np.testing.assert_allclose(0.9 * float(ref.f_min) / float(model.m), 7.97991, atol=5e-6)
    np.testing.assert_allclose(float(make_reference(hover(), model, 5.0).f_min), 0.063 * 9.81, rtol=1e-15)
    # The sampled minimum (user paths: a resolving grid, minima refined) agrees with the circle's closed form.
    fn = lambda t: jnp.stack([jnp.cos(t), jnp.sin(t), -1.5 - jnp.sin(t)])  # noqa: E731  (3.8)
    np.testing.assert_allclose(float(make_reference(UserPath(fn), model, 30.0).f_min), float(ref.f_min), rtol=1e-13)


@pytest.mark.parametrize(
    "path, horizon",
    [
        (circle(center=(0.3, -0.2), radius=1.2, rate=2.9, altitude=1.0, z_amplitude=1.4, z_sign=1.0), 9.8),
        (circle(radius=0.01, rate=3.5, z_amplitude=1.1, z_sign=1.0), 10.4),  # q = g + c sin dips near 0: r33 near -1
        (circle(radius=1.3, rate=1.2, z_amplitude=0.6), 1.2),  # w horizon < pi/2: the minimum is at the horizon's end
        (circle(radius=0.7, rate=2.4, z_amplitude=0.9, z_sign=1.0), 1.6),  # pi < w horizon < 3 pi/2
        (circle(radius=0.7, rate=2.4, z_amplitude=2.5, z_sign=1.0), 1.6),  # the same with q's least 0.52 m/s^2
        (lemniscate(radius=0.9, rate=2.9), 6.2),
        (lemniscate(radius=1.9, rate=1.5), 0.5),  # w horizon < pi/2: F's minimum at the end, its maximum inside
    ],
)
def test_closed_form_extremes_equal_the_sampled_ones(path, horizon):
    """The circle's and the lemniscate's closed forms against autodiff samples of the same path with their minima
    refined (jaxquad.model.feasibility), over whole and partial periods."""
    model = mambo()
    closed, sampled = path.extremes(model, horizon), UserPath(lambda t: path.position(t)).extremes(model, horizon)
    np.testing.assert_allclose(float(closed.f_min), sampled.f_min, rtol=1e-12)
    np.testing.assert_allclose(float(closed.tilt_min), sampled.tilt_min, rtol=1e-12)
    assert 0.0 <= float(closed.t_f) <= horizon and 0.0 <= float(closed.t_tilt) <= horizon
    _, _, R_r, f_r = reference_kinematics(path, model, closed.t_f)  # the minima are where they are said to be
    np.testing.assert_allclose(float(f_r), float(closed.f_min), rtol=1e-12)
    _, _, R_r, _ = reference_kinematics(path, model, closed.t_tilt)
    np.testing.assert_allclose(1.0 + float(R_r[2, 2]), float(closed.tilt_min), rtol=1e-12)
    np.testing.assert_allclose(float(closed.f_max), sampled.f_max, rtol=1e-12)  # the maxima, likewise
    assert 0.0 <= float(closed.t_f_max) <= horizon
    np.testing.assert_allclose(float(reference_kinematics(path, model, closed.t_f_max)[3]), sampled.f_max, rtol=1e-12)


def test_a_path_beyond_the_vehicles_thrust_is_refused_with_the_figures():
    """Feasibility counts the four rotors' total thrust (jaxquad.model.vehicle): the Crazyflie's 4 x 0.14375 N =
    0.575 N, 2.17 times its weight. A lemniscate's largest f_r is m sqrt(g^2 + (289/64) A^2), A = a w^2 (its closed
    form): with a = 1 m, w = 2.3 rad/s, 0.027 sqrt(9.81^2 + 4.5156 x 2.3^4) = 0.4029 N flies; w = 3 rad/s needs
    0.5803 N and is refused, naming the figure, where and the limit. f_r / m depends on the path alone, so the Mambo
    (2.11 times its weight, against the Crazyflie's 2.17) is refused there too, with its own figures."""
    from jaxquad.app.scenario import load
    from jaxquad.model.vehicle import CRAZYFLIE, MAMBO

    assert CRAZYFLIE.max_total_thrust == pytest.approx(0.575) and MAMBO.max_total_thrust == pytest.approx(1.30657, 1e-5)
    crazyflie = make_model(0.027, [1.4e-5, 1.4e-5, 2.17e-5], 9.81)
    need = lambda w: 0.027 * np.sqrt(9.81**2 + 289 / 64 * w**4)  # noqa: E731
    ok = check_feasible(lemniscate(rate=2.3), crazyflie, 10.0, CRAZYFLIE.max_total_thrust)
    np.testing.assert_allclose(float(ok.f_max), need(2.3), rtol=1e-12)
    with pytest.raises(
        InfeasiblePathError,
        match=r"f_r = 0\.5803 N at t = 0\.25\d* s, more than the vehicle's four rotors "
        r"give together \(0\.575 N, 2\.17 times the weight 0\.2649 N\)",
    ):
        check_feasible(lemniscate(rate=3.0), crazyflie, 10.0, CRAZYFLIE.max_total_thrust)
    fast = {"trajectory": {"kind": "lemniscate", "rate": 3.0}, "simulation": {"duration": 5.0}}
    with pytest.raises(InfeasiblePathError, match=r"f_r = 0\.5803 N .*\(0\.575 N, 2\.17 times"):
        load(fast | {"vehicle": {"name": "crazyflie-2.1"}})
    with pytest.raises(InfeasiblePathError, match=r"f_r = 1\.354 N .*\(1\.307 N, 2\.11 times the weight 0\.618 N\)"):
        load(fast)
    assert load(fast | {"trajectory": {"kind": "lemniscate", "rate": 2.3}}).vehicle == MAMBO


def test_feasibility_cannot_be_aliased():
    """A vertical shake at 100 Hz, sampled 0.01 s apart, looks still: on a fixed grid of 3001 times over 30 s every
    sample sits at sin(w t) = 0. The check resolves it: an amplitude with b w^2 > g is refused, one below gets the
    exact f_min = m sqrt(1 + (g - b w^2)^2)."""
    model, w = mambo(), 2.0 * np.pi * 100.0
    shake = lambda b: lambda t: jnp.stack([jnp.cos(t), jnp.sin(t), -1.5 - b * jnp.sin(w * t)])  # noqa: E731
    with pytest.raises(InfeasiblePathError, match="infeasible path"):
        make_reference(UserPath(lambda t: jnp.stack([0.0 * t, 0.0 * t, -1.5 - 1e-4 * jnp.sin(w * t)])), model, 30.0)
    with pytest.raises(InfeasiblePathError, match="f_r = 0"):  # its closed form, at w t = 3 pi / 2 + arcsin(...)
        make_reference(circle(radius=0.0, rate=w, z_amplitude=1e-4, z_sign=1.0), model, 30.0)
    b = 2e-5
    expected = float(model.m) * np.sqrt(1.0 + (float(model.g) - b * w**2) ** 2)
    np.testing.assert_allclose(float(make_reference(UserPath(shake(b)), model, 30.0).f_min), expected, rtol=1e-12)


def test_infeasible_paths_are_refused():
    model = mambo()
    with pytest.raises(InfeasiblePathError, match=r"r33 = -1 .*t = 0 s"):  # a descent at 2 g needs upside-down flight
        make_reference(UserPath(lambda t: jnp.array([0.0, 0.0, 9.81 * t**2])), model, 2.0)
    free_fall = UserPath(lambda t: jnp.array([0.0, 0.0, 0.5 * 9.81 * t**2]))
    with pytest.raises(InfeasiblePathError, match="f_r = 0"):
        make_reference(free_fall, model, 2.0)
    assert free_fall.extremes(model, 2.0).tilt_min == 0.0  # no thrust, no attitude: counted as upside down
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        make_reference(UserPath(lambda t: jnp.array([t, t])), model, 2.0)
    with pytest.raises(ValueError, match="z_sign"):
        circle(z_sign=2.0)


def test_a_path_the_grid_cannot_resolve_is_refused(monkeypatch):
    """The grid stops doubling at LARGEST_GRID (2^21 times); a path whose minima still move there is refused rather
    than passed. Here the limit is lowered to 8192 times, below the 65,536 that the 100 Hz shake needs."""
    from jaxquad.model import feasibility

    monkeypatch.setattr(feasibility, "LARGEST_GRID", 8192)
    w = 2.0 * np.pi * 100.0
    shake = UserPath(lambda t: jnp.stack([jnp.cos(t), jnp.sin(t), -1.5 - 2e-5 * jnp.sin(w * t)]))
    with pytest.raises(ValueError, match=r"still gains minima at 8192 samples over \[0, 30\] s"):
        make_reference(shake, mambo(), 30.0)


def test_a_reference_refuses_a_flight_longer_than_its_horizon():
    """check_covers: the horizon itself and a rounding error past it pass; 1 % past it is refused, naming the fix."""
    ref = make_reference(circle(), mambo(), 10.0)
    ref.check_covers(10.0)
    ref.check_covers(10.0 * (1 + 1e-13))
    from jaxquad.core.errors import JaxquadError

    with pytest.raises(JaxquadError, match=r"make_reference\(path, model, horizon=10.1\)"):
        ref.check_covers(10.1)
