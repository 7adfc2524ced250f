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
        r"not-tune.json is not the JSON of `jaxquad tune` \(it has no tuned_gains\)",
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
        r"\('adam', 'cmaes', 'bo', 'random', 'lm', 'lbfgs', 'hybrid'\)",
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
        r"adam needs 'surrogate', or choose method cmaes, bo or random",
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
