"""A formation's run reported: its drones pooled into the keys every run reports, and the `formation` section of
`jaxquad simulate --json` (keys are a contract: extend, never rename) with its table."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.sim.metrics import over_survivors
from jaxquad.sim.rollout import Rollout

FORMATION_KEYS = ("mean_formation_error", "final_formation_error", "formation_settling_time", "min_distance")
"""The formation-wide numbers of the JSON, each a batch mean over the formations that did not diverge but
min_distance, the least over every formation (a diverged one's too: its drones may have met before it diverged)."""
DRONE_KEYS = ("mean_position_error", "final_position_error", "max_position_error", "settling_time")
"""The per-drone numbers of the JSON (batch means over the formations that did not diverge)."""


def _number(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def formation_section(r: Rollout, resolved: dict) -> dict:
    """The `formation` section of a formation run's JSON (FORMATION_KEYS, DRONE_KEYS, the series, per member)."""
    f, fm = resolved["formation"], jax.tree.map(np.asarray, r.formation)
    diverged = np.asarray(jnp.any(r.metrics.diverged, axis=-1))
    ok = ~diverged if (~diverged).any() else np.ones_like(diverged)
    threshold = f["collision_distance"]
    per_drone = {k: [_number(v) for v in np.mean(np.asarray(getattr(r.metrics, k))[ok], axis=0)] for k in DRONE_KEYS}
    means = np.asarray(per_drone["mean_position_error"], dtype=float)
    out = {
        "drones": f["drones"],
        "graph": f.get("graph", "edges"),
        "edges": f.get("edges"),
        "feedforward": f["feedforward"],
        "mean_formation_error": over_survivors(fm.mean_formation_error, diverged),
        "final_formation_error": over_survivors(fm.final_formation_error, diverged),
        "formation_settling_time": over_survivors(fm.formation_settling_time, diverged),
        "formation_settled": int(np.sum(fm.formation_settled & ~diverged)),
        "min_distance": _number(np.min(fm.min_distance)),
        "min_distance_time": _number(fm.min_distance_time[np.argmin(fm.min_distance)]),
        "collision_distance": threshold,
        "collisions": int(np.sum(fm.min_distance < threshold)),
        "mean_tracking_error": _number(np.mean(means)),
        "max_tracking_error": _number(np.max(means)),
        "per_drone": per_drone | {"diverged": np.sum(np.asarray(r.metrics.diverged), axis=0).tolist()},
        "formation_error": [_number(v) for v in np.mean(fm.formation_error[ok], axis=0)],
        "per_member": {k: [_number(v) for v in getattr(fm, k)] for k in (*FORMATION_KEYS, "min_distance_time")},
    }
    return out


def formation_rows(doc: dict) -> list[tuple[str, str]]:
    """The rows a formation adds to the simulate table."""
    f = doc["formation"]
    fmt = lambda x, unit: "n/a" if x is None else f"{x:.6g} {unit}".rstrip()  # noqa: E731
    per = f["per_drone"]["mean_position_error"]
    rows = [
        ("formation", f"{f['drones']} drones, graph {f['graph']}, feedforward {f['feedforward']}"),
        ("mean formation error", fmt(f["mean_formation_error"], "m")),
        ("final formation error", fmt(f["final_formation_error"], "m")),
        ("formation settling (2 %)", fmt(f["formation_settling_time"], "s")),
        (
            "least distance",
            f"{fmt(f['min_distance'], 'm')} at t = {fmt(f['min_distance_time'], 's')} "
            f"({f['collisions']} formation(s) closer than {f['collision_distance']:g} m)",
        ),
        ("mean error per drone", ", ".join(fmt(v, "") for v in per) + " m"),
    ]
    return rows
