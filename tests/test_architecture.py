"""The layers as folders: every import inside jaxquad (function-level ones included) goes to the same layer or one
below, no module imports itself through others (no cycles), and few modules sit directly in jaxquad/."""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "jaxquad"
LAYERS = ("core", "model", "control", "sim", "analysis", "identification", "studies", "app")
"""From the bottom up: a module may import its own layer and the ones before it."""
TOP = {"runtime": 0, "__init__": len(LAYERS), "__main__": len(LAYERS)}
"""The modules directly in jaxquad/ and the layer each counts as."""


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, pathlib.Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def type_only(tree: ast.AST) -> set[ast.AST]:
    """The import nodes under `if TYPE_CHECKING:`, which the type checker follows and the interpreter never runs."""
    return {
        n
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and getattr(block.test, "id", "") == "TYPE_CHECKING"
        for stmt in block.body
        for n in ast.walk(stmt)
    }


def imports(path: pathlib.Path, name: str, typing: bool = True) -> set[str]:
    """The jaxquad modules `path` imports anywhere in it (absolute or relative, `from pkg import module` as the
    module); without typing, leaving out the imports for the type checker alone."""
    known = modules()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    tree = ast.parse(path.read_text())
    skipped = set() if typing else type_only(tree)
    for node in ast.walk(tree):
        if node in skipped:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "jaxquad"}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            if base.split(".")[0] != "jaxquad":
                continue
            for alias in node.names:
                out.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base)
    return out - {name}


def layer(name: str) -> int:
    parts = name.split(".")
    if len(parts) == 1:
        return TOP["__init__"]
    if parts[1] in LAYERS:
        return LAYERS.index(parts[1])
    return TOP[parts[1]]


GRAPH = {name: imports(path, name) for name, path in modules().items()}
RUNTIME_GRAPH = {name: imports(path, name, typing=False) for name, path in modules().items()}
"""The imports the interpreter runs: a cycle through type-only imports is no cycle at import time."""


def test_few_modules_sit_directly_in_the_package():
    top = sorted(p.stem for p in PACKAGE.glob("*.py"))
    assert set(top) <= set(TOP) and len(top) <= 8, top
    folders = sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and not p.name.startswith("__"))
    assert folders == sorted(LAYERS)


def upward(graph: dict[str, set[str]], name: str) -> list[str]:
    """The modules `name` imports from a layer above its own."""
    return sorted(m for m in graph[name] if layer(m) > layer(name))


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """An import cycle of the graph (depth-first search: a back edge closes one), or None."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n) :] + [n]
            if n in graph and not state.get(n):
                found = visit(n)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if not state.get(m):
            found = visit(m)
            if found:
                return found
    return None


@pytest.mark.parametrize("name", sorted(GRAPH))
def test_imports_point_down_the_layers(name):
    assert not upward(GRAPH, name), f"{name} (layer {layer(name)}) imports {upward(GRAPH, name)} from above it"


def test_no_import_cycles():
    assert cycle(RUNTIME_GRAPH) is None, " -> ".join(cycle(RUNTIME_GRAPH))
    assert "jaxquad.studies.sweep" in GRAPH["jaxquad.studies.problem"] - RUNTIME_GRAPH["jaxquad.studies.problem"]


def test_the_checks_see_a_violation():
    """An upward import (the model importing configuration) and a cycle, added to a copy of the graph, are caught."""
    bad = {**GRAPH, "jaxquad.model.params": GRAPH["jaxquad.model.params"] | {"jaxquad.app.scenario"}}
    assert upward(bad, "jaxquad.model.params") == ["jaxquad.app.scenario"]
    assert cycle(bad) is not None  # app.scenario imports model.params
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_the_graph_sees_function_level_imports():
    """cli.py imports most of what it runs inside its functions: those imports are in the graph."""
    assert {"jaxquad.studies.tuning", "jaxquad.app.report"} <= GRAPH["jaxquad.app.cli"]


def test_a_setting_becomes_a_loop_in_one_place():
    """The continuous-vs-sampled dispatch is make_loop's alone: no other module constructs a loop class."""
    loops = {"ContinuousLoop", "AdaptiveLoop", "SampledLoop"}
    sites = []
    for name, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) in loops:
                sites.append(name)
    assert sites == ["jaxquad.sim.rollout"] * 3


def identifiers(path: pathlib.Path) -> set[str]:
    """Every name a module binds or reads: variables, attributes, functions, classes, arguments, imported names."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        for field in ("id", "attr", "name", "arg", "asname"):
            value = getattr(node, field, None)
            if isinstance(value, str):
                out.add(value)
    return out


def test_no_module_below_control_names_drones_or_formations():
    """A formation wraps single-drone pieces from control/ up: core/ and model/ know one vehicle."""
    below = [(n, p) for n, p in modules().items() if layer(n) < LAYERS.index("control")]
    named = {n: sorted(i for i in identifiers(p) if "drone" in i.lower() or "formation" in i.lower()) for n, p in below}
    assert below and not {n: ids for n, ids in named.items() if ids}


SPEAKS = {
    "jaxquad.core.interrupts": "the command line's one line when it is interrupted while it starts (before app/ can "
    "be imported) and from the signal handler while a compile holds the interrupt"
}
"""The modules below app/ that write to the terminal, and why nothing else can."""


def test_only_app_prints():
    """Output to the terminal is app/'s: below it a module returns what it found (progress bars aside), but for
    SPEAKS."""
    printing = []
    for name, path in modules().items():
        if layer(name) == LAYERS.index("app") and name.split(".")[1] == "app" or name in SPEAKS:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            func = node.func if isinstance(node, ast.Call) else None
            if isinstance(func, ast.Name) and func.id == "print":
                printing.append(f"{name}:{node.lineno}")
            elif (
                isinstance(func, ast.Attribute)
                and func.attr == "write"
                and getattr(func.value, "attr", "") in ("stdout", "stderr")
            ):
                printing.append(f"{name}:{node.lineno}")
    assert not printing, printing
