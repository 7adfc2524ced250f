"""Gain sweeps: a grid or random set of gain points, each flown from a batch of initial conditions, in chunks of a
fixed size (one compiled program, bounded memory), resumable, aggregated per point.

A sweep file is a scenario TOML with a [sweep] section:

    [sweep]
    kind = "grid"              # or "random"
    chunk = 4096               # rollouts per compiled call
    [sweep.gains]
    k_rho = [0.5, 1.0, 1.8]    # grid: the values of each name (the grid is their product)
    k_nu = {low = 0.2, high = 3.0, log = true}   # random: a range (with points = N and seed = S in [sweep])

Names are those of jaxquad.tuning.gain_map.TUNABLE. A diagonal (K_omega, K_R, C_omega) sweeps a factor on the
scenario's diagonal; every other name sets the gain itself. The initial conditions are the scenario's [batch].
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .parallel import batch_mesh, gather, sharded_vmap
from .sampled import sampled_rollout
from .simulate import LoopParams, rollout
from .tuning.gain_map import _ELEMENT, TUNABLE, expand, gain_value

SWEEP_DEFAULTS = {"kind": "grid", "chunk": 4096, "points": 64, "seed": 0, "gains": {}}
KINDS = ("grid", "random")
DIAGONALS = ("K_omega", "K_R", "C_omega")
"""Names whose sweep value is a factor on the scenario's diagonal."""
PERCENTILES = (50, 90)
METRICS = ("mean_position_error", "settling_time", "max_position_error")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A checked [sweep]: the names swept and the (points, names) table of their values."""

    kind: str
    names: tuple[str, ...]
    values: np.ndarray
    chunk: int


def sweep_spec(section: dict, controller_kind: str) -> SweepSpec:
    """SweepSpec from a [sweep] table.

    Raises:
        ValueError: an unknown key or gain, an empty grid, a non-positive value, a bad range, chunk or points < 1.
    """
    unknown = sorted(set(section) - set(SWEEP_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in [sweep]; allowed: {sorted(SWEEP_DEFAULTS)}")
    s = {**SWEEP_DEFAULTS, **section}
    if s["kind"] not in KINDS:
        raise ValueError(f"[sweep] kind = {s['kind']!r} is unknown; choose one of {KINDS}")
    for key in ("chunk", "points"):
        if not (isinstance(s[key], int) and s[key] >= 1):
            raise ValueError(f"[sweep] {key} must be a positive integer, got {s[key]!r}")
    gains = s["gains"]
    if not isinstance(gains, dict) or not gains:
        raise ValueError("[sweep.gains] is empty: give at least one gain and its values, e.g. k_rho = [1.0, 1.8]")
    for name in gains:
        if name not in TUNABLE[controller_kind]:
            raise ValueError(f"unknown gain {name!r} in [sweep.gains] for controller kind {controller_kind!r}; "
                             f"sweepable: {list(TUNABLE[controller_kind])}")  # fmt: skip
    names = expand(gains, controller_kind)
    if s["kind"] == "grid":
        axes = []
        for name in names:
            v = np.asarray(gains[name], dtype=np.float64).ravel()
            if v.size == 0:
                raise ValueError(f"[sweep.gains] {name} = [] is an empty grid axis: give at least one value")
            axes.append(v)
        values = np.array(list(itertools.product(*axes)), dtype=np.float64)
    else:
        rng = np.random.default_rng(s["seed"])
        cols = []
        for name in names:
            r = gains[name]
            if not (isinstance(r, dict) and {"low", "high"} <= set(r) and set(r) <= {"low", "high", "log"}):
                raise ValueError(f"[sweep.gains] {name} must be {{low = ..., high = ..., log = true|false}} for a "
                                 f"random sweep, got {r!r}")  # fmt: skip
            lo, hi = float(r["low"]), float(r["high"])
            if not 0 < lo <= hi:
                raise ValueError(f"[sweep.gains] {name}: need 0 < low <= high, got low = {lo}, high = {hi}")
            u = rng.uniform(size=s["points"])
            cols.append(lo * (hi / lo) ** u if r.get("log", False) else lo + (hi - lo) * u)
        values = np.stack(cols, -1)
    if not np.all(np.isfinite(values) & (values > 0)):
        bad = values[~np.all(np.isfinite(values) & (values > 0), axis=1)][0]
        raise ValueError(f"every swept gain must be positive and finite; the point {dict(zip(names, bad.tolist()))} "
                         "is not")  # fmt: skip
    return SweepSpec(kind=s["kind"], names=names, values=values, chunk=s["chunk"])


def with_gains(gains, names: tuple[str, ...], row: jax.Array):
    """gains with each name set to its value in row (a diagonal scaled by it)."""
    updates: dict[str, Any] = {}
    for name, v in zip(names, row):
        if name in _ELEMENT:
            field, i = _ELEMENT[name]
            updates[field] = updates.get(field, getattr(gains, field)).at[i].set(v)
        elif name in DIAGONALS:
            updates[name] = gain_value(gains, name) * v
        else:
            updates[name] = v
    return eqx.tree_at(lambda g: [getattr(g, f) for f in updates], gains, list(updates.values()))


def check_points(gains, spec: SweepSpec) -> None:
    """L3 > 2 L2 / L1 at every point that sweeps an observer gain (Sec. 5.2), else a ValueError naming the point."""
    if not {"L1", "L2", "L3"} & set(spec.names):
        return
    for row in spec.values:
        L1, L2, L3 = np.asarray(with_gains(gains, spec.names, jnp.asarray(row)).L)
        if not L3 > 2 * L2 / L1:
            raise ValueError(f"the point {dict(zip(spec.names, row.tolist()))} violates L3 > 2 L2 / L1 "
                             f"({L3:g} <= {2 * L2 / L1:g}); narrow the L ranges")  # fmt: skip


@eqx.filter_jit
def sweep_chunk(scenario_parts, names: tuple[str, ...], rows, x0, c0, keys, mesh=None):
    """Metrics of one chunk of rollouts: member i flies the gains of rows[i] from x0[i] (c0[i], keys[i] if given),
    the chunk split over mesh's devices (default: all local devices)."""
    controller, sim, sampling, params, hardware = scenario_parts

    def one(row, x, c, key):
        p = LoopParams(gains=with_gains(params.gains, names, row), plant=params.plant, model=params.model,
                       reference=params.reference)  # fmt: skip
        if sampling is None:
            r = rollout(controller, sim, p, x, c, keep_states=False, diagnostics=False)
        else:
            r = sampled_rollout(controller, sim, sampling, p, hardware, x, key, c, keep_states=False)
        return {k: getattr(r.metrics, k) for k in (*METRICS, "diverged")}

    optional = lambda leaf: None if leaf is None else 0  # noqa: E731
    return sharded_vmap(one, (rows, x0, c0, keys), (0, 0, optional(c0), optional(keys)), mesh=mesh)


def _fingerprint(resolved: dict) -> str:
    return hashlib.sha256(json.dumps(resolved, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_sweep(scenario, spec: SweepSpec, out: str, resume: bool = False, progress: bool = True,
              devices: int | None = None) -> dict:  # fmt: skip
    """Fly every (point, member) pair, chunk by chunk, each chunk split over the first `devices` JAX devices
    (default: all, of every process after jax.distributed); progress (per-rollout metrics, chunks done) is saved to OUT/progress.npz after each chunk, and
    `resume` continues from it. Returns the per-point summary document."""
    from tqdm.auto import tqdm

    check_points(scenario.params.gains, spec)
    x0_all = scenario.initial_batch()
    c0_all = scenario.controller_initial_batch()
    keys_all = None if scenario.sampling is None else scenario.noise_keys()
    B = int(x0_all.rho.shape[0])
    P = spec.values.shape[0]
    total = P * B
    n_chunks = -(-total // spec.chunk)
    path = Path(out) / "progress.npz"
    fingerprint = _fingerprint(scenario.resolved)
    results = {k: np.full(total, np.nan) for k in METRICS} | {"diverged": np.zeros(total, bool)}
    done = 0
    if resume:
        if not path.is_file():
            raise ValueError(f"--resume: no progress file {path}; run without --resume to start the sweep")
        saved = np.load(path)
        if str(saved["fingerprint"]) != fingerprint:
            raise ValueError(f"--resume: {path} belongs to another sweep (its scenario or [sweep] differ)")
        done = int(saved["chunks_done"])
        results = {k: saved[k].copy() for k in results}
    parts = (scenario.controller, scenario.simulation, scenario.sampling, scenario.params, scenario.hardware)
    available = jax.devices()  # every process's, once jax.distributed is initialised
    if devices is not None and not 1 <= devices <= len(available):
        raise ValueError(f"devices = {devices}: there are {len(available)} JAX devices; choose 1 to {len(available)}")
    mesh = batch_mesh(available[:devices])
    writer = jax.process_index() == 0  # one process writes the progress file (a shared folder across hosts)
    take = lambda tree, idx: None if tree is None else jax.tree.map(lambda a: a[idx], tree)  # noqa: E731
    bar = tqdm(total=n_chunks, initial=done, desc=f"sweep {scenario.name}", unit="chunk", disable=not progress)
    for c in range(done, n_chunks):
        flat = np.arange(c * spec.chunk, (c + 1) * spec.chunk) % total  # the last chunk wraps: same shape, same program
        point, member = flat // B, flat % B
        m = gather(sweep_chunk(parts, spec.names, jnp.asarray(spec.values[point]), take(x0_all, member),
                               take(c0_all, member), take(keys_all, member), mesh))  # fmt: skip
        n = min(spec.chunk, total - c * spec.chunk)
        for k in results:
            results[k][flat[:n]] = np.asarray(m[k])[:n]
        if writer:
            os.makedirs(out, exist_ok=True)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, fingerprint=fingerprint, chunks_done=c + 1, **results)
            os.replace(tmp, path)
        bar.update(1)
    bar.close()
    return summarize(scenario, spec, results, B)


def summarize(scenario, spec: SweepSpec, results: dict, B: int) -> dict:
    """One row per point: its gains, mean, max and percentiles of each metric over the members that did not diverge,
    and the diverged count."""
    rows = []
    for p, values in enumerate(spec.values):
        sl = slice(p * B, (p + 1) * B)
        ok = ~results["diverged"][sl]
        row = {"point": p, **dict(zip(spec.names, values.tolist())), "members": B, "diverged": int(np.sum(~ok))}
        for k in METRICS:
            v = results[k][sl][ok]
            stats = {"mean": np.mean, "max": np.max} | {f"p{q}": (lambda a, q=q: np.percentile(a, q)) for q in PERCENTILES}
            row |= {f"{k}_{s}": (float(f(v)) if v.size else None) for s, f in stats.items()}
        rows.append(row)
    base = {n: float(np.asarray(gain_value(scenario.params.gains, n)).ravel()[0]) if n not in DIAGONALS else 1.0
            for n in spec.names}  # fmt: skip
    return {"scenario": scenario.resolved | {"name": scenario.name}, "names": list(spec.names), "kind": spec.kind,
            "base_point": base, "points": rows}  # fmt: skip


def write_table(doc: dict, path: str) -> None:
    """The per-point rows as CSV."""
    rows = doc["points"]
    cols = list(rows[0])
    with open(path, "w") as fh:
        fh.write(",".join(cols) + "\n")
        for r in rows:
            fh.write(",".join("" if r[c] is None else f"{r[c]:.10g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + "\n")
