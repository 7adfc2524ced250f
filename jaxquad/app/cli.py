"""The command line: `jaxquad simulate | tune | study sample-time | study convergence | study linear | show
(PRESET | FILE.toml)`,
`jaxquad evaluate GAINS (PRESET | FILE.toml)`, `jaxquad export TUNE.json`, `jaxquad sweep FILE.toml`,
`jaxquad compare-saturation [FILE.toml]`, `jaxquad identify LOG.csv ... --fit NAMES --out DIR`, `jaxquad presets`,
`jaxquad reproduce` (docs/cli.md). It parses, calls
and prints."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax

from jaxquad.core.caches import enable_xla_cache, program_folder
from jaxquad.core.errors import JaxquadError, JaxquadWarning
from jaxquad.core.interrupts import Interrupted, catching_ctrl_c, exit_status, interrupt_name, leave_at_once
from jaxquad.sim.settings import INTEGRATORS, SENSOR_KINDS

FREE_SPACE = 16 * 2**20
"""The free space an output folder must have besides its estimated outputs [bytes]: more than a run's JSON,
figures and checkpoint take."""


def _writable_folder(folder: Path, what: str, need: int = 0) -> None:
    """JaxquadError unless folder exists as a writable folder or can be made one, on a disk with FREE_SPACE and
    `need` (the outputs' estimated size, jaxquad.app.limits.output_bytes) bytes free."""
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir():
        raise JaxquadError(f"{what}: {existing} is a file, so {folder} cannot be a folder; choose another path")
    try:  # a real probe: permissions alone do not tell (root, read-only mounts, /proc)
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as e:
        raise JaxquadError(
            f"{what}: the folder {existing} is not writable ({e.strerror}); choose another path"
        ) from None
    free = shutil.disk_usage(existing).free
    if free < FREE_SPACE + need:
        outputs = _size(FREE_SPACE) + (f" and the {_size(need)} its tables and progress take" if need else "")
        raise JaxquadError(
            f"{what}: the disk of {existing} has {_size(free)} free, less than the {outputs}; free some space or "
            "choose another path"
        )


def _size(n: int) -> str:
    return f"{n / 2**30:.3g} GiB" if n >= 2**30 else f"{n / 2**20:.3g} MiB"


def _check_outputs(
    files: dict[str, str | None] | None = None, folders: dict[str, str | None] | None = None, need: int = 0
) -> None:
    """Before any work: every output file ({flag: path}) can be written as a file, every output folder as a folder,
    each folder's disk with room for `need` bytes of estimated outputs besides FREE_SPACE.

    Raises:
        JaxquadError: a file path that is a folder, a folder path that is a file, or a place that cannot be written.
    """
    for flag, path in (files or {}).items():
        if path:
            if Path(path).is_dir():
                raise JaxquadError(
                    f"{flag} {path} is a folder; give a file name, e.g. {Path(path) / 'out'}"
                    f"{'.json' if 'json' in flag else '.png'}"
                )
            _writable_folder(Path(path).absolute().parent, f"{flag} {path}")
    for flag, path in (folders or {}).items():
        if path:
            _writable_folder(Path(path).absolute(), f"{flag} {path}", need)


def _write_json(doc: dict, path: str | None) -> None:
    """Write a command's JSON document where --json says (atomically, creating its folder), if it says."""
    from jaxquad.core.files import write_json

    if path:
        write_json(doc, path)
        print(f"wrote {path}")


def _simulate(args) -> int:
    from jaxquad.app.limits import check_memory, rollout_numbers
    from jaxquad.app.report import altitude_document, altitude_summary, run_scenario, summary_table, to_json
    from jaxquad.app.scenario import load, load_with_gains

    _check_outputs({"--json": args.json, "--plot": args.plot, "--animation": args.animation, "--log": args.log})
    if args.log and not args.log.lower().endswith(".csv"):
        raise JaxquadError(f"--log {args.log}: a flight log is written as CSV; name it .csv")
    if args.animation and not args.animation.lower().endswith((".gif", ".mp4")):
        raise JaxquadError(f"--animation {args.animation}: an animation is written as .gif or .mp4; name it so")
    scenario = load_with_gains(args.scenario, args.set, args.gains) if args.gains else load(args.scenario, args.set)
    if args.stiffness:
        _one_drone(scenario, "--stiffness")
    keep_states = args.plot is not None or args.stiffness or args.animation is not None
    check_memory(
        f"simulate {scenario.name} with a batch of {scenario.members}",
        scenario.members,
        rollout_numbers(scenario.simulation, keep_states, scenario.fleet.size),
        "reduce [batch] size or the duration, raise "
        "output_dt, or fly the starts in chunks with `jaxquad sweep` ([sweep] chunk)",
    )
    if args.log:
        from jaxquad.identification.recording import check_recordable

        check_recordable(scenario)
    if scenario.altitude_initial is not None:  # [controller] loop = 'altitude': the reduced system of Sec. 5.2
        if args.stiffness:
            raise JaxquadError(
                "--stiffness analyses the full closed loop; this scenario has [controller] loop = 'altitude'"
            )
        doc = altitude_document(scenario)
        print(altitude_summary(doc))
        plot = lambda plotting: plotting.plot_altitude(doc)  # noqa: E731
    else:
        run = run_scenario(scenario, keep_states=keep_states, program_folder=program_folder())
        doc = to_json(run)
        print(summary_table(doc))
        if args.stiffness:
            doc["stiffness"] = _stiffness(run)
        plot = lambda plotting: plotting.plot_run(run)  # noqa: E731
    _write_json(doc, args.json)
    if args.log:
        from jaxquad.identification.log import write_log
        from jaxquad.identification.recording import record_flight

        print(f"wrote {write_log(args.log, *record_flight(scenario))}")
    if args.plot:  # matplotlib is imported only when a figure is asked for
        from jaxquad.app import plotting

        print(f"wrote {plotting.save_figure(plot(plotting), args.plot, dpi=110)}")
    if args.animation:
        if scenario.altitude_initial is not None:
            raise JaxquadError("--animation shows the drones flying; this scenario has [controller] loop = 'altitude'")
        from jaxquad.app.plotting import animate_top_view

        written = animate_top_view(run, args.animation)
        if written:
            print(f"wrote {written}")
    return 0


def _identify(args) -> int:
    from jaxquad.app.identify import identify, read_logs, summary, write_outputs
    from jaxquad.app.scenario import load

    _check_outputs(folders={"--out": args.out})
    if not args.window > 0:
        raise JaxquadError(f"--window {args.window:g}: a window is a positive time [s]")
    logs, holdout = read_logs(args.logs), read_logs(args.holdout)
    for log in logs + holdout:
        if log.skipped:
            print(f"{log.name}: skipped {log.skipped} rows with a NaN")
    scenario = load(args.scenario)
    _one_drone(scenario, "identify")
    ident = identify(
        logs,
        args.fit.split(","),
        scenario,
        signals=args.signals.split(",") if args.signals else None,
        window=args.window,
        holdout=holdout,
        progress=lambda p, i, cost, lam: print(f"pass {p}, iteration {i}: chi^2/2 = {cost:.6g} (lambda {lam:.2g})"),
    )
    print(summary(ident))
    for path in write_outputs(ident, args.out):
        print(f"wrote {path}")
    return 0


def _one_drone(scenario, what: str) -> None:
    """A JaxquadError for work that studies one drone's closed loop, asked of a formation."""
    if scenario.fleet.size:
        raise JaxquadError(
            f"{what} studies one drone's closed loop; {scenario.name} flies a formation of "
            f"{scenario.fleet.size} drones: drop its [formation] section"
        )


def _stiffness(run) -> list[dict]:
    """Eigen-analysis of the first member's closed loop at t = 0 and at the end of the run, printed as a table."""
    from jaxquad.analysis.stiffness import rollout_stiffness, stiffness_table

    sc = run.scenario
    reports = rollout_stiffness(sc.controller, sc.params, sc.simulation, run.rollout)
    print("\nclosed-loop Jacobian (jax.jacfwd), first member")
    print(stiffness_table(reports))
    return reports


def _interrupted(what: str) -> int:
    """The interrupt's exit status (130 for Ctrl-C, 143 for SIGTERM), after a line saying what was kept and how to
    go on."""
    print(f"\ninterrupted ({interrupt_name()}): {what}", file=sys.stderr)
    return exit_status()


def _tune(args) -> int:
    from jaxquad.app.limits import check_memory, gradient_numbers, rollout_numbers
    from jaxquad.app.scenario import load
    from jaxquad.studies.tuning import tune
    from jaxquad.studies.tuning.lm import DAMPINGS, theta_entries

    plant_from = [f"tuning.plant_from={json.dumps(args.plant_from)}"] if args.plant_from else []
    scenario = load(args.scenario, [*args.set, *plant_from])
    overrides = {
        k: v
        for k, v in (("steps", args.steps), ("batch", args.batch), ("seed", args.seed), ("method", args.method))
        if v is not None
    }
    if "seed" in overrides and overrides["seed"] == scenario.tuning().validation_seed:
        overrides["validation_seed"] = overrides["seed"] + 1  # keep validation apart from the chosen training seed
    cfg = scenario.tuning(overrides)
    checkpoint = args.checkpoint or (
        str(Path(args.json).with_suffix(".checkpoint.npz")) if args.json else f"out/tune/{scenario.name}.checkpoint.npz"
    )
    _check_outputs({"--json": args.json, "--checkpoint": checkpoint}, {"--plot": args.plot})
    sim = scenario.simulation
    if cfg.method in ("adam", "lbfgs", "cmaes-grad"):
        check_memory(
            f"tune {scenario.name}: the training batch of {cfg.batch}",
            cfg.batch,
            gradient_numbers(sim, scenario.sampling, scenario.fleet.size),
            "reduce [tuning] batch (--batch) or the duration",
        )
    if cfg.method in ("lm", "hybrid"):
        polish = cfg.polish if cfg.method == "hybrid" else 1
        width = polish * max(len(DAMPINGS), 1 + theta_entries(scenario, cfg))  # its trials, or theta's tangents
        if cfg.method == "hybrid":
            width = max(width, cfg.population)
        check_memory(
            f"tune {scenario.name}: {width} candidates, trials or tangents x the training batch of {cfg.batch}",
            width * cfg.batch,
            rollout_numbers(sim, False, scenario.fleet.size),
            "reduce [tuning] batch (--batch) or the duration",
        )
    elif cfg.method not in ("adam", "lbfgs"):  # a search's generations (cmaes-grad's beside its gradient)
        width = cfg.population if cfg.method != "bo" else 1
        check_memory(
            f"tune {scenario.name}: {width} candidates x the training batch of {cfg.batch}",
            width * cfg.batch,
            rollout_numbers(sim, False, scenario.fleet.size),
            "reduce [tuning] population or batch (--batch), or the duration",
        )
    check_memory(
        f"tune {scenario.name}: the validation batch of {cfg.validation_batch}",
        cfg.validation_batch,
        rollout_numbers(sim, False, scenario.fleet.size),
        "reduce [tuning] validation_batch or the duration",
    )
    budget = "".join(
        f", at most {v:g} {unit}"
        for v, unit in ((cfg.budget_rollouts, "rollouts"), (cfg.budget_seconds, "s"))
        if v is not None
    )
    what = (
        "steps"
        if cfg.method in ("adam", "lbfgs")
        else f"steps of {len(DAMPINGS)} trial dampings"
        if cfg.method == "lm"
        else f"steps (population {cfg.population}, then {cfg.polish} polished by lm after {cfg.search_share:.0%})"
        if cfg.method == "hybrid"
        else f"steps of population {cfg.population}"
        if cfg.method != "bo"
        else f"suggestions after {cfg.population} initial points"
    )
    print(
        f"tuning {', '.join(cfg.tuned)} of {scenario.name} by {cfg.method} ({cfg.objective} objective): {cfg.steps} "
        f"{what}{budget}, batch {cfg.batch}, validation {cfg.validation_batch}; checkpoint {checkpoint}"
    )
    try:
        result = tune(scenario, cfg, checkpoint=checkpoint, resume=args.resume, program_folder=program_folder())
    except Interrupted as e:
        return _interrupted(e.what)
    try:
        return _tune_report(args, scenario, cfg, result)
    except KeyboardInterrupt:
        return _interrupted(
            f"the tuning is done and saved whole in {checkpoint} (the files written above are whole); run the same "
            "command with --resume to write its results without tuning again"
        )


def _tune_report(args, scenario, cfg, result) -> int:
    """The tables, JSON and figures of a finished tuning run."""
    from jaxquad.app.plotting import plot_tuning, save_figure
    from jaxquad.app.tuning_report import comparison_flights, gains_table, nominal_validation, to_json, validation_table

    doc = to_json(result, scenario, cfg)
    nominal = nominal_validation(scenario, cfg, result, program_folder=program_folder())
    if nominal is not None:
        doc["nominal_validation"] = nominal
    print(gains_table(doc))
    print()
    print(validation_table(doc))
    if nominal is not None:
        print()
        print(validation_table(doc, "nominal_validation"))
    p, b = result.proposals, result.budget
    print(
        f"{p['candidates']} gain sets flown, {p['infeasible']} infeasible, {p['nan']} with a NaN objective; "
        f"{b['rollouts']} training rollouts in {b['seconds']:.1f} s (stopped by {b['stopped_by']}); skipped updates "
        f"(non-finite gradient): {result.skipped_updates}; {result.timing['compile_s']:.0f} s compiling, then "
        f"{result.timing['wall_s']:.0f} s tuning and validating"
    )
    _write_json(doc, args.json)
    if args.plot:
        for name, fig in plot_tuning(doc, comparison_flights(scenario, cfg, result)).items():
            print(f"wrote {save_figure(fig, f'{args.plot}/{name}.png')}")
    return 0


def _finish_study(doc: dict, scenario, t0: float, title: str, json_path: str | None) -> None:
    """A study's document completed with its scenario, wall time since t0 and title; the time printed and the
    document written where --json says."""
    doc |= {"scenario": scenario.resolved | {"name": scenario.name}, "wall_s": time.perf_counter() - t0, "title": title}
    print(f"{doc['wall_s']:.0f} s")
    _write_json(doc, json_path)


def _study_sample_time(args) -> int:
    from jaxquad.app.plotting import plot_sample_time, save_figure
    from jaxquad.app.scenario import load
    from jaxquad.app.tables import SAMPLE_TIME_HEADER, sample_time_row
    from jaxquad.sim.settings import Sampling
    from jaxquad.studies.sample_time import study

    _check_outputs({"--json": args.json, "--plot": args.plot})
    scenario = load(args.scenario, args.set)
    _one_drone(scenario, "study sample-time")
    if scenario.batch is not None:
        print("the study linearises on the reference: [batch] is ignored")
    print(
        f"sample-time study of {scenario.name} ({scenario.resolved['controller']['kind']} feedback): spectral radius "
        "of the one-sample map on the reference, Ts from 1e-6 to 1e-2 s"
    )
    print(SAMPLE_TIME_HEADER)

    def show(row):
        print(sample_time_row(row), flush=True)

    t0 = time.perf_counter()
    try:
        doc = study(
            scenario.controller,
            scenario.params,
            scenario.sampling or Sampling(),
            integrators=args.integrators,
            sensors=args.sensors,
            progress=show,
        )
    except KeyboardInterrupt:
        return _interrupted(
            "the rows above are all this study keeps (it saves no progress: each row takes seconds); "
            "narrow it with --integrators and --sensors"
        )
    _finish_study(doc, scenario, t0, f"{scenario.name}: one-sample map on the reference", args.json)
    if args.plot:
        print(f"wrote {save_figure(plot_sample_time(doc), args.plot)}")
    return 0


def _times(text: str, duration: float) -> list[float]:
    """--at's times: comma-separated numbers of seconds in [0, duration].

    Raises:
        JaxquadError: an empty item, one that is not a finite number, or one outside [0, duration].
    """
    times = []
    for item in text.split(","):
        try:
            t = float(item)
        except ValueError:
            raise JaxquadError(
                f"--at {text}: {item.strip()!r} is not a number of seconds; give times as t1,t2,... (e.g. --at 0,2.5)"
            ) from None
        if not 0.0 <= t <= duration:  # NaN fails too
            raise JaxquadError(
                f"--at {text}: {item.strip()} s is outside the scenario's flight [0, {duration:g}] s; choose times "
                "in it (or raise simulation.duration)"
            )
        times.append(t)
    return times


def _study_linear(args) -> int:
    from jaxquad.app.plotting import plot_bode, plot_poles, save_figure
    from jaxquad.app.scenario import load
    from jaxquad.app.tables import linear_table
    from jaxquad.studies.linear import study

    _check_outputs({"--json": args.json}, {"--plot": args.plot})
    scenario = load(args.scenario, args.set)
    _one_drone(scenario, "study linear")
    if scenario.altitude_initial is not None:
        raise JaxquadError(
            "study linear analyses the full closed loop; this scenario has [controller] loop = 'altitude'"
        )
    times = None if args.at is None else _times(args.at, scenario.simulation.duration)
    if scenario.batch is not None:
        print("the study linearises on the reference: [batch] is ignored")
    where = "at hover (the path's point at t = 0)" if times is None else f"on the path at t = {args.at} s"
    sampled = "" if scenario.sampling is None else " and the sampled loop of [sampling]"
    print(
        f"linear study of {scenario.name} ({scenario.resolved['controller']['kind']} feedback) {where}: the "
        f"continuous loop{sampled} linearised by jax.jacfwd, broken at each plant input for its margins"
    )
    t0 = time.perf_counter()
    doc = study(
        scenario.controller,
        scenario.params,
        times=times,
        sampling=scenario.sampling,
        progress=lambda row: print(linear_table(row), flush=True),
    )
    title = f"{scenario.name}: closed loop linearised {'at hover' if times is None else 'on the path'}"
    _finish_study(doc, scenario, t0, title, args.json)
    if args.plot:
        print(f"wrote {save_figure(plot_poles(doc), f'{args.plot}/poles.png')}")
        print(f"wrote {save_figure(plot_bode(doc), f'{args.plot}/bode.png')}")
    return 0


def _study_convergence(args) -> int:
    from jaxquad.app.limits import check_memory, gradient_numbers, output_bytes, rollout_numbers
    from jaxquad.app.plotting import plot_convergence, save_figure
    from jaxquad.app.scenario import load, load_with_gains
    from jaxquad.studies.convergence import (
        OUTCOMES,
        RESULTS,
        Interrupted,
        convergence_study,
        criterion_of,
        write_starts,
    )

    overrides = list(args.set)
    if args.horizon is not None:
        if not args.horizon > 0:
            raise JaxquadError(f"--horizon {args.horizon} must be a positive number of seconds")
        overrides.append(f"simulation.duration={args.horizon!r}")
    if args.adversarial is not None and args.adversarial < 1:
        raise JaxquadError(f"--adversarial {args.adversarial} must be a positive number of searches (or leave it out)")
    scenario = load(args.scenario, overrides)  # a horizon shorter than output_dt is refused here
    _one_drone(scenario, "study convergence")
    given = {k: v for k, v in (("samples", args.samples), ("seed", args.seed)) if v is not None}
    spec = scenario.convergence(given)
    horizon = overrides[len(args.set) :]
    compared = [
        load_with_gains(args.scenario, args.set + horizon, t) if t.endswith(".json") else load(t, horizon)
        for t in args.compare or []
    ]  # each flies the same starts (the base's [convergence])
    targets = [(t, criterion_of(t, spec)) for t in compared]  # each by its own criterion (checked before any work)
    out = args.out or f"out/convergence/{scenario.name}"
    json_path, plot_path = args.json or f"{out}/convergence.json", args.plot or f"{out}/convergence.png"
    chunk = min(spec.chunk, spec.samples)
    check_memory(
        f"study convergence {scenario.name}: a chunk of {chunk} starts",
        chunk,
        rollout_numbers(scenario.simulation, False),
        "lower [convergence] chunk",
    )
    if args.adversarial:
        check_memory(
            f"study convergence {scenario.name}: {args.adversarial} adversarial searches",
            args.adversarial,
            gradient_numbers(scenario.simulation, scenario.sampling),
            "lower --adversarial",
        )
    need = output_bytes(spec.samples * (1 + len(targets)), len(RESULTS) + 2)  # per start: class, outcome, RESULTS
    _check_outputs({"--json": json_path, "--plot": plot_path}, {"--out": out}, need)
    print(
        f"convergence of {scenario.name}: {spec.samples} starts over {scenario.simulation.duration:g} s in chunks "
        f"of {chunk}; progress in {out}/progress.npz"
    )
    try:
        doc = convergence_study(
            scenario,
            spec,
            out,
            targets=targets,
            adversarial=args.adversarial or 0,
            resume=args.resume,
            say=print,
            overwrite=args.overwrite,
        )
    except Interrupted as e:
        return _interrupted(
            f"the study is saved in {out}/progress.npz (--resume skips it); the search keeps nothing"
            if e.part == "adversarial"
            else f"{e.what}{' (the study of the base before it is saved too)' if e.part == 'compare' else ''}"
        )
    if jax.process_index() != 0:
        return 0
    counts, t = doc["counts"], doc["time_to_converge"]
    print(", ".join(f"{o} {counts[o]} ({100 * doc['fractions'][o]:.3f} %)" for o in OUTCOMES))
    if t["p50"] is not None:
        print(
            f"time to converge: p50 {t['p50']:.3g} s, p90 {t['p90']:.3g} s, p99 {t['p99']:.3g} s, max {t['max']:.3g} s"
        )
    for eq in doc["equilibria"]:
        near = eq["near"]
        held = eq["start"]["time_at_start_angle"]
        print(
            f"{eq['equilibrium']}: "
            + (
                "held for the whole horizon, "
                if held >= scenario.simulation.duration
                else f"held for {held:.3g} s, then "
            )
            + f"{eq['start']['outcome']}; the {near['samples']} starts near it: "
            + ", ".join(f"{o} {n}" for o, n in near["outcomes"].items())
            + f" (attitude converged in {near['attitude_converged']}; position error up to "
            f"{near['largest_position_error_m']:.3g} m)"
        )
    for c in doc.get("compare", []):
        moved = "; ".join(
            f"{a} -> {b}: {n}" for a, row in c["transitions"].items() for b, n in row.items() if a != b and n
        )
        dt = c["time_difference"]
        print(
            f"{c['target']}: converged {100 * c['fractions']['converged']:.3f} %, {c['changed']} starts changed "
            f"outcome ({moved or 'none'})"
            + (
                f"; time to converge {dt['mean']:+.3g} s on average over the {dt['starts']} starts both converge"
                if dt["starts"]
                else ""
            )
        )
    for r in doc.get("adversarial", {}).get("searches", []):
        a, b = r["start"], r["end"]
        print(
            f"  start {r['index']}: J {a['J']:.3g} ({a['outcome']}) -> {b['J']:.3g} ({b['outcome']}, final position "
            f"error {b['final_position_error']:.3g} m); {r['failure_class']}, {r['distance_to_nearest']:.3g} rad "
            f"from {r['nearest_equilibrium']}"
        )
    Path(out).mkdir(parents=True, exist_ok=True)
    print(f"wrote {write_starts(doc, f'{out}/starts.csv')}")
    print(f"wrote {save_figure(plot_convergence(doc), plot_path)}")
    _write_json({k: v for k, v in doc.items() if k != "per_start"}, json_path)
    print(f"{doc['wall_s']:.0f} s")
    return 0


def _sweep(args) -> int:
    from jaxquad.app.limits import check_memory, output_bytes, rollout_numbers
    from jaxquad.app.plotting import plot_sweep, save_figure
    from jaxquad.app.scenario import load
    from jaxquad.studies.sweep import FORMATION_METRICS, METRICS, best_point, run_sweep, write_table

    scenario = load(args.scenario, args.set)
    spec = scenario.sweep()
    out = args.out or f"out/sweep/{scenario.name}"
    B = scenario.members
    _check_outputs(
        folders={"--out": out}, need=output_bytes(spec.values.shape[0] * B, len(METRICS + FORMATION_METRICS) + 1)
    )
    chunk = min(spec.chunk, spec.values.shape[0] * B)
    check_memory(
        f"sweep {scenario.name}: a chunk of {chunk} rollouts",
        chunk,
        rollout_numbers(scenario.simulation, False, scenario.fleet.size),
        "lower [sweep] chunk",
    )
    print(
        f"sweep of {', '.join(spec.names)} on {scenario.name}: {spec.values.shape[0]} points x {B} starts = "
        f"{spec.values.shape[0] * B} rollouts in chunks of {chunk}; progress in {out}/progress.npz"
    )
    t0 = time.perf_counter()
    try:
        doc = run_sweep(scenario, spec, out, resume=args.resume, devices=args.devices, overwrite=args.overwrite)
    except Interrupted as e:
        return _interrupted(e.what)
    doc["wall_s"] = time.perf_counter() - t0
    if jax.process_index() != 0:
        return 0  # one of several processes (JAXQUAD_COORDINATOR): the first one writes the results
    Path(out).mkdir(parents=True, exist_ok=True)
    _write_json(doc, f"{out}/sweep.json")
    write_table(doc, f"{out}/sweep.csv")
    print(f"wrote {out}/sweep.csv")
    print(f"wrote {save_figure(plot_sweep(doc), f'{out}/sweep.png')}")
    best = best_point(doc)
    if best is not None:
        print(
            "lowest mean position error: "
            + ", ".join(f"{n} = {best[n]:.4g}" for n in spec.names)
            + f" -> {best['mean_position_error_mean']:.4g} m (settling {best['settling_time_mean']:.3g} s)"
        )
    print(f"{doc['wall_s']:.0f} s")
    return 0


def _compare_saturation(args) -> int:
    from jaxquad.app.compare import compare_saturation
    from jaxquad.app.plotting import save_figure

    _check_outputs(folders={"--out": args.out})
    t0 = time.perf_counter()
    doc, figures = compare_saturation(args.scenario, args.out, output=args.output, tuned=args.tuned)
    doc["wall_s"] = time.perf_counter() - t0
    _write_json(doc, f"{args.out}/compare-saturation.json")
    for name, fig in figures.items():
        save_figure(fig, f"{args.out}/{name}")
    print(f"wrote {args.out}/compare-saturation.png ({doc['wall_s']:.0f} s)")
    return 0


def _reproduce(args) -> int:
    from jaxquad.app.reproduce import reproduce

    _check_outputs(folders={"--out": args.out})
    numbers = reproduce(args.out)
    print(
        f"wrote {len(numbers['figures'])} figures, report.md and numbers.json to {args.out} ({numbers['wall_s']:.0f} s)"
    )
    return 0


def _evaluate(args) -> int:
    import dataclasses

    from jaxquad.app.limits import check_memory, rollout_numbers
    from jaxquad.app.scenario import load, load_with_gains
    from jaxquad.app.tuning_report import evaluation_table
    from jaxquad.studies.tuning.config import PLANT_SPREADS
    from jaxquad.studies.tuning.evaluation import evaluate_gains, held_out_seed

    _check_outputs({"--json": args.json})
    if args.seed is not None and args.seed < 0:
        raise JaxquadError(f"--seed {args.seed} must be an integer >= 0 (or leave it out: held-out starts)")
    base = load(args.scenario, args.set)
    _one_drone(base, "evaluate")
    other = load_with_gains(args.scenario, args.set, args.gains)
    tuned = base.tuning()
    seed = held_out_seed(tuned) if args.seed is None else args.seed
    cfg = dataclasses.replace(tuned, validation_seed=seed)
    flown = {tuned.seed: "the tuning's training draws", tuned.validation_seed: "the tuning's validation draws"}
    check_memory(
        f"evaluate on {base.name}: the validation batch of {cfg.validation_batch}",
        cfg.validation_batch,
        rollout_numbers(base.simulation, False),
        "lower [tuning] validation_batch (--set tuning.validation_batch=N)",
    )
    spread = ", ".join(
        f"{k} {getattr(cfg, k):g}"
        for k in ("position", "velocity", "attitude", "rate", *PLANT_SPREADS)
        if getattr(cfg, k)
    )
    which = flown.get(seed, f"held out: the tuning trained on seed {tuned.seed}, validated on {tuned.validation_seed}")
    print(
        f"the gains of {args.gains} beside {base.name}'s own, on {cfg.validation_batch} starts of seed {seed} "
        f"({which}; {spread or 'no spread'})"
    )
    doc = evaluate_gains({"scenario": base, "evaluated": other}, cfg, program_folder=program_folder())
    print(evaluation_table(doc))
    print(
        f"compile {doc['timing']['compile_s']:.1f} s, {2 * cfg.validation_batch} rollouts in "
        f"{doc['timing']['run_s']:.1f} s"
    )
    _write_json(
        {
            "scenario": base.resolved | {"name": base.name},
            "gains_file": args.gains,
            "tuning": dataclasses.asdict(cfg),
            "held_out": seed not in flown,
            **doc,
        },
        args.json,
    )
    return 0


def _export(args) -> int:
    from jaxquad.app.export import gains_toml, matlab_script, read_tune_json
    from jaxquad.core.files import write_text

    if not (args.matlab or args.toml):
        raise JaxquadError("export writes nothing without --matlab FILE.m or --toml FILE.toml (or both)")
    _check_outputs({"--matlab": args.matlab, "--toml": args.toml})
    doc = read_tune_json(args.tune_json)
    for path, text in ((args.matlab, matlab_script), (args.toml, gains_toml)):
        if path:
            write_text(text(doc), path)
            print(f"wrote {path}")
    return 0


def _presets(args) -> int:
    from jaxquad.app.presets import PRESETS

    w = max(map(len, PRESETS))
    for name, (description, _) in PRESETS.items():
        print(f"{name:<{w}}  {description}")
    return 0


def _show(args) -> int:
    from jaxquad.app.presets import PRESETS
    from jaxquad.app.scenario import build, raw_scenario
    from jaxquad.app.schema import resolve
    from jaxquad.app.toml_text import toml_text

    raw, name = raw_scenario(args.scenario, args.set)
    resolved = resolve(raw)
    build(resolved, name=name)  # every key and value checked, as load checks them for the verbs that fly it
    described = {"description": PRESETS[args.scenario][0]} if args.scenario in PRESETS else {}
    print(toml_text(described | (resolved if args.resolved else raw)), end="")
    return 0


def _shared(set_example: str | None = None) -> argparse.ArgumentParser:
    """The parent parser of the options the verbs share: --debug (given before or after the verb) and, with
    set_example, --set, its help ending in that verb's example."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="show the Python traceback of an error"
    )
    if set_example is not None:
        p.add_argument(
            "--set",
            action="append",
            default=[],
            metavar="SECTION.KEY=VALUE",
            help=f"override a scenario key with a TOML value, e.g. {set_example}",
        )
    return p


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxquad")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "(not installed)"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxquad", description=__doc__, parents=[_shared()])
    p.add_argument("--version", action="version", version=f"jaxquad {_version()}")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser(
        "simulate",
        parents=[_shared("--set gains.k0=1 --set controller.saturation=separate")],
        help="run a scenario (a preset name or a TOML file) and print its metrics",
    )
    s.add_argument("scenario", help="a preset (see `jaxquad presets`) or a scenario TOML file")
    s.add_argument(
        "--gains",
        metavar="GAINS",
        help="fly these gains: the JSON of `jaxquad tune` (its gain schedule and estimator constants included) or a "
        "TOML file with a [gains] table",
    )
    s.add_argument("--json", metavar="OUT.json", help="write the run as JSON")
    s.add_argument(
        "--plot",
        metavar="OUT.png",
        help="plot reference and actual position and the error norms (a "
        "formation: its paths in 3-D, the formation error, every drone's error, the least distance)",
    )
    s.add_argument(
        "--animation",
        metavar="OUT.gif",
        help="a top-view animation of the first member's flight, as "
        ".gif (Pillow) or .mp4 (where ffmpeg is installed; skipped with a message otherwise)",
    )
    s.add_argument(
        "--stiffness",
        action="store_true",
        help="print the closed-loop eigenvalues, fastest time constant, the largest stable forward-Euler and RK4 "
        "steps and ROS2's spectral radius at [simulation] dt, at the start and the end of the run (also into --json)",
    )
    s.add_argument(
        "--log",
        metavar="OUT.csv",
        help="write the flight's log, a row per sample of the sampled loop: its commands, sensor readings, estimator "
        "output and a motion-capture pose (docs/identification.md; the input of `jaxquad identify`)",
    )
    s.set_defaults(run=_simulate)
    idf = sub.add_parser(
        "identify",
        parents=[_shared()],
        help="fit the plant to flight logs: parameters with standard errors, what the logs do not fix, "
        "held-out prediction (docs/identification.md)",
    )
    idf.add_argument("logs", nargs="+", metavar="LOG.csv", help="flight logs, CSV or MAT (docs/identification.md)")
    idf.add_argument(
        "--fit",
        required=True,
        metavar="NAMES",
        help="comma-separated: mass, inertia, thrust_coefficient, torque_to_thrust, motor_time_constant, rotor_drag, "
        "body_drag, rotor_height, command_delay, gyro_bias, accel_bias, gyro_scale, accel_scale",
    )
    idf.add_argument(
        "--scenario",
        default="mambo-real-6.1",
        metavar="PRESET|FILE.toml",
        help="whose [plant], [vehicle] and sensors the fit starts from (default mambo-real-6.1)",
    )
    idf.add_argument(
        "--signals",
        metavar="NAMES",
        help="comma-separated measured groups to fit: position, attitude, gyro, accel, flow, altitude "
        "(default: the first four the logs have)",
    )
    idf.add_argument("--window", type=float, default=0.5, metavar="S", help="prediction window [s] (default 0.5)")
    idf.add_argument("--holdout", nargs="+", default=[], metavar="LOG.csv", help="logs to predict, not fit")
    idf.add_argument(
        "--out", required=True, metavar="DIR", help="write identified.toml, identification.json, residuals.png"
    )
    idf.set_defaults(run=_identify)
    t = sub.add_parser(
        "tune",
        parents=[_shared("--set tuning.learning_rate=0.02")],
        help="tune the gains over batches of initial conditions: by gradient descent, CMA-ES, Bayesian "
        "optimisation or random search ([tuning])",
    )
    t.add_argument(
        "scenario",
        help="a preset (e.g. tune-sf) or a scenario TOML file; its [tuning] section, if any, over the defaults",
    )
    t.add_argument("--steps", type=int, metavar="N", help="optimiser steps (overrides [tuning] steps)")
    t.add_argument("--batch", type=int, metavar="B", help="training initial conditions per step ([tuning] batch)")
    t.add_argument("--seed", type=int, metavar="S", help="seed of the training batch and of a search ([tuning] seed)")
    t.add_argument(
        "--method",
        metavar="METHOD",
        help="adam (gradient descent), lm (Levenberg-Marquardt), lbfgs, hybrid (cmaes, then lm), cmaes, sep-cmaes "
        "(diagonal CMA-ES), cmaes-grad (cmaes with gradient steps injected), bo or random; default: cmaes on "
        "randomised plants; for one drone under output feedback lm with the Mambo's estimator, else hybrid; "
        "else adam "
        "([tuning] method; budgets: --set tuning.budget_seconds=60, tuning.budget_rollouts)",
    )
    t.add_argument(
        "--plant-from",
        metavar="DIR/identified.toml",
        help="tune on the plant `jaxquad identify` fitted, each member's drawn by its standard errors "
        "([tuning] plant_from, plant_sigmas)",
    )
    t.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    t.add_argument(
        "--checkpoint",
        metavar="FILE.npz",
        help="where progress is saved (default: beside --json, else out/tune/NAME.checkpoint.npz)",
    )
    t.add_argument("--json", metavar="OUT.json", help="write gains, validation metrics and the per-step history")
    t.add_argument("--plot", metavar="DIR", help="write loss.png, trajectories.png and errors.png into DIR")
    t.set_defaults(run=_tune)
    ev = sub.add_parser(
        "evaluate",
        parents=[_shared("--set plant.mass=0.0756 --set tuning.validation_batch=256")],
        help="fly a gain set (a tune JSON or a [gains] TOML) beside a scenario's own gains on its "
        "validation batch, and print both",
    )
    ev.add_argument("gains", metavar="GAINS", help="the JSON of `jaxquad tune`, or a TOML file with a [gains] table")
    ev.add_argument(
        "scenario",
        help="a preset or a scenario TOML file: validation_batch starts of its [tuning], with its spreads and "
        "randomised plants, are flown",
    )
    ev.add_argument(
        "--seed",
        type=int,
        metavar="S",
        help="the starts' seed (default: held out, the first after [tuning] validation_seed that is not its seed; "
        "give validation_seed to fly the tuning's own validation draws)",
    )
    ev.add_argument("--json", metavar="OUT.json", help="write both gain sets, their figures and per-start metrics")
    ev.set_defaults(run=_evaluate)
    ex = sub.add_parser(
        "export",
        parents=[_shared()],
        help="write tuned gains for the Simulink model (a MATLAB script) or a scenario file ([gains])",
    )
    ex.add_argument("tune_json", metavar="TUNE.json", help="the JSON of `jaxquad tune`")
    ex.add_argument("--matlab", metavar="FILE.m", help="a MATLAB script assigning the gains under the thesis' names")
    ex.add_argument("--toml", metavar="FILE.toml", help="a [gains] block (for a scenario file or `jaxquad evaluate`)")
    ex.set_defaults(run=_export)
    study = sub.add_parser("study", parents=[_shared()], help="studies of a scenario's closed loop")
    st = study.add_subparsers(dest="study", required=True)
    sst = st.add_parser(
        "sample-time",
        parents=[_shared("--set gains.K_omega=[0.0017,0.0022,0.003]")],
        help="the largest stable sample time of the sampled-data loop per controller "
        "integrator, ideal and Mambo sensors, with the eigenvalues that explain it",
    )
    sst.add_argument("scenario", help="a preset or a scenario TOML file ([sampling] gives plant_substeps and rotors)")
    sst.add_argument(
        "--json", metavar="OUT.json", help="write {'results': [{controller_integrator, sensors, max_stable_Ts, ...}]}"
    )
    sst.add_argument("--plot", metavar="OUT.png", help="plot the spectral radius against Ts")
    sst.add_argument(
        "--integrators",
        nargs="+",
        choices=INTEGRATORS,
        default=list(INTEGRATORS),
        help="controller integrators to study (default: all)",
    )
    sst.add_argument(
        "--sensors",
        nargs="+",
        choices=SENSOR_KINDS,
        default=list(SENSOR_KINDS),
        help="sensor models to study (default: both)",
    )
    sst.set_defaults(run=_study_sample_time)
    sl = st.add_parser(
        "linear",
        parents=[_shared("--set gains.k0=10")],
        help="linearise the closed loop on the reference (at hover, or on the path at given times): poles with "
        "damping and natural frequency, gain, phase and delay margins at each plant input, the set-point "
        "bandwidth; with [sampling] the sampled loop's discrete poles and margins too",
    )
    sl.add_argument("scenario", help="a preset or a scenario TOML file (one drone)")
    sl.add_argument(
        "--at",
        metavar="T1,T2,...",
        help="linearise on the scenario's own path at these times [s], time frozen (default: at hover at the "
        "path's point at t = 0)",
    )
    sl.add_argument("--json", metavar="OUT.json", help="write the study: poles, margins, bandwidths, Bode data")
    sl.add_argument("--plot", metavar="DIR", help="write poles.png (pole map) and bode.png (margins marked) into DIR")
    sl.set_defaults(run=_study_linear)
    sc = st.add_parser(
        "convergence",
        parents=[_shared("--set convergence.position=2.0")],
        help="fly many starts around the reference (attitudes uniform on SO(3), the undesired "
        "equilibria and their neighbours) and map which converge, how fast, and which do not",
    )
    sc.add_argument(
        "scenario",
        help="a preset (convergence-sf, convergence-of, convergence-5ms) or a scenario TOML "
        "file; its [convergence] section, if any, over the defaults",
    )
    sc.add_argument("--samples", type=int, metavar="N", help="starts ([convergence] samples, default 100000)")
    sc.add_argument("--seed", type=int, metavar="S", help="seed of the starts ([convergence] seed)")
    sc.add_argument("--horizon", type=float, metavar="T", help="seconds flown from each start ([simulation] duration)")
    sc.add_argument(
        "--out",
        metavar="DIR",
        help="folder for progress.npz, starts.csv and, by default, the JSON and "
        "the plot (default out/convergence/NAME)",
    )
    sc.add_argument("--json", metavar="OUT.json", help="write the study (default DIR/convergence.json)")
    sc.add_argument(
        "--plot",
        metavar="OUT.png",
        help="the convergence map and the time-to-converge distribution (default DIR/convergence.png)",
    )
    sc.add_argument(
        "--adversarial",
        type=int,
        metavar="K",
        help="then search by gradient ascent, from the K worst "
        "starts that did not diverge, for starts that converge slowest or not at all",
    )
    sc.add_argument(
        "--compare",
        nargs="+",
        metavar="TARGET",
        help="fly the same starts with other scenarios (presets or "
        "TOML files, e.g. thesis-6.1-separate) or other gains (a `jaxquad tune` JSON on this scenario), "
        "and report the differences start by start",
    )
    sc.add_argument("--resume", action="store_true", help="continue an interrupted study from DIR/progress.npz")
    sc.add_argument(
        "--overwrite", action="store_true", help="delete the progress of an earlier study in DIR and start afresh"
    )
    sc.set_defaults(run=_study_convergence)
    sw = sub.add_parser(
        "sweep",
        parents=[_shared("--set batch.size=16")],
        help="fly a grid or random set of gains, trajectory parameters and [batch] spreads "
        "([sweep]) from a batch of starts ([batch])",
    )
    sw.add_argument("scenario", help="a scenario TOML file with a [sweep] section")
    sw.add_argument("--out", metavar="DIR", help="folder for sweep.json, sweep.csv, sweep.png (default out/sweep/NAME)")
    sw.add_argument("--resume", action="store_true", help="continue an interrupted sweep from DIR/progress.npz")
    sw.add_argument(
        "--overwrite", action="store_true", help="delete the progress of an earlier sweep in DIR and start afresh"
    )
    sw.add_argument(
        "--devices",
        type=int,
        metavar="N",
        help="split each chunk over the first N JAX devices (default: all; on a CPU host one device per core)",
    )
    sw.set_defaults(run=_sweep)
    cs = sub.add_parser(
        "compare-saturation",
        parents=[_shared()],
        help="the PD saturated at once (4.11) against P and D separately (4.12) "
        "on the thesis' scenarios and over a sweep of gains x starts",
    )
    cs.add_argument(
        "scenario",
        nargs="?",
        help="a scenario TOML file with [sweep] and [batch] (default: a built-in grid of k_rho, k_nu, k0 x 32 starts)",
    )
    cs.add_argument("--out", default="out/compare-saturation", metavar="DIR", help="folder for the JSON and PNG")
    cs.add_argument(
        "--output",
        action="store_true",
        help="also compare the variants for output feedback: thesis-6.2 "
        "(ROS2 at 5 ms) and a sweep of mambo-6.2-scaled in the 5 ms loop",
    )
    cs.add_argument(
        "--tuned",
        action="store_true",
        help="also the fair comparison: tune each state-feedback variant "
        "with tune-sf's [tuning], then validate both on the same starts (about 8 minutes); with --output, "
        "each output-feedback variant with tune-of's too (about 12 minutes more)",
    )
    cs.set_defaults(run=_compare_saturation)
    sub.add_parser("presets", parents=[_shared()], help="list the built-in scenarios").set_defaults(run=_presets)
    sh = sub.add_parser(
        "show",
        parents=[_shared("--set gains.k0=1")],
        help="print a scenario as TOML: a preset's keys (or a file's, over what it extends), checked",
    )
    sh.add_argument("scenario", help="a preset (see `jaxquad presets`) or a scenario TOML file")
    sh.add_argument("--resolved", action="store_true", help="every key, the defaults filled in")
    sh.set_defaults(run=_show)
    r = sub.add_parser(
        "reproduce", parents=[_shared()], help="regenerate the thesis' figures and a report of its claims beside ours"
    )
    r.add_argument("--out", default="out/reproduce", metavar="DIR", help="folder for the PNGs, report.md, numbers.json")
    r.set_defaults(run=_reproduce)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command of argv (default: sys.argv[1:]) and return its exit status. An interrupt ends a process
    started from the shell at once (jaxquad.core.interrupts.leave_at_once) once its message is out."""
    args = parser().parse_args(argv)
    try:
        with catching_ctrl_c(), warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            enable_xla_cache()
            status = args.run(args)
    except Exception as e:
        if getattr(args, "debug", False):
            raise
        return _report(e)
    except KeyboardInterrupt:  # commands that save progress (tune, sweep) say where themselves
        if getattr(args, "debug", False):
            raise
        print(f"\njaxquad: interrupted ({interrupt_name()}); the files written above are whole", file=sys.stderr)
        status = exit_status()
    if argv is None and status in (130, 143):
        leave_at_once(status)
    if argv is None:  # the work is done and written: a Ctrl-C during the interpreter's teardown changes nothing
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
    return status


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A JaxquadWarning as one line on stderr (`jaxquad: warning: ...`); any other warning as Python shows it."""
    if issubclass(category, JaxquadWarning):
        print(f"jaxquad: warning: {message}", file=sys.stderr)
    else:
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _report(e: Exception) -> int:
    """One line on stderr for an error, and the exit status: 2 bad input (a JaxquadError), 3 a path, 4 out of memory,
    1 any other exception (a ValueError included): a fault of jaxquad's own, with how to get its traceback."""
    if isinstance(e, BrokenPipeError):  # stdout closed early (`jaxquad presets | head`): stop quietly, like others
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    if isinstance(e, JaxquadError):  # ScenarioError, InfeasiblePathError and every other checked input
        print(f"jaxquad: error: {e}", file=sys.stderr)
        return 2
    if isinstance(e, OSError):  # a path that cannot be read or written (earlier output files are left as they were)
        where = f" {e.filename}" if e.filename else ""
        print(
            f"jaxquad: error: cannot use{where}: {e.strerror or e}; check that the folder exists and is writable, "
            f"and that a file is not given where a folder is expected (or the reverse)",
            file=sys.stderr,
        )
        return 3
    if isinstance(e, MemoryError) or "RESOURCE_EXHAUSTED" in str(e):
        print(
            f"jaxquad: error: out of memory ({type(e).__name__}: {_first_line(e)}); reduce the batch, the "
            f"duration or the sweep's chunk, or raise output_dt",
            file=sys.stderr,
        )
        return 4
    print(
        f"jaxquad: error: internal error, {type(e).__name__}: {_first_line(e)}; rerun with --debug to see the "
        f"traceback, and please report it",
        file=sys.stderr,
    )
    return 1


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else "(no message)"


if __name__ == "__main__":
    sys.exit(main())
