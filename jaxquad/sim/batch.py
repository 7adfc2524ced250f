"""The jit boundary: one rollout or a batch, split over the local devices (jaxquad.core.parallel) and vmapped within
each. Shared gains and plant are given to every member as its own copy (LoopParams.split), so that a gradient with
respect to them takes the fast path."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax

from jaxquad.control.formation import FormationController
from jaxquad.core.errors import JaxquadError
from jaxquad.core.parallel import sharded_vmap
from jaxquad.core.programs import in_dtype
from jaxquad.model.dynamics import PlantState
from jaxquad.sim.arguments import check_gains, check_states
from jaxquad.sim.loop import Loop
from jaxquad.sim.rollout import Observer, Rollout, make_loop, rollout
from jaxquad.sim.settings import Hardware, LoopParams, Sampling, Simulation

Array = jax.Array


def batch_rollout(
    loop: Loop,
    params: LoopParams,
    x0: PlantState,
    *,
    keys: Array | None = None,
    c0: Any = None,
    params_batched: bool = False,
    keep_states: bool = False,
    observer: Observer | None = None,
) -> Rollout:
    """A batch of runs of `loop` (traceable; jit it at the edge): x0, and keys and c0 if given, carry a leading batch
    axis; params too if params_batched."""
    axis = lambda leaf: None if leaf is None else 0  # noqa: E731
    fly = lambda p, x, k, c: rollout(loop, p, x, c0=c, key=k, keep_states=keep_states, observer=observer)  # noqa: E731
    if params_batched:
        return sharded_vmap(fly, (params, x0, keys, c0), (0, 0, axis(keys), axis(c0)))

    def fn(own, shared, x, k, c):
        return fly(LoopParams.join(own, shared), x, k, c)

    return sharded_vmap(fn, (*params.split(x0.rho.shape[0]), x0, keys, c0), (0, None, 0, axis(keys), axis(c0)))


@eqx.filter_jit
def run_batch(
    loop: Loop,
    params: LoopParams,
    x0: PlantState,
    keys: Array | None = None,
    *,
    c0: Any = None,
    params_batched: bool = False,
    keep_states: bool = False,
    observer: Observer | None = None,
) -> Rollout:
    """batch_rollout, jit-compiled (the compiled program is reused for equal shapes and settings); keys positional,
    as Scenario.rollout_arguments gives them."""
    return batch_rollout(
        loop, params, x0, keys=keys, c0=c0, params_batched=params_batched, keep_states=keep_states, observer=observer
    )


def _checked(controller, params: LoopParams, x0: PlantState, batched: bool, params_batched: bool = False) -> None:
    """The public functions' arguments, checked before anything is traced (jaxquad.sim.arguments)."""
    if not isinstance(params, LoopParams):
        raise JaxquadError(
            f"params: expected LoopParams (a scenario's .params, or LoopParams(gains=, plant=, model=, reference=)), "
            f"got {type(params).__name__}"
        )
    drones = int(controller.A.shape[0]) if isinstance(controller, FormationController) else 0
    check_states(x0, batched, drones)
    if params_batched and batched:
        return
    check_gains(params.gains, params.gains, "params.gains")


def _edge(batched: bool) -> Callable:
    """The public function of a jitted one: its controller, params and x0 checked (_checked) before the call and
    before `.lower(...)`, so that a wrong argument is named before JAX traces anything; with [simulation] dtype
    float32, traced and run on its arguments narrowed with JAX's 64-bit types off (in_dtype)."""

    def wrap(jitted):
        signature = inspect.signature(jitted)

        def edge(method, args, kwargs):
            a = signature.bind(*args, **kwargs).arguments
            _checked(a["controller"], a["params"], a["x0"], batched, bool(a.get("params_batched", False)))
            return in_dtype(a["sim"].dtype, method, args, kwargs)

        @functools.wraps(jitted)
        def call(*args, **kwargs):
            return edge(jitted, args, kwargs)

        def lower(*args, **kwargs):
            return edge(jitted.lower, args, kwargs)

        call.lower = lower  # type: ignore[attr-defined]
        return call

    return wrap


@_edge(batched=False)
@eqx.filter_jit
def simulate(
    controller, sim: Simulation, params: LoopParams, x0: PlantState, *, c0: Any = None, observer: Observer | None = None
) -> Rollout:
    """One continuous-time rollout, jit-compiled.

    Raises:
        JaxquadError: params that are not LoopParams, or x0 not one start of float64 arrays with R on SO(3).
    """
    return rollout(make_loop(controller, sim), params, x0, c0=c0, observer=observer)


@_edge(batched=True)
@eqx.filter_jit
def simulate_batch(
    controller,
    sim: Simulation,
    params: LoopParams,
    x0: PlantState,
    *,
    params_batched: bool = False,
    keep_states: bool = False,
    c0: Any = None,
    observer: Observer | None = None,
) -> Rollout:
    """A batch of continuous-time rollouts (batch_rollout), jit-compiled.

    Raises:
        JaxquadError: params that are not LoopParams, or x0 not a batch of float64 starts with R on SO(3).
    """
    return batch_rollout(
        make_loop(controller, sim),
        params,
        x0,
        c0=c0,
        params_batched=params_batched,
        keep_states=keep_states,
        observer=observer,
    )


@_edge(batched=True)
@eqx.filter_jit
def simulate_sampled_batch(
    controller,
    sim: Simulation,
    sampling: Sampling,
    params: LoopParams,
    hardware: Hardware,
    x0: PlantState,
    keys: Array,
    *,
    params_batched: bool = False,
    keep_states: bool = False,
    c0: Any = None,
    observer: Observer | None = None,
) -> Rollout:
    """A batch of sampled-data runs (one noise stream per member in keys; batch_rollout), jit-compiled.

    Raises:
        JaxquadError: params that are not LoopParams, or x0 not a batch of float64 starts with R on SO(3).
    """
    return batch_rollout(
        make_loop(controller, sim, sampling, hardware),
        params,
        x0,
        keys=keys,
        c0=c0,
        params_batched=params_batched,
        keep_states=keep_states,
        observer=observer,
    )
