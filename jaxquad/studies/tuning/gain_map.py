"""Unconstrained parameters theta <-> controller gains: every gain the map produces meets its conditions by
construction.

optax sees theta, a dict {name: array} with theta = 0 at the starting gains. A positive gain is g = g0 exp(theta)
(a step in theta is a relative change of the gain, whatever its size: K_omega ~ 1e-3 N m s beside k_rho ~ 1). The
observer gains keep L3 > 2 L2 / L1 (Sec. 5.2) by carrying the margin of one of them (observer_gains). k_inf stays
kinf_factor f_min / m with kinf_factor < 1 fixed, so the thrust stays positive (4.14).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.output_feedback import OutputFeedbackGains
from jaxquad.control.schedule import GainSchedule
from jaxquad.control.state_feedback import StateFeedbackGains
from jaxquad.core.errors import JaxquadError
from jaxquad.model.estimators import MAMBO_VALUES, EstimatorConstants

Array = jax.Array

TUNABLE = {
    "state": ("k_rho", "k_nu", "k0", "k1", "k2", "k3", "K_omega", "K_R"),
    "output": ("k_rho", "k_nu", "k0", "L1", "L2", "L3", "k1", "k2", "k3", "K_omega", "C_omega", "c_R", "c_omega"),
}
"""The names a tuning run may tune, by controller kind. K_omega, K_R, C_omega are diagonals: three parameters each.
With integral action ([controller] integral) k_int joins them (tunable)."""

INTEGRAL_GAIN = "k_int"
COUPLING_GAINS = ("k_c", "k_cv")
"""A formation's coupling gains (jaxquad.control.coupling): tunable where the scenario has a [formation]."""

ESTIMATOR_NAMES = tuple(MAMBO_VALUES)
"""The Mambo estimator's constants ([estimator]): tunable where the loop runs that estimator, each positive through
the exp map and accel_weight in (0, 1) through the logistic one (estimator_constants)."""

GROUPS = {"L": ("L1", "L2", "L3"), "k": ("k1", "k2", "k3")}
"""Shorthands accepted in `tune` and `freeze`."""

ELEMENTS = {"L1": ("L", 0), "L2": ("L", 1), "L3": ("L", 2), "k1": ("k", 0), "k2": ("k", 1), "k3": ("k", 2)}
"""Names that are one entry of a gain vector: (field, index)."""


def tunable(controller: dict, formation: bool = False, estimator: bool = False) -> tuple[str, ...]:
    """The names a tuning run or a sweep may change under a resolved [controller]: TUNABLE[kind], then k_int where
    there is integral action, then k_c, k_cv in a formation, then the estimator's constants where the loop runs the
    Mambo's estimator (named only: a tune without a list takes the gains alone)."""
    names = TUNABLE[controller["kind"]]
    names = names + (INTEGRAL_GAIN,) if controller.get("integral", "none") != "none" else names
    names = names + COUPLING_GAINS if formation else names
    return names + ESTIMATOR_NAMES if estimator else names


def expand(names, controller: dict, formation: bool = False, estimator: bool = False) -> tuple[str, ...]:
    """Names with the shorthands L, k expanded, checked against tunable(controller, formation, estimator), in that
    order.

    Raises:
        JaxquadError: an unknown name (the message lists the tunable ones).
    """
    allowed, kind = tunable(controller, formation, estimator), controller["kind"]
    out: set[str] = set()
    for name in names:
        members = GROUPS.get(name, (name,))
        unknown = [m for m in members if m not in allowed]
        if len(unknown) == 1 and unknown[0] in ESTIMATOR_NAMES:
            raise JaxquadError(
                f"{unknown[0]!r} is a constant of the Mambo's estimator: tuning it needs the sampled loop with "
                "[sampling] sensors = 'mambo'"
            )
        if unknown == [INTEGRAL_GAIN]:
            raise JaxquadError(
                f"gain {INTEGRAL_GAIN!r} needs integral action: set [controller] integral = 'altitude' or 'position'"
            )
        if len(unknown) == 1 and unknown[0] in COUPLING_GAINS:
            raise JaxquadError(f"gain {unknown[0]!r} couples a formation's drones: it needs a [formation] section")
        if unknown:
            raise JaxquadError(
                f"unknown gain {name!r} for controller kind {kind!r}; tunable: {list(allowed)} (or the groups "
                f"{[g for g in GROUPS if set(GROUPS[g]) <= set(allowed)]})"
            )
        out.update(members)
    return tuple(n for n in allowed if n in out)


def gain_value(gains, name: str) -> Array:
    """The value of one tunable name (a scalar, or a 3-vector for a diagonal; with a leading drone axis in a
    formation's gains)."""
    if name in ELEMENTS:
        field, i = ELEMENTS[name]
        return getattr(gains, field)[..., i]
    return getattr(gains, name)


def observer_gains(L0: Array, theta: dict, tuned: tuple[str, ...]) -> Array:
    """(L1, L2, L3) from their starting values L0 and theta, with L3 > 2 L2 / L1 whatever theta is.

    If L3 is tuned it carries the margin: L3 = 2 L2/L1 + (L3_0 - 2 L2_0/L1_0) exp(theta_L3), and L1, L2 are free.
    If L3 is fixed but L2 is tuned, L2 = (L1 L3 / 2) s with s in (0, 1) a logistic function of theta_L2. If only L1 is
    tuned, L1 = 2 L2/L3 + (L1_0 - 2 L2/L3) exp(theta_L1). theta = 0 gives L0 in every case.
    """
    L1_0, L2_0, L3_0 = L0[0], L0[1], L0[2]
    th = {n: theta.get(n, jnp.zeros((), L0.dtype)) for n in ("L1", "L2", "L3")}
    if "L3" in tuned:
        L1 = L1_0 * jnp.exp(th["L1"])
        L2 = L2_0 * jnp.exp(th["L2"])
        L3 = 2.0 * L2 / L1 + (L3_0 - 2.0 * L2_0 / L1_0) * jnp.exp(th["L3"])
    elif "L2" in tuned:
        L1 = L1_0 * jnp.exp(th["L1"])
        s0 = 2.0 * L2_0 / (L1_0 * L3_0)
        L2 = 0.5 * L1 * L3_0 * jax.nn.sigmoid(th["L2"] + jnp.log(s0 / (1.0 - s0)))
        L3 = L3_0
    else:
        L1 = 2.0 * L2_0 / L3_0 + (L1_0 - 2.0 * L2_0 / L3_0) * jnp.exp(th["L1"])
        L2, L3 = L2_0, L3_0
    return jnp.stack([L1, L2, L3])


class GainMap(eqx.Module):
    """theta -> gains: the starting gains with the tuned names replaced, every condition kept (module docstring)."""

    initial: StateFeedbackGains | OutputFeedbackGains
    """The gains at theta = 0 (a formation's: every drone's, a leading drone axis)."""
    tuned: tuple[str, ...] = eqx.field(static=True)
    """The tuned names, in TUNABLE order."""
    drones: int = eqx.field(static=True, default=0)
    """A formation's size: theta then scales every drone's gain by one factor (0: one drone)."""
    per_drone: bool = eqx.field(static=True, default=False)
    """A formation's gains tuned drone by drone: theta of each tuned name but the coupling gains has the drone axis
    ([tuning] per_drone)."""
    estimator: EstimatorConstants | None = None
    """The estimator's constants at theta = 0, where the tuned names include some (ESTIMATOR_NAMES)."""
    schedule: GainSchedule | None = None
    """The gain schedule at theta = 0 (every knot 0: its gains' factors are 1); theta of a scheduled name is its
    knots ([tuning] gain_schedule)."""

    def __check_init__(self):
        if not self.tuned:
            raise JaxquadError("nothing left to tune: every gain is frozen; name at least one in [tuning] tune")

    def theta0(self) -> dict[str, Array]:
        """theta at the starting gains: zeros shaped like each tuned value."""

        def one(name, a):
            return a if not self.drones or (self.per_drone and name not in COUPLING_GAINS) else a[0]

        theta = {n: jnp.zeros_like(one(n, gain_value(self.initial, n))) for n in self.gains}
        if self.schedule is not None:
            theta |= {n: jnp.zeros_like(y) for n, y in self.schedule.knots.items()}
        if self.estimator is not None:
            theta |= {n: jnp.zeros_like(getattr(self.estimator, n)) for n in self.tuned if n in ESTIMATOR_NAMES}
        return theta

    @property
    def gains(self) -> tuple[str, ...]:
        """The tuned names that are controller gains (the rest: the estimator's constants)."""
        return tuple(n for n in self.tuned if n not in ESTIMATOR_NAMES)

    def estimator_constants(self, theta: dict[str, Array]) -> EstimatorConstants | None:
        """The estimator's constants at theta: c0 exp(theta_c) for a noise covariance, and for accel_weight
        w0 sigmoid(theta_w + l) / sigmoid(l) with l = logit(w0), which is w0 exactly at theta = 0 and stays in (0, 1]
        (to rounding: w0 / sigmoid(l) is 1 within an ulp); None where none is tuned."""
        if self.estimator is None:
            return None
        c = self.estimator
        values = {}
        for name in self.tuned:
            if name == "accel_weight":
                w0 = c.accel_weight
                logit = jnp.log(w0 / (1.0 - w0))
                values[name] = w0 * jax.nn.sigmoid(theta[name] + logit) / jax.nn.sigmoid(logit)
            elif name in ESTIMATOR_NAMES:
                values[name] = getattr(c, name) * jnp.exp(theta[name])
        return eqx.tree_at(lambda e: [getattr(e, n) for n in values], c, list(values.values()))

    def __call__(self, theta: dict[str, Array]):
        g = self.initial
        fields: dict[str, Any] = {}
        scheduled = {} if self.schedule is None else self.schedule.knots
        if scheduled:
            assert self.schedule is not None
            fields["schedule"] = dataclasses.replace(self.schedule, knots={n: theta[n] for n in scheduled})
        for name in self.gains:
            if name in ELEMENTS or name not in theta or name in scheduled:
                continue
            g_n = getattr(g, name)
            fields[name] = g_n * jnp.broadcast_to(
                jnp.exp(theta[name]), g_n.shape
            )  # a formation: one factor, or each drone's
        if {"k1", "k2", "k3"} & set(self.tuned):
            zero = jnp.zeros(g.k.shape[:-1] if self.per_drone else (), g.k.dtype)
            factor = jnp.exp(jnp.stack([theta.get(n, zero) for n in ("k1", "k2", "k3")], axis=-1))
            fields["k"] = g.k * jnp.broadcast_to(factor, g.k.shape)
        if {"L1", "L2", "L3"} & set(self.tuned):
            assert isinstance(g, OutputFeedbackGains)  # observer gains are tunable under output feedback only
            fields["L"] = observer_gains(g.L, theta, self.tuned)
        return dataclasses.replace(g, **fields)


def gains_feasible(gains) -> Array:
    """Whether gains meet the conditions the checked constructors demand (state_feedback_gains,
    output_feedback_gains): every entry positive and finite, kinf_factor < 1, and L3 > 2 L2 / L1 where there is an
    observer. The map gives such gains for every finite theta; this counts what a search proposed. A schedule's knots
    are log factors: any finite value is feasible."""
    fields = [n for n in gains.__dataclass_fields__ if getattr(gains, n) is not None and n != "schedule"]
    leaves = [jnp.ravel(getattr(gains, n)) for n in fields]
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x) & (x > 0)) for x in leaves])) & jnp.all(gains.kinf_factor < 1)
    if getattr(gains, "schedule", None) is not None:
        ok = ok & jnp.all(jnp.stack([jnp.all(jnp.isfinite(y)) for y in gains.schedule.knots.values()]))
    if hasattr(gains, "L"):
        ok = ok & (gains.L[2] > 2.0 * gains.L[1] / gains.L[0])
    return ok


def gain_table(gains) -> dict[str, float | list[float]]:
    """The gains as [gains] keys of a scenario file (k_inf's factor lives under [controller]): paste-able TOML
    values."""
    return {
        name: np.asarray(getattr(gains, name)).tolist()
        for name in gains.__dataclass_fields__
        if name not in ("kinf_factor", "schedule") and getattr(gains, name) is not None
    }
