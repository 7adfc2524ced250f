"""Faults that must lose nothing and say what went wrong: failed writes keep earlier files, outputs that cannot be
written are refused before any work, unreadable scenario files are named."""

import json
import os
import re

import numpy as np
import pytest

from jaxquad.app.cli import main
from jaxquad.app.plotting import save_figure
from jaxquad.core.files import atomic, write_json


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


@pytest.mark.parametrize("argv, message", [
    (["simulate", "thesis-6.1", "--json", "{dir}"], r"--json {dir} is a folder; give a file name"),
    (["simulate", "thesis-6.1", "--plot", "{file}/run.png"], r"--plot {file}/run.png: {file} is a file"),
    (["tune", "tune-sf", "--plot", "{file}"], r"--plot {file}: {file} is a file, so {file} cannot be a folder"),
    (["sweep", "{toml}", "--out", "{file}"], r"--out {file}: {file} is a file"),
    (["reproduce", "--out", "{file}/sub"], r"--out {file}/sub: {file} is a file"),
])  # fmt: skip
def test_outputs_that_cannot_be_written_are_refused_before_any_work(tmp_path, capsys, argv, message):
    folder, file = tmp_path / "a-folder", tmp_path / "a-file"
    folder.mkdir()
    file.write_text("not a folder")
    toml = tmp_path / "s.toml"
    toml.write_text("[sweep.gains]\nk_rho = [1.0, 2.0]\n")
    fill = {"dir": str(folder), "file": str(file), "toml": str(toml)}
    assert main([a.format(**fill) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxquad: error: ") and "Traceback" not in err
    assert __import__("re").search(message.format(**fill), err), err
    assert file.read_text() == "not a folder" and os.listdir(folder) == []


def test_a_binary_scenario_file_is_named(tmp_path, capsys):
    path = tmp_path / "scenario.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff")
    assert main(["simulate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path} is not a text file" in err and "UTF-8" in err


def test_an_unwritable_output_is_an_error_not_a_traceback(tmp_path, capsys, monkeypatch):
    """An OSError that only shows when writing (here: the JSON writer refused by the system) is one line, exit 3."""
    import jaxquad.core.files

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / "run.json"))

    monkeypatch.setattr(jaxquad.core.files.tempfile, "mkstemp", refuse)
    assert main(["study", "sample-time", "thesis-6.2", "--integrators", "euler", "--sensors", "ideal",
                 "--json", str(tmp_path / "run.json")]) == 3  # fmt: skip
    err = capsys.readouterr().err
    assert f"cannot use {tmp_path / 'run.json'}: Permission denied" in err and "Traceback" not in err


def _save_foreign(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_bytes(b"PK\x03\x04 truncated"), r"is not a readable checkpoint \(BadZipFile"),
    (lambda p: p.write_bytes(b""), r"is not a readable checkpoint"),
    (lambda p: _save_foreign(p, theta=np.zeros(3)), r"is not a jaxquad checkpoint \(it has no fingerprint\)"),
    (lambda p: _save_foreign(p, fingerprint="0" * 64), r"was written by a different scenario or \[tuning\] section"),
    (lambda p: _save_foreign(p, fingerprint=np.array([{"a": 1}], dtype=object)), r"is not a readable checkpoint"),
])  # fmt: skip
def test_a_corrupt_or_foreign_checkpoint_is_named_and_never_unpickled(tmp_path, capsys, make, message):
    """tune --resume on a truncated, empty, foreign or pickled file: one line naming it, exit status 2, file kept."""
    path = tmp_path / "t.checkpoint.npz"
    make(path)
    before = path.read_bytes()
    code = main(["tune", "tune-sf", "--steps", "1", "--checkpoint", str(path), "--resume"])
    err = capsys.readouterr().err
    assert code == 2 and str(path) in err and "Traceback" not in err
    assert re.search(message, err), err
    assert path.read_bytes() == before


def test_a_corrupt_sweep_progress_file_is_named(tmp_path, capsys):
    from jaxquad.app.scenario import load
    from jaxquad.studies.sweep import run_sweep

    out = tmp_path / "sweep"
    out.mkdir()
    (out / "progress.npz").write_bytes(b"not a zip file")
    sc = load({"sweep": {"gains": {"k_rho": [1.0, 1.8]}}, "simulation": {"duration": 1.0, "solver": "rk4",
                                                                         "dt": 0.05, "output_dt": 0.05}})  # fmt: skip
    with pytest.raises(ValueError, match=r"progress.npz is not a readable progress file"):
        run_sweep(sc, sc.sweep(), str(out), resume=True, progress=False)
    assert (out / "progress.npz").read_bytes() == b"not a zip file"


def test_a_closed_stdout_stops_quietly():
    """`jaxquad presets | head -1`: the reader goes away; jaxquad stops without an error message or a traceback."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "jaxquad", "presets"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # before jaxquad has written a line
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) in (0, 141) and err == "", err
