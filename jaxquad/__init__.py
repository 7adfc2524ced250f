"""jaxquad: a differentiable JAX simulator of the Parrot Mambo under the Lefeber et al. tracking controllers.

Importing jaxquad turns on float64 and, unless JAXQUAD_CPU_DEVICES says otherwise or JAX is already running,
exposes every CPU core as a JAX device so that batches are split over all cores (jaxquad.parallel). With
JAXQUAD_COORDINATOR=host:port, JAXQUAD_NUM_PROCESSES and JAXQUAD_PROCESS_ID set, it first joins the other processes
(jax.distributed.initialize), and batches are split over the devices of all of them.
"""

import os

# Runtime checks inside compiled programs (equinox's error_if, which diffrax uses) return NaN instead of calling back
# to the host: a rollout reports NaN as divergence anyway, and only programs without host callbacks can be kept in
# JAX's persistent compilation cache. EQX_ON_ERROR=raise, set before importing jaxquad, restores equinox's default.
os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

if os.environ.get("JAXQUAD_COORDINATOR"):  # one of several processes (hosts): join them before any computation
    from .parallel import join_processes  # noqa: E402

    join_processes(os.environ["JAXQUAD_COORDINATOR"], os.environ["JAXQUAD_NUM_PROCESSES"], os.environ["JAXQUAD_PROCESS_ID"])

from .parallel import use_all_cpu_cores  # noqa: E402

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    use_all_cpu_cores(int(os.environ["JAXQUAD_CPU_DEVICES"]) if "JAXQUAD_CPU_DEVICES" in os.environ else None)

from . import so3  # noqa: E402
from .controllers.base import Measurement  # noqa: E402
from .controllers.state_feedback import StateFeedback, StateFeedbackGains, state_feedback_gains, thesis_gains  # noqa: E402
from .dynamics import PlantState, plant_vector_field  # noqa: E402
from .params import QuadrotorModel, make_model, mambo  # noqa: E402
from .reference import (  # noqa: E402
    InfeasiblePathError,
    Reference,
    UserPath,
    circle,
    hover,
    lemniscate,
    make_reference,
    reference_state,
)
from .scenario import Scenario, ScenarioError, load  # noqa: E402
from .simulate import LoopParams, Rollout, Simulation, rollout, simulate, simulate_batch  # noqa: E402

__all__ = [
    "InfeasiblePathError", "LoopParams", "Measurement", "PlantState", "QuadrotorModel", "Reference", "Rollout",
    "Scenario", "ScenarioError", "Simulation", "StateFeedback", "StateFeedbackGains", "UserPath", "circle", "hover",
    "lemniscate", "load", "make_model", "make_reference", "mambo", "plant_vector_field", "reference_state", "rollout",
    "simulate", "simulate_batch", "so3", "state_feedback_gains", "thesis_gains", "use_all_cpu_cores",
]  # fmt: skip
