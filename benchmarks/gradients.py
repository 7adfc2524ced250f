"""Gradients through the tuning rollouts: what a gradient member costs against a forward member, and how well the
gradient predicts descent as the horizon grows (long rollouts can give exploding, uninformative gradients).

Cost: on tune-sf at its 30 s horizon, one jax.value_and_grad of the batch objective against one forward evaluation of
it (jaxquad.studies.tuning.evaluate_members) at B = 16, 32, 128, 512 and 2,048, per member, their ratio and the
compile times apart (best of repeats). Quality: on tune-sf, tune-of and tune-of-5ms at the preset's starting theta,
over horizons of 2, 5, 10 and 30 s, on one fixed batch of 16 (the same starts, plants and noise keys at every theta
and horizon): ||g||; its cosine with central differences of the same objective (steps of 1e-5 in theta = ln(gain /
starting gain), a relative step of the gain; the cosine of those with steps of 1e-4 says whether the objective itself
is smooth at that scale); the actual decrease J(theta) - J(theta - h g) over the predicted h ||g||^2 for h that
predict a decrease of 1e-3, 1e-2 and 1e-1 of J; the same for adam's first update, -lr sign(g). A preset's gradient
stops predicting descent at the first horizon where the cosine falls below 0.9 or the ratio at 1e-3 leaves [0.5, 2].
Batches are drawn as the tuner draws its first training batch (Batches); float64, the batch split over all CPU cores
as JAX devices; the perturbed thetas fly together, vmapped.

lm's step (jaxquad.studies.tuning.lm) on each quality preset at its own horizon and training batch: the residuals'
forward pass, their Jacobian by forward mode (one tangent per entry of theta), the trial dampings flown as one
population, and the whole step, each best of repeats and with its compile time: what an lm step costs where, against
the forward evaluation it is made of.

    python benchmarks/gradients.py [--quick] [--cost-presets tune-sf] [--batch-sizes 16 32 128 512 2048]
                                   [--presets tune-sf tune-of tune-of-5ms] [--horizons 2 5 10 30]
                                   [--lm-presets tune-sf tune-of tune-of-5ms]
                                   [--out benchmarks/results/gradients.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import jaxquad  # noqa: F401  (x64 and the CPU devices)
from jaxquad.app.scenario import load
from jaxquad.studies.tuning import Objective, TuningBatch, evaluate_members, lm, make_objective
from jaxquad.studies.tuning.batches import Batches
from jaxquad.studies.tuning.config import TuningConfig

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the shared helpers beside this script
from common import time_best, write_results  # noqa: E402
from report import table  # noqa: E402

QUICK = ["simulation.solver='rk4'", "simulation.dt=0.02", "simulation.duration=2.0", "simulation.output_dt=0.04"]
"""--quick: thesis-4.2's loop as tests/test_tuning.py differentiates it (RK4 at 20 ms over 2 s, B = 2 as there)."""
QUALITY_BATCH = 16
FD_STEPS = (1e-5, 1e-4)
"""Central-difference steps in theta: the gradient is checked against the first, the first against the second."""
FRACTIONS = (1e-3, 1e-2, 1e-1)
"""Descent predicted by the gradient, h ||g||^2, as a fraction of J."""
COSINE, BAND = 0.9, (0.5, 2.0)
"""The gradient predicts descent while its cosine with central differences is at least COSINE and the descent ratio
at the smallest fraction lies in BAND."""


@eqx.filter_jit
def loss_and_grad(objective, theta, batch):
    """((J, per-member metrics), dJ/dtheta): what adam's update differentiates."""
    return jax.value_and_grad(objective, has_aux=True)(theta, batch)


@eqx.filter_jit
def losses(objective: Objective, thetas: dict, batch: TuningBatch):
    """J at each of P candidates (thetas' leading axis) on the same batch, P x B members in one vmapped rollout: the
    objective's own loss, as adam's update differentiates it."""
    return jax.vmap(lambda theta: objective(theta, batch)[0])(thetas)


@dataclasses.dataclass(frozen=True)
class Case:
    """A preset's fixed-batch objective over a horizon, at its starting theta, with its value_and_grad compiled."""

    cfg: TuningConfig
    objective: Objective
    theta: dict
    batch: TuningBatch
    value_and_grad: object
    value_and_grad_compile_s: float


@functools.cache
def case(preset: str, extra: tuple[str, ...], horizon: float, B: int) -> Case:
    """The tuner's objective and first training batch of B members; one Case per preset, horizon and B, so that the
    cost and the quality share the program they both fly."""
    scenario = load(preset, [*extra, f"simulation.duration={horizon}"])
    cfg = scenario.tuning({"batch": B})
    objective = make_objective(scenario, cfg)
    theta, batch = objective.gain_map.theta0(), Batches.of(scenario, cfg).train(0)
    t0 = time.perf_counter()
    compiled = loss_and_grad.lower(objective, theta, batch).compile()
    return Case(cfg, objective, theta, batch, compiled, time.perf_counter() - t0)


def cost(preset: str, extra: tuple[str, ...], horizon: float, B: int, repeats: int) -> dict:
    """One value_and_grad against one forward evaluation on B members, best of repeats, compiles apart."""
    c = case(preset, extra, horizon, B)
    t0 = time.perf_counter()
    forward = evaluate_members.lower(c.objective, c.theta, c.batch).compile()
    forward_compile_s = time.perf_counter() - t0
    forward_s = time_best(lambda: forward(c.objective, c.theta, c.batch), repeats)
    vag_s = time_best(lambda: c.value_and_grad(c.objective, c.theta, c.batch), repeats)
    return {
        "preset": preset,
        "batch": B,
        "horizon_s": horizon,
        "repeats": repeats,
        "forward_s": forward_s,
        "value_and_grad_s": vag_s,
        "forward_s_per_member": forward_s / B,
        "value_and_grad_s_per_member": vag_s / B,
        "value_and_grad_over_forward": vag_s / forward_s,
        "forward_compile_s": forward_compile_s,
        "value_and_grad_compile_s": c.value_and_grad_compile_s,
    }


def lm_cost(preset: str, extra: tuple[str, ...], repeats: int, B: int | None = None) -> dict:
    """lm's step on the preset's own training batch (or B members) and horizon, and its parts (the module
    docstring), best of repeats."""
    scenario = load(preset, list(extra))
    cfg = scenario.tuning({"method": "lm"} if B is None else {"method": "lm", "batch": B})
    objective = make_objective(scenario, cfg)
    theta, batch = objective.gain_map.theta0(), Batches.of(scenario, cfg).train(0)
    flat, unravel = ravel_pytree(theta)
    trials = jnp.stack([flat] * len(lm.DAMPINGS))
    mu = jnp.asarray(lm.MU0, flat.dtype)

    def residuals(o, f, b):
        return o.residuals(unravel(f), b)[0]

    parts = {
        "forward": (eqx.filter_jit(residuals), (objective, flat, batch)),
        "jacobian": (
            eqx.filter_jit(lambda o, f, b: jax.jacfwd(lambda g: residuals(o, g, b))(f)),
            (objective, flat, batch),
        ),
        "trials": (
            eqx.filter_jit(lambda o, F, b: o.population(jax.vmap(unravel)(F), b)[1]["objective"]),
            (objective, trials, batch),
        ),
        "step": (eqx.filter_jit(lm.lm_step), (objective, theta, mu, batch)),
    }
    row = {"preset": preset, "batch": cfg.batch, "horizon_s": scenario.simulation.duration, "theta_entries": flat.size}
    compiled = {}
    for name, (fn, args) in parts.items():
        t0 = time.perf_counter()
        compiled[name] = fn.lower(*args).compile()
        row[f"{name}_compile_s"] = time.perf_counter() - t0
        row[f"{name}_s"] = time_best(lambda name=name, args=args: compiled[name](*args), repeats)
    row["residuals"] = int(compiled["forward"](*parts["forward"][1]).size)
    row["jacobian_over_forward"] = row["jacobian_s"] / row["forward_s"]
    row["jacobian_share_of_step"] = row["jacobian_s"] / row["step_s"]
    return row


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def quality(preset: str, extra: tuple[str, ...], horizon: float, B: int) -> dict:
    """The gradient at the starting theta against central differences and against the descent it predicts."""
    c = case(preset, extra, horizon, B)
    (J, members), grad = c.value_and_grad(c.objective, c.theta, c.batch)
    flat, unravel = ravel_pytree(c.theta)
    theta, g = np.asarray(flat), np.asarray(ravel_pytree(grad)[0])
    g_norm = float(np.linalg.norm(g))
    usable = bool(np.isfinite(g_norm) and g_norm > 0)
    d = g if usable else np.zeros_like(g)  # the direction flown (none without a usable gradient)
    hs = np.array([f * float(J) / g_norm**2 if usable else 0.0 for f in FRACTIONS])
    adam = -c.cfg.learning_rate * np.sign(d)
    eye = np.eye(theta.size)
    blocks = {"theta": theta[None], "descent": theta - hs[:, None] * d, "adam": (theta + adam)[None]}
    for h in FD_STEPS:
        blocks |= {f"+{h}": theta + h * eye, f"-{h}": theta - h * eye}
    Js = np.asarray(losses(c.objective, jax.vmap(unravel)(jnp.concatenate(list(blocks.values()))), c.batch))
    at = dict(zip(blocks, np.split(Js, np.cumsum([len(b) for b in blocks.values()])[:-1]), strict=True))
    fd = [(at[f"+{h}"] - at[f"-{h}"]) / (2 * h) for h in FD_STEPS]
    descent = at["theta"][0] - np.concatenate([at["descent"], at["adam"]])
    predicted = np.append(hs * g_norm**2, -adam @ d)
    ratios = [float(r) for r in descent / predicted] if usable else [None] * len(predicted)
    return {
        "preset": preset,
        "horizon_s": horizon,
        "batch": B,
        "objective": float(J),
        "diverged": int(np.sum(members["diverged"])),
        "grad_norm": g_norm,
        "cos_fd": cosine(g, fd[0]) if usable else None,
        "cos_fd_steps": cosine(fd[0], fd[1]),
        **{f"descent_ratio_{f:g}": r for f, r in zip(FRACTIONS, ratios[:-1], strict=True)},
        "adam_step_ratio": ratios[-1],
    }


def verdict(rows: list[dict]) -> dict:
    """The first horizon at which a preset's gradient stops predicting descent, and why."""
    key = f"descent_ratio_{FRACTIONS[0]:g}"
    for r in sorted(rows, key=lambda r: r["horizon_s"]):
        if r["cos_fd"] is None:
            why = "no finite, nonzero gradient"
        elif not r["cos_fd"] >= COSINE:
            why = f"cosine with central differences {r['cos_fd']:.3g} < {COSINE}"
        elif not BAND[0] <= r[key] <= BAND[1]:
            why = f"actual / predicted descent at {FRACTIONS[0]:g} of J is {r[key]:.3g}, outside {list(BAND)}"
        else:
            continue
        return {"preset": r["preset"], "breaks_at_s": r["horizon_s"], "why": why}
    return {
        "preset": rows[0]["preset"],
        "breaks_at_s": None,
        "why": f"none up to {max(r['horizon_s'] for r in rows):g} s",
    }


def show(rows: list[dict]) -> None:
    """The newest row of a table, with its header before the first."""
    lines = table(rows[-1:])
    print("\n".join(lines if len(rows) == 1 else lines[-1:]), flush=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="toy sizes (a smoke test): thesis-4.2, B = 2, 2 s")
    ap.add_argument("--cost-presets", nargs="+", default=None, help="the cost's loops, each at its own horizon")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=None)
    ap.add_argument("--presets", nargs="+", default=None, help="the quality's loops")
    ap.add_argument("--horizons", type=float, nargs="+", default=None, help="the quality's horizons [s]")
    ap.add_argument("--lm-presets", nargs="+", default=None, help="the loops of lm's step, each at its own batch")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "gradients.json"))
    args = ap.parse_args(argv)
    extra = tuple(QUICK) if args.quick else ()
    quick_presets = ["thesis-4.2"] if args.quick else None
    cost_presets = args.cost_presets or quick_presets or ["tune-sf"]
    batch_sizes = args.batch_sizes or ([2] if args.quick else [16, 32, 128, 512, 2048])
    presets = args.presets or quick_presets or ["tune-sf", "tune-of", "tune-of-5ms"]
    horizons = args.horizons or ([2.0] if args.quick else [2.0, 5.0, 10.0, 30.0])
    B_quality = 2 if args.quick else QUALITY_BATCH
    lm_presets = args.lm_presets or presets

    costs = []
    for preset in cost_presets:
        horizon = load(preset, list(extra)).simulation.duration
        for B in batch_sizes:
            costs.append(cost(preset, extra, horizon, B, repeats=2 if B >= 2048 else 3))
            show(costs)
    print()
    rows, verdicts = [], []
    for preset in presets:
        for h in horizons:
            rows.append(quality(preset, extra, h, B_quality))
            show(rows)
        verdicts.append(verdict([r for r in rows if r["preset"] == preset]))
    print()
    lm_steps = []
    for preset in lm_presets:
        lm_steps.append(lm_cost(preset, extra, repeats=3, B=B_quality if args.quick else None))
        show(lm_steps)
    print()
    for v in verdicts:
        where = v["why"] if v["breaks_at_s"] is None else f"{v['breaks_at_s']:g} s ({v['why']})"
        print(f"{v['preset']}: the horizon at which the gradient stops predicting descent: {where}")
    doc = {
        "benchmark": "gradients",
        "dtype": "float64",
        "quality_batch": B_quality,
        "fd_steps": list(FD_STEPS),
        "descent_fractions": list(FRACTIONS),
        "cosine_threshold": COSINE,
        "ratio_band": list(BAND),
        "cost": costs,
        "quality": rows,
        "verdicts": verdicts,
        "lm_step": lm_steps,
    }
    write_results(doc, args.out)
    return doc


if __name__ == "__main__":
    main()
