"""What every benchmark script shares: best-of timing, a pytree cast to a dtype, a tuning problem's dimension, the
device description and the results file."""

from __future__ import annotations

import datetime
import json
import os
import platform
import tempfile
import time

import jax
import jax.numpy as jnp


def cast(tree, dtype):
    """Every floating leaf of tree (arrays or Python numbers) in dtype; the other leaves as they are."""
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(jnp.result_type(a), jnp.floating) else a, tree)


def save_figure(fig, path: str) -> None:
    """A matplotlib figure laid out and written as PNG at path (its folder made if missing)."""
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


def dimension(scenario, section: dict) -> int:
    """d of a tuning problem: the entries of theta that `tune` moves on the scenario under the [tuning] section."""
    from jaxquad.studies.tuning import make_objective

    theta = make_objective(scenario, scenario.tuning(section)).gain_map.theta0()
    return int(sum(jnp.size(x) for x in jax.tree.leaves(theta)))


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
    return (
        f"{len(jax.devices())} x {jax.devices()[0].device_kind} ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores)"
    )


def provenance() -> dict:
    """When and where a benchmark ran: UTC date, host, JAX devices and version."""
    return {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.system()} {platform.machine()}, {os.cpu_count()} cores",
        "device": device_description(),
        "device_count": len(jax.devices()),
        "jax": jax.__version__,
    }


def write_results(doc: dict, path: str, stamp: bool = True) -> None:
    """Write a benchmark's JSON document with its provenance (stamp: this run's; else the document's own),
    atomically (a failed write keeps the old file)."""
    doc = {**doc, **provenance()} if stamp else doc
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=folder, suffix=".tmp", delete=False) as fh:
        json.dump(doc, fh, indent=1)
    os.replace(fh.name, path)
    print(f"wrote {path}")
