"""Figures of runs, tuning, sweeps and studies (as the thesis' Figs. 4.2, 4.3, 6.1): each function returns matplotlib
Figures and leaves the backend alone (they are made without pyplot); save_figure writes one as PNG.
In a notebook, display(fig) shows one; `fig.savefig(path)` or save_figure saves it.
"""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib.collections import Collection
from matplotlib.figure import Figure

from jaxquad.app.report import ScenarioRun
from jaxquad.core.errors import JaxquadError
from jaxquad.core.files import atomic


def _document(doc, what: str, keys: tuple[str, ...]) -> None:
    """JaxquadError unless doc is the JSON document `what` writes, holding keys (a plot function's check)."""
    if not isinstance(doc, dict):
        raise JaxquadError(f"expected the document of {what} (a dict, as its JSON holds), got {type(doc).__name__}")
    missing = [k for k in keys if k not in doc]
    if missing:
        raise JaxquadError(f"this is not the document of {what}: it has no {missing[0]!r}")


def _run(run, what: str) -> None:
    if not isinstance(run, ScenarioRun):
        raise JaxquadError(f"{what} draws a ScenarioRun (jaxquad.run_scenario(...)), got {type(run).__name__}")


def save_figure(fig: Figure, path: str, dpi: int = 120) -> str:
    """Write fig as a PNG at path, atomically (creating its folder); returns the path."""
    with atomic(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight")
    return str(path)


def plot_run(run: ScenarioRun, max_members: int = 32) -> Figure:
    """Per axis rho_r against rho (first member); ||rho_e||, (4.3), ||log R_e||, ||omega_e|| over time for up to
    max_members members; the x-y view of the path (first member); and the control effort: the thrust f, the torques
    and the four rotor thrusts the command asks for against the vehicle's limits, the time at them named. A
    formation's run as plot_formation."""
    _run(run, "plot_run")
    r = run.rollout
    if r.formation is not None:
        return plot_formation(run)
    ts = np.asarray(r.ts[0])
    fig = Figure(figsize=(17, 10))
    grid = fig.add_gridspec(4, 3)
    axes = np.array([[fig.add_subplot(grid[i, j]) for j in range(2)] for i in range(4)])
    for ax in axes[1:, :].ravel():
        ax.sharex(axes[0, 0])
    if r.x is not None:
        assert r.rho_r is not None  # kept with the states
        rho, rho_r = np.asarray(r.x.rho[0]), np.asarray(r.rho_r[0])
        for i, label in enumerate(("x (north)", "y (east)", "z (down)")):
            ax = axes[i, 0]
            ax.plot(ts, rho_r[:, i], "k--", label="reference")
            ax.plot(ts, rho[:, i], label="drone")
            if r.measured is not None:  # the sampled-data loop: what the controller measured
                ax.plot(np.asarray(r.measured.t[0]), np.asarray(r.measured.rho[0])[:, i], ":", label="estimate")
            ax.set_ylabel(f"{label} [m]")
            ax.grid(alpha=0.3)
        axes[0, 0].legend(loc="upper right")
        top = fig.add_subplot(grid[0:2, 2])
        top.plot(rho_r[:, 1], rho_r[:, 0], "k--", label="reference")
        top.plot(rho[:, 1], rho[:, 0], label="drone")
        top.plot(rho[0, 1], rho[0, 0], "o", color="C0", label="start")
        top.set_xlabel("y east [m]")
        top.set_ylabel("x north [m]")
        top.set_aspect("equal", adjustable="datalim")
        top.set_title("x-y view (north up)")
        top.legend(loc="upper right", fontsize=8)
        top.grid(alpha=0.3)
    axes[3, 0].plot(ts, np.asarray(r.series.f[0]))
    axes[3, 0].set_ylabel("thrust f [N]")
    axes[3, 0].set_xlabel("time [s]")
    axes[3, 0].grid(alpha=0.3)
    n = min(max_members, run.batch_size)
    panels = [
        ("position_error", "||rho - rho_r|| [m]"),
        ("error_measure", "error measure (4.3)"),
        ("angle_R_e", "||log R_e|| [rad]"),
        ("omega_e_norm", "||omega_e|| [rad/s]"),
    ]
    for ax, (key, label) in zip(axes[:, 1], panels, strict=True):
        vals = np.asarray(getattr(r.series, key))
        for j in range(n):
            ax.semilogy(ts, np.maximum(vals[j], 1e-16), lw=0.8, alpha=0.6 if n > 1 else 1.0)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[3, 1].set_xlabel("time [s]")
    _effort(fig.add_subplot(grid[2, 2], sharex=axes[0, 0]), fig.add_subplot(grid[3, 2], sharex=axes[0, 0]), run)
    fig.suptitle(f"{run.scenario.name}: {run.batch_size} run(s), {run.scenario.simulation.solver}")
    fig.tight_layout()
    return fig


def _effort(torques, rotors, run: ScenarioRun) -> None:
    """The first member's torques and commanded rotor thrusts against [0, max_rotor_thrust]."""
    r, v = run.rollout, run.scenario.vehicle
    ts = np.asarray(r.ts[0])
    tau = np.asarray(r.series.tau[0])
    for i, axis in enumerate("xyz"):
        torques.plot(ts, tau[:, i], lw=0.9, label=f"tau_{axis}")
    torques.set_ylabel("torque [N m]")
    torques.legend(loc="upper right", fontsize=8, ncol=3)
    torques.grid(alpha=0.3)
    T = np.asarray(r.series.rotor_thrust[0])
    for i in range(4):
        rotors.plot(ts, T[:, i], lw=0.9, label=f"rotor {i + 1}")
    for limit in (0.0, v.max_rotor_thrust):
        rotors.axhline(limit, color="r", ls=":", lw=1.0)
    at = float(np.asarray(r.metrics.time_at_rotor_limits)[0])
    rotors.set_title(
        f"commanded rotor thrusts ({v.name}: 0 to {v.max_rotor_thrust:.4g} N; {at:.3g} s outside)", fontsize=9
    )
    rotors.set_ylabel("rotor thrust [N]")
    rotors.set_xlabel("time [s]")
    rotors.legend(loc="upper right", fontsize=8, ncol=4)
    rotors.grid(alpha=0.3)


def plot_formation(run: ScenarioRun) -> Figure:
    """A formation's first member: every drone's path against its reference in 3-D (NED drawn with up as up), and
    over time the formation error, every drone's ||rho - rho_r|| and the least distance between two drones."""
    _run(run, "plot_formation")
    r, f = run.rollout, run.scenario.resolved["formation"]
    ts = np.asarray(r.ts[0])
    fig = Figure(figsize=(14, 6.5))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.2, 1.0))
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")
    if r.x is not None:
        assert r.rho_r is not None  # kept with the states
        rho, rho_r = np.asarray(r.x.rho[0]), np.asarray(r.rho_r[0])
        for i in range(rho.shape[1]):
            ax3.plot(rho_r[:, i, 0], rho_r[:, i, 1], -rho_r[:, i, 2], "--", color=f"C{i}", lw=0.8)
            ax3.plot(rho[:, i, 0], rho[:, i, 1], -rho[:, i, 2], color=f"C{i}", label=f"drone {i}")
            ax3.scatter(*rho[0, i, :2], -rho[0, i, 2], color=f"C{i}", marker="o")
        ax3.set_xlabel("x north [m]")
        ax3.set_ylabel("y east [m]")
        ax3.set_zlabel("altitude -z [m]")
        ax3.legend(loc="upper left")
        ax3.set_title("paths (dashed: references; dots: starts)")
    fm = r.formation
    assert fm is not None  # plot_run sends a formation's runs here
    axes = [fig.add_subplot(grid[k, 1]) for k in range(3)]
    axes[0].semilogy(ts, np.maximum(np.asarray(fm.formation_error[0]), 1e-16), "k")
    axes[0].set_ylabel("formation error [m]")
    errors = np.asarray(r.series.position_error[0])
    for i in range(errors.shape[1]):
        axes[1].semilogy(ts, np.maximum(errors[:, i], 1e-16), color=f"C{i}", label=f"drone {i}")
    axes[1].set_ylabel("||rho - rho_r|| [m]")
    axes[1].legend(fontsize=8, ncol=2)
    if r.x is not None:
        rho = np.asarray(r.x.rho[0])
        first, second = np.triu_indices(rho.shape[1], 1)
        axes[2].plot(ts, np.min(np.linalg.norm(rho[:, first] - rho[:, second], axis=-1), axis=1), "k")
    axes[2].axhline(f["collision_distance"], color="r", ls=":", label="collision_distance")
    axes[2].set_ylabel("least distance [m]")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(
        f"{run.scenario.name}: {f['drones']} drones, graph {f.get('graph', 'edges')}, feedforward {f['feedforward']}"
    )
    fig.tight_layout()
    return fig


def animate_top_view(run: ScenarioRun, path: str, fps: int = 15, seconds_per_frame: float = 0.2) -> str | None:
    """A top view (north up, east right) of the first member's drones and references flying, written to path as GIF
    (Pillow) or MP4 (ffmpeg) by its suffix; returns path, or None (with the reason printed) where that writer is
    missing. Needs the run's states (keep_states)."""
    _run(run, "animate_top_view")
    from matplotlib import animation

    suffix = str(path).rsplit(".", 1)[-1].lower()
    writers = {"gif": "pillow", "mp4": "ffmpeg"}
    if suffix not in writers:
        raise JaxquadError(f"an animation is written as .gif or .mp4, got {path!r}")
    if not animation.writers.is_available(writers[suffix]):
        print(f"skipped {path}: matplotlib's {writers[suffix]} writer is not installed here")
        return None
    r = run.rollout
    assert r.x is not None and r.rho_r is not None, "animate_top_view needs the run's states (keep_states)"
    rho, rho_r, ts = np.asarray(r.x.rho[0]), np.asarray(r.rho_r[0]), np.asarray(r.ts[0])
    if rho.ndim == 2:  # one drone
        rho, rho_r = rho[:, None], rho_r[:, None]
    every = max(1, round(seconds_per_frame / float(ts[1] - ts[0])))
    frames = range(0, len(ts), every)
    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    n = rho.shape[1]
    for i in range(n):
        ax.plot(rho_r[:, i, 1], rho_r[:, i, 0], "--", color=f"C{i}", lw=0.6)
    trails = [ax.plot([], [], color=f"C{i}", lw=1.0)[0] for i in range(n)]
    drones = ax.scatter(rho[0, :, 1], rho[0, :, 0], c=[f"C{i}" for i in range(n)], s=40, zorder=3)
    targets = ax.scatter(
        rho_r[0, :, 1], rho_r[0, :, 0], facecolors="none", edgecolors=[f"C{i}" for i in range(n)], s=60, zorder=3
    )
    clock = ax.set_title("")
    lo = np.minimum(rho.min(axis=(0, 1)), rho_r.min(axis=(0, 1))) - 0.2
    hi = np.maximum(rho.max(axis=(0, 1)), rho_r.max(axis=(0, 1))) + 0.2
    ax.set_xlim(lo[1], hi[1])
    ax.set_ylim(lo[0], hi[0])
    ax.set_aspect("equal")
    ax.set_xlabel("y east [m]")
    ax.set_ylabel("x north [m]")
    ax.grid(alpha=0.3)

    def draw(k):
        for i, line in enumerate(trails):
            line.set_data(rho[: k + 1, i, 1], rho[: k + 1, i, 0])
        drones.set_offsets(rho[k, :, [1, 0]].T)
        targets.set_offsets(rho_r[k, :, [1, 0]].T)
        clock.set_text(f"{run.scenario.name}: t = {ts[k]:.1f} s (circles: references)")
        return [*trails, drones, targets, clock]

    anim = animation.FuncAnimation(fig, draw, frames=frames, blit=False)
    from pathlib import Path

    Path(path).absolute().parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(path), writer=writers[suffix], fps=fps, dpi=72)
    return str(path)


def plot_altitude(doc: dict) -> Figure:
    """A reduced altitude run (Figs. 5.1, 5.2, B.1): errors against estimates, V (5.9), -(B.1)."""
    _document(
        doc, "a reduced altitude run (jaxquad simulate, loop = 'altitude')", ("t", "diagnostics", "position_error")
    )
    t, d = np.asarray(doc["t"]), doc["diagnostics"]
    fig = Figure(figsize=(16, 3.8))
    axes = fig.subplots(1, 4)
    axes[0].plot(t, doc["position_error"], label="||rho_e||")
    axes[0].plot(t, d["rho_e_hat_norm"], "--", label="||rho_e_hat||")
    axes[1].plot(t, d["nu_e_norm"], label="||nu_e||")
    axes[1].plot(t, d["nu_e_hat_norm"], "--", label="||nu_e_hat||")
    axes[2].semilogy(t, d["V_5_9"], label="V (5.9)")
    axes[3].semilogy(t, -np.asarray(d["B_1"]), label="-(B.1)")
    axes[3].semilogy(t, -np.asarray(d["dV_5_9"]), "k:", label="-dV/dt (jax.jvp)")
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.suptitle(f"{doc['scenario']['name']}: reduced altitude error system")
    fig.tight_layout()
    return fig


def plot_tuning(doc: dict, flights: dict) -> dict[str, Figure]:
    """{"loss": training and validation objective per step, "trajectories": reference against the first validation
    member's position per axis, starting and tuned gains, "errors": ||rho - rho_r|| of the first validation members,
    before and after, and with a gain schedule "schedule": each scheduled gain against time} (the CLI saves them as
    NAME.png)."""
    _document(doc, "jaxquad tune", ("history", "validation"))
    loss = Figure(figsize=(8, 4.5))
    ax = loss.subplots()
    train = [(r["step"], r["train"]["objective"]) for r in doc["history"] if "train" in r]
    val = [(r["step"], r["validation"]["objective"]) for r in doc["history"] if "validation" in r]
    ax.plot(*zip(*train, strict=True), label="training batch")
    ax.plot(*zip(*val, strict=True), "o", label="validation batch (at the steps it was flown)")  # no line between
    ax.set_xlabel("step")
    ax.set_ylabel("objective: mean ||rho - rho_r|| + w S [m]")
    ax.set_title(f"tuning {doc['scenario'].get('name', '')}".strip())
    ax.grid(alpha=0.3)
    ax.legend()

    ts, rho_r = flights["ts"], flights["rho_r"]
    start, tuned = flights["start"]["rho"][0], flights["tuned"]["rho"][0]
    if rho_r.ndim == 2:  # one drone; a formation has a drone axis after the time axis, and every drone is drawn
        rho_r, start, tuned = rho_r[:, None], start[:, None], tuned[:, None]
    trajectories = Figure(figsize=(9, 8))
    axes = trajectories.subplots(3, 1, sharex=True)
    for i, (ax, label) in enumerate(zip(axes, ("x (north)", "y (east)", "z (down)"), strict=True)):
        for d in range(rho_r.shape[1]):
            first = d == 0  # every drone is drawn, the legend names each line once
            ax.plot(ts, rho_r[:, d, i], "k--", label="reference" if first else None)
            ax.plot(ts, start[:, d, i], color="C0", label="starting gains" if first else None)
            ax.plot(ts, tuned[:, d, i], color="C1", label="tuned gains" if first else None)
        ax.set_ylabel(f"{label} [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("time [s]")

    errors = Figure(figsize=(9, 4.5))
    ax = errors.subplots()
    for label, style in (("start", "--"), ("tuned", "-")):
        for j, e in enumerate(flights[label]["position_error"]):  # a formation's: the mean over its drones
            e = e if e.ndim == 1 else e.mean(axis=-1)
            ax.semilogy(ts, np.maximum(e, 1e-12), style, color=f"C{j}", label=f"member {j}, {label}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("||rho - rho_r|| [m]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    out = {"loss": loss, "trajectories": trajectories, "errors": errors}
    if "gain_schedule" in doc:
        out["schedule"] = _plot_schedule(doc, float(ts[-1]))
    return out


def _plot_schedule(doc: dict, duration: float) -> Figure:
    """Each scheduled gain against time over the flight: the tuned spline through its knots (dots), beside the
    starting constant."""
    import jax.numpy as jnp

    from jaxquad.control.schedule import spline

    sch = doc["gain_schedule"]
    names = list(sch["values"])
    fig = Figure(figsize=(9, 2.6 * len(names)))
    axes = np.atleast_1d(fig.subplots(len(names), 1, sharex=True))
    t = np.linspace(0.0, duration, 801)
    for ax, n in zip(axes, names, strict=True):
        g0, v = doc["initial_gains"][n], np.asarray(sch["values"][n])
        y = jnp.asarray(np.log(v / g0))
        s = np.asarray(spline(y - y[0], jnp.asarray(t), jnp.asarray(sch["span_s"]), sch["periodic"]))
        ax.plot(t, g0 * np.exp(float(y[0]) + s), color="C1", label="tuned schedule")
        knots = np.asarray(sch["knot_times_s"])
        for k in range(int(np.ceil(duration / sch["span_s"])) if sch["periodic"] else 1):
            shown = knots + k * sch["span_s"]
            ax.plot(
                shown[shown <= duration], v[shown <= duration], "o", color="C1", ms=4, label="knots" if k == 0 else None
            )
        ax.axhline(g0, color="C0", ls="--", label="starting gain")
        ax.set_ylabel(n)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"gain schedule over the {sch['over']} ({len(v)} knots, span {sch['span_s']:.4g} s)")
    axes[-1].set_xlabel("time [s]")
    return fig


def plot_sample_time(doc: dict) -> Figure:
    """`jaxquad study sample-time`: the spectral radius of the one-sample map against Ts, one line per
    (controller integrator, sensors), with the stability limit 1 and the Mambo's 5 ms marked."""
    _document(doc, "jaxquad study sample-time", ("grid", "results", "stability_tol"))
    fig = Figure(figsize=(8, 5))
    ax = fig.subplots()
    grid = np.asarray(doc["grid"])
    for row in doc["results"]:
        ax.loglog(
            grid,
            np.asarray(row["spectral_radius"]) - 1.0 + 1e-12,
            marker=".",
            label=f"{row['controller_integrator']}, {row['sensors']} sensors",
        )
    ax.axvline(0.005, color="k", ls=":", lw=1, label="Ts = 5 ms (Mambo)")
    ax.axhline(doc["stability_tol"], color="r", ls="--", lw=1, label="stability limit (radius 1)")
    ax.set_xlabel("sample time Ts [s]")
    ax.set_ylabel("spectral radius - 1 of the one-sample map")
    ax.set_title(doc.get("title", "sampled-data loop linearised on the reference"))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_sweep(doc: dict, metric: str = "mean_position_error_mean") -> Figure:
    """A sweep: a heatmap of `metric` for a 2-D grid (the scenario's own values starred), parallel
    coordinates for three or more swept names, otherwise the points over the two names (or against the one),
    coloured by it; diverged members counted in red."""
    _document(doc, "jaxquad sweep", ("kind", "names", "points", "base_point"))
    names, rows = doc["names"], doc["points"]
    if len(names) >= 3:
        return _plot_parallel(doc, metric)
    value = np.array([np.nan if r[metric] is None else r[metric] for r in rows])
    fig = Figure(figsize=(7, 5.5))
    ax = fig.subplots()
    base = doc["base_point"]
    im: Collection  # a QuadMesh or a PathCollection, either one the colorbar's mappable
    if doc["kind"] == "grid" and len(names) == 2:
        xs, ys = (sorted({r[n] for r in rows}) for n in names)
        grid = np.full((len(ys), len(xs)), np.nan)
        for r, v in zip(rows, value, strict=True):
            grid[ys.index(r[names[1]]), xs.index(r[names[0]])] = v
        im = ax.pcolormesh(np.arange(len(xs) + 1) - 0.5, np.arange(len(ys) + 1) - 0.5, grid, shading="flat")
        ax.set_xticks(range(len(xs)), [f"{x:.3g}" for x in xs])
        ax.set_yticks(range(len(ys)), [f"{y:.3g}" for y in ys])
        for r in rows:
            if r["diverged"]:
                ax.text(
                    xs.index(r[names[0]]),
                    ys.index(r[names[1]]),
                    str(r["diverged"]),
                    color="r",
                    ha="center",
                    va="center",
                )
        bx, by = np.interp(base[names[0]], xs, range(len(xs))), np.interp(base[names[1]], ys, range(len(ys)))
        ax.plot([bx], [by], "w*", ms=16, mec="k", label=f"scenario ({base[names[0]]:.3g}, {base[names[1]]:.3g})")
    else:
        x = np.array([r[names[0]] for r in rows])
        y = np.array([r[names[1]] for r in rows]) if len(names) > 1 else value
        im = ax.scatter(x, y, c=value, s=30)
        if len(names) > 1:
            ax.plot([base[names[0]]], [base[names[1]]], "k*", ms=14, label="scenario")
        else:  # the scenario's own value of the one name; its metric was not flown unless it is a point
            _bands(ax, rows, names[0], metric)
            ax.axvline(base[names[0]], color="k", ls="--", label=f"scenario ({base[names[0]]:.3g})")
    ax.set_xlabel(_swept_label(names[0]))
    ax.set_ylabel(_swept_label(names[1]) if len(names) > 1 else _metric_label(metric))
    fig.colorbar(im, ax=ax, label=_metric_label(metric))
    ax.set_title(f"{doc['scenario']['name']}: {len(rows)} points x {rows[0]['members']} starts (red: diverged)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def _bands(ax, rows: list[dict], name: str, metric: str) -> None:
    """Over a 1-D sweep, the batch's median (p50) of the metric and the band up to its p90, point by point (the
    starts that did not diverge)."""
    stem = metric.rsplit("_", 1)[0]
    if f"{stem}_p50" not in rows[0]:
        return
    order = sorted((r for r in rows if r[f"{stem}_p50"] is not None), key=lambda r: r[name])
    x = np.array([r[name] for r in order])
    p50, p90 = (np.array([r[f"{stem}_{q}"] for r in order]) for q in ("p50", "p90"))
    ax.fill_between(x, p50, p90, color="C0", alpha=0.2, label="p50 to p90 over the starts")
    ax.plot(x, p50, "-", color="C0", lw=1.0, label="p50")


def _metric_label(metric: str) -> str:
    return metric.replace("_", " ") + (" [s]" if metric.startswith("settling") else " [m]")


def _swept_label(name: str) -> str:
    """A swept name with its unit from the key reference (jaxquad.app.keys): a gain, an entry of k or L (k1, L2),
    a diagonal's factor, "trajectory.NAME" or "initial.NAME" (a start spread)."""
    from jaxquad.app.keys import KEY_DOCS

    if name in ("K_omega", "K_R", "C_omega"):
        return f"{name} (factor on the scenario's)"
    section, key = ("sweep." + name.split(".")[0], name.split(".")[1]) if "." in name else ("gains", name)
    entry = KEY_DOCS.get(section, {}).get(key) or KEY_DOCS["gains"].get(key.rstrip("123"))
    unit = entry[1] if entry else ""
    return f"{name} [{unit}]" if unit else name


def _plot_parallel(doc: dict, metric: str) -> Figure:
    """Parallel coordinates: one vertical axis per swept name and a last one for `metric`, each scaled to its range
    (a gain logarithmically where it spans a decade or more); a line per point, coloured by the metric, points with
    diverged members dotted red, the scenario's own values dashed black."""
    names, rows = doc["names"], doc["points"]
    cols = [*names, metric]
    table = np.array([[np.nan if r[c] is None else r[c] for c in cols] for r in rows], dtype=float)
    base = np.array([doc["base_point"][n] for n in names] + [np.nan])
    lo, hi = np.nanmin(table, axis=0), np.nanmax(table, axis=0)
    log = np.array(["." not in c for c in names] + [False]) & (lo > 0) & (hi >= 10 * lo)
    axis = lambda v: np.where(log, np.log10(np.where(log, v, 1.0)), v)  # noqa: E731  (positive where log)
    a, b = axis(lo), axis(hi)
    scaled = lambda v: (axis(v) - a) / np.where(b > a, b - a, 1.0)  # noqa: E731

    fig = Figure(figsize=(2.0 + 1.6 * len(cols), 5.5))
    ax = fig.subplots()
    cmap = matplotlib.colormaps["viridis"]
    order = np.argsort(-np.nan_to_num(table[:, -1], nan=np.inf))  # the best points drawn last, on top
    finite = table[:, -1][np.isfinite(table[:, -1])]
    vmin, vmax = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    xs = np.arange(len(cols))
    for i in order:
        y = scaled(table[i])
        if rows[i]["diverged"]:
            ax.plot(xs, y, ":", color="r", lw=0.8, alpha=0.7)
        else:
            ax.plot(xs, y, color=cmap((table[i, -1] - vmin) / max(vmax - vmin, 1e-300)), lw=0.9, alpha=0.8)
    ax.plot(xs[:-1], scaled(base)[:-1], "k--", lw=2)
    for x, _, a, b, lg in zip(xs.tolist(), cols, lo, hi, log, strict=True):
        ax.axvline(x, color="k", lw=0.8)
        ax.text(x, -0.04, f"{a:.3g}", ha="center", va="top", fontsize=8)
        ax.text(x, 1.04, f"{b:.3g}" + (" (log)" if lg else ""), ha="center", va="bottom", fontsize=8)
    ax.set_xticks(xs, [*names, _metric_label(metric)], rotation=20, fontsize=8)
    ax.set_yticks([])
    ax.set_ylim(-0.12, 1.12)
    fig.colorbar(
        matplotlib.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(vmin, vmax)),
        ax=ax,
        label=_metric_label(metric),
    )
    ax.set_title(
        f"{doc['scenario']['name']}: {len(rows)} points x {rows[0]['members']} starts (dashed: the "
        "scenario's values; dotted red: diverged)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def plot_saturation_comparison(doc: dict) -> Figure:
    """Per gain point, the separate variant's batch-mean position error and settling time against the
    joint one's (below the diagonal: separate wins)."""
    _document(doc, "jaxquad compare-saturation", ("points",))
    fig = Figure(figsize=(11, 5))
    axes = fig.subplots(1, 2)
    for ax, key, unit in zip(axes, ("mean_position_error", "settling_time"), ("m", "s"), strict=True):
        pts = [
            (r[f"joint_{key}"], r[f"separate_{key}"])
            for r in doc["points"]
            if r[f"joint_{key}"] is not None and r[f"separate_{key}"] is not None
        ]
        j, s = np.array(pts).T
        k0 = np.array(
            [
                r.get("k0", np.nan)
                for r in doc["points"]
                if r[f"joint_{key}"] is not None and r[f"separate_{key}"] is not None
            ]
        )
        sc = ax.scatter(j, s, c=np.log10(k0) if np.all(np.isfinite(k0)) else None, s=25)
        lim = [min(j.min(), s.min()), max(j.max(), s.max())]
        ax.plot(lim, lim, "k--", lw=1)
        ax.set_xlabel(f"saturated at once (4.11): {key.replace('_', ' ')} [{unit}]")
        ax.set_ylabel(f"P and D separately (4.12) [{unit}]")
        ax.grid(alpha=0.3)
        if np.all(np.isfinite(k0)):
            fig.colorbar(sc, ax=ax, label="log10 k0")
    fig.suptitle(f"{len(doc['points'])} gain points x {doc['members']} starts: above the diagonal, 'at once' wins")
    fig.tight_layout()
    return fig


def plot_convergence(doc: dict) -> Figure:
    """`jaxquad study convergence`: the convergence map over (initial attitude-error angle, initial position error),
    coloured by time to converge, with the diverged and undecided starts marked; and the distribution of the time
    to converge."""
    _document(doc, "jaxquad study convergence", ("fractions", "per_start", "time_to_converge"))
    s = doc["per_start"]
    angle, position, t, outcome = (
        np.asarray(s[k]) for k in ("initial_angle", "initial_position_error", "time_to_converge", "outcome")
    )
    searches = doc.get("adversarial", {}).get("searches", [])
    fig = Figure(figsize=(19 if searches else 13, 5))
    axes = fig.subplots(1, 3 if searches else 2, gridspec_kw={"width_ratios": [1.4, 1, 1][: 3 if searches else 2]})
    ax, hist = axes[0], axes[1]
    ok = outcome == 0
    points = ax.scatter(angle[ok], position[ok], c=t[ok], s=3, cmap="viridis", rasterized=True)
    fig.colorbar(points, ax=ax, label="time to converge [s]")
    for code, marker, colour, name in ((1, "x", "red", "diverged"), (2, "o", "orange", "undecided")):
        sel = outcome == code
        if sel.any():
            ax.scatter(angle[sel], position[sel], marker=marker, s=18, color=colour, label=f"{name} ({sel.sum()})")
    ax.axvline(np.pi, color="k", ls=":", lw=1)
    ax.set_xlabel("initial attitude error ||log R_e|| [rad]")
    ax.set_ylabel("initial position error [m]")
    f = doc["fractions"]
    ax.set_title(f"{doc['scenario']['name']}: {doc['samples']} starts, {100 * f['converged']:.2f} % converged")
    if (~ok).any():
        ax.legend(loc="upper left", fontsize=8)
    if ok.any():
        hist.hist(t[ok], bins=60, color="C0")
    for q in ("p50", "p90", "p99"):
        if doc["time_to_converge"][q] is not None:
            hist.axvline(doc["time_to_converge"][q], color="k", ls="--", lw=1)
            hist.text(doc["time_to_converge"][q], hist.get_ylim()[1] * 0.95, f" {q}", fontsize=8, va="top")
    hist.set_xlabel("time to converge [s]")
    hist.set_ylabel("starts")
    hist.set_yscale("log")
    hist.grid(alpha=0.3)
    for i, r in enumerate(searches):  # each search: its start and end on the map, its objective against the step
        a, b = r["start"], r["end"]
        ax.annotate(
            "",
            (b["initial_angle"], b["initial_position_error"]),
            (a["initial_angle"], a["initial_position_error"]),
            arrowprops={"arrowstyle": "->", "color": f"C{i % 10}"},
        )
        axes[2].plot(r["J_history"], color=f"C{i % 10}", label=f"start {r['index']}: {r['failure_class']}")
    if searches:
        axes[2].set_xlabel("ascent step")
        axes[2].set_ylabel("J = log(late error measure (4.3))")
        axes[2].set_title("adversarial search")
        axes[2].legend(fontsize=6)
        axes[2].grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_poles(doc: dict) -> Figure:
    """`jaxquad study linear`: the continuous loop's poles in the s-plane (symmetric-log axes, one colour per
    operating point) and, with [sampling], the sampled loop's poles in the z-plane with the unit circle."""
    _document(doc, "jaxquad study linear", ("operating_points", "channels"))
    points = doc["operating_points"]
    sampled = any("sampled" in p for p in points)
    fig = Figure(figsize=(13 if sampled else 7, 5.5))
    axes = fig.subplots(1, 2, squeeze=False)[0] if sampled else [fig.subplots()]
    ax = axes[0]
    for i, p in enumerate(points):
        s = np.array([[q["re"], q["im"]] for q in p["continuous"]["poles"]])
        ax.scatter(s[:, 0], s[:, 1], marker="x", color=f"C{i % 10}", label=p["label"])
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel("Re s [1/s] (symmetric log)")
    ax.set_ylabel("Im s [rad/s] (symmetric log)")
    ax.set_title("continuous loop: poles")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    if sampled:
        ax = axes[1]
        theta = np.linspace(0.0, 2.0 * np.pi, 361)
        ax.plot(np.cos(theta), np.sin(theta), "k-", lw=0.8)
        for i, p in enumerate(points):
            if "sampled" in p:
                z = np.array([q["z"] for q in p["sampled"]["poles"]])
                ax.scatter(z[:, 0], z[:, 1], marker="o", facecolors="none", color=f"C{i % 10}", label=p["label"])
        ax.set_aspect("equal")
        ax.set_xlabel("Re z")
        ax.set_ylabel("Im z")
        ax.set_title(f"sampled loop (Ts = {points[0]['sampled']['Ts']:g} s): poles z")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(doc.get("title", "closed loop linearised on the reference"))
    fig.tight_layout()
    return fig


def plot_bode(doc: dict) -> Figure:
    """`jaxquad study linear`: the Bode plot of L_i(jw), the loop broken at each plant input (one column each),
    every operating point's continuous loop (solid) and sampled loop (dashed, to the Nyquist frequency), with the
    margins marked: at a gain crossover a segment from the phase down to -180 deg (the phase margin), at a phase
    crossover a segment from the magnitude up to 0 dB (the gain margin)."""
    _document(doc, "jaxquad study linear", ("operating_points", "channels"))
    channels = doc["channels"]
    fig = Figure(figsize=(4.2 * len(channels), 7))
    axes = fig.subplots(2, len(channels), sharex="col")
    for i, p in enumerate(doc["operating_points"]):
        for part, style in (("continuous", "-"), ("sampled", "--")):
            if part not in p:
                continue
            bode = p[part]["bode"]
            w = np.asarray(bode["frequency"])
            for j, name in enumerate(channels):
                mag, phase = np.asarray(bode[name]["magnitude_db"]), np.asarray(bode[name]["phase_deg"])
                m = p[part]["margins"][name]
                label = (
                    f"{p['label']}, {part}: PM {_margin_text(m['phase_margin_deg'], 3)} deg, "
                    f"GM {_margin_text(m['gain_margin_db'], 3)} dB, DM {_margin_text(m['delay_margin_s'], 3)} s"
                )
                axes[0, j].semilogx(w, mag, style, color=f"C{i % 10}", lw=1, label=label)
                axes[1, j].semilogx(w, phase, style, color=f"C{i % 10}", lw=1)
                if m["gain_crossover"] is not None:
                    wc = m["gain_crossover"]
                    at = np.interp(np.log(wc), np.log(w), phase)
                    axes[1, j].plot([wc, wc], [at, at - m["phase_margin_deg"]], ":", color=f"C{i % 10}", marker=".")
                if m["phase_crossover"] is not None:
                    wp = m["phase_crossover"]
                    axes[0, j].plot([wp, wp], [-m["gain_margin_db"], 0.0], ":", color=f"C{i % 10}", marker=".")
    for j, name in enumerate(channels):
        axes[0, j].axhline(0.0, color="k", lw=0.8)
        axes[0, j].set_title(f"loop broken at {name}")
        axes[0, j].set_ylabel("|L(jw)| [dB]")
        axes[0, j].legend(fontsize=6, loc="lower left")
        axes[1, j].set_ylabel("arg L(jw) [deg]")
        axes[1, j].set_xlabel("w [rad/s]")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3, which="both")
    fig.suptitle(doc.get("title", "closed loop linearised on the reference") + ": L = -K P, broken at each input")
    fig.tight_layout()
    return fig


def _margin_text(v, digits: int) -> str:
    return "inf" if v is None else f"{v:.{digits}g}"
