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

from jaxquad.core.errors import JaxquadError, cut
from jaxquad.core.files import atomic
from jaxquad.model.estimators import MAMBO_VALUES as MAMBO_ESTIMATOR
from jaxquad.model.vehicle import MAMBO

_SETTINGS: dict[str, str] = {}
"""fingerprint -> the settings it hashes (as JSON), for the files saved under it and the refusals of others."""
_MAMBO = MAMBO.table()
"""The default [vehicle], as a resolved scenario holds it."""


def fingerprint(settings: dict, *arrays: np.ndarray) -> str:
    """A hash of settings (JSON, keys sorted; non-JSON values by str; the scenario's free-text description left out,
    and its [vehicle] and [estimator] where they are the Mambo's, so that a checkpoint written before those sections
    existed still resumes) and of the arrays' bytes."""
    scenario = settings.get("scenario")
    if isinstance(scenario, dict):
        defaults = {"vehicle": _MAMBO, "estimator": MAMBO_ESTIMATOR}
        kept = {k: v for k, v in scenario.items() if k != "description" and not (k in defaults and v == defaults[k])}
        settings = settings | {"scenario": kept}
    doc = json.dumps(settings, sort_keys=True, default=str)
    digest = hashlib.sha256(doc.encode() + b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest()
    _SETTINGS[digest] = doc
    return digest


def _settings_of(fingerprint: str) -> str | None:
    """The settings behind a fingerprint made in this process (or a prefix of one)."""
    return next((doc for digest, doc in _SETTINGS.items() if digest.startswith(fingerprint)), None)


def save(path: str | os.PathLike, fingerprint: str, **arrays) -> None:
    """Write the arrays, the fingerprint and the settings it hashes to path (a temporary file renamed into place
    when complete)."""
    settings = _settings_of(fingerprint)
    payload: dict[str, object] = {"fingerprint": fingerprint, **arrays}
    if settings is not None:
        payload["settings"] = settings
    with atomic(Path(path), "wb") as fh:
        np.savez(fh, **payload)  # type: ignore[arg-type]  # savez's keywords are the arrays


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
        raise JaxquadError(f"--resume: {path} {foreign}{_difference(data.get('settings'), _settings_of(fingerprint))}")
    data.pop("settings", None)
    return data


def _flat(value, prefix: str = "") -> dict[str, object]:
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in _flat(item, f"{prefix}{key}.").items()}
    return {prefix.rstrip("."): value}


def _difference(saved, here: str | None) -> str:
    """Where the saved settings and this run's differ (the first few keys), as a clause of a refusal."""
    if saved is None or here is None:
        return ""
    a, b = _flat(json.loads(str(saved))), _flat(json.loads(here))
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k, "(unset)") != b.get(k, "(unset)"))
    if not keys:
        return ""
    shown = "; ".join(
        f"{k}: {cut(a.get(k, '(unset)'), 40)} there, {cut(b.get(k, '(unset)'), 40)} here" for k in keys[:3]
    )
    more = f" and {len(keys) - 3} more" if len(keys) > 3 else ""
    return (
        f" (it differs in {shown}{more}): run with the settings it was written with, or start afresh without --resume"
    )
