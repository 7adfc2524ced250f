"""jaxquad: a differentiable JAX simulator of the Parrot Mambo under the Lefeber et al. tracking controllers.

Importing jaxquad calls configure() (jaxquad.runtime): float64, and every CPU core a JAX device so that batches are
split over all cores, unless JAXQUAD_CPU_DEVICES says otherwise; with JAXQUAD_COORDINATOR set it first joins the
other processes (jax.distributed). Call jaxquad.configure(...) again before the first computation to change that.
"""

import os

# Before equinox is imported (runtime.py says why); EQX_ON_ERROR=raise, set before importing jaxquad, restores
# equinox's default.
os.environ.setdefault("EQX_ON_ERROR", "nan")

from jaxquad.core.interrupts import starting  # noqa: E402  (the standard library only)

with starting():
    from jaxquad.runtime import configure  # noqa: E402

    configure()

    from jaxquad.app.presets import PRESETS  # noqa: E402
    from jaxquad.app.report import ScenarioRun, run_scenario  # noqa: E402
    from jaxquad.app.scenario import Scenario, load  # noqa: E402
    from jaxquad.app.schema import ScenarioError  # noqa: E402
    from jaxquad.control.output_feedback import (  # noqa: E402
        EstimatorState,
        OutputFeedback,
        OutputFeedbackGains,
        output_feedback_gains,
        thesis_output_gains,
    )
    from jaxquad.control.state_feedback import StateFeedback, StateFeedbackGains, state_feedback_gains, thesis_gains  # noqa: E402
    from jaxquad.core import so3  # noqa: E402
    from jaxquad.core.errors import JaxquadError  # noqa: E402
    from jaxquad.core.parallel import replicated, use_all_cpu_cores  # noqa: E402
    from jaxquad.model.dynamics import PlantState, plant_vector_field  # noqa: E402
    from jaxquad.model.initial_conditions import BatchSpec, sample_initial_states  # noqa: E402
    from jaxquad.model.params import QuadrotorModel, make_model, mambo  # noqa: E402
    from jaxquad.model.reference import (  # noqa: E402
        InfeasiblePathError,
        Reference,
        UserPath,
        circle,
        hover,
        lemniscate,
        make_reference,
        reference_state,
    )
    from jaxquad.model.sensors import Measurement  # noqa: E402
    from jaxquad.model.vehicle import VEHICLES, Vehicle, vehicle  # noqa: E402
    from jaxquad.sim.batch import simulate, simulate_batch, simulate_sampled_batch  # noqa: E402
    from jaxquad.sim.rollout import Rollout, rollout  # noqa: E402
    from jaxquad.sim.settings import LoopParams, Sampling, Simulation  # noqa: E402
    from jaxquad.studies.convergence import convergence  # noqa: E402
    from jaxquad.studies.sweep import sweep  # noqa: E402
    from jaxquad.studies.tuning import TuningResult, tune  # noqa: E402

_PLOTTING = (
    "plot_run",
    "plot_tuning",
    "plot_sweep",
    "plot_sample_time",
    "plot_saturation_comparison",
    "plot_convergence",
    "save_figure",
)
"""jaxquad.app.plotting's functions, imported (with matplotlib) on first use: `import jaxquad` stays light."""


def __getattr__(name: str):
    if name in _PLOTTING:
        from jaxquad.app import plotting

        return getattr(plotting, name)
    raise AttributeError(f"module 'jaxquad' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_PLOTTING})


__all__ = [
    "PRESETS",
    "BatchSpec",
    "EstimatorState",
    "InfeasiblePathError",
    "JaxquadError",
    "LoopParams",
    "Measurement",
    "OutputFeedback",
    "OutputFeedbackGains",
    "PlantState",
    "QuadrotorModel",
    "Reference",
    "Rollout",
    "Sampling",
    "Scenario",
    "ScenarioError",
    "ScenarioRun",
    "Simulation",
    "StateFeedback",
    "StateFeedbackGains",
    "TuningResult",
    "UserPath",
    "VEHICLES",
    "Vehicle",
    "circle",
    "configure",
    "convergence",
    "hover",
    "lemniscate",
    "load",
    "make_model",
    "make_reference",
    "mambo",
    "output_feedback_gains",
    "plant_vector_field",
    "reference_state",
    "replicated",
    "rollout",
    "run_scenario",
    "sample_initial_states",
    "simulate",
    "simulate_batch",
    "simulate_sampled_batch",
    "so3",
    "state_feedback_gains",
    "sweep",
    "thesis_gains",
    "thesis_output_gains",
    "tune",
    "use_all_cpu_cores",
    "vehicle",
    *_PLOTTING,
]
