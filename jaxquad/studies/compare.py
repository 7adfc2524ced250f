"""The saturation variants of Sec. 4.2 swept point by point (`jaxquad compare-saturation`): the PD saturated at once
(4.11) beside P and D saturated separately (4.12), each variant a built problem with the same [sweep] and [batch]."""

from __future__ import annotations

from jaxquad.studies.problem import Problem
from jaxquad.studies.sweep import run_sweep


def _winner(a, b) -> str:
    """The variant with the lower of two batch means (None: every member diverged), "tie" or "neither"."""
    if a is None or b is None:
        return "joint" if b is None and a is not None else "separate" if a is None and b is not None else "neither"
    return "joint" if a < b else "separate" if b < a else "tie"


def sweep_comparison(scenarios: dict[str, Problem], out: str, *, progress: bool = True) -> dict:
    """Both variants ({"joint": problem, "separate": problem}) over their [sweep] x [batch], point by point, each
    sweep's progress in out/VARIANT: the batch means and which variant wins on mean position error and on settling
    time."""
    docs = {s: run_sweep(sc, sc.sweep(), f"{out}/{s}", progress=progress) for s, sc in scenarios.items()}
    names = docs["joint"]["names"]
    rows = []
    for j, s in zip(docs["joint"]["points"], docs["separate"]["points"], strict=True):
        row = {n: j[n] for n in names}
        for label, r in (("joint", j), ("separate", s)):
            row |= {
                f"{label}_mean_position_error": r["mean_position_error_mean"],
                f"{label}_settling_time": r["settling_time_mean"],
                f"{label}_diverged": r["diverged"],
            }
        row["error_winner"] = _winner(j["mean_position_error_mean"], s["mean_position_error_mean"])
        row["settling_winner"] = _winner(j["settling_time_mean"], s["settling_time_mean"])
        rows.append(row)
    wins = {
        k: {w: sum(r[k] == w for r in rows) for w in ("joint", "separate", "tie", "neither")}
        for k in ("error_winner", "settling_winner")
    }
    return {
        "names": names,
        "members": docs["joint"]["points"][0]["members"],
        "points": rows,
        "wins": wins,
        "scenario": docs["joint"]["scenario"],
        "compile_s": sum(d["timing"]["compile_s"] for d in docs.values()),
    }
