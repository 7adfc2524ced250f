"""What every benchmark script shares: best-of timing, the device description and the results file."""

from __future__ import annotations

import json
import os
import platform
import time

import jax


def time_best(fn, repeats: int) -> float:
    """The shortest wall time of `repeats` calls of fn (its result waited for) [s]."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def device_description() -> str:
    """e.g. '2 x cpu (x86_64, 2 cores)': JAX's devices and the host."""
    return (f"{len(jax.devices())} x {jax.devices()[0].device_kind} ({platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} cores)")  # fmt: skip


def write_results(doc: dict, path: str) -> None:
    """Write a benchmark's JSON document (with the device and the JAX version added) and say where."""
    doc = {**doc, "device": device_description(), "jax": jax.__version__}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(doc, fh, indent=1)
    print(f"wrote {path}")
