"""Work refused before it starts: an estimate of a command's largest arrays against the memory this machine has free.

The estimate counts the numbers a rollout keeps per member and output sample, and under reverse mode the numbers it
stores per solver step; it leaves out XLA's working buffers, so it is a lower bound of what the command needs. It
runs in microseconds, before anything is drawn, traced or compiled.
"""

from __future__ import annotations

import os

from jaxquad.core.errors import JaxquadError
from jaxquad.sim.settings import FIXED_STEP_SOLVERS, Sampling, Simulation

SERIES_NUMBERS = 20
"""Numbers a rollout keeps per member and output sample without states: its series (jaxquad.sim.metrics.Series)
and the observer's diagnostics."""
STATE_NUMBERS = 80
"""Numbers a rollout with kept states adds per member and output sample: the plant's 18, the reference's 3, the
controller's and estimator's states and the last measurement."""
STEP_NUMBERS = 60
"""Numbers reverse mode stores per member and solver step (with per-step checkpointing: the step's carry)."""
BYTES = 8
"""float64."""
SHARE = 0.8
"""The most of the free memory a command may plan to fill."""
TEXT_BYTES = 25
"""A number written as text in a CSV or JSON table, with its separator (17 significant digits, sign and exponent)."""


def free_bytes() -> int | None:
    """The memory this machine has free (Linux: MemAvailable), else its physical memory; None where neither is known."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def solver_steps(simulation: Simulation, sampling: Sampling | None) -> int:
    """Steps a member takes over the flight: samples (sampled-data loop), fixed steps, or output samples (adaptive:
    its least)."""
    if sampling is not None:
        return round(simulation.duration / sampling.Ts)
    if simulation.solver in FIXED_STEP_SOLVERS:
        return round(simulation.duration / simulation.dt)
    return simulation.n_outputs


def rollout_numbers(simulation: Simulation, keep_states: bool, drones: int = 0) -> int:
    """Numbers one member's rollout returns (a formation's: every drone's)."""
    return max(drones, 1) * simulation.n_outputs * (SERIES_NUMBERS + (STATE_NUMBERS if keep_states else 0))


def gradient_numbers(simulation: Simulation, sampling: Sampling | None, drones: int = 0) -> int:
    """Numbers one member stores for value_and_grad: its series and, per solver step, its carry (a formation's:
    every drone's)."""
    return rollout_numbers(simulation, False, drones) + max(drones, 1) * STEP_NUMBERS * solver_steps(
        simulation, sampling
    )


def output_bytes(rows: int, numbers_per_row: int) -> int:
    """The bytes a study's files may take for `rows` rollouts of numbers_per_row numbers each, every number kept
    twice: in its progress file (float64) and in its CSV or JSON table (text)."""
    return rows * numbers_per_row * (BYTES + TEXT_BYTES)


def check_memory(what: str, members: int, numbers_per_member: int, fix: str, free: int | None = None) -> None:
    """Raise ValueError if members x numbers_per_member float64s exceed SHARE of the free memory.

    Args:
        what: the work, as the message names it (e.g. "simulate thesis-6.1: the batch of 100000").
        fix: what to change (named keys or flags).
        free: the free memory in bytes (default: free_bytes()).
    """
    free = free_bytes() if free is None else free
    need = members * numbers_per_member * BYTES
    if free is not None and need > SHARE * free:
        raise JaxquadError(
            f"{what} needs at least {_gib(need)} ({members} members x {numbers_per_member} numbers x {BYTES} bytes), "
            f"more than this machine has free ({_gib(free)}); {fix}"
        )


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"
