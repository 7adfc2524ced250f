"""Every file jaxquad writes, written atomically: into a temporary file in the target's folder, renamed into place
only when complete. A run that fails while writing leaves no fragment and never damages an earlier file."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


@contextlib.contextmanager
def atomic(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """A file handle whose content replaces path when the block ends without an exception (its folder is created);
    on an exception the temporary file is removed and path is left as it was. An OSError of the write (a full disk)
    names path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix + ".tmp")
    except OSError as e:  # named as the file asked for, not the temporary one
        raise type(e)(e.errno, e.strerror, str(path)) from None
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes it private; the file gets the mode open() would give it
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
        os.replace(tmp, path)
    except OSError as e:  # a full disk names the file asked for
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if e.filename not in (None, tmp):
            raise
        raise type(e)(e.errno, e.strerror, str(path)) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def finite(value):
    """value with every non-finite float replaced by None (JSON has no NaN or infinity: a diverged number is data)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def write_json(doc: dict, path: str | os.PathLike) -> None:
    """doc as indented JSON at path, atomically, non-finite numbers as null."""
    with atomic(path) as fh:
        json.dump(finite(doc), fh, indent=1, allow_nan=False)
        fh.write("\n")


def write_text(text: str, path: str | os.PathLike) -> None:
    """text at path, atomically."""
    with atomic(path) as fh:
        fh.write(text)
