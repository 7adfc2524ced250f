"""Saved progress of a long study (a tuning checkpoint, a sweep's progress file): an .npz of arrays with the
fingerprint of the settings that decide its numbers, written atomically, and read back only by a run with the same
fingerprint. Nothing in it is unpickled."""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.core.files import atomic


def fingerprint(settings: dict, *arrays: np.ndarray) -> str:
    """A hash of settings (JSON, keys sorted; non-JSON values by str) and of the arrays' bytes."""
    doc = json.dumps(settings, sort_keys=True, default=str).encode()
    return hashlib.sha256(doc + b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest()


def save(path: str | os.PathLike, fingerprint: str, **arrays) -> None:
    """Write the arrays and the fingerprint to path (a temporary file renamed into place when complete)."""
    with atomic(Path(path), "wb") as fh:
        np.savez(fh, fingerprint=fingerprint, **arrays)


def load(path: str | os.PathLike, fingerprint: str, what: str, missing: str, foreign: str) -> dict[str, np.ndarray]:
    """The arrays saved at path by a run with this fingerprint.

    Raises:
        JaxquadError: no file (`missing` says what to do), a file that is not a readable .npz of plain arrays, or one
            written with other settings (`foreign` says what to do). Each message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise JaxquadError(f"--resume: no {what} at {path}; {missing}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:
        raise JaxquadError(
            f"{path} is not a readable {what} ({type(e).__name__}: {e}); delete it and start afresh without --resume"
        ) from None
    if "fingerprint" not in data:
        raise JaxquadError(
            f"{path} is not a jaxquad {what} (it has no fingerprint); delete it and start afresh without --resume"
        )
    if str(data["fingerprint"]) != fingerprint:
        raise JaxquadError(f"--resume: {path} {foreign}")
    return data
