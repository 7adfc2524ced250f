"""Mutation testing of the numerical modules: small deliberate errors, one at a time, against the fast tier.

    .venv/bin/python -m tests.mutation [--per-module N] [--seed S] [--modules PATH ...] [--json OUT.json]
    .venv/bin/python -m tests.mutation --rerun OUT.json --json AGAIN.json   # the survivors, after new tests
    .venv/bin/python -m tests.mutation --hand HAND.json ...                  # also mutants written by hand

Each mutant changes one operator or constant inside a function body of a numerical module (+ and -, * and /, a
comparison's boundary or direction, a unary minus dropped, a number changed), never a docstring, a message, a
`raise` or an `assert`. A hand-made mutant (--hand: a JSON list of {"module", "old", "new"}, `old` a fragment found
once in the module) replaces `old` by `new` anywhere, module constants included. The mutated module is written into
a scratch clone of the working tree, and the tests that cover it (TESTS) run there with `-m "not slow" -x`. A mutant
is caught when they fail, survives when they pass, and times out past --timeout seconds (counted as caught: the
tests did not pass). Prints a table as it goes and writes the survivors with their source lines, so each can be
judged equivalent or not. Not part of the suite: a run over a
few dozen mutants takes the better part of an hour on 2 cores.
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures
import json
import os
import queue
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = {
    "jaxquad/core/so3.py": ["tests/test_so3.py", "tests/test_appendix_a.py"],
    "jaxquad/model/dynamics.py": ["tests/test_simulate.py", "tests/test_appendix_a.py"],
    "jaxquad/model/reference.py": ["tests/test_reference.py", "tests/test_appendix_a.py"],
    "jaxquad/model/feasibility.py": ["tests/test_reference.py"],
    "jaxquad/model/sensors.py": ["tests/test_sensors.py", "tests/test_sampled.py"],
    "jaxquad/model/estimators.py": ["tests/test_sensors.py", "tests/test_sampled.py"],
    "jaxquad/model/rotors.py": ["tests/test_sensors.py", "tests/test_sampled.py"],
    "jaxquad/control/saturation.py": ["tests/test_controller.py", "tests/test_appendix_a.py"],
    "jaxquad/control/state_feedback.py": [
        "tests/test_controller.py",
        "tests/test_appendix_a.py",
        "tests/test_lyapunov.py",
    ],
    "jaxquad/control/output_feedback.py": [
        "tests/test_output_feedback.py",
        "tests/test_appendix_a.py",
        "tests/test_lyapunov.py",
    ],
    "jaxquad/sim/integrators.py": ["tests/test_rosenbrock.py", "tests/test_simulate.py", "tests/test_sampled.py"],
    "jaxquad/sim/metrics.py": ["tests/test_simulate.py", "tests/test_thesis_scenarios.py", "tests/test_formation.py"],
    "jaxquad/sim/sampled.py": ["tests/test_sampled.py"],
    "jaxquad/sim/arguments.py": ["tests/test_faults.py", "tests/test_api.py"],
    "jaxquad/studies/tuning/objective.py": [
        "tests/test_tuners.py",
        "tests/test_tuning.py",
        "tests/test_gradient_tuners.py",
        "tests/test_formation.py",
    ],
    "jaxquad/studies/tuning/search.py": ["tests/test_tuners.py"],
    "jaxquad/studies/tuning/lm.py": ["tests/test_gradient_tuners.py"],
    "jaxquad/studies/tuning/selection.py": ["tests/test_gradient_tuners.py"],
    "jaxquad/studies/tuning/gain_map.py": ["tests/test_tuning.py", "tests/test_tuners.py"],
}
"""Each numerical module and the test files of the fast tier that cover it."""

SWAPS = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
}


def _skipped(tree: ast.AST) -> set[int]:
    """ids of the nodes no mutant touches: docstrings, messages (f-strings), raise and assert statements, and
    everything outside function bodies (constants, signatures, annotations)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise | ast.Assert | ast.JoinedStr) or (
            isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)
        ):
            skip |= {id(n) for n in ast.walk(node)}
        if isinstance(node, ast.FunctionDef):
            for part in (node.args, node.returns, *node.decorator_list):
                if part is not None:
                    skip |= {id(n) for n in ast.walk(part)}
        if isinstance(node, ast.AnnAssign):
            skip |= {id(n) for n in ast.walk(node.annotation)}
    inside = {id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) for n in ast.walk(f)}
    return skip | ({id(n) for n in ast.walk(tree)} - inside)


def candidates(source: str) -> list[tuple[int, str]]:
    """(index in ast.walk order, a description) of every mutable site of a module."""
    tree = ast.parse(source)
    skip = _skipped(tree)
    out = []
    for i, node in enumerate(ast.walk(tree)):
        if id(node) in skip:
            continue
        line = getattr(node, "lineno", 0)
        if isinstance(node, ast.BinOp) and type(node.op) in SWAPS:
            out.append((i, f"line {line}: {type(node.op).__name__} -> {SWAPS[type(node.op)].__name__}"))
        elif isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in SWAPS:
            out.append((i, f"line {line}: {type(node.ops[0]).__name__} -> {SWAPS[type(node.ops[0])].__name__}"))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            out.append((i, f"line {line}: unary minus dropped"))
        elif isinstance(node, ast.Constant) and type(node.value) in (int, float):
            out.append((i, f"line {line}: {node.value!r} -> {_changed(node.value)!r}"))
    return out


def _changed(value: int | float) -> int | float:
    return value + 1 if isinstance(value, int) else (1.0 if value == 0.0 else value * 1.5)


def mutate(source: str, index: int) -> str:
    """The module with the site `index` (candidates) mutated, as source."""
    tree = ast.parse(source)
    node = list(ast.walk(tree))[index]
    if isinstance(node, ast.BinOp):
        node.op = SWAPS[type(node.op)]()
    elif isinstance(node, ast.Compare):
        node.ops = [SWAPS[type(node.ops[0])]()]
    elif isinstance(node, ast.UnaryOp):
        node.op = ast.UAdd()
    else:
        node.value = _changed(node.value)
    return ast.unparse(tree)


def run_tests(clone: Path, tests: list[str], timeout: float, cache: str, workers: int = 0) -> tuple[str, float]:
    """('caught' | 'survived' | 'timeout', seconds) of the tests in the clone (workers > 0: that many pytest-xdist
    processes)."""
    env = os.environ | {"JAXQUAD_TEST_XLA_CACHE": cache, "PYTHONPATH": str(clone)}
    spread = ["-n", str(workers)] if workers else ["-p", "no:xdist"]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(
            [
                sys.executable,
                "-m",
                "pytest",
                "-q",
                "-x",
                "-m",
                "not slow",
                "-p",
                "no:cacheprovider",
                "-o",
                "addopts=",
                *spread,
                *tests,
            ],
            cwd=clone,
            env=env,
            capture_output=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - t0
    return ("survived" if p.returncode == 0 else "caught"), time.perf_counter() - t0


def _by_hand(h: dict, original: str) -> tuple:
    """The task of a hand-made mutant {"module", "old", "new"}: `old` must occur exactly once in the module."""
    if original.count(h["old"]) != 1:
        raise SystemExit(f"{h['module']}: {h['old']!r} occurs {original.count(h['old'])} times; it must occur once")
    line = next(x.strip() for x in original.splitlines() if h["old"] in x)
    what = f"by hand: {h['old']} -> {h['new']}"
    keys = {"old": h["old"], "new": h["new"]}
    return h["module"], original, original.replace(h["old"], h["new"]), what, line, keys


def _clone(to: Path) -> Path:
    shutil.copytree(ROOT, to, ignore=shutil.ignore_patterns(".git", ".venv", "out", "__pycache__", ".peers"))
    return to


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-module", type=int, default=5, help="mutants drawn per module (default 5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modules", nargs="+", default=list(TESTS), help="module paths (default: all of TESTS)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per mutant's tests")
    ap.add_argument("--jobs", type=int, default=2, help="mutants tested at once, each in a clone of its own")
    ap.add_argument("--json", default="out/mutation.json")
    ap.add_argument("--rerun", metavar="OUT.json", help="test again the survivors of an earlier run (after new tests)")
    ap.add_argument("--hand", metavar="HAND.json", help='also these hand-made mutants: [{"module", "old", "new"}]')
    ap.add_argument(
        "--skip-baseline",
        action="store_true",
        help="do not first run the tests unmutated (when the suite has just passed on this tree)",
    )
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    scratch = Path(tempfile.mkdtemp(prefix="jaxquad-mutation-"))
    cache = str(scratch / "xla")  # shared: the programs a mutant leaves unchanged load from it
    clones = queue.Queue()
    for j in range(args.jobs):
        clones.put(_clone(scratch / f"tree{j}"))
    tasks = []  # (module, original source, mutated source, the mutant described, its source line, row keys)

    def drawn(module: str, original: str, index: int, what: str) -> tuple:
        line = original.splitlines()[int(what.split()[1].rstrip(":")) - 1].strip()
        return module, original, mutate(original, index), what, line, {"index": index}

    if args.rerun:
        for r in json.loads(Path(args.rerun).read_text())["rows"]:
            original = (ROOT / r["module"]).read_text()
            if r["outcome"] == "survived" and "old" in r:
                tasks.append(_by_hand(r, original))
            elif r["outcome"] == "survived":  # the site by its index (two sites of a line may read alike)
                tasks += [
                    drawn(r["module"], original, i, what)
                    for i, what in candidates(original)
                    if what == r["mutant"] and r.get("index", i) == i
                ]
    for module in [] if args.rerun else args.modules:
        original = (ROOT / module).read_text()
        sites = candidates(original)
        tasks += [
            drawn(module, original, i, what) for i, what in sorted(rng.sample(sites, min(args.per_module, len(sites))))
        ]
    for h in json.loads(Path(args.hand).read_text()) if args.hand else []:
        tasks.append(_by_hand(h, (ROOT / h["module"]).read_text()))

    def attempt(task) -> dict:
        module, original, mutated, what, line, keys = task
        clone = clones.get()
        try:
            (clone / module).write_text(mutated)
            outcome, seconds = run_tests(clone, TESTS[module], args.timeout, cache)
        finally:
            (clone / module).write_text(original)
            clones.put(clone)
        row = {"module": module, "mutant": what, "source": line, "outcome": outcome, "s": round(seconds, 1), **keys}
        print(f"{outcome:8s} {seconds:6.0f} s  {module} {what}  | {line[:70]}", flush=True)
        return row

    try:
        union = sorted({t for task in tasks for t in TESTS[task[0]]})
        if not args.skip_baseline:
            print(f"baseline: {len(union)} test files unmutated, then {len(tasks)} mutants", flush=True)
            outcome, seconds = run_tests(scratch / "tree0", union, 4 * args.timeout, cache, workers=args.jobs)
            if outcome != "survived":
                raise SystemExit(f"the tests do not pass unmutated ({outcome}); fix that first")
            print(f"baseline passed in {seconds:.0f} s", flush=True)
        with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(attempt, tasks))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    caught = sum(r["outcome"] != "survived" for r in rows)
    print(f"\n{caught} of {len(rows)} mutants caught ({100 * caught / max(len(rows), 1):.0f} %)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(
        json.dumps(
            {"seed": args.seed, "per_module": args.per_module, "caught": caught, "mutants": len(rows), "rows": rows},
            indent=1,
        )
        + "\n"
    )
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
