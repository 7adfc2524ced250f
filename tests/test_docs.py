"""The documentation stands alone and cannot drift: generated documents are current, every scenario key is
described, links resolve, nothing names a file outside the repository, and the README stays short."""

import os
import re
import subprocess

import pytest

from jaxquad.app import keys, schema

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tracked() -> list[str]:
    """The repository's files: committed, and new ones git does not ignore."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    return [f for f in out if os.path.isfile(os.path.join(ROOT, f))]


def test_generated_documents_are_current():
    from importlib.util import module_from_spec, spec_from_file_location

    spec = spec_from_file_location("docs_generate", os.path.join(ROOT, "docs", "generate.py"))
    generate = module_from_spec(spec)
    spec.loader.exec_module(generate)
    for path, text in generate.documents().items():
        with open(path) as fh:
            assert fh.read() == text, f"{os.path.relpath(path, ROOT)} is out of date: run python docs/generate.py"


def test_every_scenario_key_is_described(monkeypatch):
    assert keys.undocumented() == []
    # ... and a new key without a description is caught
    monkeypatch.setitem(schema.SAMPLING_KEYS, "new_key", 1.0)
    assert keys.undocumented() == ["[sampling] new_key"]
    with pytest.raises(ValueError, match=r"\[sampling\] new_key"):
        keys.markdown()


OUTSIDE = [
    re.escape(".." + "/shared"),
    "shared/" + "(spec|reference|seed)",
    r"equations\." + "md",
    r"appendix_a\." + "md",
    r"mambo_parameters\." + "md",
    r"thesis_scenarios\." + "json",
]
"""Names of the sources beside the repository (written in pieces, so that this file does not match itself)."""


def test_nothing_names_a_file_outside_the_repository():
    pattern = re.compile("|".join(OUTSIDE))
    hits = []
    for f in _tracked():
        if f.endswith((".png", ".npz")):
            continue
        try:
            text = open(os.path.join(ROOT, f), encoding="utf-8").read()
        except UnicodeDecodeError:
            continue
        hits += [f"{f}:{n}: {line.strip()}" for n, line in enumerate(text.splitlines(), 1) if pattern.search(line)]
    assert hits == []


def test_links_in_the_docs_resolve():
    broken = []
    for f in [
        "README.md",
        *(os.path.join("docs", d) for d in os.listdir(os.path.join(ROOT, "docs")) if d.endswith(".md")),
    ]:
        text = open(os.path.join(ROOT, f)).read()
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if "://" in target:
                continue
            if not os.path.exists(os.path.normpath(os.path.join(ROOT, os.path.dirname(f), target))):
                broken.append(f"{f}: {target}")
    assert broken == []


def test_the_readme_is_short_and_ci_runs_its_test_command():
    readme = open(os.path.join(ROOT, "README.md")).read()
    assert len(readme.encode()) <= 10_240, f"README.md is {len(readme.encode())} bytes; move the details to docs/"
    commands = re.findall(r"```sh\n(.*?)\n```", readme, re.S)
    assert any(c.strip() == ".venv/bin/python -m pytest" for c in commands), commands
    assert ".venv/bin/python -m pytest" in open(os.path.join(ROOT, ".ci", "run")).read()
