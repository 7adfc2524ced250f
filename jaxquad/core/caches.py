"""The two optional caches of the command line, which never stop a run: JAX's persistent compilation cache (XLA's
executables, in JAXQUAD_CACHE_DIR) and jaxquad's own folder of lowered programs (JAXQUAD_PROGRAM_DIR,
jaxquad.core.programs).

Any failure to make, read or write either (a folder that is a file, an unwritable HOME, a full disk, a damaged entry)
gives one JaxquadWarning per cache, naming the variable and the fix, and the run goes on without that cache. A
damaged entry of JAX's cache is deleted, so that this run's compile writes it again (JAX itself warns on every read
of it and never rewrites it).
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

from jaxquad.core.errors import JaxquadWarning

_warned: set[str] = set()

FIXES = {
    "JAXQUAD_CACHE_DIR": "set JAXQUAD_CACHE_DIR to a writable folder, or JAXQUAD_CACHE_DIR=off to run without it",
    "JAXQUAD_PROGRAM_DIR": "set JAXQUAD_PROGRAM_DIR to a writable folder, or JAXQUAD_PROGRAM_DIR=off to run without it",
}


def warn_once(variable: str, what: str) -> None:
    """A JaxquadWarning the first time a cache fails in this process: what failed, and the fix (the command line
    prints it as one line)."""
    if variable not in _warned:
        _warned.add(variable)
        warnings.warn(f"{what}; this run goes on without that cache ({FIXES[variable]})", JaxquadWarning, stacklevel=3)


def _default(name: str) -> str:
    return str(Path.home() / ".cache" / "jaxquad" / name)


def usable_folder(folder: str, variable: str, what: str) -> bool:
    """Whether folder exists, or can be made, as a folder this process can write to (warn_once if not)."""
    try:
        Path(folder).mkdir(parents=True, exist_ok=True, mode=0o700)
        with tempfile.TemporaryFile(dir=folder):  # a real probe: permissions alone do not tell
            pass
    except OSError as e:
        warn_once(variable, f"the {what} {folder} cannot be used ({e.strerror or type(e).__name__})")
        return False
    return True


def enable_xla_cache() -> str | None:
    """Turn on JAX's persistent compilation cache in JAXQUAD_CACHE_DIR (default ~/.cache/jaxquad/xla; "off": none)
    where that folder can be used, with damaged entries repaired. Returns the folder, or None."""
    import jax

    folder = os.environ.get("JAXQUAD_CACHE_DIR", _default("xla"))
    if folder == "off" or not usable_folder(folder, "JAXQUAD_CACHE_DIR", "XLA cache folder"):
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    _guard_xla_cache(folder)
    return folder


def program_folder() -> str | None:
    """Where lowered programs are kept across invocations: JAXQUAD_PROGRAM_DIR, by default ~/.cache/jaxquad/programs;
    None (trace every time) with JAXQUAD_PROGRAM_DIR=off or JAXQUAD_CACHE_DIR=off, or where it cannot be used."""
    folder = os.environ.get("JAXQUAD_PROGRAM_DIR", _default("programs"))
    if "off" in (folder, os.environ.get("JAXQUAD_CACHE_DIR")):
        return None
    return folder if usable_folder(folder, "JAXQUAD_PROGRAM_DIR", "program folder") else None


def _guard_xla_cache(folder: str) -> None:
    """Wrap the read and the write of JAX's cache (jax._src.compilation_cache, of the JAX version pyproject.toml
    pins): a read that fails deletes the entry and is a miss; a write that fails is skipped. Either warns once."""
    from jax._src import compilation_cache as cc

    if getattr(cc.get_executable_and_time, "_jaxquad", False):
        return
    read, write = cc.get_executable_and_time, cc.put_executable_and_time

    def get_executable_and_time(cache_key, *args, **kwargs):
        try:
            return read(cache_key, *args, **kwargs)
        except Exception as e:
            for suffix in ("-cache", "-atime"):
                Path(folder, f"{cache_key}{suffix}").unlink(missing_ok=True)
            warn_once(
                "JAXQUAD_CACHE_DIR",
                f"a damaged entry of the XLA cache in {folder} was deleted ({type(e).__name__}) and is compiled again",
            )
            return None, None

    def put_executable_and_time(*args, **kwargs):
        try:
            write(*args, **kwargs)
        except Exception as e:
            warn_once("JAXQUAD_CACHE_DIR", f"the XLA cache in {folder} cannot be written ({type(e).__name__}: {e})")

    get_executable_and_time._jaxquad = True  # type: ignore[attr-defined]
    cc.get_executable_and_time = get_executable_and_time
    cc.put_executable_and_time = put_executable_and_time
