"""The saturation-variant comparison of Sec. 4.2: the PD saturated at once (4.11) beside P and D saturated separately
(4.12), on the thesis' scenarios and across a sweep of (k_rho, k_nu, k0) times a batch of initial conditions.

Each variant keeps its own k_inf (0.9 and 0.45 f_min / m, (4.14)/(4.15)); everything else is shared.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

from .controllers.saturation import SATURATIONS
from .report import run_scenario
from .scenario import build, load, resolve
from .sweep import run_sweep

THESIS_CASES = {"thesis-4.2": 10.0, "thesis-6.1": 1.0}
"""The thesis' two settings of k0 (Table 4.2 and Sec. 6.1), both from rest at the origin on (3.8)."""

DEFAULT_SWEEP = {
    "name": "compare-saturation",
    "gains": {"k0": 10.0},
    "simulation": {"solver": "rk4", "dt": 0.025, "output_dt": 0.05},
    "batch": {"size": 32, "seed": 0, "position": 0.5, "velocity": 0.2, "attitude": 0.3, "rate": 0.5},
    "sweep": {"kind": "grid", "chunk": 1024,
              "gains": {"k_rho": [1.0, 1.8, 3.0], "k_nu": [0.5, 1.0, 2.0], "k0": [1.0, 3.0, 10.0]}},
}  # fmt: skip
"""The built-in sweep: 27 gain points x 32 starts around rest at the origin, 30 s, RK4 at 25 ms."""


def thesis_comparison() -> list[dict]:
    """Both variants on thesis-4.2 (k0 = 10) and thesis-6.1 (k0 = 1), nominal start, the scenarios' own solver."""
    rows = []
    for preset, k0 in THESIS_CASES.items():
        for saturation in SATURATIONS:
            m = run_scenario(load(preset, [f"controller.saturation='{saturation}'"]), keep_states=False).rollout.metrics
            rows.append({"scenario": preset, "k0": k0, "saturation": saturation,
                         "settling_time": float(m.settling_time[0]), "mean_position_error": float(m.mean_position_error[0]),
                         "diverged": bool(m.diverged[0])})  # fmt: skip
    return rows


def _winner(a, b) -> str:
    if a is None or b is None:
        return "joint" if b is None and a is not None else "separate" if a is None and b is not None else "neither"
    return "joint" if a < b else "separate" if b < a else "tie"


def sweep_comparison(source: str | None, out: str, progress: bool = True) -> dict:
    """Both variants over the [sweep] x [batch] of `source` (a TOML file; None: DEFAULT_SWEEP), point by point: the
    batch means and which variant wins on mean position error and on settling time."""
    raw = DEFAULT_SWEEP if source is None else tomllib.loads(Path(source).read_text())
    docs = {}
    for saturation in SATURATIONS:
        scenario = _scenario(raw, saturation)
        docs[saturation] = run_sweep(scenario, scenario.sweep(), f"{out}/{saturation}", progress=progress)
    names = docs["joint"]["names"]
    rows = []
    for j, s in zip(docs["joint"]["points"], docs["separate"]["points"]):
        row = {n: j[n] for n in names}
        for label, r in (("joint", j), ("separate", s)):
            row |= {f"{label}_mean_position_error": r["mean_position_error_mean"],
                    f"{label}_settling_time": r["settling_time_mean"], f"{label}_diverged": r["diverged"]}  # fmt: skip
        row["error_winner"] = _winner(j["mean_position_error_mean"], s["mean_position_error_mean"])
        row["settling_winner"] = _winner(j["settling_time_mean"], s["settling_time_mean"])
        rows.append(row)
    wins = {k: {w: sum(r[k] == w for r in rows) for w in ("joint", "separate", "tie", "neither")}
            for k in ("error_winner", "settling_winner")}  # fmt: skip
    return {"names": names, "members": docs["joint"]["points"][0]["members"], "points": rows, "wins": wins,
            "scenario": docs["joint"]["scenario"]}  # fmt: skip


def _scenario(raw: dict, saturation: str):
    """The sweep scenario with the given saturation (and that variant's default k_inf)."""
    raw = copy.deepcopy(raw)
    raw.setdefault("controller", {})["saturation"] = saturation
    raw["controller"].pop("kinf_factor", None)
    return build(resolve(raw), name=f"{raw.get('name', 'sweep')}-{saturation}")


def comparison_table(thesis: list[dict]) -> str:
    lines = [f"{'scenario':<12} {'k0':>4} {'saturation':<10} {'settling [s]':>12} {'mean error [m]':>15}"]
    for r in thesis:
        lines.append(f"{r['scenario']:<12} {r['k0']:>4g} {r['saturation']:<10} {r['settling_time']:>12.4f} "
                     f"{r['mean_position_error']:>15.5f}")  # fmt: skip
    return "\n".join(lines)


def wins_table(doc: dict) -> str:
    w = doc["wins"]
    n = len(doc["points"])
    return (f"over {n} gain points x {doc['members']} starts: lower mean position error: joint {w['error_winner']['joint']}, "
            f"separate {w['error_winner']['separate']}; shorter settling: joint {w['settling_winner']['joint']}, "
            f"separate {w['settling_winner']['separate']} (ties {w['settling_winner']['tie']})")  # fmt: skip
