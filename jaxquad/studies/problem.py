"""What a study is given and what it declares: a built problem (jaxquad.app.scenario.Scenario is one), described here
as a Protocol so that the studies never import the configuration that builds it; and the scenario section a study
reads (Section), which the configuration checks without knowing the study."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import jax

from jaxquad.core.errors import JaxquadError
from jaxquad.core.keys import Key
from jaxquad.model.dynamics import PlantState
from jaxquad.model.initial_conditions import BatchSpec
from jaxquad.sim.fleet import Fleet
from jaxquad.sim.loop import Loop
from jaxquad.sim.settings import LoopParams, Sampling, Simulation

if TYPE_CHECKING:  # the studies import this module: their settings are named for the type checker alone
    from jaxquad.identification.prior import PlantPrior
    from jaxquad.studies.sweep import SweepSpec
    from jaxquad.studies.tuning.config import TuningConfig


class Problem(Protocol):
    """A closed loop to fly, its numbers and its starts, with the study sections that came with it. Its members are
    read-only (properties), so that a frozen dataclass (Scenario) is one."""

    @property
    def name(self) -> str: ...

    @property
    def resolved(self) -> dict:
        """The settings as plain values (what a study's output records and its checkpoints fingerprint)."""
        ...

    @property
    def controller(self) -> Any: ...

    @property
    def params(self) -> LoopParams: ...

    @property
    def initial(self) -> PlantState:
        """The nominal initial plant state."""
        ...

    @property
    def controller_initial(self) -> Any:
        """The controller's start where it has state and it is given (None: controller.init)."""
        ...

    @property
    def simulation(self) -> Simulation: ...

    @property
    def sampling(self) -> Sampling | None: ...

    @property
    def batch(self) -> BatchSpec | None:
        """How initial states are drawn around `initial` (None: the nominal start alone)."""
        ...

    @property
    def loop(self) -> Loop: ...

    @property
    def fleet(self) -> Fleet:
        """The drones flown: one, or a formation's N (their states on a leading drone axis)."""
        ...

    @property
    def plant_prior(self) -> PlantPrior | None:
        """The spread of an identified plant that tuning draws its members' plants from ([tuning] plant_from)."""
        ...

    def noise_keys(self) -> jax.Array:
        """One noise key per batch member."""
        ...

    def tuning(self, overrides: dict | None = None) -> TuningConfig:
        """The checked [tuning] settings (a TuningConfig) with overrides over them."""
        ...

    def sweep(self, section: dict | None = None) -> SweepSpec:
        """The checked [sweep] settings (a SweepSpec), `section` instead of the problem's own if given."""
        ...

    def convergence(self, overrides: dict | None = None) -> Any:
        """The checked [convergence] settings (a ConvergenceSpec): the defaults, the problem's own section over
        them, and overrides over both."""
        ...


@dataclasses.dataclass(frozen=True)
class Section:
    """An optional scenario section that a study reads, as the study declares it."""

    defaults: dict[str, Any]
    """Every key with its default (None: none; a dict: a sub-table of names, listed by `names`)."""
    check: Callable[[dict, dict], Any]
    """(the section as given, the scenario resolved so far) -> the study's checked settings; raises ValueError
    naming the key and the fix."""
    fill_defaults: bool = True
    """Whether the resolved scenario records the section with every default filled in (else as given)."""
    names: Callable[[], dict[str, dict[str, tuple[str, ...]]]] = lambda: {}
    """{sub-table: {variant: names it accepts}}, variant a controller or trajectory kind, or "" for all."""
    keys: dict[str, Key] = dataclasses.field(default_factory=dict)
    """The keys as the study declares them (jaxquad.core.keys), the source of their documentation; empty:
    jaxquad.app.keys describes them."""


def check_problem(problem, where: str) -> None:
    """JaxquadError unless problem is a built scenario (a Problem: jaxquad.load(...) gives one), for the public
    entry points of the studies."""
    if not all(hasattr(problem, a) for a in ("name", "controller", "params", "simulation", "tuning", "sweep")):
        raise JaxquadError(
            f"{where}: expected a scenario (jaxquad.load(PRESET or FILE.toml)), got {type(problem).__name__}"
        )
