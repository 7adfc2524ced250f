"""`jaxquad study linear`: the closed loop linearised on its reference (jaxquad.analysis.linear) against closed forms
of (4.11)-(4.29) at hover, its margins against scipy.signal on the same model, its delay margin against a flight of
the delayed linear loop, and the command line's contract."""

import json

import numpy as np
import pytest
from scipy import signal
from scipy.linalg import expm
from scipy.optimize import brentq

from jaxquad.analysis.linear import CHANNELS, continuous_models, continuous_report, hover_params
from jaxquad.app.cli import main
from jaxquad.app.scenario import load

GAINS = [
    "gains.k0=2.5",
    "gains.k_rho=1.3",
    "gains.k_nu=0.8",
    "gains.k=[0.7,1.2,1.6]",
    "gains.K_omega=[0.0021,0.0019,0.0035]",
    "gains.K_R=[0.0041,0.006,0.0095]",
]
"""thesis-6.1 with gains that no symmetry relates: the attitude gains not proportional to J, k1, k2, k3 apart."""


def _model(name: str, sets=()):
    sc = load(name, list(sets))
    (model,) = continuous_models(sc.controller, hover_params(sc.params), [0.0])
    return sc, model


@pytest.fixture(scope="module")
def pd():
    """(scenario, model, report) of thesis-6.1 with GAINS at hover; thesis-6.1's own gains and the command line's
    run share its compiled program (the same structure)."""
    sc, model = _model("thesis-6.1", GAINS)
    return sc, model, continuous_report(model)


def _matches(found: np.ndarray, expected: np.ndarray, rtol: float) -> bool:
    """Whether the multisets agree: each expected root paired with a distinct found one within rtol |root|."""
    left = list(found)
    for r in expected:
        k = int(np.argmin([abs(f - r) for f in left]))
        if abs(left[k] - r) > rtol * abs(r):
            return False
        left.pop(k)
    return not left


def _attitude_roots(gains, J) -> np.ndarray:
    """(4.29) linearised: with R_e = exp(S(eta)), R_e^T e_i = e_i - eta x e_i, so sum_i k_i e_i x R_e^T e_i =
    -(k1 + k2 + k3 - k_j) eta_j per axis j, and eta' = omega_e (R_e' = R_e S(omega_e)); the torque makes
    J omega_e' equal (4.29) on the nominal model, so each axis is J_j s^2 + K_omega,j s + K_R,j (sum k - k_j)."""
    k, Kw, KR = (np.asarray(getattr(gains, n)) for n in ("k", "K_omega", "K_R"))
    return np.concatenate([np.roots([J[j], Kw[j], KR[j] * (k.sum() - k[j])]) for j in range(3)])


def test_poles_at_hover_are_the_closed_forms_of_the_translational_and_attitude_loops(pd):
    """At hover (R_r = I, omega_r = 0, f_r = m g) sigma (4.13) has slope k0 at 0 and the thrust vector f_r e3 + m u
    (4.17) is met once R_e = I, so (4.4)-(4.5) linearise to rho_e' = nu_e, nu_e' = u = -k0 (k_rho rho_e + k_nu nu_e)
    per axis: s^2 + k0 k_nu s + k0 k_rho, three times. The attitude error (4.24)-(4.29) is autonomous on the nominal
    model (_attitude_roots), so the twelve poles are these six pairs, to 1e-8."""
    sc, model, _ = pd
    g, J = sc.params.gains, np.diag(np.asarray(sc.params.model.J))
    translation = np.roots([1.0, float(g.k0 * g.k_nu), float(g.k0 * g.k_rho)])
    assert np.allclose(translation, [-1.0 + 1.5j, -1.0 - 1.5j])  # k0 k_nu = 2, k0 k_rho = 3.25
    expected = np.concatenate([np.tile(translation, 3), _attitude_roots(g, J)])
    assert _matches(np.linalg.eigvals(model.A), expected, 1e-8)
    assert [n for n, _ in model.states] == ["rho", "nu", "R", "omega", "xi"] and model.A.shape == (12, 12)
    assert np.abs(model.A - model.A_cl).max() <= 1e-12 * np.abs(model.A).max()  # the loop's field = plant with K
    assert model.residual < 1e-12  # the reference is a solution of the nominal loop


def test_integral_action_gives_the_cubic_per_axis():
    """With integral action on the position, xi' = rho_e and k_int xi inside sigma: per axis
    s^3 + k0 k_nu s^2 + k0 k_rho s + k0 k_int (thesis-6.1-pid: k0 = 1, k_int = 0.5), the attitude pairs unchanged."""
    sc, model = _model("thesis-6.1-pid")
    g, J = sc.params.gains, np.diag(np.asarray(sc.params.model.J))
    cubic = np.roots([1.0, float(g.k0 * g.k_nu), float(g.k0 * g.k_rho), float(g.k0 * g.k_int)])
    expected = np.concatenate([np.tile(cubic, 3), _attitude_roots(g, J)])
    assert _matches(np.linalg.eigvals(model.A), expected, 1e-8)
    assert model.states[-1] == ("xi", 3)


def test_output_feedback_translational_poles_separate_into_controller_and_observer():
    """thesis-6.2 at hover: the translational loop on the estimates (5.3) with the observer (5.5) (input u, (5.5b))
    has, by the separation principle, the controller's s^2 + k0 k_nu s + k0 k_rho and the observer error's
    s^3 + (L1 + L3) s^2 + (L1 + L3) L1 s + (L1 + L3) L2, each three times, among its 27 poles."""
    sc, model = _model("thesis-6.2")
    g = sc.params.gains
    L1, L2, L3 = (float(v) for v in g.L)
    controller = np.roots([1.0, float(g.k0 * g.k_nu), float(g.k0 * g.k_rho)])
    observer = np.roots([1.0, L1 + L3, (L1 + L3) * L1, (L1 + L3) * L2])
    eigs = np.linalg.eigvals(model.A)
    for r in np.concatenate([controller, observer]):
        assert np.sum(np.abs(eigs - r) <= 1e-7 * abs(r)) == 3, r
    assert model.A.shape == (27, 27) and ("R_hat", 3) in model.states
    assert np.abs(model.A - model.A_cl).max() <= 1e-12 * np.abs(model.A).max()
    assert np.max(eigs.real) < 0


def test_the_loop_broken_at_an_input_is_K_P_with_the_other_inputs_closed(pd):
    """L_i(jw) of loop_at_input against the transfer matrices of plant and controller linearised apart:
    M = K P (u = K y, y = P u), and with input i broken, the others closed, L_i = -(M_ii + M_io (I - M_oo)^-1 M_oi)."""
    _, m, _ = pd
    for w in (0.3, 2.0, 40.0):
        s = 1j * w
        P = m.C_p @ np.linalg.solve(s * np.eye(m.A_p.shape[0]) - m.A_p, m.B_p)
        K = m.D_k + m.C_k @ np.linalg.solve(s * np.eye(m.A_k.shape[0]) - m.A_k, m.B_k)
        M = K @ P
        for i in range(4):
            o = [j for j in range(4) if j != i]
            expected = -(M[i, i] + M[i, o] @ np.linalg.solve(np.eye(3) - M[np.ix_(o, o)], M[o, i]))
            A, b, c = m.loop_at_input(i)
            assert c @ np.linalg.solve(s * np.eye(A.shape[0]) - A, b) == pytest.approx(expected, rel=1e-10)


def _scipy_margins(A, b, c) -> dict:
    """The margins of L = c (sI - A)^-1 b by scipy.signal's frequency response on a dense grid, each crossing
    refined by brentq."""
    sys = signal.StateSpace(A, b[:, None], c[None, :], np.zeros((1, 1)))

    def H(w):
        return signal.freqresp(sys, w=np.atleast_1d(w))[1]

    w = np.logspace(-3, 5, 80001)
    Hw = H(w)
    gain = [
        brentq(lambda v: abs(H(v)[0]) - 1.0, w[k], w[k + 1], xtol=1e-14, rtol=1e-14)
        for k in np.flatnonzero(np.diff(np.sign(np.abs(Hw) - 1.0)))
    ]
    phase = [
        brentq(lambda v: H(v)[0].imag, w[k], w[k + 1], xtol=1e-14, rtol=1e-14)
        for k in np.flatnonzero(np.diff(np.sign(Hw.imag)))
    ]
    phase = [v for v in phase if H(v)[0].real < 0]
    pm = [(180.0 + np.degrees(np.angle(H(v)[0])) + 180.0) % 360.0 - 180.0 for v in gain]
    gm = [-20.0 * np.log10(abs(H(v)[0])) for v in phase]
    return {"gain": gain, "pm": pm, "phase": phase, "gm": gm}


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")  # its zeros: a polynomial with ~0 leading terms
def test_margins_agree_with_scipy_signal(pd):
    """Every channel's gain and phase crossovers, phase margin, delay margin and gain (reduction) margins against
    scipy.signal on the same L_i; the thrust loop also against its closed form L_f = k0 (k_nu s + k_rho) / s^2 (z
    alone feels f at hover): |L| = 1 at w^4 = k0^2 (k_nu^2 w^2 + k_rho^2), phase margin atan(k_nu w / k_rho)."""
    sc, model, report = pd
    for i, name in enumerate(CHANNELS):
        ref, ours = _scipy_margins(*model.loop_at_input(i)), report["margins"][name]
        assert [c["frequency"] for c in ours["gain_crossovers"]] == pytest.approx(ref["gain"], rel=1e-9)
        assert [c["phase_margin_deg"] for c in ours["gain_crossovers"]] == pytest.approx(ref["pm"], abs=1e-7)
        assert [c["frequency"] for c in ours["phase_crossovers"]] == pytest.approx(ref["phase"], rel=1e-9)
        assert [c["gain_margin_db"] for c in ours["phase_crossovers"]] == pytest.approx(ref["gm"], abs=1e-7)
        j = int(np.argmin(ref["pm"]))
        assert ours["phase_margin_deg"] == pytest.approx(ref["pm"][j], abs=1e-7)
        delay = min(np.radians(p % 360.0) / w for p, w in zip(ref["pm"], ref["gain"], strict=True))
        assert ours["delay_margin_s"] == pytest.approx(delay, rel=1e-9)
    g = sc.params.gains
    k0, kn, kr = float(g.k0), float(g.k_nu), float(g.k_rho)
    w2 = 0.5 * (k0**2 * kn**2 + np.sqrt(k0**4 * kn**4 + 4.0 * k0**2 * kr**2))
    f = report["margins"]["f"]
    assert f["gain_crossover"] == pytest.approx(np.sqrt(w2), rel=1e-10)
    assert f["phase_margin_deg"] == pytest.approx(np.degrees(np.arctan(kn * np.sqrt(w2) / kr)), abs=1e-8)
    assert f["gain_margin_db"] is None and f["phase_crossovers"] == []  # the phase never reaches -180 deg
    assert report["margins"]["tau_x"]["gain_reduction_margin_db"] < 0  # conditionally stable: the cascade


def _fly_delayed(A, b, c, delay: float, steps_per_delay: int, seconds: float) -> np.ndarray:
    """|z| over time of the loop closed again with its input delayed: z' = A z + b e, e(t) = -c z(t - delay), the
    input held over each step h = delay / steps_per_delay (z advanced exactly over a step by the matrix exponential of
    [[A, b], [0, 0]])."""
    n, h = A.shape[0], delay / steps_per_delay
    E = expm(np.block([[A, b[:, None]], [np.zeros((1, n + 1))]]) * h)
    Phi, Gamma = E[:n, :n], E[:n, n]
    z = np.random.default_rng(0).standard_normal(n)  # a start that excites every mode
    z /= np.linalg.norm(z)
    held = np.zeros(steps_per_delay)  # e over the last delay (the loop at rest before t = 0)
    norms = []
    for k in range(int(seconds / h)):
        e = held[k % steps_per_delay]
        held[k % steps_per_delay] = -c @ z  # used steps_per_delay steps later
        z = Phi @ z + Gamma * e
        norms.append(np.linalg.norm(z))
    return np.asarray(norms)


def test_an_input_delay_within_the_delay_margin_is_flown_stable_and_beyond_it_unstable(pd):
    """The linear closed loop (the model's L_i closed again) flown with the input of the channel of least delay
    margin delayed exactly (a shift register of held inputs, each step integrated exactly, steps of 1/400 of the
    delay, which adds half a step): at 0.95 of the delay margin the perturbation decays, at 1.05 it grows."""
    _, model, report = pd
    i = min(range(4), key=lambda j: report["margins"][CHANNELS[j]]["delay_margin_s"])
    margin = report["margins"][CHANNELS[i]]["delay_margin_s"]
    A, b, c = model.loop_at_input(i)
    for factor, grows in ((0.95, False), (1.05, True)):
        norms = _fly_delayed(A, b, c, factor * margin, 400, 4.0)
        late, early = norms[-len(norms) // 8 :].max(), norms[: len(norms) // 8].max()
        assert (late > 10.0 * early) if grows else (late < 0.1 * early), (factor, early, late)


def test_cli_writes_the_tables_json_and_both_figures_and_refuses_bad_times(tmp_path, capsys, pd):
    """thesis-6.1 with a 5 ms [sampling] loop, ideal sensors: the tables, the JSON (poles equal to the Python
    analysis', the sampled loop's poles log(z)/Ts below 10 rad/s within 1 % of the continuous ones), poles.png and
    bode.png; on the circle at --at times; --at that is not a number or outside [0, duration], a formation, and --at
    on a moving path with the Mambo's estimator are refused with exit status 2 before any work."""
    out, plots = tmp_path / "lin.json", tmp_path / "plots"
    argv = ["study", "linear", "thesis-6.1", "--set", "sampling.sensors=ideal", "--json", str(out)]
    assert main([*argv, "--plot", str(plots)]) == 0
    printed = capsys.readouterr().out
    assert "phase margin [deg]" in printed and "sampled loop at t = 0 s, Ts = 0.005 s" in printed
    doc = json.loads(out.read_text())
    assert {"operating_points", "channels", "axes", "timing", "scenario", "wall_s", "title"} <= set(doc)
    (point,) = doc["operating_points"]
    assert point["label"] == "hover" and point["rho"] == [1.0, 0.0, -1.5]
    c, s = point["continuous"], point["sampled"]
    assert {"states", "poles", "stable", "margins", "bandwidth", "set_point_dc_gain", "bode"} <= set(c)
    assert c["stable"] and s["stable"] and set(c["margins"]) == set(s["margins"]) == set(CHANNELS)
    _, model = _model("thesis-6.1")
    ours = np.array([p["re"] + 1j * p["im"] for p in c["poles"]])
    assert _matches(ours, np.linalg.eigvals(model.A), 1e-12)
    slow = [p["re"] + 1j * p["im"] for p in s["poles"] if p["natural_frequency"] and 0.1 < p["natural_frequency"] < 10]
    assert len(slow) == 9 and _matches(np.array(slow), ours[np.abs(ours) < 10], 1e-2)  # the rates' poles move 8 %
    assert s["margins"]["f"]["phase_margin_deg"] == pytest.approx(c["margins"]["f"]["phase_margin_deg"], abs=1.0)
    assert all(1.0 < w < 3.0 for w in c["bandwidth"].values())
    for name in ("poles.png", "bode.png"):
        assert (plots / name).stat().st_size > 10_000
    assert main(["study", "linear", "thesis-6.1", "--at", "0,2.5", "--json", str(out)]) == 0
    points = json.loads(out.read_text())["operating_points"]
    assert [p["label"] for p in points] == ["t = 0 s", "t = 2.5 s"] and not points[0]["hover"]
    assert points[1]["rho"] == pytest.approx([np.cos(2.5), np.sin(2.5), -1.5 - np.sin(2.5)], abs=1e-12)  # (3.8)
    for p in points:  # on the circle omega_r != 0: the reference is a solution of the loop, in these coordinates too
        assert p["continuous"]["stable"] and p["continuous"]["reference_residual"] < 1e-12
    for bad, message in (
        (["--at", "1,abc"], "'abc' is not a number of seconds"),
        (["--at", "31"], "outside the scenario's flight [0, 30] s"),
        (["--at", "nan"], "outside"),
    ):
        assert main(["study", "linear", "thesis-6.1", *bad]) == 2
        assert message in capsys.readouterr().err
    assert main(["study", "linear", "formation-3"]) == 2
    assert "drop its [formation] section" in capsys.readouterr().err
    assert main(["study", "linear", "mambo-6.1", "--at", "2"]) == 2
    assert "sensors = 'mambo' starts at rest" in capsys.readouterr().err
