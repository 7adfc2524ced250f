"""The convergence study's starts, criterion and chunked run: many starts around the reference at t = 0, each flown
over the horizon and classed converged, diverged or undecided.

The starts (`starts`), in this order:
* the three undesired equilibria of the attitude potential of (4.29), sum_i k_i (1 - e_i^T R_e e_i): R_e the
  rotation by pi about e1, e2 or e3, omega_e = 0, no position or velocity error;
* `PERTURBED` starts near each of them, R_e turned further by `perturbation` rad about a random axis, with no other
  error;
* a stratified set: attitude-error angles evenly spaced from 0 to pi (both included), random axes;
* the rest with attitudes uniform on SO(3) (the Haar measure: a uniform unit quaternion).
Elsewhere, the position, velocity and rate errors are uniform in balls of the [convergence] radii.

A start converges when, over the last `window` of the horizon, its position error stays within max(tolerance,
relative_tolerance x its initial value) and its attitude error angle ||log R_e|| within attitude_tolerance (so the
run ends inside the band and does not grow out of it). It diverges on the rollout's own test (a solver failure, a
non-finite state, or a position error past [simulation] divergence_bound). Otherwise it is undecided. Its time to
converge is the first output time from which it stays inside the band; its time at the start angle, the first
output time at which its attitude error angle is more than `perturbation` from where it began (the horizon if never):
for a start at an undesired equilibrium, how long the closed loop held it there.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core import so3
from jaxquad.core.errors import JaxquadError
from jaxquad.core.files import atomic
from jaxquad.core.keys import (
    Check,
    check,
    declared,
    defaults,
    every,
    integer,
    is_integer,
    is_number,
    key,
    positive_integer,
    rule,
)
from jaxquad.core.parallel import batch_mesh, sharded_vmap
from jaxquad.model.dynamics import PlantState
from jaxquad.model.initial_conditions import ball
from jaxquad.model.reference import reference_state
from jaxquad.model.sensors import exact_measurement
from jaxquad.sim.loop import Loop, control_args
from jaxquad.sim.rollout import rollout
from jaxquad.sim.settings import LoopParams
from jaxquad.studies import checkpoints
from jaxquad.studies.chunks import fly_in_chunks
from jaxquad.studies.problem import Problem, Section

CRITERION_KEYS = ("tolerance", "relative_tolerance", "attitude_tolerance", "window")
"""The [convergence] keys of the criterion (the others decide the starts)."""
EQUILIBRIA = ("pi about e1", "pi about e2", "pi about e3")
PERTURBED = 8
"""Perturbed starts per equilibrium."""
SPECIAL = len(EQUILIBRIA) * (1 + PERTURBED)
"""The starts at and near the undesired equilibria, which come first."""
CLASSES = (*EQUILIBRIA, *(f"near {e}" for e in EQUILIBRIA), "stratified", "haar")
"""Each start's class, by index (the `kind` of a start)."""
OUTCOMES = ("converged", "diverged", "undecided")
RESULTS = (
    "initial_position_error",
    "initial_angle",
    "final_position_error",
    "final_angle",
    "max_position_error",
    "time_to_converge",
    "time_at_start_angle",
    "converged",
    "diverged",
)
"""What each start's rollout reports (per-start arrays of the progress file)."""
PERCENTILES = (50, 90, 99)
ANGLE_BINS = 12
POSITION_BINS = 10
WORST = 20

_positive = rule(lambda v: is_number(v) and 0 < v < math.inf, "{key} must be a positive, finite number, got {value!r}")
_radius = rule(
    lambda v: is_number(v) and 0 <= v < math.inf, "{key} is a radius and must be >= 0 and finite, got {value!r}"
)


def _at_most(upper: float) -> Check:
    """A check: a positive, finite number up to upper."""
    return every(_positive, rule(lambda v: v <= upper, f"{{key}} must be at most {upper}, got {{value!r}}"))


@dataclasses.dataclass(frozen=True)
class ConvergenceSpec:
    """A checked [convergence] section: each field declares its key (jaxquad.core.keys)."""

    samples: int = key(
        100_000,
        type="integer",
        check=rule(
            lambda v: is_integer(v) and v > SPECIAL,
            f"{{key}} must be an integer above {SPECIAL} (the {SPECIAL} starts at and near the undesired "
            "equilibria come first), got {value!r}",
        ),
        doc="Starts flown (> 27: the undesired equilibria and the 24 starts near them come first).",
    )
    seed: int = key(0, type="integer", check=integer, doc="Seed of the random starts.")
    position: float = key(1.0, unit="m", check=_radius, doc="Radius of the ball of position errors.")
    velocity: float = key(1.0, unit="m/s", check=_radius, doc="Radius of the ball of velocity errors.")
    rate: float = key(1.0, unit="rad/s", check=_radius, doc="Radius of the ball of rate errors omega_e.")
    stratified: float = key(
        0.1,
        check=rule(
            lambda v: is_number(v) and 0 <= v <= 1, "{key} is a fraction of the samples, from 0 to 1, got {value!r}"
        ),
        doc="Fraction of the starts whose attitude-error angles are evenly spaced from 0 to pi (the rest: uniform "
        "on SO(3)).",
    )
    perturbation: float = key(
        1e-3,
        unit="rad",
        check=_at_most(0.5),
        doc="How far the starts near each undesired equilibrium are turned from it.",
    )
    tolerance: float = key(
        0.01, unit="m", check=_positive, doc="Floor of the position band of the convergence criterion."
    )
    relative_tolerance: float = key(
        0.01, check=_positive, doc="Position band as a fraction of the initial position error."
    )
    attitude_tolerance: float = key(
        1e-3, unit="rad", check=_positive, doc="Band of the attitude error angle ||log R_e||."
    )
    window: float = key(
        0.1,
        check=_at_most(1.0),
        doc="Fraction of the horizon, at its end, over which a converged start stays in the band.",
    )
    chunk: int = key(
        4096,
        type="integer",
        check=positive_integer,
        doc="Starts per compiled call: memory stays bounded whatever the number of samples.",
    )

    @property
    def special(self) -> int:
        """The equilibria and the starts near them (SPECIAL)."""
        return SPECIAL

    @property
    def n_stratified(self) -> int:
        return int(round(self.stratified * (self.samples - self.special)))

    def criterion(self) -> dict:
        """The convergence criterion, in words and numbers (the output's `criterion`)."""
        return {
            "rule": "converged: over the last `window` of the horizon, the position error stays within "
            "max(tolerance, relative_tolerance x its initial value) and the attitude error angle "
            "||log R_e|| within attitude_tolerance; diverged: the rollout's divergence test; else "
            "undecided. time_to_converge: the first output time from which the run stays in the band.",
            "tolerance_m": self.tolerance,
            "relative_tolerance": self.relative_tolerance,
            "attitude_tolerance_rad": self.attitude_tolerance,
            "window": self.window,
        }


CONVERGENCE_KEYS = declared(ConvergenceSpec)
"""Every [convergence] key, as ConvergenceSpec declares it."""
CONVERGENCE_DEFAULTS = defaults(CONVERGENCE_KEYS)
"""Every [convergence] key with its default."""


def convergence_spec(section: dict) -> ConvergenceSpec:
    """ConvergenceSpec from a [convergence] table (CONVERGENCE_DEFAULTS where absent): each key's own check.

    Raises:
        JaxquadError: an unknown key, or a value out of range (named, with what it must be).
    """
    unknown = sorted(set(section) - set(CONVERGENCE_DEFAULTS))
    if unknown:
        raise JaxquadError(f"unknown key(s) {unknown} in [convergence]; allowed: {sorted(CONVERGENCE_DEFAULTS)}")
    s = {**CONVERGENCE_DEFAULTS, **section}
    check(CONVERGENCE_KEYS, "[convergence]", s)
    values: dict[str, Any] = {k: float(v) if CONVERGENCE_KEYS[k].type == "number" else v for k, v in s.items()}
    return ConvergenceSpec(**values)


SECTION = Section(
    defaults=CONVERGENCE_DEFAULTS, keys=CONVERGENCE_KEYS, check=lambda given, resolved: convergence_spec(given)
)
"""[convergence] as the configuration sees it (jaxquad.app.schema)."""


def _rotations_by(angles: jax.Array, key) -> jax.Array:
    """Rotations by the given angles about uniformly random axes."""
    axis = jax.random.normal(key, (angles.shape[0], 3), angles.dtype)
    axis = axis / jnp.linalg.norm(axis, axis=1, keepdims=True)
    return jax.vmap(so3.exp)(axis * angles[:, None])


def haar(key, n: int, dtype=jnp.float64) -> jax.Array:
    """n rotations uniform on SO(3) (the Haar measure): unit quaternions uniform on S^3, as matrices."""
    q = jax.random.normal(key, (n, 4), dtype)
    w, x, y, z = (q / jnp.linalg.norm(q, axis=1, keepdims=True)).T
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def error_starts(
    spec: ConvergenceSpec, dtype=jnp.float64
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, np.ndarray]:
    """The starts as errors: (R_e (N, 3, 3), position offsets (N, 3) [m], velocity offsets (N, 3) [m/s], omega_e
    (N, 3) [rad/s], class index (N,)), reproducible from spec.seed (see the module's docstring for the order)."""
    N, n_strat = spec.samples, spec.n_stratified
    k = jax.random.split(jax.random.PRNGKey(spec.seed), 6)
    flips = jnp.stack([jnp.diag(jnp.asarray(d, dtype)) for d in ((1, -1, -1), (-1, 1, -1), (-1, -1, 1))])
    near = flips[:, None] @ _rotations_by(jnp.full(3 * PERTURBED, spec.perturbation, dtype), k[0]).reshape(
        3, PERTURBED, 3, 3
    )
    strat = _rotations_by(jnp.linspace(0.0, jnp.pi, n_strat, dtype=dtype), k[1])
    n_haar = N - spec.special - n_strat
    R_e = jnp.concatenate([flips, near.reshape(-1, 3, 3), strat, haar(k[2], n_haar, dtype)])
    kind = np.concatenate(
        [np.arange(3), np.repeat(np.arange(3, 6), PERTURBED), np.full(n_strat, 6), np.full(n_haar, 7)]
    )
    # the equilibria and their neighbours have no other error: the neighbours differ from them by the turn alone
    pure = jnp.arange(N) < spec.special
    offsets = [
        jnp.where(
            pure[:, None],
            0.0,
            jnp.concatenate([jnp.zeros((len(EQUILIBRIA), 3), dtype), ball(key, N - len(EQUILIBRIA), radius, dtype)]),
        )
        for key, radius in zip(k[3:6], (spec.position, spec.velocity, spec.rate), strict=True)
    ]
    d_rho, d_v, omega_e = offsets
    return R_e, d_rho, d_v, omega_e, kind


def plant_start(controller, params: LoopParams, R_e, d_rho, d_v, omega_e) -> PlantState:
    """The plant state at t = 0 whose errors, as the controller computes them at its first measurement (from its
    default start, init), are these: rho = rho_r + d_rho, velocity rho_r' + d_v, and the attitude and rate errors
    R_e and omega_e.

    The two controllers define them differently: (4.24) R_e = R_d^T Q against (5.12) R_e = R_d Q^T (Q = R_r^T R), and
    (4.26) omega_e = omega - ... against (5.14) omega_e = omega_d - w. So Q is the one of R_d R_e and R_e^T R_d (R_d
    read at Q = I) that gives R_e, and omega the one of the two unit slopes that gives omega_e. Both are exact where
    R_d does not depend on Q nor omega_d on omega, as in both laws at their first measurement (a test checks 64
    starts of each law to 1e-12)."""
    ref = reference_state(params.reference.path, params.model, jnp.zeros((), R_e.dtype))
    rho, velocity = ref.rho_r + d_rho, ref.rho_r_dot + d_v

    def errors(Q, omega):
        R = ref.R_r @ Q
        x = PlantState(rho=rho, nu=R.T @ velocity, R=R, omega=omega)
        y = exact_measurement(jnp.zeros((), R.dtype), x)
        args = control_args(params)
        return controller.errors(args, y, controller.init(args, y))

    zero = jnp.zeros(3, R_e.dtype)
    M = errors(jnp.eye(3, dtype=R_e.dtype), zero).R_e  # R_d^T or R_d
    Q_a, Q_b = M.T @ R_e, R_e.T @ M
    miss = lambda Q: jnp.sum((errors(Q, zero).R_e - R_e) ** 2)  # noqa: E731
    Q = jnp.where(miss(Q_a) <= miss(Q_b), Q_a, Q_b)
    at_rest = errors(Q, zero).omega_e  # omega_e(omega) = at_rest + s omega with s = +1 or -1
    up, down = omega_e - at_rest, at_rest - omega_e
    omega = jnp.where(
        jnp.sum((errors(Q, up).omega_e - omega_e) ** 2) <= jnp.sum((errors(Q, down).omega_e - omega_e) ** 2), up, down
    )
    R = ref.R_r @ Q
    return PlantState(rho=rho, nu=R.T @ velocity, R=R, omega=omega)


class ConvergenceBase(eqx.Module):
    """What every start of the study shares."""

    loop: Loop
    params: LoopParams
    tolerance: float = eqx.field(static=True)
    relative_tolerance: float = eqx.field(static=True)
    attitude_tolerance: float = eqx.field(static=True)
    window: float = eqx.field(static=True)
    perturbation: float = eqx.field(static=True)


def fly(base: ConvergenceBase, R_e, d_rho, d_v, omega_e, key):
    """(the rollout, its RESULTS) of one start given by its errors (plant_start)."""
    return fly_from(base, plant_start(base.loop.controller, base.params, R_e, d_rho, d_v, omega_e), key)


def fly_from(base: ConvergenceBase, x0: PlantState, key):
    """(the rollout, its RESULTS) of one start given by its plant state: the criterion read from the series."""
    r = rollout(base.loop, base.params, x0, key=key, keep_states=False)
    ts, s = r.ts, r.series
    band = jnp.maximum(base.tolerance, base.relative_tolerance * s.position_error[0])
    inside = (s.position_error <= band) & (s.angle_R_e <= base.attitude_tolerance)
    outside_last = jnp.max(jnp.where(~inside, jnp.arange(ts.shape[0]), -1))
    since = ts[jnp.clip(outside_last + 1, 0, ts.shape[0] - 1)]
    stays = outside_last + 1 < ts.shape[0]
    converged = stays & (since <= ts[-1] - base.window * (ts[-1] - ts[0])) & ~r.metrics.diverged
    left = jnp.abs(s.angle_R_e - s.angle_R_e[0]) > base.perturbation
    return r, {
        "initial_position_error": s.position_error[0],
        "initial_angle": s.angle_R_e[0],
        "time_at_start_angle": jnp.where(jnp.any(left), ts[jnp.argmax(left)], ts[-1]),
        "final_position_error": s.position_error[-1],
        "final_angle": s.angle_R_e[-1],
        "max_position_error": r.metrics.max_position_error,
        "time_to_converge": jnp.where(converged, since, jnp.nan),
        "converged": converged,
        "diverged": r.metrics.diverged,
    }


@eqx.filter_jit
def convergence_chunk(base: ConvergenceBase, R_e, d_rho, d_v, omega_e, keys, mesh=None) -> dict:
    """RESULTS of one chunk of starts (the error starts of error_starts, with keys[i] member i's noise key if given),
    split over mesh's devices."""
    one = lambda *start: fly(base, *start)[1]  # noqa: E731
    return sharded_vmap(one, (R_e, d_rho, d_v, omega_e, keys), (0, 0, 0, 0, None if keys is None else 0), mesh=mesh)


def convergence_base(problem: Problem, spec: ConvergenceSpec) -> ConvergenceBase:
    return ConvergenceBase(
        loop=problem.loop,
        params=problem.params,
        tolerance=spec.tolerance,
        relative_tolerance=spec.relative_tolerance,
        attitude_tolerance=spec.attitude_tolerance,
        window=spec.window,
        perturbation=spec.perturbation,
    )


def noise_keys(problem: Problem, n: int) -> jax.Array | None:
    """Start i's noise key, from [sampling] seed (None for the continuous loop, which has no noise)."""
    if problem.sampling is None:
        return None
    return jax.random.split(jax.random.key(problem.resolved["sampling"]["seed"]), n)


def _fingerprint(resolved: dict, spec: ConvergenceSpec, chunk: int) -> str:
    settings = {"scenario": resolved, "convergence": dataclasses.asdict(spec), "chunk": chunk}
    return checkpoints.fingerprint(settings)[:16]


def run_convergence(
    problem: Problem,
    spec: ConvergenceSpec,
    out: str | None = None,
    resume: bool = False,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Fly every start of spec over the problem's horizon, in chunks (progress to OUT/progress.npz after each;
    `resume` continues from it, `overwrite` deletes it first), and return the study's document (summarize)."""
    dtype = problem.initial.rho.dtype
    R_e, d_rho, d_v, omega_e, kind = error_starts(spec, dtype)
    N = spec.samples
    keys_all = noise_keys(problem, N)
    chunk = min(spec.chunk, N)
    results = {k: np.full(N, np.nan) for k in RESULTS} | {"converged": np.zeros(N, bool), "diverged": np.zeros(N, bool)}
    base = convergence_base(problem, spec)
    mesh = batch_mesh()

    def chunk_arguments(c):
        flat = np.arange(c * chunk, (c + 1) * chunk) % N
        keys = None if keys_all is None else keys_all[flat]
        return flat, (base, R_e[flat], d_rho[flat], d_v[flat], omega_e[flat], keys, mesh)

    timing = fly_in_chunks(
        convergence_chunk,
        chunk_arguments,
        N,
        chunk,
        results,
        out,
        _fingerprint(problem.resolved, spec, chunk),
        resume,
        "convergence study",
        problem.name,
        progress,
        overwrite,
        dtype=problem.simulation.dtype,
    )
    starts = {
        "R_e_rotation_vector": np.asarray(jax.vmap(so3.log)(R_e)),
        "position_offset": np.asarray(d_rho),
        "velocity_offset": np.asarray(d_v),
        "omega_e": np.asarray(omega_e),
    }
    doc = summarize(problem, spec, results, kind, starts)
    flown = min(timing["chunks_this_session"] * chunk, N)
    doc["timing"] = timing | {"starts_per_second": flown / timing["run_s"] if flown else None}
    return doc


def outcome(results: dict) -> np.ndarray:
    """Each start's outcome index into OUTCOMES."""
    return np.where(results["diverged"], 1, np.where(results["converged"], 0, 2))


def _percentiles(t: np.ndarray) -> Mapping[str, float | None]:
    t = t[np.isfinite(t)]
    if not t.size:
        return {f"p{q}": None for q in PERCENTILES} | {"max": None}
    return {f"p{q}": float(np.percentile(t, q)) for q in PERCENTILES} | {"max": float(np.max(t))}


def _bins(values: np.ndarray, edges: np.ndarray, outcomes: np.ndarray, times: np.ndarray, name: str) -> list[dict]:
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = (values >= lo) & ((values < hi) | (hi == edges[-1]) & (values <= hi))
        n = int(inside.sum())
        fractions = {o: (float(np.mean(outcomes[inside] == i)) if n else None) for i, o in enumerate(OUTCOMES)}
        rows.append(
            {
                f"{name}_low": float(lo),
                f"{name}_high": float(hi),
                "samples": n,
                "fractions": fractions,
                "time_to_converge": _percentiles(times[inside]),
            }
        )
    return rows


def summarize(problem: Problem, spec: ConvergenceSpec, results: dict, kind: np.ndarray, starts: dict) -> dict:
    """The study's document: counts, fractions, time percentiles, bins by initial attitude angle and position
    error, each undesired equilibrium and its neighbours, and the worst starts."""
    o = outcome(results)
    t = results["time_to_converge"]
    angle, position = results["initial_angle"], results["initial_position_error"]
    p_edges = np.linspace(0.0, max(float(np.max(position)), 1e-12), POSITION_BINS + 1)

    def start(i: int) -> dict:
        return {
            "index": int(i),
            "class": CLASSES[kind[i]],
            "outcome": OUTCOMES[o[i]],
            **{k: float(results[k][i]) if k not in ("converged", "diverged") else bool(results[k][i]) for k in RESULTS},
            **{k: v[i].tolist() for k, v in starts.items()},
        }

    # the worst: not converged first, then the slowest, then the largest final error
    final = np.nan_to_num(results["final_position_error"], nan=np.inf)  # a non-finite end is the worst of all
    order = np.lexsort((-final, -np.nan_to_num(t, nan=np.inf), o == 0))
    equilibria = []
    for e, name in enumerate(EQUILIBRIA):
        near = np.flatnonzero(kind == len(EQUILIBRIA) + e)
        equilibria.append(
            {
                "equilibrium": name,
                "start": start(e),
                "near": {
                    "samples": int(near.size),
                    "outcomes": {out: int(np.sum(o[near] == i)) for i, out in enumerate(OUTCOMES)},
                    "attitude_converged": int(np.sum(results["final_angle"][near] <= spec.attitude_tolerance)),
                    "largest_position_error_m": float(np.max(results["max_position_error"][near])),
                },
            }
        )
    return {
        "scenario": problem.resolved | {"name": problem.name},
        "samples": spec.samples,
        "settings": dataclasses.asdict(spec),
        "criterion": spec.criterion(),
        "counts": {out: int(np.sum(o == i)) for i, out in enumerate(OUTCOMES)},
        "fractions": {out: float(np.mean(o == i)) for i, out in enumerate(OUTCOMES)},
        "time_to_converge": _percentiles(t),
        "by_attitude_angle": _bins(angle, np.linspace(0.0, np.pi, ANGLE_BINS + 1), o, t, "angle"),
        "by_position_error": _bins(position, p_edges, o, t, "position_error"),
        "by_class": {
            c: {out: int(np.sum(o[kind == k] == i)) for i, out in enumerate(OUTCOMES)} for k, c in enumerate(CLASSES)
        },
        "equilibria": equilibria,
        "worst": [start(i) for i in order[:WORST]],
        "per_start": {"class": kind, "outcome": o, **results},
    }


def write_starts(doc: dict, path: str) -> str:
    """Every start's class, outcome and RESULTS as CSV (one row per start, in the order of error_starts)."""
    s = doc["per_start"]
    cols = ("class", "outcome", *RESULTS)
    with atomic(path) as fh:
        fh.write("index," + ",".join(cols) + "\n")
        for i in range(len(s["outcome"])):
            cells = [CLASSES[s["class"][i]], OUTCOMES[s["outcome"][i]]]
            cells += [str(bool(s[k][i])) if k in ("converged", "diverged") else f"{s[k][i]:.10g}" for k in RESULTS]
            fh.write(f"{i}," + ",".join(cells) + "\n")
    return path
