"""The documentation stands alone and cannot drift: generated documents are current, every scenario key is
described, links resolve, nothing names a file outside the repository, and the README stays short."""

import dataclasses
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


def _generate():
    """docs/generate.py as a module."""
    from importlib.util import module_from_spec, spec_from_file_location

    spec = spec_from_file_location("docs_generate", os.path.join(ROOT, "docs", "generate.py"))
    generate = module_from_spec(spec)
    spec.loader.exec_module(generate)
    return generate


def test_generated_documents_are_current():
    for path, text in _generate().documents().items():
        with open(path) as fh:
            assert fh.read() == text, f"{os.path.relpath(path, ROOT)} is out of date: run python docs/generate.py"


def _api_reference() -> str:
    with open(os.path.join(ROOT, "docs", "api.md")) as fh:
        return fh.read()


def new_function():
    """A public function the package does not have."""


def test_every_public_name_is_in_the_api_reference(monkeypatch):
    import jaxquad
    from jaxquad.sim.metrics import Metrics, Series

    api, text = _generate().api(), _api_reference()
    assert api.missing(text) == []
    documented = {name for name, _ in api.expected()}
    assert {f"jaxquad.{n}" for n in jaxquad.__all__} <= documented
    for title, cls in [
        ("jaxquad.Rollout", jaxquad.Rollout),
        ("jaxquad.ScenarioRun", jaxquad.ScenarioRun),
        ("jaxquad.TuningResult", jaxquad.TuningResult),
        ("jaxquad.sim.metrics.Series", Series),
        ("jaxquad.sim.metrics.Metrics", Metrics),
    ]:
        assert {f"{title}.{f.name}" for f in dataclasses.fields(cls)} <= documented
    # ... and a name, a field or a new export missing from the text is caught
    assert api.missing(text.replace("#### `jaxquad.sweep`\n", "")) == ["jaxquad.sweep"]
    assert api.missing(re.sub(r"^- `ts`: .*\n", "", text, count=1, flags=re.M)) == ["jaxquad.Rollout.ts"]
    monkeypatch.setattr(jaxquad, "new_function", new_function, raising=False)
    monkeypatch.setattr(jaxquad, "__all__", [*jaxquad.__all__, "new_function"])
    assert api.missing(text) == ["jaxquad.new_function"]


def test_the_result_objects_document_their_fields():
    """Every documented function and class has a docstring, and every field of a result object one (its shape and
    unit)."""
    assert _generate().api().undocumented() == []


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
