"""The whole convergence study: the base's starts, the same starts flown by comparison targets, and the adversarial
search from the worst of them (convergence_study, which `jaxquad study convergence` calls)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.studies.convergence.adversarial import FAILURE_CLASSES, STEPS, gradient_search, worst_starts
from jaxquad.studies.convergence.study import (
    CLASSES,
    CRITERION_KEYS,
    OUTCOMES,
    ConvergenceSpec,
    convergence_base,
    error_starts,
    noise_keys,
    run_convergence,
)
from jaxquad.studies.problem import Problem, check_problem


class Interrupted(KeyboardInterrupt):
    """Ctrl-C inside convergence_study. `part` says what was running: "study" (the base's starts, whose chunks done
    are saved in out/progress.npz), "compare" (a target's, saved in out/compare-N/progress.npz) or "adversarial" (the
    search, which keeps nothing; the study before it is saved). `what` is the chunks' own account of their progress
    file, where they gave one (jaxquad.core.interrupts.Interrupted)."""

    def __init__(self, part: str, what: str | None = None):
        super().__init__(part)
        self.part, self.what = part, what


@contextmanager
def _part(part: str) -> Iterator[None]:
    """A KeyboardInterrupt in the block raised again as Interrupted(part)."""
    try:
        yield
    except KeyboardInterrupt as e:
        raise Interrupted(part, getattr(e, "what", None)) from e


def _silent(line: str) -> None:
    """A `say` that says nothing."""


def convergence_study(
    problem: Problem,
    spec: ConvergenceSpec,
    out: str | None = None,
    *,
    targets: Sequence[tuple[Problem, ConvergenceSpec]] = (),
    adversarial: int = 0,
    resume: bool = False,
    progress: bool = True,
    say: Callable[[str], None] = _silent,
    overwrite: bool = False,
) -> dict:
    """The study of problem's starts (progress in out/progress.npz); then the same starts flown by each target with
    its spec (criterion_of), in out/compare-N, and compared start by start (the document's `compare`); then, with
    adversarial = K, the search from its K worst starts (`adversarial`). resume continues from the progress files
    there are (`overwrite` deletes them first); say gets a line as each part after the first begins. Returns the
    document, with its `wall_s`.

    Raises:
        Interrupted: Ctrl-C, with the part that was running.
    """
    t0 = time.perf_counter()
    with _part("study"):
        doc = run_convergence(problem, spec, out, resume=resume, progress=progress, overwrite=overwrite)
    others = []
    for i, (target, target_spec) in enumerate(targets):
        say(f"the same starts flown by {target.name}")
        folder = None if out is None else f"{out}/compare-{i + 1}"
        # resumed only where an interrupted run reached this target
        started = folder is not None and (Path(folder) / "progress.npz").exists()
        with _part("compare"):
            others.append(
                run_convergence(
                    target, target_spec, folder, resume=resume and started, progress=progress, overwrite=overwrite
                )
            )
    if targets:
        doc["compare"] = [compare(doc, other, target.name) for (target, _), other in zip(targets, others, strict=True)]
    if adversarial:
        say(f"adversarial search from the {adversarial} worst starts that did not diverge")
        with _part("adversarial"):
            doc["adversarial"] = adversarial_search(problem, spec, doc, adversarial)
    doc["wall_s"] = time.perf_counter() - t0
    return doc


def convergence(
    problem: Problem,
    section: dict | None = None,
    out: str | None = None,
    resume: bool = False,
    progress: bool = True,
    adversarial_searches: int = 0,
    overwrite: bool = False,
) -> dict:
    """The convergence study of problem from Python: section is a [convergence] table (its keys and checks as in a
    scenario file) over the problem's own; with adversarial_searches = K, then the search from its K worst starts.
    Returns the study's document (study.summarize): "counts" and "fractions" of each outcome (OUTCOMES),
    "time_to_converge" percentiles [s], the starts "by_attitude_angle", "by_position_error" and "by_class", the
    "equilibria", the "worst" starts, "per_start" (every start's arrays, each (samples,): its class, outcome and
    RESULTS), "scenario", "samples", "settings", "criterion", "timing", "wall_s", and "adversarial" with
    adversarial_searches."""
    check_problem(problem, "convergence")
    return convergence_study(
        problem,
        problem.convergence(section),
        out,
        adversarial=adversarial_searches,
        resume=resume,
        progress=progress,
        overwrite=overwrite,
    )


def adversarial_search(problem: Problem, spec: ConvergenceSpec, doc: dict, K: int, steps: int = STEPS) -> dict:
    """The adversarial search (`steps` steps) from the K worst starts of a study's document
    (adversarial.worst_starts): the document's `adversarial` entry."""
    if isinstance(K, bool) or not isinstance(K, int) or K < 1:
        raise JaxquadError(f"--adversarial {K!r} must be a positive number of searches")
    idx = worst_starts(doc, K)
    t0 = time.perf_counter()
    if not idx.size:  # every start diverged or is an equilibrium: nothing to search from
        return {"searches": [], "steps": steps, "failure_classes": FAILURE_CLASSES, "wall_s": 0.0}
    R_e, d_rho, d_v, omega_e, _ = error_starts(spec, problem.initial.rho.dtype)
    keys = noise_keys(problem, spec.samples)
    starts = tuple(np.asarray(a)[idx] for a in (R_e, d_rho, d_v, omega_e))
    reports = gradient_search(convergence_base(problem, spec), spec, starts, None if keys is None else keys[idx], steps)
    for i, r in zip(idx, reports, strict=True):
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
        raise JaxquadError(f"{name} flew other starts than the study it is compared with (samples or seed differ)")
    a, b = base["per_start"], other["per_start"]
    both = a["converged"] & b["converged"]
    dt = b["time_to_converge"][both] - a["time_to_converge"][both]
    changed = np.flatnonzero(a["outcome"] != b["outcome"])
    return {
        "target": name,
        "counts": other["counts"],
        "fractions": other["fractions"],
        "time_to_converge": other["time_to_converge"],
        "transitions": {
            o: {p: int(np.sum((a["outcome"] == i) & (b["outcome"] == j))) for j, p in enumerate(OUTCOMES)}
            for i, o in enumerate(OUTCOMES)
        },
        "changed": int(changed.size),
        "time_difference": {
            "starts": int(both.sum()),
            **(
                {}
                if not both.any()
                else {
                    "mean": float(np.mean(dt)),
                    "p50": float(np.percentile(dt, 50)),
                    "p90": float(np.percentile(dt, 90)),
                    "min": float(np.min(dt)),
                    "max": float(np.max(dt)),
                }
            ),
        },
        "changed_starts": [
            {
                "index": int(i),
                "class": CLASSES[a["class"][i]],
                "base": OUTCOMES[a["outcome"][i]],
                "target": OUTCOMES[b["outcome"][i]],
                "initial_angle": float(a["initial_angle"][i]),
                "initial_position_error": float(a["initial_position_error"][i]),
            }
            for i in changed[:20]
        ],
    }
