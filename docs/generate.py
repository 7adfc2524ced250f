"""Regenerate the generated documents: docs/scenarios.md from the scenario schema in code (jaxquad.app.keys),
docs/api.md from the docstrings of the public API (docs/api.py), and docs/benchmarks.md and the README's headline
figures from benchmarks/results.json (benchmarks/report.py).

    python docs/generate.py [--check]

--check writes nothing and exits 1 if any document is out of date (the tests run it).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import sys

DOCS = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(DOCS)


def _load(name: str, path: str):
    """The module at path, registered as name (dataclasses look their module up in sys.modules)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _benchmark_report():
    return _load("benchmark_report", os.path.join(ROOT, "benchmarks", "report.py"))


def api():
    """docs/api.py, the API reference's generator."""
    return _load("docs_api", os.path.join(DOCS, "api.py"))


HEADLINE = re.compile(r"(<!-- headline:start[^\n]*-->\n).*?(<!-- headline:end -->)", re.S)
"""The README's block of headline figures."""


def documents() -> dict[str, str]:
    """{path: the text it should hold}."""
    from jaxquad.app.keys import markdown

    report = _benchmark_report()
    if not os.path.exists(report.RESULTS):
        raise SystemExit(f"{report.RESULTS} is missing: run python benchmarks/run_all.py --peers first")
    with open(report.RESULTS) as fh:
        results = json.load(fh)
    readme_path = os.path.join(ROOT, "README.md")
    with open(readme_path) as fh:
        readme = fh.read()
    headline = report.headline(results)
    readme = HEADLINE.sub(lambda m: m.group(1) + (headline + "\n" if headline else "") + m.group(2), readme)
    return {
        os.path.join(DOCS, "scenarios.md"): markdown(),
        os.path.join(DOCS, "api.md"): api().markdown(),
        os.path.join(DOCS, "benchmarks.md"): report.markdown(results),
        readme_path: readme,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a generated document is out of date")
    args = ap.parse_args(argv)
    stale = []
    for path, text in documents().items():
        current = open(path).read() if os.path.exists(path) else None
        if current == text:
            continue
        if args.check:
            stale.append(os.path.relpath(path, ROOT))
        else:
            with open(path, "w") as fh:
                fh.write(text)
            print(f"wrote {os.path.relpath(path, ROOT)}")
    if stale:
        print(f"out of date: {', '.join(stale)}; run python docs/generate.py", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
