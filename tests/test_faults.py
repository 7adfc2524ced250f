"""Faults that must lose nothing and say what went wrong: failed writes keep earlier files, outputs that cannot be
written are refused before any work, unreadable scenario files are named."""

import io
import json
import os
import re

import numpy as np
import pytest

from jaxquad.app.cli import main
from jaxquad.app.plotting import save_figure
from jaxquad.core.errors import JaxquadError
from jaxquad.core.files import atomic, finite, write_json


def test_a_failed_write_keeps_the_earlier_file(tmp_path):
    path = tmp_path / "run.json"
    write_json({"metrics": {"mean_position_error": 0.1}}, path)
    before = path.read_bytes()
    with pytest.raises(TypeError):
        write_json({"metrics": {"mean_position_error": object()}}, path)  # fails half-way through the document
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["run.json"]  # no temporary file left behind
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # the mode open() gives, not mkstemp's private one
    with pytest.raises(KeyboardInterrupt), atomic(path) as fh:
        fh.write("half a document")
        raise KeyboardInterrupt
    assert path.read_bytes() == before


def test_non_finite_numbers_are_written_as_null(tmp_path):
    """A diverged run's NaN and infinity are data (null), not a crash of the writer."""
    path = tmp_path / "diverged.json"
    write_json({"settling_time": float("nan"), "max": [1.0, float("inf")], "n": np.float64("-inf")}, path)
    assert json.loads(path.read_text()) == {"settling_time": None, "max": [1.0, None], "n": None}


def test_a_figure_onto_a_folder_fails_and_leaves_it(tmp_path):
    from matplotlib.figure import Figure

    folder = tmp_path / "plots"
    folder.mkdir()
    (folder / "keep.txt").write_text("kept")
    with pytest.raises(OSError):
        save_figure(Figure(), str(folder))
    assert sorted(os.listdir(folder)) == ["keep.txt"] and os.listdir(tmp_path) == ["plots"]


def test_an_unwritable_output_is_an_error_not_a_traceback(tmp_path, capsys, monkeypatch):
    """An OSError that only shows when writing (here: the JSON writer refused by the system) is one line, exit 3."""
    import jaxquad.core.files

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / "run.json"))

    monkeypatch.setattr(jaxquad.core.files.tempfile, "mkstemp", refuse)
    assert (
        main(
            [
                "study",
                "sample-time",
                "thesis-6.2",
                "--integrators",
                "euler",
                "--sensors",
                "ideal",
                "--json",
                str(tmp_path / "run.json"),
            ]
        )
        == 3
    )
    err = capsys.readouterr().err
    assert f"cannot use {tmp_path / 'run.json'}: Permission denied" in err and "Traceback" not in err


def test_a_closed_stdout_stops_quietly():
    """`jaxquad presets | head -1`: the reader goes away; jaxquad stops without an error message or a traceback."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "jaxquad", "presets"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # before jaxquad has written a line
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) in (0, 141) and err == "", err


def _resume(checkpoint):
    return ["tune", "tune-sf", "--steps", "1", "--checkpoint", "{tmp}/" + checkpoint, "--resume"]


SWEEP = '[sweep.gains]\nk_rho = [1.0, 2.0]\n[simulation]\nduration = 1.0\nsolver = "rk4"\ndt = 0.05\noutput_dt = 0.05\n'
FAULTS = {  # name: (argv, exit status, what stderr must say); {tmp} is a folder of the test's own
    # Oversize work, refused on a memory estimate before anything is drawn or compiled.
    "oversize batch": (["simulate", "thesis-6.1", "--set", "batch.size=1000000000"], 2, r"needs at least [\d.e+]+ GiB"),
    "oversize duration": (
        ["simulate", "thesis-6.1", "--set", "simulation.duration=1e9"],
        2,
        r"more than this machine has free",
    ),
    "oversize tuning batch": (["tune", "tune-sf", "--batch", "1000000000"], 2, r"training batch of 1000000000 needs"),
    "oversize validation": (
        ["tune", "tune-sf", "--set", "tuning.validation_batch=1000000000"],
        2,
        r"validation batch of 1000000000 needs",
    ),
    "oversize chunk": (
        ["sweep", "{tmp}/s.toml", "--set", "sweep.chunk=100000000", "--set", "batch.size=100000000"],
        2,
        r"a chunk of 100000000 rollouts needs .* lower \[sweep\] chunk",
    ),
    # Non-finite and absurd values.
    "infinite duration": (
        ["simulate", "thesis-6.1", "--set", "simulation.duration=inf"],
        2,
        r"duration must be a positive, finite number, got inf",
    ),
    "absurd duration": (
        ["simulate", "thesis-6.1", "--set", "simulation.duration=1e308"],
        2,
        r"output samples, more than 1e\+12",
    ),
    "nan output_dt": (
        ["simulate", "thesis-6.1", "--set", "simulation.output_dt=nan"],
        2,
        r"output_dt must be a positive, finite number, got nan",
    ),
    "hanging tolerance": (
        ["simulate", "thesis-6.1", "--set", "simulation.rtol=1e-300", "--set", "simulation.max_steps=1000000000000"],
        2,
        r"rtol = 1e-300.*float64 cannot meet",
    ),
    "huge max_steps": (
        ["simulate", "thesis-6.1", "--set", "simulation.max_steps=1000000000000"],
        2,
        r"max_steps must be an integer from 1 to 1e\+08",
    ),
    "fractional max_steps": (
        ["simulate", "thesis-6.1", "--set", "simulation.max_steps=1.5"],
        2,
        r"max_steps must be an integer .* got 1.5",
    ),
    "infinite gain": (["simulate", "thesis-6.1", "--set", "gains.k0=inf"], 2, r"k0 must be positive and finite"),
    "absurd path": (
        ["simulate", "thesis-6.1", "--set", "trajectory.rate=1e300"],
        2,
        r"the path or its derivatives are not finite",
    ),
    "nan start": (
        ["simulate", "thesis-6.1", "--set", "initial.rho=[nan, 0.0, 0.0]"],
        2,
        r"\[initial\] rho must be finite",
    ),
    "fractional steps": (
        ["tune", "tune-sf", "--set", "tuning.steps=2.5"],
        2,
        r"\[tuning\] steps must be a positive integer, got 2.5",
    ),
    "fractional noise seed": (
        ["simulate", "mambo-6.1", "--set", "sampling.seed=1.5"],
        2,
        r"\[sampling\] seed must be an integer, got 1.5",
    ),
    "zero sample time": (
        ["study", "sample-time", "thesis-6.2", "--set", "sampling.Ts=0"],
        2,
        r"Ts must be a positive number",
    ),
    "too few convergence samples": (
        ["study", "convergence", "convergence-sf", "--samples", "0"],
        2,
        r"\[convergence\] samples must be an integer above 27 .*got 0",
    ),
    "horizon below the output step": (
        ["study", "convergence", "convergence-sf", "--horizon", "0.001"],
        2,
        r"output_dt = 0.05 s exceeds the duration 0.001 s",
    ),
    "no adversarial searches": (
        ["study", "convergence", "convergence-sf", "--adversarial", "0"],
        2,
        r"--adversarial 0 must be a positive number of searches",
    ),
    "unknown compare target": (
        ["study", "convergence", "convergence-sf", "--compare", "thesis-9.9"],
        2,
        r"'thesis-9.9' is neither a preset nor a file",
    ),
    "compare with a foreign JSON": (
        ["study", "convergence", "convergence-sf", "--compare", "{tmp}/not-tune.json"],
        2,
        r"not-tune.json is not the JSON of `jaxquad tune` \(it has no tuned_gains",
    ),
    "compare with the other kind's gains": (
        ["study", "convergence", "convergence-sf", "--compare", "{tmp}/tune-of.json"],
        2,
        r"tune-of.json holds gains tuned for 'output' feedback, but convergence-sf flies 'state' feedback",
    ),
    "negative horizon": (
        ["study", "convergence", "convergence-sf", "--horizon", "-1"],
        2,
        r"--horizon -1.0 must be a positive number",
    ),
    "convergence window past the horizon": (
        ["study", "convergence", "convergence-sf", "--set", "convergence.window=2"],
        2,
        r"\[convergence\] window must be at most 1.0, got 2",
    ),
    "unknown tuning method": (
        ["tune", "tune-sf", "--method", "nelder-mead"],
        2,
        r"method = 'nelder-mead' is unknown; choose one of "
        r"\('adam', 'cmaes', 'bo', 'random', 'lm', 'lbfgs', 'hybrid', 'sep-cmaes', 'cmaes-grad'\)",
    ),
    "zero rollout budget": (
        ["tune", "tune-sf", "--method", "cmaes", "--set", "tuning.budget_rollouts=0"],
        2,
        r"budget_rollouts must be a positive integer \(rollouts\), got 0",
    ),
    "negative time budget": (
        ["tune", "tune-sf", "--method", "random", "--set", "tuning.budget_seconds=-5"],
        2,
        r"budget_seconds must be positive and finite \(seconds\), got -5",
    ),
    "oversize population": (
        ["tune", "tune-sf", "--method", "cmaes", "--set", "tuning.population=100000000"],
        2,
        r"100000000 candidates x the training batch of 32 needs",
    ),
    "population of one": (
        ["tune", "tune-sf", "--method", "cmaes", "--set", "tuning.population=1"],
        2,
        r"population must be an integer >= 2",
    ),
    "adam on the true objective": (
        ["tune", "tune-sf", "--set", "tuning.objective='true'"],
        2,
        r"adam needs 'surrogate', or choose method cmaes, sep-cmaes, bo or random",
    ),
    "negative learning rate": (
        ["tune", "tune-sf", "--set", "tuning.learning_rate=-1"],
        2,
        r"learning_rate must be positive and finite, got -1",
    ),
    # Names and types.
    "text gain": (["simulate", "thesis-6.1", "--set", "gains.k0='ten'"], 2, r"\[gains\] k0 = 'ten' must be a number"),
    "boolean radius": (
        ["simulate", "thesis-6.1", "--set", "trajectory.radius=true"],
        2,
        r"\[trajectory\] radius = True must be a number",
    ),
    "misspelt stiff state": (
        ["simulate", "thesis-6.2", "--set", "simulation.stiff_states=['omega', 'omgea_hat']"],
        2,
        r"unknown state name\(s\) \['omgea_hat'\]",
    ),
    "misspelt tuned gain": (["tune", "tune-sf", "--set", "tuning.tune=['k_rho', 'kp']"], 2, r"'kp'"),
    "misspelt convergence key": (
        ["study", "convergence", "convergence-sf", "--set", "convergence.sample=3"],
        2,
        r"unknown key\(s\) \['sample'\] in \[convergence\]",
    ),
    "oversize convergence chunk": (
        ["study", "convergence", "convergence-sf", "--set", "convergence.chunk=1000000000", "--samples", "1000000000"],
        2,
        r"a chunk of 1000000000 starts needs .* lower \[convergence\] chunk",
    ),
    "misspelt key": (["simulate", "thesis-6.1", "--set", "gains.kp=1.0"], 2, r"unknown key\(s\) \['kp'\] in \[gains\]"),
    "override without value": (["simulate", "thesis-6.1", "--set", "simulation"], 2, r"--set takes section.key=value"),
    "unknown integrator": (
        ["study", "sample-time", "thesis-6.2", "--integrators", "heun"],
        2,
        r"invalid choice: 'heun'",
    ),
    "unknown command": (["fly", "thesis-6.1"], 2, r"invalid choice: 'fly'"),
    "unknown preset": (["simulate", "thesis-9.9"], 2, r"'thesis-9.9' is neither a preset nor a file"),
    # Paths, and outputs that cannot be written: refused before any work.
    "scenario is a folder": (["simulate", "{tmp}"], 2, r"is a folder; give a scenario TOML file"),
    "binary scenario": (["simulate", "{tmp}/binary.toml"], 2, r"binary.toml is not a text file .*UTF-8"),
    "json onto a folder": (
        ["simulate", "thesis-6.1", "--json", "{tmp}/a-folder"],
        2,
        r"--json \S+/a-folder is a folder; give a file name",
    ),
    "plot under a file": (
        ["simulate", "thesis-6.1", "--plot", "{tmp}/a-file/run.png"],
        2,
        r"--plot \S+/a-file/run.png: \S+/a-file is a file",
    ),
    "tune plots onto a file": (
        ["tune", "tune-sf", "--plot", "{tmp}/a-file"],
        2,
        r"--plot \S+/a-file: \S+/a-file is a file, so \S+ cannot be a folder",
    ),
    "sweep onto a file": (
        ["sweep", "{tmp}/s.toml", "--out", "{tmp}/a-file"],
        2,
        r"--out \S+/a-file: \S+/a-file is a file",
    ),
    "reproduce under a file": (
        ["reproduce", "--out", "{tmp}/a-file/sub"],
        2,
        r"--out \S+/a-file/sub: \S+/a-file is a file",
    ),
    "missing comparison file": (
        ["compare-saturation", "{tmp}/none.toml", "--out", "{tmp}/cmp"],
        2,
        r"none.toml' is neither a preset nor a file",
    ),
    "unwritable folder": (
        ["simulate", "thesis-6.1", "--json", "/proc/jaxquad/run.json"],
        2,
        r"the folder /proc is not writable",
    ),
    "resume without checkpoint": (
        ["tune", "tune-sf", "--resume", "--checkpoint", "{tmp}/none.npz"],
        2,
        r"no checkpoint at .*none.npz",
    ),
    "resume without progress": (
        ["sweep", "{tmp}/s.toml", "--resume", "--out", "{tmp}/none"],
        2,
        r"no progress file at .*none/progress.npz",
    ),
    "sweep without [sweep]": (["sweep", "thesis-6.1"], 2, r"has no \[sweep\] section"),
    "no such devices": (["sweep", "{tmp}/s.toml", "--devices", "0"], 2, r"devices = 0: there are \d+ JAX devices"),
    # Checkpoint and progress files that are truncated, foreign or pickled: named, never unpickled, kept.
    "truncated checkpoint": (_resume("truncated.npz"), 2, r"truncated.npz is not a readable checkpoint \(BadZipFile"),
    "empty checkpoint": (_resume("empty.npz"), 2, r"empty.npz is not a readable checkpoint"),
    "foreign checkpoint": (
        _resume("foreign.npz"),
        2,
        r"foreign.npz is not a jaxquad checkpoint \(it has no fingerprint\)",
    ),
    "another run's checkpoint": (
        _resume("other.npz"),
        2,
        r"other.npz was written by a different scenario or \[tuning\] section",
    ),
    "pickled checkpoint": (_resume("pickled.npz"), 2, r"pickled.npz is not a readable checkpoint"),
    "corrupt sweep progress": (
        ["sweep", "{tmp}/s.toml", "--resume", "--out", "{tmp}/bad-sweep"],
        2,
        r"bad-sweep/progress.npz is not a readable progress file",
    ),
}


def _npz(**arrays):
    with io.BytesIO() as fh:
        np.savez(fh, **arrays)
        return fh.getvalue()


FILES = {  # what the fault cases find in their folder; every byte must be there, unchanged, when they are done
    "s.toml": SWEEP.encode(),
    "a-file": b"not a folder",
    "binary.toml": b"\x89PNG\r\n\x1a\n\x00\xff",
    "truncated.npz": b"PK\x03\x04 truncated",
    "empty.npz": b"",
    "foreign.npz": _npz(theta=np.zeros(3)),
    "other.npz": _npz(fingerprint="0" * 64),
    "pickled.npz": _npz(fingerprint=np.array([{"a": 1}], dtype=object)),
    "bad-sweep/progress.npz": b"not a zip file",
    "not-tune.json": b'{"a": 1}',
    "tune-of.json": b'{"scenario": {"controller": {"kind": "output"}}, "tuned_gains": {"k_rho": 1.0}}',
}
DRIVER = """
import contextlib, io, json, multiprocessing, sys, time
import importlib, pkgutil, jaxquad
import jax._src.xla_bridge as xla_bridge
from jaxquad.app.cli import main

for module in pkgutil.walk_packages(jaxquad.__path__, "jaxquad."):  # imported once, here: every case runs in a
    if module.name != "jaxquad.__main__":                            # process of its own, forked from this one
        importlib.import_module(module.name)

def case(argv, conn):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as e:  # argparse
            code = e.code
    conn.send((code, err.getvalue()))

fork = multiprocessing.get_context("fork")
for name, argv in json.load(sys.stdin).items():
    assert not xla_bridge.backends_are_initialized()  # no JAX backend here: each case starts its own
    t0 = time.perf_counter()
    receive, send = fork.Pipe(duplex=False)
    p = fork.Process(target=case, args=(argv, send))
    p.start()
    send.close()  # so that a case that dies before it answers ends recv() with EOFError, not a hang
    code, err = receive.recv()
    p.join()
    assert p.exitcode == 0, (name, p.exitcode)
    print(json.dumps({"name": name, "code": code, "err": err, "s": time.perf_counter() - t0}), flush=True)
"""


@pytest.fixture(scope="module")
def fault_results(tmp_path_factory):
    """Every FAULTS case through the command line, each in a fresh process (forked from one that has imported
    jaxquad and done nothing else, so nothing an earlier case compiled, set or wrote helps): {name: (exit status,
    stderr, seconds)}. Afterwards the folder holds FILES, byte for byte, and nothing else."""
    import subprocess
    import sys

    tmp = tmp_path_factory.mktemp("faults")
    (tmp / "a-folder").mkdir()
    (tmp / "bad-sweep").mkdir()
    for name, data in FILES.items():
        (tmp / name).write_bytes(data)
    argvs = {name: [a.format(tmp=tmp) for a in argv] for name, (argv, _, _) in FAULTS.items()}
    env = os.environ | {"JAXQUAD_CACHE_DIR": "off"}
    p = subprocess.run(
        [sys.executable, "-c", DRIVER],
        input=json.dumps(argvs),
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    rows = [json.loads(line) for line in p.stdout.splitlines()]
    found = {str(f.relative_to(tmp)): f.read_bytes() for f in tmp.rglob("*") if f.is_file()}
    assert found == FILES and os.listdir(tmp / "a-folder") == []  # nothing written, nothing changed
    return {r["name"]: (r["code"], r["err"], r["s"]) for r in rows}


@pytest.mark.parametrize("name", FAULTS)
def test_every_fault_is_one_clear_line_before_any_work(fault_results, name):
    """Exit status 2 and one line that names the value (and the key or flag), no traceback, in under 10 s: each
    case fails on its checks, before any program is compiled."""
    _, code, message = FAULTS[name]
    got, err, seconds = fault_results[name]
    assert got == code and "Traceback" not in err, err
    assert re.search(message, err), err
    assert seconds < 10.0, seconds
    lines = err.strip().splitlines()
    assert lines[-1].startswith("jaxquad") and "error: " in lines[-1], err
    assert len(lines) == 1 or lines[0].startswith("usage: "), err  # argparse puts its usage first


@pytest.mark.parametrize(
    "fault, code, message",
    [
        (RuntimeError("boom"), 1, r"internal error, RuntimeError: boom; .* --debug"),
        (RuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 9 GiB"), 4, r"out of memory .*reduce the batch"),
        (MemoryError(), 4, r"out of memory \(MemoryError"),
        (KeyboardInterrupt(), 130, r"jaxquad: interrupted"),
        (OverflowError("cannot convert float infinity to integer"), 1, r"internal error, OverflowError"),
        # only a JaxquadError is bad input; a bare ValueError from inside the work is a fault of jaxquad's own
        (
            ValueError("operands could not be broadcast"),
            1,
            r"^jaxquad: error: internal error, ValueError: operands could not be broadcast; "
            r"rerun with --debug to see the traceback, and please report it$",
        ),
        (
            JaxquadError("[gains] k0 = -1 must be positive; set gains.k0 above 0"),
            2,
            r"^jaxquad: error: \[gains\] k0 = -1 must be positive; set gains.k0 above 0$",
        ),
    ],
)
def test_errors_in_a_command_are_one_line_and_debug_shows_the_traceback(monkeypatch, capsys, fault, code, message):
    import jaxquad.app.cli as cli

    def fail(args):
        raise fault

    monkeypatch.setattr(cli, "_presets", fail)
    assert main(["presets"]) == code
    err = capsys.readouterr().err
    assert re.search(message, err) and "Traceback" not in err, err
    with pytest.raises(type(fault)):
        main(["presets", "--debug"])
    with pytest.raises(type(fault)):
        main(["--debug", "presets"])


def test_a_failing_run_leaves_the_earlier_outputs_byte_for_byte(tmp_path, capsys):
    """Yesterday's results, then a run into the same files that fails (an infeasible path found after the outputs
    were checked): every byte stays."""
    out = {name: tmp_path / name for name in ("run.json", "run.png")}
    out["run.json"].write_text('{"metrics": {"mean_position_error": 0.1}}\n')
    out["run.png"].write_bytes(b"\x89PNG yesterday")
    before = {name: p.read_bytes() for name, p in out.items()}
    argv = [
        "simulate",
        "thesis-6.1",
        "--json",
        str(out["run.json"]),
        "--plot",
        str(out["run.png"]),
        "--set",
        "trajectory.radius=0.0",
        "--set",
        "trajectory.rate=4.0",
    ]
    assert main(argv) == 2
    assert "infeasible path" in capsys.readouterr().err
    assert {name: p.read_bytes() for name, p in out.items()} == before
    assert sorted(os.listdir(tmp_path)) == sorted(out)


SIGNAL_SWEEP = (
    "[sweep]\nchunk = 1\n[sweep.gains]\nk_rho = [1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.4]\nk_nu = [0.8, 1.0, "
    '1.2, 1.4, 1.6, 1.8, 2.0, 2.2]\n[simulation]\nduration = 10.0\nsolver = "rk4"\ndt = 0.01\n'
    "output_dt = 0.01\n"
)
"""64 chunks of one 10-s flight: seconds of work after the first chunk is saved, so that a loaded machine still
signals the sweep before it ends."""


def _sweep_until_progress(toml, out, sig):
    """A fresh `jaxquad sweep` sent `sig` once its first chunks are saved; (exit status, stderr)."""
    import signal
    import subprocess
    import sys
    import time

    env = os.environ | {"JAXQUAD_CACHE_DIR": os.environ["JAXQUAD_TEST_XLA_CACHE"], "JAXQUAD_PROGRAM_DIR": "off"}
    # A run started in the background (CI under nohup, a shell's `&`) can inherit SIGINT ignored, which Python keeps,
    # or blocked in the signal mask, which exec keeps: the child puts Ctrl-C back first, as an interactive shell has it.
    start = (
        "import runpy, signal, sys; signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT}); "
        "signal.signal(signal.SIGINT, signal.default_int_handler); "
        "sys.argv[0] = 'jaxquad'; runpy.run_module('jaxquad', run_name='__main__')"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", start, "sweep", str(toml), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    progress = out / "progress.npz"
    deadline = time.monotonic() + 120
    while not progress.exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    p.send_signal(getattr(signal, sig))
    return p.wait(timeout=120), p.stderr.read()


@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_an_interrupted_or_killed_sweep_resumes_to_the_same_numbers(tmp_path, sig):
    """64 chunks of one rollout: stopped by Ctrl-C (SIGINT: a message naming the progress file and --resume, exit
    130) or killed (SIGKILL) after the first chunks, then `--resume`: the same numbers as a sweep never stopped."""
    from jaxquad.app.scenario import load
    from jaxquad.studies.sweep import run_sweep

    toml = tmp_path / "s.toml"
    toml.write_text(SIGNAL_SWEEP)
    code, err = _sweep_until_progress(toml, tmp_path / "out", sig)
    assert code != 0, f"the sweep finished before {sig} arrived: {err}"
    if sig == "SIGINT":
        assert code == 130 and "progress.npz; run the same command with --resume" in err and "Traceback" not in err, err
    assert main(["sweep", str(toml), "--out", str(tmp_path / "out"), "--resume"]) == 0
    resumed = json.loads((tmp_path / "out" / "sweep.json").read_text())
    sc = load(str(toml))
    whole = run_sweep(sc, sc.sweep(), None, progress=False)
    assert resumed["points"] == json.loads(json.dumps(finite(whole["points"])))


SHORT_SF = ["simulation.solver='rk4'", "simulation.dt=0.02", "simulation.duration=2.0", "simulation.output_dt=0.04"]
"""tests/test_tuning.py's short state-feedback loop (the same compiled programs)."""


# --- Interrupts: Ctrl-C and SIGTERM at every moment of a tune end with the truth, checked against the disk. ---

INTERRUPTED_TUNE = [
    "tune",
    "thesis-4.2",
    *[a for kv in SHORT_SF for a in ("--set", kv)],
    *("--set", "tuning.validation_batch=2", "--set", "tuning.checkpoint_every=1", "--set", "tuning.validate_every=2"),
    *("--steps", "4", "--batch", "2"),
]
"""tests/test_tuning.py's CLI tune (the same compiled programs): 4 steps, a checkpoint after each, a validation every
2. Compiled.run is called for the start's validation (1), step 0 (2), step 1 (3), the validation at step 2 (4), step 2
(5), step 3 (6) and the final validation (7)."""


def _steps_on_disk(path) -> int | None:
    if not path.exists():
        return None
    with np.load(path) as z:
        return int(z["step"])


@pytest.fixture
def ctrl_c():
    """Ctrl-C and SIGTERM as an interactive shell has them (a test process may inherit SIGINT ignored)."""
    import signal

    previous = {
        s: signal.signal(s, d)
        for s, d in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL))
    }
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        for s, handler in previous.items():
            signal.signal(s, handler)


MOMENTS = {  # moment: (what to wrap, at which call, steps the checkpoint then holds (None: no file), stderr says)
    "the cold compile": ("jaxquad.core.programs._compile_here", 1, None, r"nothing was saved yet"),
    "the start's validation": ("jaxquad.core.programs.Compiled.run", 1, None, r"nothing was saved yet"),
    "the first step": ("jaxquad.core.programs.Compiled.run", 2, 0, r"0 steps saved in .*--resume"),
    "a later step": ("jaxquad.core.programs.Compiled.run", 5, 2, r"2 steps saved in .*--resume"),
    "a validation": ("jaxquad.core.programs.Compiled.run", 4, 2, r"2 steps saved in .*--resume"),
    "a checkpoint write": ("jaxquad.studies.tuning.checkpoint.Checkpoint.save", 2, 2, r"2 steps saved in"),
    "the final validation": ("jaxquad.core.programs.Compiled.run", 7, 4, r"4 steps saved in .*--resume"),
    "the JSON write": ("jaxquad.app.cli._write_json", 1, 4, r"the tuning is done and saved whole in .*--resume"),
    "the figures": ("jaxquad.app.plotting.save_figure", 1, 4, r"the tuning is done and saved whole"),
}


@pytest.mark.parametrize("moment", MOMENTS)
def test_an_interrupt_at_any_moment_of_a_tune_says_what_the_disk_holds(tmp_path, monkeypatch, capsys, ctrl_c, moment):
    """A Ctrl-C sent (signal.raise_signal, as a terminal sends it) inside the call named: exit 130 and one line that
    is true of the files: no checkpoint before the first step, else the steps it holds; the JSON whole or absent.
    During a compile or a checkpoint write the interrupt waits for its end (jaxquad.core.interrupts.deferred)."""
    import importlib
    import signal

    target, at, steps, says = MOMENTS[moment]
    module_name, _, attr = target.rpartition(".")
    try:
        owner = importlib.import_module(module_name)
    except ModuleNotFoundError:  # a method: module.Class.name
        module_name, _, cls = module_name.rpartition(".")
        owner = getattr(importlib.import_module(module_name), cls)
    original, calls = getattr(owner, attr), []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == at:
            signal.raise_signal(signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, attr, interrupted)
    checkpoint, out = tmp_path / "run.npz", tmp_path / "run.json"
    outputs = ["--json", str(out)] + (["--plot", str(tmp_path / "p")] if moment == "the figures" else [])
    code = main([*INTERRUPTED_TUNE, "--checkpoint", str(checkpoint), *outputs])
    err = capsys.readouterr().err
    assert code == 130 and len(calls) >= at, (code, len(calls), err)
    assert "Traceback" not in err and re.search(says, err), err
    assert _steps_on_disk(checkpoint) == steps, err
    if moment in ("the cold compile", "a checkpoint write"):
        assert "stopping once the" in err, err
    if out.exists():  # written whole, or not at all
        assert moment == "the figures" and json.loads(out.read_text())["tuned_gains"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_sigterm_is_an_interrupt_that_exits_143(tmp_path, capsys, ctrl_c, monkeypatch):
    import signal

    import jaxquad.studies.tuning.checkpoint as ck

    original = ck.Checkpoint.save

    def terminated(self, *args, **kwargs):
        original(self, *args, **kwargs)
        signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(ck.Checkpoint, "save", terminated)
    checkpoint = tmp_path / "run.npz"
    assert main([*INTERRUPTED_TUNE, "--checkpoint", str(checkpoint)]) == 143
    err = capsys.readouterr().err
    assert re.search(r"interrupted \(SIGTERM\): 1 step saved in .*run.npz", err), err
    assert _steps_on_disk(checkpoint) == 1


def _jaxquad_process(argv, env=None, unset=(), **kwargs):
    """`jaxquad ARGV` as a child with Ctrl-C as a shell gives it (see _sweep_until_progress), the variables of env
    set and those of unset removed."""
    import subprocess
    import sys

    start = (
        "import runpy, signal, sys; signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM}); "
        "signal.signal(signal.SIGINT, signal.default_int_handler); signal.signal(signal.SIGTERM, signal.SIG_DFL); "
        "sys.argv[0] = 'jaxquad'; runpy.run_module('jaxquad', run_name='__main__')"
    )
    return subprocess.Popen(
        [sys.executable, "-c", start, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={
            k: v
            for k, v in (os.environ | {"JAXQUAD_PROGRAM_DIR": "off", "PYTHONUNBUFFERED": "1"} | (env or {})).items()
            if k not in unset
        },
        **kwargs,
    )


def test_ctrl_c_during_a_cold_compile_never_crashes(tmp_path):
    """A real Ctrl-C into a process compiling from nothing (no caches): it waits for the compile, then ends with
    status 130, never by SIGSEGV, saying that nothing was saved, and no checkpoint is there."""
    import signal
    import time

    checkpoint = tmp_path / "c.npz"
    p = _jaxquad_process([*INTERRUPTED_TUNE, "--checkpoint", str(checkpoint)], env={"JAXQUAD_CACHE_DIR": "off"})
    line = p.stdout.readline()  # "tuning ...": the scenario is built, the compile begins
    assert line.startswith("tuning "), (line, p.stderr.read() if p.poll() is not None else "")
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    code, err = p.wait(timeout=300), p.stderr.read()
    assert code == 130, (code, err)
    assert re.search(r"nothing was saved yet", err) and "Traceback" not in err, err
    assert not checkpoint.exists()


def test_an_interrupt_while_starting_is_one_line():
    """Ctrl-C while `import jaxquad` runs (raised here from inside the import of one of its modules)."""
    import subprocess
    import sys

    start = (
        "import importlib.abc, signal, sys\n"
        "class Finder(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        if name == 'jaxquad.app.presets': signal.raise_signal(signal.SIGINT)\n"
        "sys.meta_path.insert(0, Finder()); signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "sys.argv[0] = 'jaxquad'; import runpy; runpy.run_module('jaxquad', run_name='__main__')\n"
    )
    p = subprocess.run([sys.executable, "-c", start, "presets"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 130, p
    assert p.stderr.strip() == "jaxquad: interrupted (Ctrl-C) while starting; nothing was run or saved", p.stderr


# --- Exports check what they write: every gain set evaluate refuses, export refuses. ---

BAD_GAINS = {  # name: how a tune JSON's tuned_gains is damaged, and what the message names
    "a NaN gain": (lambda g: g.update(k_rho=float("nan")), r"k_rho must be positive and finite"),
    "an infinite gain": (lambda g: g.update(k0=float("inf")), r"k0 must be positive and finite"),
    "a negative gain": (lambda g: g.update(k_nu=-1.0), r"k_nu must be positive"),
    "k of two entries": (lambda g: g.update(k=[1.0, 2.0]), r"gain k must have shape \(3,\)"),
    "an unknown gain": (lambda g: g.update(k_p=1.0), r"unknown key\(s\) \['k_p'\]"),
    "a string": (lambda g: g.update(k_rho="fast"), r"k_rho = 'fast' must be a number"),
    "a null gain": (lambda g: g.update(k_rho=None), r"k_rho = None must be a number"),
    "the other controller's gains": (lambda g: g.update(L=[1.0, 1.0, 3.0]), r"unknown key\(s\) \['L'\]"),
}


@pytest.fixture(scope="module")
def tune_json(tmp_path_factory):
    """A state-feedback tune JSON of thesis-4.2's own gains, as `jaxquad tune` writes it."""
    from jaxquad.app.scenario import load

    sc = load("thesis-4.2")
    doc = {
        "scenario": {k: v for k, v in sc.resolved.items() if k != "tuning"} | {"name": sc.name},
        "tuned_gains": dict(sc.resolved["gains"]),
        "method": "adam",
    }
    path = tmp_path_factory.mktemp("tune-json") / "good.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("damage", BAD_GAINS)
def test_export_refuses_every_gain_set_evaluate_refuses(tmp_path, capsys, tune_json, damage):
    change, says = BAD_GAINS[damage]
    doc = json.loads(tune_json.read_text())
    change(doc["tuned_gains"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc, allow_nan=True))
    assert main(["evaluate", str(bad), "thesis-4.2"]) == 2
    evaluate_err = capsys.readouterr().err
    assert main(["export", str(bad), "--toml", str(tmp_path / "g.toml"), "--matlab", str(tmp_path / "g.m")]) == 2
    err = capsys.readouterr().err
    assert re.search(says, err) and str(bad) in err and "Traceback" not in err, err
    assert "error: " in evaluate_err and "Traceback" not in evaluate_err, evaluate_err
    assert sorted(os.listdir(tmp_path)) == ["bad.json"]  # nothing written


def test_export_refuses_a_missing_gain_and_writes_a_whole_set(tmp_path, capsys, tune_json):
    doc = json.loads(tune_json.read_text())
    del doc["tuned_gains"]["k_nu"]
    (tmp_path / "short.json").write_text(json.dumps(doc))
    assert main(["export", str(tmp_path / "short.json"), "--toml", str(tmp_path / "g.toml")]) == 2
    assert "tuned_gains has no k_nu" in capsys.readouterr().err
    assert main(["export", str(tune_json), "--toml", str(tmp_path / "g.toml")]) == 0
    assert "k_nu = " in (tmp_path / "g.toml").read_text()


# --- Caches never stop a run: one warning line, and the run goes on uncached. ---

TINY = ["--set", "simulation.duration=0.5", "--set", "simulation.solver='rk4'", "--set", "simulation.dt=0.05"]
TINY += ["--set", "simulation.output_dt=0.05"]


@pytest.mark.parametrize("fault", ["HOME a file", "HOME on a read-only file system", "JAXQUAD_PROGRAM_DIR a file"])
def test_a_cache_that_cannot_be_used_warns_once_and_the_run_goes_on(tmp_path, fault):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    env = {
        "HOME a file": {"HOME": str(a_file), "JAXQUAD_PROGRAM_DIR": "off"},
        "HOME on a read-only file system": {"HOME": "/proc", "JAXQUAD_PROGRAM_DIR": "off"},  # even root cannot
        "JAXQUAD_PROGRAM_DIR a file": {"JAXQUAD_PROGRAM_DIR": str(a_file), "JAXQUAD_CACHE_DIR": str(tmp_path / "x")},
    }[fault]
    unset = {"JAXQUAD_CACHE_DIR", "JAXQUAD_PROGRAM_DIR"} - set(env)
    p = _jaxquad_process(["simulate", "thesis-4.2", *TINY], env=env, unset=unset)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    warnings = [line for line in err.splitlines() if line.startswith("jaxquad: warning:")]
    variable = "JAXQUAD_PROGRAM_DIR" if "PROGRAM" in fault else "JAXQUAD_CACHE_DIR"
    assert len(warnings) == 1 and variable in warnings[0] and "goes on without" in warnings[0], err
    assert "Traceback" not in err and "UserWarning" not in err, err


def test_a_truncated_xla_cache_entry_is_rewritten(tmp_path):
    """An entry cut to half its bytes: one warning line, the run's numbers unchanged, and the entry whole again
    (the next run reads it without a word). The run is thesis-6.2's output feedback under ROS2, whose program
    compiles in about 3 s at the tests' optimisation level: the cache keeps only programs that took over 1 s (a
    short state-feedback run now compiles in 0.85 s and leaves no entry)."""
    env = {"JAXQUAD_CACHE_DIR": str(tmp_path / "xla"), "JAXQUAD_PROGRAM_DIR": "off"}
    short = ["--set", "simulation.duration=0.5", "--set", "simulation.solver='ros2'", "--set", "simulation.dt=0.05"]
    argv = ["simulate", "thesis-6.2", *short, "--set", "simulation.output_dt=0.05", "--json", str(tmp_path / "r.json")]

    def run():
        p = _jaxquad_process(argv, env=env)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        return json.loads((tmp_path / "r.json").read_text())["metrics"], err

    first, _ = run()
    entries = sorted((tmp_path / "xla").glob("*-cache"))
    assert entries
    sizes = {e: e.stat().st_size for e in entries}
    for e in entries:
        e.write_bytes(e.read_bytes()[: sizes[e] // 2])
    second, err = run()
    assert second == first
    warnings = [line for line in err.splitlines() if "warning" in line.lower()]
    assert len(warnings) == 1 and "damaged entry of the XLA cache" in warnings[0] and "UserWarning" not in err, err
    assert all(e.stat().st_size > sizes[e] // 2 for e in entries)  # written whole again
    third, err = run()
    assert third == first and "warning" not in err.lower(), err


# --- Environment variables are checked in one line. ---


@pytest.mark.parametrize(
    "env, says",
    [
        ({"JAXQUAD_CPU_DEVICES": "abc"}, r"JAXQUAD_CPU_DEVICES='abc' must be a whole number"),
        ({"JAXQUAD_CPU_DEVICES": "0"}, r"JAXQUAD_CPU_DEVICES = 0: give at least 1"),
        ({"JAXQUAD_COORDINATOR": "localhost:1234"}, r"needs num_processes and process_id"),
        (
            {"JAXQUAD_COORDINATOR": "localhost:1234", "JAXQUAD_NUM_PROCESSES": "2", "JAXQUAD_PROCESS_ID": "5"},
            r"process_id 5 of 2 processes",
        ),
    ],
)
def test_a_bad_environment_variable_is_one_line(env, says):
    p = _jaxquad_process(["presets"], env=env)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 2 and re.fullmatch(rf"jaxquad: error: .*{says}.*\n", err), err


# --- Progress is never reset silently. ---


@pytest.mark.parametrize("verb", ["sweep", "study convergence"])
def test_a_folder_with_progress_is_refused_without_resume_and_keeps_its_bytes(tmp_path, capsys, verb):
    (tmp_path / "s.toml").write_text(SWEEP)
    progress = tmp_path / "out" / "progress.npz"
    progress.parent.mkdir()
    progress.write_bytes(b"112 chunks of yesterday")
    argv = ["sweep", str(tmp_path / "s.toml")] if verb == "sweep" else ["study", "convergence", "thesis-6.1"]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert re.search(r"progress.npz holds the progress of an earlier .*--resume.*--overwrite.*another folder", err)
    assert progress.read_bytes() == b"112 chunks of yesterday"


def test_overwrite_starts_a_sweep_afresh(tmp_path, capsys):
    (tmp_path / "s.toml").write_text(SWEEP)
    progress = tmp_path / "out" / "progress.npz"
    progress.parent.mkdir()
    progress.write_bytes(b"not even a zip file")
    assert main(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--overwrite"]) == 0
    assert json.loads((tmp_path / "out" / "sweep.json").read_text())["points"]


# --- The Python API checks its arguments at its edge: a JaxquadError naming the argument, no frame inside JAX. ---


def _no_jax_frames(excinfo):
    """No frame of JAX's or equinox's, but equinox's binding of a module's method (LoopParams.with_gains)."""
    frames = [str(entry.path) for entry in excinfo.traceback]
    inside = [f for f in frames if f"{os.sep}jax{os.sep}" in f or ("equinox" in f and not f.endswith("_prebuilt.py"))]
    assert not inside, frames


@pytest.fixture(scope="module")
def loop():
    from jaxquad.app.scenario import load

    return load("thesis-4.2", [*SHORT_SF, "batch.size=2"])


def _batched(x, dtype=None):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda a: jnp.stack([a, a]).astype(dtype or a.dtype), x)


API_FAULTS = {  # name: (call on the loop, what the message says)
    "with_gains(dict)": (lambda sc: sc.params.with_gains({"k_rho": 1.0}), r"gains: expected StateFeedbackGains"),
    "with_gains(None)": (lambda sc: sc.params.with_gains(None), r"got NoneType"),
    "with_gains(the other controller's)": (
        lambda sc: sc.params.with_gains(__import__("jaxquad").thesis_output_gains()),
        r"expected StateFeedbackGains .* got OutputFeedbackGains",
    ),
    "with_gains(k of 2)": (
        lambda sc: sc.params.with_gains(
            type(sc.params.gains)(**{**vars(sc.params.gains), "k": __import__("jax").numpy.ones(2)})
        ),
        r"gains.k has shape \(2,\), the loop's has \(3,\)",
    ),
    "simulate_batch(one start)": (
        lambda sc: __import__("jaxquad").simulate_batch(sc.controller, sc.simulation, sc.params, sc.initial),
        r"x0.rho has shape \(3,\); expected \(B, 3\)",
    ),
    "simulate_batch(float32)": (
        lambda sc: __import__("jaxquad").simulate_batch(
            sc.controller, sc.simulation, sc.params, _batched(sc.initial, "float32")
        ),
        r"x0.rho is float32; the loop runs in float64",
    ),
    "simulate(R = 0)": (
        lambda sc: __import__("jaxquad").simulate(
            sc.controller, sc.simulation, sc.params, __import__("dataclasses").replace(sc.initial, R=0 * sc.initial.R)
        ),
        r"x0.R is not a rotation",
    ),
    "tune(a preset's name)": (lambda sc: __import__("jaxquad").tune("tune-sf"), r"tune: expected a scenario"),
    "tune(cfg a list)": (lambda sc: __import__("jaxquad").tune(sc, ["steps=3"]), r"cfg is a \[tuning\] dict"),
    "sweep(None)": (lambda sc: __import__("jaxquad").sweep(None), r"sweep: expected a scenario .* got NoneType"),
    "convergence(a dict)": (lambda sc: __import__("jaxquad").convergence({}), r"convergence: expected a scenario"),
    "run_scenario(a number)": (lambda sc: __import__("jaxquad").run_scenario(42), r"run_scenario: expected a scen"),
    "simulate(params a dict)": (
        lambda sc: __import__("jaxquad").simulate(sc.controller, sc.simulation, {}, sc.initial),
        r"params: expected LoopParams",
    ),
}


@pytest.mark.parametrize("fault", API_FAULTS)
def test_a_bad_argument_of_the_python_api_is_named_before_jax_sees_it(loop, fault):
    call, says = API_FAULTS[fault]
    with pytest.raises(JaxquadError, match=says) as excinfo:
        call(loop)
    _no_jax_frames(excinfo)


def test_a_formation_s_start_of_the_wrong_drone_count_is_named():
    """simulate (one start) and simulate_batch of a 3-drone formation given 2 drones' states: the drone axis named."""
    import jax

    import jaxquad
    from jaxquad.app.scenario import load

    sc = load("formation-3", SHORT_SF)
    two = jax.tree.map(lambda a: a[:2], sc.initial)  # (3, ...) per drone -> 2 drones
    with pytest.raises(JaxquadError, match=r"x0.rho has shape \(2, 3\); expected \(3, 3\)") as excinfo:
        jaxquad.simulate(sc.controller, sc.simulation, sc.params, two)
    _no_jax_frames(excinfo)
    with pytest.raises(JaxquadError, match=r"x0.rho has shape \(1, 2, 3\); expected \(B, 3, 3\)"):
        jaxquad.simulate_batch(sc.controller, sc.simulation, sc.params, jax.tree.map(lambda a: a[None], two))


@pytest.mark.parametrize(
    "plot, argument, says",
    [
        ("plot_sweep", {}, r"not the document of jaxquad sweep: it has no 'kind'"),
        ("plot_convergence", [1, 2], r"expected the document of jaxquad study convergence .* got list"),
        ("plot_run", {"rollout": None}, r"plot_run draws a ScenarioRun .* got dict"),
        ("plot_sample_time", None, r"got NoneType"),
    ],
)
def test_a_plot_function_given_the_wrong_object_says_what_it_draws(plot, argument, says):
    import jaxquad

    with pytest.raises(JaxquadError, match=says):
        getattr(jaxquad, plot)(argument)


# --- Messages name the thing and the fix. ---


def test_messages_name_the_thing_and_the_fix(tmp_path, capsys):
    import jaxquad

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and re.fullmatch(r"jaxquad \S+\n", capsys.readouterr().out)
    bom = tmp_path / "bom.toml"
    bom.write_bytes("\ufeff[trajectory]\nradius = 0.5\n".encode())
    assert jaxquad.load(str(bom)).resolved["trajectory"]["radius"] == 0.5
    assert jaxquad.load("thesis-4.2", "gains.k0=2.0").resolved["gains"]["k0"] == 2.0  # one string: one override
    with pytest.raises(JaxquadError, match=r"the key 'gains.' has an empty part"):
        jaxquad.load("thesis-4.2", ["gains.=2"])
    with pytest.raises(JaxquadError) as long:
        jaxquad.load("thesis-4.2", ["x" * 20000])
    assert len(str(long.value)) < 200 and "20002 characters" in str(long.value)
    (tmp_path / "no-scenario.json").write_text('{"tuned_gains": {"k_rho": 1.0}}')
    assert main(["export", str(tmp_path / "no-scenario.json"), "--toml", str(tmp_path / "g.toml")]) == 2
    assert "it has no scenario table" in capsys.readouterr().err
    assert main(["simulate", "thesis-4.2", "--set", "trajectory.rate=0"]) == 2
    assert "rate = 0 must be > 0" in capsys.readouterr().err


# --- Every constraint docs/scenarios.md states is refused. ---

STATED = re.compile(r"\(> ?0\)|\(>= ?0\)|at least \d|at least 1e|must divide|must differ|in \(0, 1\)|<= ?\d")
"""The phrases by which docs/scenarios.md states a constraint on a key's value."""
CONSTRAINTS = {  # "section.key": (an override that breaks it, what the refusal says)
    "trajectory.rate": ("trajectory.rate=0", r"rate = 0 must be > 0"),
    "trajectory.radius": ("trajectory.radius=-0.5", r"radius = -0.5 must be >= 0"),
    "trajectory.z_amplitude": ("trajectory.z_amplitude=-1.0", r"z_amplitude = -1.0 must be >= 0"),
    "controller.kinf_factor": ("controller.kinf_factor=1.0", r"kinf_factor"),
    "simulation.rtol": ("simulation.rtol=1e-16", r"rtol"),
    "simulation.atol": ("simulation.atol=1e-22", r"atol"),
    "simulation.dt": ("simulation.dt=0.003", r"dt"),  # with rk4 (base below): the adaptive solver has no step
    "formation.drones": ("formation.drones=1", r"drones"),
    "tuning.box": ("tuning.box=25.0", r"box"),
    "tuning.validation_seed": ("tuning.validation_seed=0", r"validation_seed"),
    "estimator.accel_weight": ("estimator.accel_weight=1.0", r"accel_weight = 1.0 must be in \(0, 1\)"),
}
BASES = {
    "formation.drones": ["formation.drones=3"],
    "simulation.dt": ["simulation.solver='rk4'"],
    "estimator.accel_weight": ["sampling.sensors='mambo'"],
}
"""What each constraint's scenario needs for the key to exist."""


def _stated_constraints() -> set[str]:
    text = open(os.path.join(os.path.dirname(__file__), "..", "docs", "scenarios.md"), encoding="utf-8").read()
    found, section = set(), None
    for line in text.splitlines():
        if line.startswith("## ["):
            section = line[4:].rstrip("]")
        elif line.startswith("| `") and section and STATED.search(line.split("|")[-2]) and "rounded" not in line:
            found.add(f"{section}.{line.split('`')[1]}")
    return found


def test_every_constraint_the_docs_state_is_refused():
    """The keys whose meaning in docs/scenarios.md states a constraint are exactly those of CONSTRAINTS (a new one
    needs its case), and each broken one is refused by the scenario and its [tuning] section, as every verb loads
    them."""
    from jaxquad.app.scenario import load

    assert _stated_constraints() == set(CONSTRAINTS)
    for name, (override, says) in CONSTRAINTS.items():
        base = BASES.get(name, [])
        with pytest.raises(JaxquadError, match=says):
            load("thesis-4.2", [*base, override]).tuning()


VERBS = {  # verb: its argv before the overrides; {sweep} and {tmp} are the test's own files
    "simulate": ["simulate", "thesis-4.2"],
    "tune": ["tune", "thesis-4.2", "--checkpoint", "{tmp}/t.npz"],
    "evaluate": ["evaluate", "thesis-4.2", "thesis-4.2"],
    "sweep": ["sweep", "{sweep}", "--out", "{tmp}/sweep"],
    "study convergence": ["study", "convergence", "thesis-4.2", "--out", "{tmp}/map"],
    "study sample-time": ["study", "sample-time", "thesis-4.2"],
    "compare-saturation": ["compare-saturation", "{file}", "--out", "{tmp}/saturation"],  # a file: it has no --set
}


@pytest.mark.parametrize("verb", VERBS)
def test_every_verb_refuses_every_stated_constraint_before_any_work(verb, tmp_path, capsys):
    """Each verb's command line, given each broken constraint of CONSTRAINTS, exits 2 with the refusal and writes
    nothing."""
    (tmp_path / "sweep.toml").write_text(SWEEP)
    for name, (override, says) in CONSTRAINTS.items():
        base = BASES.get(name, [])
        overrides = [*base, override]
        file = tmp_path / "broken.toml"
        last = {o.split("=")[0]: o for o in overrides}.values()  # a later --set of a key wins
        tables = "".join(
            f"[{section}]\n" + "".join(o.split(".", 1)[1] + "\n" for o in last if o.startswith(section + "."))
            for section in dict.fromkeys(o.split(".")[0] for o in last)
        )
        file.write_text("[sweep.gains]\nk_rho = [1.0, 2.0]\n" + tables)
        argv = [a.format(tmp=tmp_path / "out", sweep=tmp_path / "sweep.toml", file=file) for a in VERBS[verb]]
        if verb != "compare-saturation":
            argv += [a for o in overrides for a in ("--set", o)]
        assert main(argv) == 2, (verb, override)
        err = capsys.readouterr().err
        assert re.search(says, err), (verb, override, err)
    assert not (tmp_path / "out").exists()


def test_a_disk_without_room_for_the_estimated_outputs_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """Any output needs FREE_SPACE; a sweep also needs room for its estimated tables and progress (1,000 points x
    1,000 starts x 6 numbers x 33 bytes: 189 MiB), so a 100 MiB disk is refused for it."""
    import shutil

    import jaxquad.app.cli

    free = {"bytes": 2**20}
    monkeypatch.setattr(jaxquad.app.cli.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(0, 0, free["bytes"]))
    assert main(["simulate", "thesis-4.2", "--json", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert re.search(r"--json \S+r\.json: the disk of \S+ has 1 MiB free, less than the 16 MiB;", err), err
    free["bytes"] = 100 * 2**20
    grid = "[batch]\nsize = 1000\n[sweep.gains]\nk_rho = [" + ", ".join(f"{1 + i / 1000}" for i in range(1000)) + "]\n"
    (tmp_path / "big.toml").write_text(grid)
    assert main(["sweep", str(tmp_path / "big.toml"), "--out", str(tmp_path / "big")]) == 2
    err = capsys.readouterr().err
    assert re.search(r"has 100 MiB free, less than the 16 MiB and the 18\d MiB its tables and progress take", err), err
    assert not (tmp_path / "big").exists()


def test_a_refused_resume_names_the_key_that_differs_and_a_new_description_resumes(tmp_path, capsys):
    (tmp_path / "s.toml").write_text(SWEEP)
    out = ["--out", str(tmp_path / "out")]
    assert main(["sweep", str(tmp_path / "s.toml"), *out]) == 0
    assert "%|" not in capsys.readouterr().err  # stderr is not a terminal here: no progress bar
    (tmp_path / "s.toml").write_text('description = "the same sweep, described"\n' + SWEEP)
    assert main(["sweep", str(tmp_path / "s.toml"), *out, "--resume"]) == 0  # free text decides no number
    (tmp_path / "s.toml").write_text(SWEEP.replace("duration = 1.0", "duration = 0.5"))
    capsys.readouterr()
    assert main(["sweep", str(tmp_path / "s.toml"), *out, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "it differs in scenario.simulation.duration: 1.0 there, 0.5 here" in err and "without --resume" in err, err
