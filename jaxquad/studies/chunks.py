"""Studies flown in chunks of a fixed size (a sweep, the convergence study): one compiled program for every chunk,
bounded memory, the per-rollout results saved to a progress file after each chunk, and `--resume` from it."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.core.interrupts import Interrupted, deferred, stop_if_interrupted
from jaxquad.core.parallel import gather
from jaxquad.core.programs import compile_program
from jaxquad.studies import checkpoints


def fly_in_chunks(
    fn: Callable,
    arguments: Callable[[int], tuple[np.ndarray, tuple]],
    total: int,
    chunk: int,
    results: dict[str, np.ndarray],
    out: str | None,
    fingerprint: str,
    resume: bool,
    what: str,
    name: str,
    progress: bool,
    overwrite: bool = False,
    dtype: str = "float64",
) -> dict:
    """Fill results[k][i] for every rollout i < total, chunk by chunk, and return the timing.

    arguments(c) gives chunk c's rollout indices (chunk of them; the last chunk wraps round, so that every chunk
    has the same shapes and the same program) and fn's arguments; fn returns {k: (chunk,) array} for every key of
    results. After each chunk the results so far go to OUT/progress.npz (out = None: nowhere), from process 0 alone;
    `resume` starts from that file, which must carry this fingerprint. `what` is the kind of study (in messages),
    `name` its scenario (in the progress bar). Progress is never thrown away unasked: a progress file already in
    out is refused unless `resume` continues from it or `overwrite` deletes it first. dtype: the floating type fn
    computes in ([simulation] dtype; compile_program).

    Raises:
        JaxquadError: resume without out, a progress file that is missing, unreadable, incomplete or another run's,
            or one there without resume or overwrite.
        Interrupted: Ctrl-C or SIGTERM, saying how many chunks the progress file holds.
    """
    from tqdm.auto import tqdm

    if resume and out is None:
        raise JaxquadError("resume continues from OUT/progress.npz: give the folder of the interrupted run as out")
    n_chunks = -(-total // chunk)
    path = None if out is None else Path(out) / "progress.npz"
    done = 0
    if path is not None and path.exists() and not resume:
        if not overwrite:
            raise JaxquadError(
                f"{path} holds the progress of an earlier {what}: continue it with --resume, start afresh with "
                f"--overwrite (which deletes it), or give another folder"
            )
        path.unlink()
    if resume:
        assert path is not None  # out is given when resuming (checked above)
        saved = checkpoints.load(
            path,
            fingerprint,
            "progress file",
            f"run without --resume to start the {what}",
            f"belongs to another {what} (its scenario or settings differ)",
        )
        try:
            done = int(saved["chunks_done"])
            for k in results:
                results[k][...] = saved[k]
        except (KeyError, ValueError) as e:
            raise JaxquadError(
                f"the progress file {path} is incomplete ({type(e).__name__}: {e}); delete it and start "
                "afresh without --resume"
            ) from None
    saved_chunks = done if resume else None
    try:
        program = compile_program(fn, arguments(done)[1], dtype=dtype) if done < n_chunks else None
        writer = jax.process_index() == 0  # one process writes the progress file (a shared folder across hosts)
        t0 = time.perf_counter()
        bar = tqdm(
            total=n_chunks, initial=done, desc=f"{what} {name}", unit="chunk", disable=None if progress else True
        )
        for c in range(done, n_chunks):
            stop_if_interrupted()
            flat, args = arguments(c)
            assert program is not None  # compiled whenever a chunk is left (done < n_chunks)
            m = gather(program.run(args))
            n = min(chunk, total - c * chunk)
            for k in results:
                results[k][flat[:n]] = np.asarray(m[k])[:n]
            if writer and path is not None:
                with deferred("progress write"):
                    checkpoints.save(path, fingerprint, chunks_done=c + 1, **results)
                    saved_chunks = c + 1
            bar.update(1)
        bar.close()
    except KeyboardInterrupt:
        if path is None:
            raise Interrupted(f"nothing was saved (the {what} was given no folder)") from None
        if saved_chunks is None:
            raise Interrupted(
                f"nothing was saved yet (it stopped before its first chunk); {path} was not written"
            ) from None
        raise Interrupted(
            f"{saved_chunks} of {n_chunks} chunks saved in {path}; run the same command with --resume to continue"
        ) from None
    return {
        "compile_s": 0.0 if program is None else program.timing.compile_s,
        "run_s": time.perf_counter() - t0,
        "chunks_this_session": n_chunks - done,
    }
