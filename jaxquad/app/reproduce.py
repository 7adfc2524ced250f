"""`jaxquad reproduce`: the thesis' figures regenerated from our model, and a report that sets each claim of the
thesis beside our number (docs/model.md lists where jaxquad departs from the printed thesis)."""

from __future__ import annotations

import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

from jaxquad.analysis.error_systems import simulate_altitude_error
from jaxquad.analysis.lyapunov import monotonicity, observer_for
from jaxquad.analysis.stiffness import stiffness
from jaxquad.app.scenario import Scenario, load
from jaxquad.core import so3
from jaxquad.core.files import atomic, write_json, write_text
from jaxquad.core.programs import compile_program
from jaxquad.model.reference import reference_state
from jaxquad.sim.batch import simulate

RUNS = ("thesis-4.2", "thesis-4.2-separate", "thesis-6.1", "thesis-6.2", "thesis-6.2-exact")


def _run(preset: str, timing: dict) -> tuple[Scenario, Any]:
    """(the scenario, its rollout with diagnostics); the compile seconds are added to timing["compile_s"]."""
    s = load(preset)
    compiled = compile_program(
        simulate,
        (s.controller, s.simulation, s.params, s.initial),
        {"c0": s.controller_initial, "observer": observer_for(s.controller)},
    )
    timing["compile_s"] += compiled.timing.compile_s
    return s, compiled()


def _log_axes(ax, ylabel):
    ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3, which="both")


def _save(fig, out, name) -> str:
    fig.tight_layout()
    with atomic(os.path.join(out, name), "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    return name


def _positions(s, r, title, out, name):
    ts, rho, rho_r = np.asarray(r.ts), np.asarray(r.x.rho), np.asarray(r.rho_r)
    fig = Figure(figsize=(8, 7))
    axes = fig.subplots(3, 1, sharex=True)
    for i, lab in enumerate(("x", "y", "z")):
        axes[i].plot(ts, rho_r[:, i], "r", label="reference")
        axes[i].plot(ts, rho[:, i], "b", label="jaxquad")
        axes[i].set_ylabel(f"{lab} [m]")
        axes[i].grid(alpha=0.3)
    axes[0].legend()
    axes[2].set_xlabel("time [s]")
    fig.suptitle(title)
    return _save(fig, out, name)


def reproduce(out: str, progress=print) -> dict:
    """Write the figures and report.md (and numbers.json) into `out`; returns the numbers."""
    os.makedirs(out, exist_ok=True)
    t_start = time.perf_counter()
    runs, timing = {}, {"compile_s": 0.0}
    for preset in RUNS:
        progress(f"simulating {preset} ...")
        runs[preset] = _run(preset, timing)
    s62 = runs["thesis-6.2"][0]
    g, model, reference = s62.params.gains, s62.params.model, s62.params.reference
    progress("simulating the reduced altitude system of Sec. 5.2 ...")
    s0 = load("thesis-5.2").altitude_initial  # Table 5.1, the estimates at zero
    assert s0 is not None  # thesis-5.2 flies [controller] loop = 'altitude'
    alt = simulate_altitude_error(g, model, reference, s0, jnp.linspace(0.0, 30.0, 6001))
    progress("closed-loop eigenvalues ...")
    stiff = stiffness(s62.controller, s62.params, 0.0, s62.initial, s62.controller_initial)
    figs = {}

    # Fig. 4.2/4.3: state feedback, k0 = 10, both saturations (full loop; the thesis plots the reduced systems).
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for preset, style in (("thesis-4.2", "b"), ("thesis-4.2-separate", "g--")):
        r = runs[preset][1]
        axes[0].plot(r.ts, r.series.rho_e_norm, style, label=preset)
        axes[1].plot(r.ts, r.series.nu_e_norm, style, label=preset)
    axes[0].set_ylabel("||rho_e|| [m]"), axes[1].set_ylabel("||nu_e|| [m/s]")
    for ax in axes:
        ax.set_xlim(0, 8), ax.set_xlabel("time [s]"), ax.grid(alpha=0.3), ax.legend()
    figs["4.2"] = _save(fig, out, "fig_4_2.png")
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    r = runs["thesis-4.2"][1]
    axes[0].plot(r.ts, r.series.angle_R_e), axes[0].set_ylabel("||log R_e|| [rad]")
    axes[1].plot(r.ts, r.series.omega_e_norm), axes[1].set_ylabel("||omega_e|| [rad/s]")
    for ax in axes:
        ax.set_xlim(0, 4), ax.set_xlabel("time [s]"), ax.grid(alpha=0.3)
    figs["4.3"] = _save(fig, out, "fig_4_3.png")

    # Fig. 5.1, 5.2, B.1: the reduced altitude system.
    ts = np.asarray(alt.ts)
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    axes[0].plot(ts, np.linalg.norm(alt.states.rho_e, axis=1), "b", label="||rho_e||")
    axes[0].plot(ts, np.linalg.norm(alt.states.rho_e_hat, axis=1), "r--", label="||rho_e_hat||")
    axes[1].plot(ts, np.linalg.norm(alt.states.nu_e, axis=1), "b", label="||nu_e||")
    axes[1].plot(ts, np.linalg.norm(alt.states.nu_e_hat, axis=1), "r--", label="||nu_e_hat||")
    for ax in axes:
        ax.set_xlim(0, 20), ax.set_xlabel("time [s]"), ax.grid(alpha=0.3), ax.legend()
    figs["5.1"] = _save(fig, out, "fig_5_1.png")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.plot(ts, alt.V)
    _log_axes(ax, "V (5.9)")
    figs["5.2"] = _save(fig, out, "fig_5_2.png")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.plot(ts, -np.asarray(alt.B1), label="-(B.1)")
    ax.plot(ts, -np.asarray(alt.dV), "k:", label="-dV/dt by jax.jvp")
    _log_axes(ax, "-dV/dt")
    ax.legend()
    figs["B.1"] = _save(fig, out, "fig_B_1.png")

    # Fig. 5.3, 5.4, B.2: the attitude controller/observer from (5.25) (the first 10 s of thesis-6.2).
    r62, r62x = runs["thesis-6.2"][1], runs["thesis-6.2-exact"][1]
    d = r62.diagnostics
    t62 = np.asarray(r62.ts)
    first10 = t62 <= 10.0
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    axes[0].plot(t62[first10], np.asarray(r62.series.angle_R_e)[first10], "b", label="||log R_e||")
    axes[0].plot(t62[first10], np.asarray(d["angle_R_tilde"])[first10], "r--", label="||log R_tilde||")
    axes[1].plot(t62[first10], np.asarray(r62.series.omega_e_norm)[first10], "b", label="||omega_e||")
    axes[1].plot(t62[first10], np.asarray(d["omega_tilde_norm"])[first10], "r--", label="||omega_tilde||")
    for ax in axes:
        ax.set_xlabel("time [s]"), ax.grid(alpha=0.3), ax.legend()
    figs["5.3"] = _save(fig, out, "fig_5_3.png")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.plot(t62, d["V_5_27"], label="torque thesis (literal)")
    ax.plot(t62, r62x.diagnostics["V_5_27"], "--", label="torque exact")
    _log_axes(ax, "V (5.27)")
    ax.legend()
    figs["5.4"] = _save(fig, out, "fig_5_4.png")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.plot(t62[first10], -np.asarray(r62x.diagnostics["B_2"])[first10], label="-(B.2), torque exact")
    ax.plot(t62[first10], -np.asarray(r62x.diagnostics["dV_5_27"])[first10], "k:", label="-dV/dt by jax.jvp")
    _log_axes(ax, "-dV/dt")
    ax.legend()
    figs["B.2"] = _save(fig, out, "fig_B_2.png")

    # Fig. 6.1, 6.2, 6.3: full flights.
    figs["6.1"] = _positions(*runs["thesis-6.1"], "thesis-6.1: state feedback, k0 = 1", out, "fig_6_1.png")
    figs["6.2"] = _positions(*runs["thesis-6.2"], "thesis-6.2: output feedback", out, "fig_6_2.png")
    c = r62.controller_state
    refs = jax.vmap(lambda t: reference_state(reference.path, model, t))(r62.ts)
    Q = jnp.einsum("tji,tjk->tik", refs.R_r, r62.x.R)  # R_r^T R, which R_hat estimates
    w = r62.x.omega - jnp.einsum("tji,tj->ti", Q, refs.omega_r)  # omega - R^T R_r omega_r, which omega_hat estimates
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for i, lab in enumerate(("roll", "pitch", "yaw")):
        axes[0].plot(t62, so3.to_euler(c.R_hat)[:, i], label=f"{lab} of R_hat")
        axes[0].plot(t62, so3.to_euler(Q)[:, i], "k:", lw=0.8)
        axes[1].plot(t62, c.omega_hat[:, i], label=f"omega_hat_{lab[0]}")
        axes[1].plot(t62, w[:, i], "k:", lw=0.8)
    axes[0].set_ylabel("Euler angles [rad] (dotted: of R_r^T R)")
    axes[1].set_ylabel("[rad/s] (dotted: omega - R^T R_r omega_r)")
    for ax in axes:
        ax.set_xlim(0, 10), ax.set_xlabel("time [s]"), ax.grid(alpha=0.3), ax.legend(fontsize=7)
    figs["6.3"] = _save(fig, out, "fig_6_3.png")

    numbers = _numbers(runs, alt, stiff)
    numbers["figures"] = figs
    numbers["wall_s"] = time.perf_counter() - t_start
    numbers["timing"] = timing | {"wall_s": numbers["wall_s"]}
    write_json(numbers, os.path.join(out, "numbers.json"))
    write_text(_report(numbers), os.path.join(out, "report.md"))
    return numbers


def _numbers(runs, alt, stiff) -> dict:
    m = {
        p: {k: float(getattr(r.metrics, k)) for k in ("mean_position_error", "settling_time", "final_position_error")}
        for p, (_, r) in runs.items()
    }
    r62, r62x = runs["thesis-6.2"][1], runs["thesis-6.2-exact"][1]
    return {
        "metrics": m,
        "reduced_altitude": {
            "mean_rho_e_norm": float(alt.mean_rho_e_norm),
            "settling_time": float(alt.settling_time),
            "V_5_9": monotonicity(alt.ts, alt.V),
            "max_B1": float(jnp.max(alt.B1)),
            "max_abs_dV_minus_B1": float(jnp.max(jnp.abs(alt.dV - alt.B1))),
        },
        "thesis-6.2": {
            "V_5_9": monotonicity(r62.ts, r62.diagnostics["V_5_9"]),
            "V_5_27": monotonicity(r62.ts, r62.diagnostics["V_5_27"]),
            "final_angle_R_e": float(r62.series.angle_R_e[-1]),
            "final_estimation_errors": {
                k: float(r62.diagnostics[k][-1])
                for k in ("rho_e_tilde_norm", "nu_e_tilde_norm", "angle_R_tilde", "omega_tilde_norm")
            },
        },
        "thesis-6.2-exact": {
            "V_5_27": monotonicity(r62x.ts, r62x.diagnostics["V_5_27"]),
            "final_angle_R_e": float(r62x.series.angle_R_e[-1]),
            # relative to |(B.2)|, with a floor of 1e-12 |(B.2)(0)| where both are round-off
            "max_rel_dV_minus_B2": float(
                jnp.max(
                    jnp.abs(r62x.diagnostics["dV_5_27"] - r62x.diagnostics["B_2"])
                    / (jnp.abs(r62x.diagnostics["B_2"]) + 1e-12 * jnp.abs(r62x.diagnostics["B_2"][0]))
                )
            ),
        },
        "stiffness": stiff,
    }


def _report(n: dict) -> str:
    m = n["metrics"]
    alt, of, ofx, st = n["reduced_altitude"], n["thesis-6.2"], n["thesis-6.2-exact"], n["stiffness"]
    rows = [
        (
            "Sec. 4.2: PD saturated at once settles faster than per term (k0 = 10)",
            '"marginally faster, with lower average error"',
            f"settling {m['thesis-4.2']['settling_time']:.3f} s vs {m['thesis-4.2-separate']['settling_time']:.3f} s; "
            f"mean error {m['thesis-4.2']['mean_position_error']:.4f} m "
            f"vs {m['thesis-4.2-separate']['mean_position_error']:.4f} m",
        ),
        (
            "Fig. 6.1: state feedback (k0 = 1) tracks (3.8)",
            "converges",
            f"mean error {m['thesis-6.1']['mean_position_error']:.4f} m, "
            f"settling {m['thesis-6.1']['settling_time']:.2f} s, "
            f"final {m['thesis-6.1']['final_position_error']:.2e} m",
        ),
        (
            "Fig. 5.1: the estimates converge to the errors (reduced system, Table 5.1)",
            "converge",
            f"mean ||rho_e|| {alt['mean_rho_e_norm']:.4f} m over 30 s, settling {alt['settling_time']:.2f} s",
        ),
        (
            "Fig. 5.2: V (5.9) decreases (reduced system)",
            "decreasing, UaGAS",
            "monotone"
            if alt["V_5_9"]["above_floor"]["monotone_nonincreasing"]
            else f"rises at {alt['V_5_9']['above_floor']['first_increase_t']} s",
        ),
        (
            "Fig. B.1: (B.1) < 0",
            "negative definite",
            f"max (B.1) = {alt['max_B1']:.3g}; abs(dV/dt - (B.1)) <= {alt['max_abs_dV_minus_B1']:.2g} "
            "(with (5.11) corrected by k0^2)",
        ),
        (
            "Fig. 6.2: output feedback tracks (3.8)",
            "converges",
            f"mean error {m['thesis-6.2']['mean_position_error']:.5f} m, "
            f"settling {m['thesis-6.2']['settling_time']:.3f} s",
        ),
        (
            "Full loop: V (5.9) decreases",
            "(plotted for the reduced system only)",
            f"not monotone: first rise at t = {of['V_5_9']['above_floor']['first_increase_t']:.3f} s (the attitude "
            "loop has not converged, so the actual thrust differs from u)",
        ),
        (
            "Fig. 5.3: attitude and estimation errors converge",
            "converge",
            f"||log R_e|| at 30 s: {of['final_angle_R_e']:.2e} rad (literal (5.22)), {ofx['final_angle_R_e']:.2e} rad "
            f"(with Delta); ||log R_tilde|| {of['final_estimation_errors']['angle_R_tilde']:.2e}",
        ),
        (
            "Fig. 5.4 / B.2: V (5.27) decreases, (B.2) is its derivative",
            "decreasing",
            f"literal: min {of['V_5_27']['V_min']:.2e} at {of['V_5_27']['t_V_min']:.2f} s, then rises to "
            f"{of['V_5_27']['V_end']:.2e}; with Delta: monotone to {ofx['V_5_27']['V_end']:.2e}, "
            f"max abs(dV/dt - (B.2)) / abs(B.2) = {ofx['max_rel_dV_minus_B2']:.1e}",
        ),
        (
            "Sec. 6.2: the discrete output-feedback loop diverges at Ts = 5 ms",
            "diverges; works for Ts <= 1e-5 s",
            f"fastest eigenvalues {st['eigenvalues_top6'][0][0]:.0f} +- {abs(st['eigenvalues_top6'][0][1]):.0f}i: "
            f"forward Euler is stable only for h < {st['forward_euler_step_bound_s']:.3g} s, RK4 for h < "
            f"{st['rk4_step_bound_s']:.3g} s",
        ),
    ]
    lines = [
        "# The thesis reproduced by jaxquad",
        "",
        "Every figure in this folder is regenerated from jaxquad's model; the table sets each claim of the thesis",
        "beside our number. Known discrepancies with the thesis' printed numbers: docs/model.md, "
        '"Where jaxquad departs"',
        "((3.8) vs Table 4.1, (4.31) not reproducible, the k0^2 slip in (5.11), Delta in (5.19b)/(5.22), A.8 vs",
        "(5.5b), the non-orthonormal (5.25c)). Figs. 4.2 and 4.3 show the full closed loop (the thesis plots the",
        "reduced error systems).",
        "",
        "| claim | thesis | jaxquad |",
        "|---|---|---|",
        *(f"| {a} | {b} | {c} |".replace("||", "‖") for a, b, c in rows),
        "",
        "| figure | file |",
        "|---|---|",
        *(f"| {k} | ![{k}]({v}) |" for k, v in n["figures"].items()),
        "",
    ]
    return "\n".join(lines)
