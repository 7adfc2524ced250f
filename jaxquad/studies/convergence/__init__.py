"""Almost-global convergence, measured (`jaxquad study convergence`): where each controller converges from starts all
over SO(3) and the undesired equilibria of its attitude potential (study), and a gradient search for the starts
where it converges slowest or not at all (adversarial)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from jaxquad.studies.convergence.adversarial import FAILURE_CLASSES, STEPS, search, worst_starts
from jaxquad.studies.convergence.study import (
    CLASSES,
    CONVERGENCE_DEFAULTS,
    CRITERION_KEYS,
    EQUILIBRIA,
    OUTCOMES,
    RESULTS,
    SECTION,
    ConvergenceSpec,
    convergence_base,
    convergence_spec,
    error_starts,
    haar,
    noise_keys,
    plant_start,
    run_convergence,
    write_starts,
)
from jaxquad.studies.problem import Problem


def adversarial_search(problem: Problem, spec: ConvergenceSpec, doc: dict, K: int, steps: int = STEPS) -> dict:
    """The adversarial search (`steps` steps) from the K worst starts of a study's document
    (adversarial.worst_starts): the document's `adversarial` entry."""
    if isinstance(K, bool) or not isinstance(K, int) or K < 1:
        raise ValueError(f"--adversarial {K!r} must be a positive number of searches")
    idx = worst_starts(doc, K)
    t0 = time.perf_counter()
    if not idx.size:  # every start diverged or is an equilibrium: nothing to search from
        return {"searches": [], "steps": steps, "failure_classes": FAILURE_CLASSES, "wall_s": 0.0}
    R_e, d_rho, d_v, omega_e, _ = error_starts(spec, problem.initial.rho.dtype)
    keys = noise_keys(problem, spec.samples)
    starts = tuple(np.asarray(a)[idx] for a in (R_e, d_rho, d_v, omega_e))
    reports = search(convergence_base(problem, spec), spec, starts, None if keys is None else keys[idx], steps)
    for i, r in zip(idx, reports):
        r["index"] = int(i)
    return {"searches": reports, "steps": steps, "failure_classes": FAILURE_CLASSES, "wall_s": time.perf_counter() - t0}


def criterion_of(problem: Problem, starts: ConvergenceSpec) -> ConvergenceSpec:
    """The starts of `starts` (samples, seed, radii, the stratified share, the perturbation, the chunk) judged by
    problem's own criterion (its [convergence] bands and window): how a comparison target flies the base's starts,
    e.g. the 5 ms loop with bands above its sensor noise."""
    own = problem.convergence()
    return dataclasses.replace(starts, **{k: getattr(own, k) for k in CRITERION_KEYS})


def compare(base: dict, other: dict, name: str) -> dict:
    """Two studies of the same starts start by start (other flown by `name`): its counts and times, how each
    outcome of base became one of other's, and the starts whose outcome changed."""
    if base["samples"] != other["samples"] or base["settings"]["seed"] != other["settings"]["seed"]:
        raise ValueError(f"{name} flew other starts than the study it is compared with (samples or seed differ)")
    a, b = base["per_start"], other["per_start"]
    both = a["converged"] & b["converged"]
    dt = b["time_to_converge"][both] - a["time_to_converge"][both]
    changed = np.flatnonzero(a["outcome"] != b["outcome"])
    return {"target": name, "counts": other["counts"], "fractions": other["fractions"],
            "time_to_converge": other["time_to_converge"],
            "transitions": {o: {p: int(np.sum((a["outcome"] == i) & (b["outcome"] == j))) for j, p in enumerate(OUTCOMES)}
                            for i, o in enumerate(OUTCOMES)},
            "changed": int(changed.size),
            "time_difference": {"starts": int(both.sum()), **({} if not both.any() else {
                "mean": float(np.mean(dt)), "p50": float(np.percentile(dt, 50)), "p90": float(np.percentile(dt, 90)),
                "min": float(np.min(dt)), "max": float(np.max(dt))})},
            "changed_starts": [{"index": int(i), "class": CLASSES[a["class"][i]], "base": OUTCOMES[a["outcome"][i]],
                                "target": OUTCOMES[b["outcome"][i]], "initial_angle": float(a["initial_angle"][i]),
                                "initial_position_error": float(a["initial_position_error"][i])}
                               for i in changed[:20]]}  # fmt: skip


def convergence(problem: Problem, section: dict | None = None, out: str | None = None, resume: bool = False,
                progress: bool = True, adversarial_searches: int = 0) -> dict:  # fmt: skip
    """The convergence study of problem from Python: section is a [convergence] table (its keys and checks as in a
    scenario file) over the problem's own; with adversarial_searches = K, then the search from its K worst starts.
    Returns the study's document, whose `per_start` holds every start's arrays."""
    spec = problem.convergence(section)
    doc = run_convergence(problem, spec, out, resume=resume, progress=progress)
    if adversarial_searches:
        doc["adversarial"] = adversarial_search(problem, spec, doc, adversarial_searches)
    return doc


__all__ = [
    "CLASSES", "CONVERGENCE_DEFAULTS", "EQUILIBRIA", "FAILURE_CLASSES", "OUTCOMES", "RESULTS", "SECTION",
    "ConvergenceSpec", "adversarial_search", "compare", "convergence", "criterion_of", "convergence_spec", "error_starts", "haar", "plant_start",
    "run_convergence", "write_starts",
]  # fmt: skip
