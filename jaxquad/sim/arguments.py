"""The checks at the edge of the public simulation functions: gains of the loop's own type and shapes, and starts
that are PlantStates of float64 arrays of the right shapes, with R on SO(3). They run before anything is traced, so
that a wrong argument is named in one JaxquadError instead of failing deep inside JAX. Traced values (a caller's own
jit or grad) are checked by shape and dtype alone."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.model.dynamics import PlantState

SO3_TOLERANCE = 1e-6
"""How far a start's R may be from a rotation: max |R^T R - I| and |det R - 1| [-]."""
SHAPES = {"rho": (3,), "nu": (3,), "R": (3, 3), "omega": (3,), "w": (4,)}
"""A PlantState's fields and the shape of one drone's."""


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_gains(gains, like, where: str = "gains") -> None:
    """gains must be of like's type (the controller's gains pytree) with like's shapes, or with the same extra
    leading (batch) axes on every leaf.

    Raises:
        JaxquadError: another type (a dict, None, the other controller's gains) or another shape, named.
    """
    if type(gains) is not type(like):
        raise JaxquadError(
            f"{where}: expected {type(like).__name__} (the loop's controller takes these; build them with "
            f"jaxquad.{_builder(like)}), got {type(gains).__name__}"
        )
    if jax.tree.structure(gains) != jax.tree.structure(like):  # type: ignore[operator]  # PyTreeDef has __eq__
        raise JaxquadError(f"{where}: its fields hold other kinds of value than the loop's {type(like).__name__}")
    extra = None
    for path, leaf, ref in zip(
        jax.tree_util.tree_flatten_with_path(gains)[0], jax.tree.leaves(gains), jax.tree.leaves(like), strict=True
    ):
        name = jax.tree_util.keystr(path[0]).lstrip(".")
        shape, want = tuple(jnp.shape(leaf)), tuple(jnp.shape(ref))
        lead = len(shape) - len(want)
        if lead < 0 or shape[lead:] != want or (extra is not None and shape[:lead] != extra):
            raise JaxquadError(
                f"{where}.{name} has shape {shape}, the loop's has {want}"
                + (f" (batched as {extra})" if extra else "")
                + f": give {type(like).__name__} of the loop's shapes"
            )
        extra = shape[:lead]
        if _concrete(leaf) and not np.all(np.isfinite(np.asarray(leaf, dtype=float))):
            raise JaxquadError(f"{where}.{name} = {np.asarray(leaf).tolist()} is not finite")


def _builder(like) -> str:
    name = type(like).__name__
    return {"StateFeedbackGains": "state_feedback_gains(...)", "OutputFeedbackGains": "output_feedback_gains(...)"}.get(
        name, f"{name}(...)"
    )


def check_states(x0, batched: bool, drones: int = 0, where: str = "x0") -> None:
    """x0 must be a PlantState of float64 arrays of one drone's shapes, behind one leading batch axis if batched and
    a drone axis of `drones` for a formation (the same for every field), with each R on SO(3) within SO3_TOLERANCE.

    Raises:
        JaxquadError: anything else, naming the field and the fix.
    """
    if not isinstance(x0, PlantState):
        raise JaxquadError(
            f"{where}: expected a PlantState (jaxquad.PlantState(rho=, nu=, R=, omega=)), got {type(x0).__name__}"
        )
    batch = None
    axes = ("B",) * batched + (drones,) * bool(drones)
    for name, want in SHAPES.items():
        leaf = getattr(x0, name)
        if leaf is None:
            continue
        shape = tuple(jnp.shape(leaf))
        lead = shape[: max(len(shape) - len(want), 0)]
        if shape[len(lead) :] != want or len(lead) != len(axes) or (drones and lead[-1] != drones):
            form = "(" + ", ".join(map(str, (*axes, *want))) + ")"
            fix = " (a batch: stack the starts, or use simulate for one)" if batched else ""
            raise JaxquadError(f"{where}.{name} has shape {shape}; expected {form}{fix}")
        if batch is not None and lead != batch:
            raise JaxquadError(f"{where}.{name} has a batch of {lead[0]}, {where}.rho one of {batch[0]}")
        batch = lead
        if jnp.result_type(leaf) != jnp.float64:
            raise JaxquadError(
                f"{where}.{name} is {jnp.result_type(leaf)}; the loop runs in float64: give float64 arrays "
                "(jnp.asarray(..., dtype=jnp.float64))"
            )
    if _concrete(x0.R):
        R = np.asarray(x0.R).reshape(-1, 3, 3)
        gap = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
        gap = np.maximum(gap, np.abs(np.linalg.det(R) - 1.0))
        worst = int(np.argmax(gap))
        if not gap[worst] <= SO3_TOLERANCE:
            member = f"[{worst}]" if batched else ""
            raise JaxquadError(
                f"{where}.R{member} is not a rotation (max |R^T R - I|, |det R - 1| = {gap[worst]:.3g} > "
                f"{SO3_TOLERANCE:g}); give R on SO(3), e.g. jaxquad.so3.exp of a rotation vector"
            )
