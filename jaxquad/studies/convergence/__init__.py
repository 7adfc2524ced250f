"""Almost-global convergence, measured (`jaxquad study convergence`): where each controller converges from starts all
over SO(3) and the undesired equilibria of its attitude potential (study), a gradient search for the starts where it
converges slowest or not at all (adversarial), and the whole study with its comparison targets and search (run)."""

from __future__ import annotations

from jaxquad.studies.convergence.adversarial import FAILURE_CLASSES
from jaxquad.studies.convergence.run import (
    Interrupted,
    adversarial_search,
    compare,
    convergence,
    convergence_study,
    criterion_of,
)
from jaxquad.studies.convergence.study import (
    CLASSES,
    CONVERGENCE_DEFAULTS,
    EQUILIBRIA,
    OUTCOMES,
    RESULTS,
    SECTION,
    ConvergenceSpec,
    convergence_base,
    convergence_spec,
    error_starts,
    haar,
    plant_start,
    run_convergence,
    write_starts,
)

__all__ = [
    "CLASSES",
    "CONVERGENCE_DEFAULTS",
    "EQUILIBRIA",
    "FAILURE_CLASSES",
    "OUTCOMES",
    "RESULTS",
    "SECTION",
    "ConvergenceSpec",
    "Interrupted",
    "adversarial_search",
    "compare",
    "convergence",
    "convergence_base",
    "convergence_spec",
    "convergence_study",
    "criterion_of",
    "error_starts",
    "haar",
    "plant_start",
    "run_convergence",
    "write_starts",
]
