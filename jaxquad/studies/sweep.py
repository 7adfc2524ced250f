"""Sweeps: a grid or random set of points over gains, trajectory parameters and initial-condition spreads, each
point flown from a batch of initial conditions, in chunks of a fixed size (one compiled program, bounded memory),
resumable, aggregated per point.

A sweep file is a scenario TOML with a [sweep] section:

    [sweep]
    kind = "grid"              # or "random"
    chunk = 4096               # rollouts per compiled call
    [sweep.gains]
    k_rho = [0.5, 1.0, 1.8]    # grid: the values of each name (the grid is their product)
    k_nu = {low = 0.2, high = 3.0, log = true}   # random: a range (with points = N and seed = S in [sweep])
    [sweep.trajectory]
    rate = [0.5, 1.0]          # a scalar of the [trajectory] (TRAJECTORY_PARAMETERS)
    [sweep.initial]
    attitude = [0.1, 0.3, 0.6] # a spread of [batch]: position, velocity, attitude, rate

Gain names are those of jaxquad.studies.tuning.gain_map.tunable (k_int with integral action). A diagonal (K_omega,
K_R, C_omega) sweeps a factor on the scenario's diagonal; every other name sets the value itself. The table's columns
name the trajectory and initial parameters "trajectory.NAME" and "initial.NAME". A trajectory point gets its own
f_min (so k_inf follows it, (4.14)) and, for output feedback, its own estimator start; an initial spread scales the
batch's unit offsets, so every spread flies the same directions.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.core.files import atomic
from jaxquad.core.keys import (
    Check,
    Key,
    check,
    choice,
    declared,
    defaults,
    derived,
    key,
    non_negative_integer,
    positive_integer,
    rule,
)
from jaxquad.core.parallel import batch_mesh, sharded_vmap
from jaxquad.model.dynamics import PlantState
from jaxquad.model.feasibility import MARGIN
from jaxquad.model.initial_conditions import SPREADS, perturb, unit_offsets
from jaxquad.model.reference import (
    Circle,
    Hover,
    InfeasiblePathError,
    Lemniscate,
    Reference,
    check_feasible,
    thrust_min,
)
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.loop import Loop, control_args
from jaxquad.sim.metrics import over_survivors, pooled
from jaxquad.sim.rollout import rollout
from jaxquad.sim.settings import LoopParams
from jaxquad.studies import checkpoints
from jaxquad.studies.chunks import fly_in_chunks
from jaxquad.studies.problem import Problem, Section, check_problem
from jaxquad.studies.tuning.gain_map import COUPLING_GAINS, ELEMENTS, TUNABLE, expand, gain_value, tunable

KINDS = ("grid", "random")
TABLES = ("gains", "trajectory", "initial")
"""[sweep]'s sub-tables, each of names and their values."""
DIAGONALS = ("K_omega", "K_R", "C_omega")
"""Names whose sweep value is a factor on the scenario's diagonal."""
TRAJECTORY_PARAMETERS: dict[str, dict[str, tuple[str, int | None, str]]] = {
    "circle": {
        "radius": ("radius", None, "nonnegative"),
        "rate": ("rate", None, "positive"),
        "altitude": ("altitude", None, "finite"),
        "z_amplitude": ("z_amplitude", None, "nonnegative"),
        "center_x": ("center", 0, "finite"),
        "center_y": ("center", 1, "finite"),
    },
    "lemniscate": {
        "radius": ("radius", None, "nonnegative"),
        "rate": ("rate", None, "positive"),
        "altitude": ("altitude", None, "finite"),
        "center_x": ("center", 0, "finite"),
        "center_y": ("center", 1, "finite"),
    },
    "hover": {
        "position_x": ("point", 0, "finite"),
        "position_y": ("point", 1, "finite"),
        "position_z": ("point", 2, "finite"),
    },
}
"""[sweep.trajectory] names by [trajectory] kind: (the path's field, its entry or None, the values allowed)."""
PATH_KINDS: dict[type, str] = {Circle: "circle", Lemniscate: "lemniscate", Hover: "hover"}
BOUNDS = {
    "positive": (lambda v: v > 0, "> 0"),
    "nonnegative": (lambda v: v >= 0, ">= 0"),
    "finite": (lambda v: True, "finite"),
}
PREFIXES = {"trajectory": "trajectory.", "initial": "initial."}
PERCENTILES = (50, 90)
METRICS = ("mean_position_error", "settling_time", "max_position_error")
FORMATION_METRICS = ("mean_formation_error", "min_distance")
"""What a formation's sweep reports besides METRICS (of its drones pooled: jaxquad.sim.metrics.pooled)."""


def columns(names: tuple[str, ...], group: str) -> tuple[tuple[int, str], ...]:
    """(column index, bare name) of the swept columns of one group: "gains", "trajectory" or "initial"."""
    if group == "gains":
        return tuple((i, n) for i, n in enumerate(names) if "." not in n)
    prefix = PREFIXES[group]
    return tuple((i, n[len(prefix) :]) for i, n in enumerate(names) if n.startswith(prefix))


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A checked [sweep]: the columns swept (gain names, "trajectory.NAME", "initial.NAME") and the (points,
    columns) table of their values."""

    kind: str
    names: tuple[str, ...]
    values: np.ndarray
    chunk: int


def _table(name: str) -> Check:
    """A check: a table (the message names it [sweep.NAME])."""
    return rule(lambda v: isinstance(v, dict), f"[sweep.{name}] must be a table of names and values, got {{value!r}}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class SweepSettings:
    """The [sweep] keys, declared (jaxquad.core.keys): each field its own, `tables` the sub-tables. Never built:
    sweep_spec checks a [sweep] table against the declaration and builds a SweepSpec."""

    kind: str = key(
        "grid",
        type="string",
        check=choice(KINDS),
        doc='"grid" (the product of all axes) | "random" (`points` draws of all ranges).',
    )
    chunk: int = key(
        4096,
        type="integer",
        check=positive_integer,
        doc="Rollouts per compiled call: memory stays bounded whatever the sweep's size.",
    )
    points: int = key(64, type="integer", check=positive_integer, doc='kind = "random": number of points.')
    seed: int = key(0, type="integer", check=non_negative_integer, doc='kind = "random": seed of the draws.')
    tables: dict[str, dict] = derived(
        gains=Key(
            default={},
            type="table",
            check=_table("gains"),
            doc="Gains to sweep: a list of values (grid) or {low, high, log} (random). A diagonal (K_omega, K_R, "
            "C_omega) sweeps a factor on the scenario's diagonal; every other name sets the value.",
        ),
        trajectory=Key(
            default={},
            type="table",
            check=_table("trajectory"),
            doc="Scalars of [trajectory] to sweep (table columns `trajectory.NAME`); each point is checked for "
            "feasibility and gets its own f_min.",
        ),
        initial=Key(
            default={},
            type="table",
            check=_table("initial"),
            doc="Spreads of [batch] to sweep (columns `initial.NAME`); needs a [batch].",
        ),
    )
    """The sub-tables (TABLES), each {name: its values or range}."""


SWEEP_KEYS = declared(SweepSettings)
"""Every [sweep] key, as SweepSettings declares it (the sub-tables' descriptions are those of their sections)."""
SWEEP_DEFAULTS = defaults(SWEEP_KEYS)
"""Every [sweep] key with its default (a sub-table: empty)."""


def _axis(table: str, name: str, value, kind: str, bound: str, rng, points: int) -> np.ndarray:
    """The values of one swept name: a grid axis, or `points` random draws from its range; checked against bound."""
    ok, wanted = BOUNDS[bound]
    if kind == "grid":
        v = np.asarray(value, dtype=np.float64).ravel()
        if v.size == 0:
            raise JaxquadError(f"[sweep.{table}] {name} = [] is an empty grid axis: give at least one value")
    else:
        if not (isinstance(value, dict) and {"low", "high"} <= set(value) and set(value) <= {"low", "high", "log"}):
            raise JaxquadError(
                f"[sweep.{table}] {name} must be {{low = ..., high = ..., log = true|false}} for a random "
                f"sweep, got {value!r}"
            )
        lo, hi, log = float(value["low"]), float(value["high"]), bool(value.get("log", False))
        if not (lo <= hi and (lo > 0 or not log)):
            raise JaxquadError(
                f"[sweep.{table}] {name}: need low <= high (and low > 0 with log = true), got low = {lo}, high = {hi}"
            )
        u = rng.uniform(size=points)
        v = lo * (hi / lo) ** u if log else lo + (hi - lo) * u
    bad = v[~(np.isfinite(v) & ok(v))]
    if bad.size:
        raise JaxquadError(
            f"[sweep.{table}] {name} = {bad[0]:g}: every value must be {wanted}"
            + (" (gains are positive and finite)" if table == "gains" else "")
        )
    return v


def sweep_spec(
    section: dict, controller: dict, trajectory_kind: str = "circle", batch: bool = True, formation: bool = False
) -> SweepSpec:
    """SweepSpec from a [sweep] table, for a scenario of the given resolved [controller] and trajectory kind, with or
    without a [batch] (whose spreads [sweep.initial] sweeps), a formation or one drone: each key's own check
    (SweepSettings), then those of the sub-tables' names and values.

    Raises:
        JaxquadError: an unknown key, gain or parameter, a value its key refuses (SweepSettings), an empty sweep or
            grid axis, a value out of range or a bad range.
    """
    unknown = sorted(set(section) - set(SWEEP_DEFAULTS))
    if unknown:
        raise JaxquadError(f"unknown key(s) {unknown} in [sweep]; allowed: {sorted(SWEEP_DEFAULTS)}")
    s = {**SWEEP_DEFAULTS, **section}
    check(SWEEP_KEYS, "[sweep]", s)
    if not any(s[table] for table in TABLES):
        raise JaxquadError(
            "[sweep.gains] is empty (and so are [sweep.trajectory] and [sweep.initial]): give at least "
            "one name and its values, e.g. k_rho = [1.0, 1.8]"
        )
    for name in s["gains"]:
        if name not in tunable(controller, formation):
            raise JaxquadError(
                f"unknown gain {name!r} in [sweep.gains] for controller kind {controller['kind']!r}"
                + (" (k_int needs [controller] integral)" if name == "k_int" else "")
                + (" (it couples a formation: it needs [formation])" if name in COUPLING_GAINS else "")
                + f"; sweepable: {list(tunable(controller, formation))}"
            )
    if formation and s["trajectory"]:
        raise JaxquadError(
            "[sweep.trajectory] moves one drone's path; a formation's drones each fly their own offset "
            "path: sweep gains or [sweep.initial] instead"
        )
    allowed = TRAJECTORY_PARAMETERS[trajectory_kind]
    for name in s["trajectory"]:
        if name not in allowed:
            raise JaxquadError(
                f"unknown parameter {name!r} in [sweep.trajectory] for [trajectory] kind "
                f"{trajectory_kind!r}; sweepable: {list(allowed)}"
            )
    for name in s["initial"]:
        if name not in SPREADS:
            raise JaxquadError(
                f"unknown parameter {name!r} in [sweep.initial]; sweepable: the [batch] spreads {list(SPREADS)}"
            )
    if s["initial"] and not batch:
        raise JaxquadError("[sweep.initial] sweeps the spreads of [batch]: add a [batch] section (size = ...)")
    entries = [("gains", n, n, "positive") for n in expand(s["gains"], controller, formation)]
    entries += [("trajectory", n, PREFIXES["trajectory"] + n, allowed[n][2]) for n in s["trajectory"]]
    entries += [("initial", n, PREFIXES["initial"] + n, "nonnegative") for n in s["initial"]]
    rng = np.random.default_rng(s["seed"])
    axes = [_axis(t, n, s[t][n], s["kind"], bound, rng, s["points"]) for t, n, _, bound in entries]
    values = np.array(list(itertools.product(*axes)) if s["kind"] == "grid" else np.stack(axes, -1), dtype=np.float64)
    return SweepSpec(kind=s["kind"], names=tuple(col for _, _, col, _ in entries), values=values, chunk=s["chunk"])


def _check_section(given: dict, resolved: dict) -> SweepSpec:
    return sweep_spec(
        given,
        resolved["controller"],
        resolved["trajectory"]["kind"],
        batch="batch" in resolved,
        formation="formation" in resolved,
    )


SECTION = Section(
    defaults=SWEEP_DEFAULTS,
    check=_check_section,
    fill_defaults=False,
    names=lambda: {
        "gains": {kind: tunable({"kind": kind, "integral": "position"}) for kind in TUNABLE}
        | {"formation": COUPLING_GAINS},
        "trajectory": {k: tuple(v) for k, v in TRAJECTORY_PARAMETERS.items()},
        "initial": {"": SPREADS},
    },
    keys=SWEEP_KEYS,
)
"""[sweep] as the configuration sees it (jaxquad.app.schema): recorded as given, its keys and its sub-tables' names
by kind (described in jaxquad.app.keys)."""


def with_gains(gains, names: tuple[str, ...], row: jax.Array):
    """gains with each gain name of names set to its value in row (a diagonal scaled by it); other columns ignored."""
    updates: dict[str, Any] = {}
    for name, v in zip(names, row, strict=True):
        if "." in name:
            continue
        if name in ELEMENTS:
            field, i = ELEMENTS[name]
            # every drone's, in a formation
            updates[field] = updates.get(field, getattr(gains, field)).at[..., i].set(v)
        elif name in DIAGONALS:
            updates[name] = gain_value(gains, name) * v
        else:
            updates[name] = jnp.broadcast_to(v, jnp.shape(getattr(gains, name)))  # every drone's, in a formation
    if not updates:
        return gains
    return eqx.tree_at(lambda g: [getattr(g, f) for f in updates], gains, list(updates.values()))


def with_path(path, trajectory: tuple[tuple[int, str], ...], row: jax.Array):
    """The path with each (column, trajectory name) of `trajectory` set to its value in row."""
    updates: dict[str, jax.Array] = {}
    for i, name in trajectory:
        field, entry, _ = TRAJECTORY_PARAMETERS[PATH_KINDS[type(path)]][name]
        value = jnp.asarray(row[i], getattr(path, field).dtype)
        updates[field] = value if entry is None else updates.get(field, getattr(path, field)).at[entry].set(value)
    if not updates:
        return path
    return eqx.tree_at(lambda p: [getattr(p, f) for f in updates], path, list(updates.values()))


def with_point(params: LoopParams, names: tuple[str, ...], row: jax.Array, horizon: float) -> LoopParams:
    """The loop's parameters at one sweep point: its gains, and its path with that path's own f_min."""
    reference = params.reference
    trajectory = columns(names, "trajectory")
    if trajectory:
        path = with_path(reference.path, trajectory, row)
        reference = Reference(path=path, f_min=jnp.asarray(thrust_min(path, params.model, horizon)), horizon=horizon)
    return LoopParams(
        gains=with_gains(params.gains, names, row), plant=params.plant, model=params.model, reference=reference
    )


def check_points(scenario: Problem, spec: SweepSpec) -> None:
    """Every point flyable: L3 > 2 L2 / L1 where an observer gain is swept (Sec. 5.2), and a feasible path (f_r > 0,
    r33 > -1 over the horizon, as check_feasible) where a trajectory parameter is; else a ValueError naming the
    point."""
    gains, name = scenario.params.gains, lambda row: dict(zip(spec.names, row.tolist(), strict=True))  # noqa: E731
    if {"L1", "L2", "L3"} & set(spec.names):
        for row in spec.values:
            L1, L2, L3 = np.asarray(with_gains(gains, spec.names, jnp.asarray(row)).L)
            if not L3 > 2 * L2 / L1:
                raise JaxquadError(
                    f"the point {name(row)} violates L3 > 2 L2 / L1 ({L3:g} <= {2 * L2 / L1:g}); narrow the L ranges"
                )
    trajectory = columns(spec.names, "trajectory")
    if not trajectory:
        return
    path, model, horizon = scenario.params.reference.path, scenario.params.model, scenario.simulation.duration
    ex = jax.jit(jax.vmap(lambda row: with_path(path, trajectory, row).extremes(model, horizon)))(spec.values)
    thrust, tilt = np.asarray(ex.f_min) / float(model.m * model.g), np.asarray(ex.tilt_min)
    bad = np.flatnonzero(~np.isfinite(thrust) | ~np.isfinite(tilt) | (thrust <= MARGIN) | (tilt <= MARGIN))
    if bad.size:
        row = spec.values[bad[0]]
        try:
            check_feasible(with_path(path, trajectory, jnp.asarray(row)), model, horizon)
        except InfeasiblePathError as e:
            raise InfeasiblePathError(f"the sweep point {name(row)}: {e}") from None


def spreads_at(spreads: jax.Array, names: tuple[str, ...], row: jax.Array) -> jax.Array:
    """The [batch] spreads (SPREADS order) at one point: the swept ones from row, the others as given."""
    swept = {n: i for i, n in columns(names, "initial")}
    return jnp.stack([row[swept[n]] if n in swept else spreads[j] for j, n in enumerate(SPREADS)])


class SweepBase(eqx.Module):
    """What every rollout of a sweep shares."""

    loop: Loop
    params: LoopParams
    """The nominal loop's numbers; each point replaces some gains or path parameters (with_point)."""
    nominal: PlantState
    """The nominal start, which each member's offset moves."""
    spreads: jax.Array
    """The [batch] spreads, SPREADS order (zeros without [batch])."""
    c0: Any
    """The controller's start (None: controller.init)."""
    c0_given: tuple[str, ...] = eqx.field(static=True)
    """The fields of c0 that the scenario gives; the others follow each point's path."""


@eqx.filter_jit
def sweep_chunk(base: SweepBase, names: tuple[str, ...], rows, offsets, keys, mesh=None):
    """Metrics of one chunk of rollouts: member i flies the point rows[i] from the nominal start moved by offsets[i]
    (unit-ball offsets (4, 3), scaled by the point's spreads), with keys[i] as its noise key if given; the chunk split
    over mesh's devices (default: all local devices)."""
    new_path = bool(columns(names, "trajectory"))
    controller, c0 = base.loop.controller, base.c0

    def one(row, offset, key):
        p = with_point(base.params, names, row, base.loop.sim.duration)
        x = base.loop.fleet.each(perturb, (0, 0, None))(base.nominal, offset, spreads_at(base.spreads, names, row))
        c = c0
        if c0 is not None and new_path:  # build()'s estimator start, for this point's path
            c = controller.init(control_args(p), exact_measurement(jnp.zeros(()), base.nominal))
            if base.c0_given:
                given = base.c0_given
                c = eqx.tree_at(lambda e: [getattr(e, k) for k in given], c, [getattr(c0, k) for k in given])
        r = rollout(base.loop, p, x, c0=c, key=key, keep_states=False)
        if r.formation is None:
            return {k: getattr(r.metrics, k) for k in (*METRICS, "diverged")}
        m = pooled(r.metrics)  # a formation's drones pooled, and its own measures
        return {k: getattr(m, k) for k in (*METRICS, "diverged")} | {
            k: getattr(r.formation, k) for k in FORMATION_METRICS
        }

    return sharded_vmap(one, (rows, offsets, keys), (0, 0, None if keys is None else 0), mesh=mesh)


def _fingerprint(resolved: dict, spec: SweepSpec, chunk: int) -> str:
    """A hash of what decides a sweep's numbers and their order: the scenario, the points and the chunk size."""
    settings = {"scenario": resolved, "kind": spec.kind, "names": spec.names, "chunk": chunk}
    return checkpoints.fingerprint(settings, spec.values)[:16]


def sweep_base(scenario: Problem) -> SweepBase:
    """What every rollout of a sweep of scenario shares (sweep_chunk's base)."""
    dtype = scenario.initial.rho.dtype
    spreads = jnp.asarray(scenario.batch.spreads if scenario.batch else (0.0,) * len(SPREADS), dtype)
    c0 = scenario.controller_initial
    given = (
        () if c0 is None else tuple(f.name for f in dataclasses.fields(c0) if f.name in scenario.resolved["initial"])
    )
    return SweepBase(
        loop=scenario.loop, params=scenario.params, nominal=scenario.initial, spreads=spreads, c0=c0, c0_given=given
    )


def sweep(
    scenario: Problem,
    spec: SweepSpec | dict | None = None,
    *,
    out: str | None = None,
    resume: bool = False,
    progress: bool = True,
    devices: int | None = None,
    overwrite: bool = False,
) -> dict:
    """Run a sweep of scenario from Python: spec is a [sweep] table as a dict (the same keys and checks as in a
    scenario file), a SweepSpec, or None for the scenario's own [sweep]. Returns what sweep.json holds (run_sweep):
    {"scenario" (resolved), "names" (the swept columns), "kind", "base_point" (the scenario's own value of each
    column), "points" (one row per point: "point", each column's value, "members", "diverged", and METRIC_mean,
    METRIC_max, METRIC_p50 and METRIC_p90 of each metric over the members that did not diverge), "timing"}.

    Raises:
        ScenarioError: a bad [sweep] key or value, or no [sweep] anywhere.
    """
    check_problem(scenario, "sweep")
    if not isinstance(spec, SweepSpec):
        spec = scenario.sweep(spec)
    return run_sweep(scenario, spec, out, resume=resume, progress=progress, devices=devices, overwrite=overwrite)


def run_sweep(
    scenario: Problem,
    spec: SweepSpec,
    out: str | None,
    resume: bool = False,
    progress: bool = True,
    devices: int | None = None,
    overwrite: bool = False,
) -> dict:
    """Fly every (point, member) pair, chunk by chunk, each chunk split over the first `devices` JAX devices
    (default: all, of every process after jax.distributed); progress (per-rollout metrics, chunks done) is saved to
    OUT/progress.npz after each chunk (out = None: nowhere), and `resume` continues from it (`overwrite` deletes it
    first; without either, a progress file there is refused). Returns the per-point summary document."""
    check_points(scenario, spec)
    B = 1 if scenario.batch is None else scenario.batch.size
    dtype = scenario.initial.rho.dtype
    n = scenario.fleet.size  # a formation's drones are each moved on their own
    offsets_all = (
        unit_offsets(scenario.batch.seed, B * max(n, 1), dtype)
        if scenario.batch
        else jnp.zeros((max(n, 1), len(SPREADS), 3), dtype)
    )
    if n:
        offsets_all = offsets_all.reshape(-1, n, len(SPREADS), 3)
    keys_all = None if scenario.sampling is None else scenario.noise_keys()
    total = spec.values.shape[0] * B
    chunk = min(spec.chunk, total)  # a sweep smaller than one chunk flies no padding
    metrics = METRICS + (FORMATION_METRICS if n else ())
    results = {k: np.full(total, np.nan) for k in metrics} | {"diverged": np.zeros(total, bool)}
    base = sweep_base(scenario)
    available = jax.devices()  # every process's, once jax.distributed is initialised
    if devices is not None and not 1 <= devices <= len(available):
        raise JaxquadError(f"devices = {devices}: there are {len(available)} JAX devices; choose 1 to {len(available)}")
    mesh = batch_mesh(available[:devices])

    def chunk_arguments(c):
        flat = np.arange(c * chunk, (c + 1) * chunk) % total
        point, member = flat // B, flat % B
        keys = None if keys_all is None else keys_all[member]
        return flat, (base, spec.names, jnp.asarray(spec.values[point]), offsets_all[member], keys, mesh)

    timing = fly_in_chunks(
        sweep_chunk,
        chunk_arguments,
        total,
        chunk,
        results,
        out,
        _fingerprint(scenario.resolved, spec, chunk),
        resume,
        "sweep",
        scenario.name,
        progress,
        overwrite,
        dtype=scenario.simulation.dtype,
    )
    return point_rows(scenario, spec, results, B) | {"timing": timing}


def base_point(scenario, spec: SweepSpec) -> dict[str, float]:
    """The scenario's own value of each swept column (a diagonal's factor: 1)."""
    out = {}
    for _, n in columns(spec.names, "gains"):
        out[n] = 1.0 if n in DIAGONALS else float(np.asarray(gain_value(scenario.params.gains, n)).ravel()[0])
    path = scenario.params.reference.path
    for i, n in columns(spec.names, "trajectory"):
        field, entry, _ = TRAJECTORY_PARAMETERS[PATH_KINDS[type(path)]][n]
        out[spec.names[i]] = float(np.asarray(getattr(path, field)).ravel()[0 if entry is None else entry])
    for i, n in columns(spec.names, "initial"):
        out[spec.names[i]] = float(getattr(scenario.batch, n))
    return out


def point_rows(scenario, spec: SweepSpec, results: dict, B: int) -> dict:
    """One row per point: its values, mean, max and percentiles of each metric over the members that did not
    diverge, and the diverged count."""
    rows = []
    stats = {"mean": np.mean, "max": np.max} | {f"p{q}": (lambda a, q=q: np.percentile(a, q)) for q in PERCENTILES}
    for p, values in enumerate(spec.values):
        sl = slice(p * B, (p + 1) * B)
        d = results["diverged"][sl]
        row = {
            "point": p,
            **dict(zip(spec.names, values.tolist(), strict=True)),
            "members": B,
            "diverged": int(np.sum(d)),
        }
        for k in (k for k in (*METRICS, *FORMATION_METRICS) if k in results):
            row |= {f"{k}_{s}": over_survivors(results[k][sl], d, f) for s, f in stats.items()}
        rows.append(row)
    return {
        "scenario": scenario.resolved | {"name": scenario.name},
        "names": list(spec.names),
        "kind": spec.kind,
        "base_point": base_point(scenario, spec),
        "points": rows,
    }


def best_point(doc: dict) -> dict | None:
    """The row of run_sweep's document with the lowest mean position error over its surviving members (None if every
    point's members all diverged)."""
    rows = (r for r in doc["points"] if r["mean_position_error_mean"] is not None)
    return min(rows, key=lambda r: r["mean_position_error_mean"], default=None)


def write_table(doc: dict, path: str) -> None:
    """The per-point rows as CSV."""
    rows = doc["points"]
    cols = list(rows[0])
    with atomic(path) as fh:
        fh.write(",".join(cols) + "\n")
        for r in rows:
            fh.write(
                ",".join("" if r[c] is None else f"{r[c]:.10g}" if isinstance(r[c], float) else str(r[c]) for c in cols)
                + "\n"
            )
