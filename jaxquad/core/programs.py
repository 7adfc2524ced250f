"""Programs kept across processes. The first process that runs a program traces and lowers it, and saves the lowered
program (jax.export) in a folder. The next process that runs the same program loads it instead of tracing it again,
and JAX's persistent compilation cache supplies the executable: a warm start does neither tracing nor the XLA compile.

An entry's file name is a digest of its key, and its key is everything the lowered program depends on:
- jaxquad's source (a digest of every module of the package);
- the versions of JAX and of every library that traces into the program;
- the settings that change tracing: float64, rank promotion, EQX_ON_ERROR, the devices and processes;
- the function and the static part of the arguments (the pytree structure with its static fields, and every
  non-array leaf; a function by its module and name);
- the shape and dtype of every array argument.
The array values are not part of it: one entry serves every value of the same shapes.

An entry is used only if its header repeats the whole key and its payload matches the checksum beside it. Anything
else is a miss, and the program is traced again and the entry rewritten: a truncated file, a foreign entry under this
name, or a program this JAX cannot load. Arguments whose static part holds something without a stable description
(e.g. a function defined outside jaxquad, such as a user's own path) are never saved. Their source could change
without changing the key.

The output structure is stored by pickle beside the program (as an object of that structure with integer leaves).
That asks the same trust as JAX's own cache folder, which holds executable machine code: both are the user's own
folders (made with mode 0700).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from jaxquad.core.caches import warn_once
from jaxquad.core.files import atomic
from jaxquad.core.interrupts import deferred
from jaxquad.core.parallel import batch_mesh, replicated

FORMAT = b"jaxquad-program 1\n"
LIBRARIES = ("jax", "jaxlib", "equinox", "diffrax", "lineax", "optimistix", "optax", "numpy", "flatbuffers")
"""The libraries whose code traces into jaxquad's programs (and flatbuffers, which serialises them)."""


@dataclasses.dataclass
class ProgramTiming:
    """Where the time before the first result went [s], and where the program came from."""

    trace_s: float
    """Tracing and lowering (0 for a loaded program)."""
    load_s: float
    """Reading and deserialising a saved program (0 for a traced one)."""
    xla_compile_s: float
    """The XLA compile, or the executable's load from JAX's persistent cache."""
    program: str
    """'loaded' (from the folder) or 'traced' (in this process)."""
    cache: str
    """'hit', 'miss', 'off' (no folder), 'stale: why' (an entry that was not used, then rewritten) or
    'not saved: why' (arguments without a stable key)."""

    @property
    def compile_s(self) -> float:
        """Everything before the program runs: trace_s + load_s + xla_compile_s."""
        return self.trace_s + self.load_s + self.xla_compile_s

    def as_dict(self) -> dict:
        return dataclasses.asdict(self) | {"compile_s": self.compile_s}


class Compiled:
    """A compiled program of one function, bound to the arguments it was compiled for: call it to run on them, or run
    it on others of the same structure, shapes and static values."""

    def __init__(self, call: Callable, bound: tuple, timing: ProgramTiming, dtype: str = "float64"):
        self._call, self._bound, self.timing, self.dtype = call, bound, timing, dtype

    def __call__(self):
        """The program's result on the arguments it was compiled for (waited for)."""
        _, args, kwargs = self._bound
        return self.run(args, kwargs)

    def run(self, args: tuple, kwargs: dict | None = None):
        """The program's result on these arguments of its function (waited for).

        Raises:
            ValueError: arguments of another structure or static value than those compiled for.
        """
        return jax.block_until_ready(in_dtype(self.dtype, self._call, (self._bound[0], args, kwargs or {})))


def narrowed(tree):
    """tree with its 64-bit arrays narrowed to 32 bits (float64 to float32, int64 to int32, complex128 to
    complex64): what a float32 program takes. Other leaves are kept."""
    wide = {"float64": np.float32, "int64": np.int32, "uint64": np.uint32, "complex128": np.complex64}

    def narrow(a):
        if isinstance(a, jax.Array | np.ndarray) and str(a.dtype) in wide:  # a PRNG key's dtype is kept
            return a.astype(wide[str(a.dtype)])
        return a

    return jax.tree.map(narrow, tree)


def in_dtype(dtype: str, f: Callable, args: tuple, kwargs: dict | None = None):
    """f(*args, **kwargs) in a [simulation] dtype: as it is for "float64"; for "float32" with JAX's 64-bit types
    off, on its arguments narrowed (narrowed), so that whatever f traces or runs is 32-bit throughout."""
    if dtype == "float64":
        return f(*args, **(kwargs or {}))
    with jax.enable_x64(False):
        args, kwargs = narrowed((args, kwargs or {}))
        return f(*args, **kwargs)


@eqx.filter_jit
def _in_memory(fn, args, kwargs):
    return fn(*args, **kwargs)


@deferred()
def compile_program(
    fn: Callable,
    args: tuple,
    kwargs: dict | None = None,
    folder: str | os.PathLike | None = None,
    dtype: str = "float64",
) -> Compiled:
    """fn(*args, **kwargs) compiled: loaded from `folder` if an entry of the same key is there, else traced (and saved
    there if folder is given). Arrays in fn (a pytree, e.g. an equinox module's method), args and kwargs are the
    program's inputs; every other leaf is static, and functions among them must be jaxquad's own to be saved.

    dtype "float32" ([simulation] dtype) traces and runs the program with JAX's 64-bit types off, on its inputs
    narrowed (in_dtype), so that every constant and intermediate is 32-bit too; its results are float32.

    Without a folder (or with arguments that cannot be saved) the program is kept in this process only, by jit's
    own cache, so that a second call with the same structure and static values compiles nothing. An interrupt
    during the compile is raised when it ends (jaxquad.core.interrupts.deferred).
    """
    c = in_dtype(dtype, _compile_program, (fn, args, kwargs or {}, folder))
    return Compiled(c._call, c._bound, c.timing, dtype)


def _compile_program(fn: Callable, args: tuple, kwargs: dict, folder: str | os.PathLike | None) -> Compiled:
    """compile_program under the 64-bit setting in force."""
    if folder is None:
        return _compile_here(fn, args, kwargs, "off")
    if jax.process_count() > 1:
        return _compile_here(fn, args, kwargs, "not saved: a program of several processes")
    dynamic, static = eqx.partition((fn, args, kwargs), eqx.is_array)
    leaves, in_tree = jax.tree.flatten(dynamic)
    key, unstable = _key(static, leaves)
    if unstable:
        return _compile_here(fn, args, kwargs, f"not saved: {unstable}")

    path = Path(folder) / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.program"
    cache = "miss"
    if path.exists():
        t0 = time.perf_counter()
        try:
            exported, out_tree = _read(path, key)
        except _Stale as why:
            cache = f"stale: {why}"
        else:
            t1 = time.perf_counter()
            executable = jax.jit(exported.call).lower(*_spread(leaves, exported.nr_devices)).compile()
            timing = ProgramTiming(0.0, t1 - t0, time.perf_counter() - t1, "loaded", "hit")
            return Compiled(_flat_call(executable, in_tree, static, out_tree), (fn, args, kwargs), timing)

    out_trees = []

    def flat(*flat_leaves):
        f, a, kw = eqx.combine(jax.tree.unflatten(in_tree, flat_leaves), static)
        out_leaves, out_tree = jax.tree.flatten(f(*a, **kw))
        out_trees.append(out_tree)
        return out_leaves

    t0 = time.perf_counter()
    try:
        exported = jax.export.export(jax.jit(flat))(*(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves))
    except Exception as e:  # a program jax.export cannot serialise is compiled here, never a crash
        return _compile_here(fn, args, kwargs, f"not saved: jax.export refused it ({type(e).__name__}: {str(e)[:120]})")
    t1 = time.perf_counter()
    try:
        _write(path, key, exported, out_trees[0])
    except OSError as e:  # the folder is a cache: a run goes on without it
        warn_once("JAXQUAD_PROGRAM_DIR", f"the program folder {folder} cannot be written ({e.strerror or e})")
    t2 = time.perf_counter()
    executable = jax.jit(exported.call).lower(*_spread(leaves, exported.nr_devices)).compile()
    timing = ProgramTiming(t1 - t0, 0.0, time.perf_counter() - t2, "traced", cache)
    return Compiled(_flat_call(executable, in_tree, static, out_trees[0]), (fn, args, kwargs), timing)


def _spread(leaves: list, n: int) -> list:
    """jax.export refuses to call a program exported for n > 1 devices (one with sharding constraints over the batch
    mesh) on arguments that all sit on one device: such arguments are replicated over the first n devices, the batch
    mesh's, as the tuning loop places its parameters."""
    if n <= 1 or any(isinstance(x, jax.Array) and len(x.sharding.device_set) == n for x in leaves):
        return leaves
    return list(replicated(tuple(leaves), batch_mesh(jax.devices()[:n])))


def _compile_here(fn, args, kwargs, cache: str) -> Compiled:
    """fn compiled in this process only (jit's in-memory cache)."""
    t0 = time.perf_counter()
    lowered = _in_memory.lower(fn, args, kwargs)  # type: ignore[attr-defined]  # equinox's _JitWrapper has .lower
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return Compiled(
        compiled, (fn, args, kwargs), ProgramTiming(t1 - t0, 0.0, time.perf_counter() - t1, "traced", cache)
    )


def _flat_call(executable, in_tree, static, out_tree) -> Callable:
    """(fn, args, kwargs) -> the result of the executable of a saved program, whose inputs are the flat arrays."""
    static_leaves, static_tree = jax.tree.flatten(static)

    def call(fn, args, kwargs):
        dynamic, other = eqx.partition((fn, args, kwargs), eqx.is_array)
        leaves, tree = jax.tree.flatten(dynamic)
        other_leaves, other_tree = jax.tree.flatten(other)
        if tree != in_tree or other_tree != static_tree or other_leaves != static_leaves:
            raise ValueError(
                "this program was compiled for arguments of another structure or static value; "
                "compile it for these (compile_program)"
            )
        leaves = jax.device_put(tuple(leaves), tuple(executable.input_shardings[0]))
        return jax.tree.unflatten(out_tree, executable(*leaves))

    return call


class _Stale(Exception):
    """An entry that must not be used (the message says why)."""


def _key(static, leaves) -> tuple[str, str | None]:
    """(the key text, None) or ('', why it is not stable across processes)."""
    static_leaves, static_tree = jax.tree.flatten(static)
    try:
        parts = {
            "source": _source_digest(),
            "versions": _versions(),
            "settings": _settings(),
            "static": _describe_tree(static_tree),
            "static_leaves": [_describe(leaf) for leaf in static_leaves],
            "arrays": [f"{x.dtype}{list(x.shape)}" for x in leaves],
        }
    except _Unstable as e:
        return "", f"{e} has no stable description"
    return json.dumps(parts, sort_keys=True), None


class _Unstable(Exception):
    """A static value whose description could differ between processes, or stay while its meaning changes."""


def _describe_tree(treedef) -> str:
    """The structure as text: each node's type and its auxiliary data (equinox's static fields among them)."""
    data = treedef.node_data()
    if data is None:
        return "*"
    node_type, aux = data
    children = ",".join(_describe_tree(child) for child in treedef.children())
    return f"{_describe(node_type)}[{_describe(aux)}]({children})"


def _describe(value) -> str:
    """value as text that is the same in every process, or _Unstable."""
    if value is None or isinstance(value, bool | int | float | complex | str | bytes):
        return repr(value)
    if isinstance(value, tuple | list):
        return "(" + ",".join(_describe(v) for v in value) + ")"
    if isinstance(value, dict):
        return "{" + ",".join(f"{_describe(k)}:{_describe(v)}" for k, v in sorted(value.items(), key=repr)) + "}"
    if isinstance(value, type) or callable(value) and hasattr(value, "__qualname__"):
        name, module = value.__qualname__, getattr(value, "__module__", None) or ""
        if isinstance(value, type) and not module.startswith("jaxquad"):  # a library's node type: its version counts
            return f"{module}.{name}"
        if module.startswith("jaxquad.") and "<" not in name:
            return f"{module}.{name}"
        raise _Unstable(f"{module}.{name}")
    text = repr(value)
    if " at 0x" in text:
        raise _Unstable(text[:80])
    return text


@functools.cache
def _source_digest() -> str:
    package = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for file in sorted(package.rglob("*.py")):
        digest.update(str(file.relative_to(package)).encode() + b"\0" + file.read_bytes() + b"\0")
    return digest.hexdigest()


@functools.cache
def _versions() -> dict:
    def version(name):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    return {name: version(name) for name in LIBRARIES}


def _settings() -> dict:
    from equinox._config import EQX_ON_ERROR

    devices = jax.devices()
    return {
        "x64": bool(jax.config.jax_enable_x64),  # type: ignore[attr-defined]  # jax Config: dynamic flag attributes
        "rank_promotion": jax.config.jax_numpy_rank_promotion,  # type: ignore[attr-defined]
        "matmul_precision": str(jax.config.jax_default_matmul_precision),  # type: ignore[attr-defined]
        "eqx_on_error": EQX_ON_ERROR,
        "devices": [f"{d.platform}:{d.device_kind}" for d in devices],
        "processes": jax.process_count(),
    }


def _read(path: Path, key: str):
    """(the Exported, the output structure) of the entry at path, if its header repeats key and its payload is whole.

    Raises:
        _Stale: anything else, with the reason.
    """
    try:
        data = path.read_bytes()
    except OSError as e:
        raise _Stale(f"cannot read {path}: {e}") from None
    if not data.startswith(FORMAT):
        raise _Stale(f"{path} is not a jaxquad program of this format")
    try:
        header_end = data.index(b"\n", len(FORMAT))
        header = json.loads(data[len(FORMAT) : header_end])
        payload = data[header_end + 1 :]
    except (ValueError, UnicodeDecodeError):
        raise _Stale(f"{path} has a damaged header") from None
    if header.get("key") != key:
        raise _Stale(f"{path} holds another program (its key differs)")
    if header.get("sha256") != hashlib.sha256(payload).hexdigest() or header.get("tree_bytes", -1) > len(payload):
        raise _Stale(f"{path} is incomplete or damaged (checksum)")
    n = header["tree_bytes"]
    try:
        skeleton = pickle.loads(payload[:n])
        exported = jax.export.deserialize(bytearray(payload[n:]))
    except Exception as e:  # a program this JAX cannot load is a miss, never a crash (e.g. jax issue 38445)
        raise _Stale(f"{path} cannot be loaded: {type(e).__name__}: {str(e)[:200]}") from None
    out_tree = jax.tree.structure(skeleton)
    if jax.tree.leaves(skeleton) != list(range(len(exported.out_avals))):
        raise _Stale(f"{path} has an output structure that does not match its program")
    return exported, out_tree


def _write(path: Path, key: str, exported, out_tree) -> None:
    # the output structure as an object of it with leaves 0, 1, ... (a PyTreeDef itself does not survive pickle with
    # equinox's modules inside)
    tree = pickle.dumps(jax.tree.unflatten(out_tree, list(range(out_tree.num_leaves))))
    payload = tree + bytes(exported.serialize())
    header = json.dumps({"key": key, "sha256": hashlib.sha256(payload).hexdigest(), "tree_bytes": len(tree)})
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    with atomic(path, "wb") as fh:
        fh.write(FORMAT + header.encode() + b"\n" + payload)
