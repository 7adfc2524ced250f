"""The adam run: batches of initial conditions, the jitted optax step, validation, checkpoints and resume; and what
every method's run shares (the batches, the objective, the batch figures, the budget spent, the result).

optax.adam (constant or cosine-decayed rate) after optax.clip_by_global_norm, inside optax.apply_if_finite: an update
whose gradient is not finite is skipped and counted, never applied. Deterministic for a given seed: the batches come
from the seeds (and the step number with resample), and a resumed run continues from the exact saved optimiser state.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxquad.control.output_feedback import EstimatorState, OutputFeedback
from jaxquad.core import so3
from jaxquad.core.interrupts import stop_if_interrupted
from jaxquad.core.parallel import replicated
from jaxquad.core.programs import compile_program
from jaxquad.model.aerodynamics import Aerodynamics
from jaxquad.model.initial_conditions import BatchSpec, ball, sample_formation_states, sample_initial_states
from jaxquad.model.params import QuadrotorModel
from jaxquad.model.propulsion import Propulsion
from jaxquad.model.turbulence import Turbulence
from jaxquad.sim.metrics import over_survivors
from jaxquad.studies import checkpoints
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.gain_map import GainMap, gain_table, gains_feasible
from jaxquad.studies.tuning.objective import MEMBER_METRICS, Objective, TuningBatch

Array = jax.Array


def _spread(value: Array, spread: float, key: Array, size: int) -> Array:
    """size draws of value (1 + u), u uniform in [-spread, spread] (one u per member)."""
    u = jax.random.uniform(key, (size,), value.dtype, -spread, spread)
    return value[None] * (1.0 + u).reshape((size,) + (1,) * value.ndim)


def _members(tree, size: int):
    """Every leaf of tree repeated for size members (a leading axis)."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (size, *a.shape)), tree)


def random_propulsion(p: Propulsion, cfg: TuningConfig, key: Array, size: int) -> Propulsion:
    """size draws of the plant's rotors: the motor time constant times (1 + u), u uniform in
    [-motor_time_constant, motor_time_constant] (key folded from `key`, apart from the other draws)."""
    tau_m = _spread(p.time_constant, cfg.motor_time_constant, jax.random.fold_in(key, 29), size)
    return dataclasses.replace(_members(p, size), time_constant=tau_m)


def random_air(aero: Aerodynamics, cfg: TuningConfig, key: Array, size: int) -> Aerodynamics:
    """size draws of the plant's air: both drags times (1 + u), u uniform in [-drag, drag], the wind plus a
    horizontal wind uniform in a disc of radius `wind`, and under turbulence the intensity times (1 + u), u uniform in
    [-turbulence, turbulence], with each member's own gusts (keys folded from `key`, apart from the other draws)."""
    k_drag, k_wind = jax.random.fold_in(key, 17), jax.random.fold_in(key, 19)
    k_angle, k_radius = jax.random.split(k_wind)
    angle = jax.random.uniform(k_angle, (size,), aero.wind.dtype, 0.0, 2.0 * jnp.pi)
    radius = cfg.wind * jnp.sqrt(jax.random.uniform(k_radius, (size,), aero.wind.dtype))  # uniform in the disc
    gust = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle), jnp.zeros_like(angle)], axis=1)
    turbulence = None
    if aero.turbulence is not None:
        tb = aero.turbulence
        turbulence = Turbulence(intensity=_spread(tb.intensity, cfg.turbulence, jax.random.fold_in(key, 23), size),
                                length_scale=jnp.broadcast_to(tb.length_scale, (size,)),
                                key=jax.random.split(jax.random.fold_in(key, 31), size))  # fmt: skip
    return Aerodynamics(rotor_drag=_spread(aero.rotor_drag, cfg.drag, k_drag, size),
                        body_drag=_spread(aero.body_drag, cfg.drag, k_drag, size),  # the same u: one factor on both
                        wind=aero.wind[None] + gust, turbulence=turbulence)  # fmt: skip


def draw_batch(scenario: Problem, cfg: TuningConfig, size: int, seed: int) -> TuningBatch:
    """size initial conditions around the scenario's [initial] (and estimator start), with per-member plants if the
    configuration randomises the plant (mass, inertia, drag, wind, motor lag, gust intensity) or the plant has gusts
    (each member its own), per-member noise keys for the sampled-data loop and noise factors if it randomises the
    sensor noise; reproducible from seed."""
    spec = BatchSpec(size=size, seed=seed, position=cfg.position, velocity=cfg.velocity, attitude=cfg.attitude, rate=cfg.rate)
    x0 = (sample_formation_states if scenario.controller.drones else sample_initial_states)(scenario.initial, spec)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 7)
    k_att, k_rate, k_m, k_J = jax.random.split(key, 4)
    c0 = None
    if isinstance(scenario.controller, OutputFeedback):
        c = scenario.controller_initial
        dt = c.R_hat.dtype
        c0 = EstimatorState(
            rho_e_hat=jnp.broadcast_to(c.rho_e_hat, (size, 3)),
            nu_e_hat=jnp.broadcast_to(c.nu_e_hat, (size, 3)),
            z=jnp.broadcast_to(c.z, (size, 3)),
            R_hat=c.R_hat[None] @ so3.exp(ball(k_att, size, cfg.estimator_attitude, dt)),
            omega_hat=c.omega_hat[None] + ball(k_rate, size, cfg.estimator_rate, dt),
            xi=None if c.xi is None else jnp.broadcast_to(c.xi, (size, 3)),
        )
    plant = None
    p = scenario.params.plant
    turbulent = p.aero is not None and p.aero.turbulence is not None
    if cfg.mass > 0 or cfg.inertia > 0 or cfg.drag > 0 or cfg.wind > 0 or cfg.motor_time_constant > 0 or turbulent:
        m = _spread(p.m, cfg.mass, k_m, size)
        scale = 1.0 + jax.random.uniform(k_J, (size, 3), p.J.dtype, -cfg.inertia, cfg.inertia)
        J = p.J[None] * scale[:, :, None] ** 0.5 * scale[:, None, :] ** 0.5
        plant = QuadrotorModel(m=m, J=J, g=jnp.broadcast_to(p.g, (size,)), J_inv=jnp.linalg.inv(J),
                               aero=None if p.aero is None else random_air(p.aero, cfg, key, size),
                               propulsion=None if p.propulsion is None else random_propulsion(p.propulsion, cfg, key, size))  # fmt: skip
    keys = noise_scale = None
    if scenario.sampling is not None:
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 11), size)
    if cfg.noise > 0:
        k_noise = jax.random.fold_in(jax.random.PRNGKey(seed), 13)
        noise_scale = 1.0 + jax.random.uniform(k_noise, (size,), x0.rho.dtype, -cfg.noise, cfg.noise)
    return TuningBatch(x0=x0, c0=c0, plant=plant, keys=keys, noise_scale=noise_scale)


def make_objective(scenario: Problem, cfg: TuningConfig) -> Objective:
    return Objective(
        loop=scenario.loop, params=scenario.params,
        gain_map=GainMap(initial=scenario.params.gains, tuned=cfg.tuned, drones=scenario.controller.drones),
        settling_weight=cfg.settling_weight, settling_width=cfg.settling_width,
        divergence_penalty=cfg.divergence_penalty, formation_weight=cfg.formation_weight,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """What the optimiser depends on, of a [tuning] section (and nothing else, so that one compiled update serves
    every seed and batch)."""

    learning_rate: float
    schedule: str
    steps: int
    clip_norm: float

    @classmethod
    def of(cls, cfg: TuningConfig) -> OptimizerSettings:
        return cls(cfg.learning_rate, cfg.schedule, cfg.steps, cfg.clip_norm)


def learning_rate(cfg: TuningConfig | OptimizerSettings) -> optax.Schedule:
    if cfg.schedule == "constant":
        return optax.constant_schedule(cfg.learning_rate)
    return optax.cosine_decay_schedule(cfg.learning_rate, decay_steps=cfg.steps, alpha=0.1)


def make_optimizer(cfg: TuningConfig | OptimizerSettings) -> optax.GradientTransformation:
    chain = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(learning_rate(cfg)))
    return optax.apply_if_finite(chain, max_consecutive_errors=cfg.steps + 1)


def batch_figures(per_member: dict) -> dict:
    """Batch figures: the mean objective over all members; position error, settling times and largest error over the
    members that did not diverge; the diverged count."""
    m = {k: np.asarray(v) for k, v in per_member.items()}
    d = m["diverged"]
    return {
        "objective": float(np.mean(m["objective"])),
        "true_objective": float(np.mean(m["true_objective"])),
        "mean_position_error": over_survivors(m["mean_position_error"], d),
        "settling_time": over_survivors(m["settling_time"], d),
        "settling_surrogate": over_survivors(m["settling_surrogate"], d),
        "max_position_error": over_survivors(m["max_position_error"], d, np.max),
        "diverged": int(np.sum(d)),
    }


def per_member_metrics(objective: Objective, theta: dict, batch: TuningBatch) -> dict:
    """Per-member metrics at theta (no gradient)."""
    return objective.members(theta, batch)


evaluate = eqx.filter_jit(per_member_metrics)
"""per_member_metrics, jit-compiled."""


def train_step(objective: Objective, settings: OptimizerSettings, theta: dict, opt_state, batch: TuningBatch):
    """One update: value_and_grad of the objective, then the optimiser of settings. (theta, opt_state, per-member
    metrics, gradient norm, whether the gains flown met their conditions) after it."""
    (loss, per_member), grads = jax.value_and_grad(objective, has_aux=True)(theta, batch)
    updates, opt_state = make_optimizer(settings).update(grads, opt_state, theta)
    feasible = gains_feasible(objective.gain_map(theta))
    return optax.apply_updates(theta, updates), opt_state, per_member, optax.tree.norm(grads), feasible


@dataclasses.dataclass
class TuningResult:
    """What a finished (or interrupted) run has: the gains, the history, validation before and after."""

    theta: dict
    steps_done: int
    initial_gains: dict
    tuned_gains: dict
    history: list[dict]
    """One record per step: {"step", "learning_rate", "grad_norm", "train": batch_figures(...)}, with "validation"
    at the start, every validate_every steps and at the end."""
    validation: dict
    """{"initial": batch_figures(...) at the starting gains, "tuned": at the tuned gains} on the validation batch."""
    skipped_updates: int
    """Updates skipped because their gradient was not finite (optax.apply_if_finite)."""
    timing: dict
    per_member: dict
    """Per-member validation metrics {"initial": {...}, "tuned": {...}} (lists)."""
    method: str = "adam"
    """[tuning] method."""
    evaluations: list[dict] = dataclasses.field(default_factory=list)
    """One record per candidate flown on the training batch: {"evaluation", "step", "rollouts", "wall_s",
    "objective", "true_objective", "diverged"}, rollouts and wall_s cumulative (training only)."""
    proposals: dict = dataclasses.field(default_factory=dict)
    """{"candidates": gains sets flown in training, "infeasible": of them violating their conditions, "nan": of them
    with a NaN objective}."""
    budget: dict = dataclasses.field(default_factory=dict)
    """{"budget_rollouts", "budget_seconds" (as configured), "rollouts", "seconds" (spent), "stopped_by": "steps",
    "budget_rollouts" or "budget_seconds"}."""


class Checkpoint:
    """A .npz holding theta, the optimiser state, the step and the history; written atomically (temp file, rename)."""

    def __init__(self, path: str | os.PathLike, fingerprint: str):
        self.path = Path(path)
        self.fingerprint = fingerprint

    def save(self, step: int, theta: dict, opt_state, history: list[dict]) -> None:
        arrays = {f"theta/{k}": np.asarray(v) for k, v in theta.items()}
        arrays |= {f"opt/{i}": np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(opt_state))}
        checkpoints.save(self.path, self.fingerprint, step=step, history=json.dumps(history), **arrays)

    def load(self, theta0: dict, opt_state0) -> tuple[int, dict, object, list[dict]]:
        """(step, theta, optimiser state, history), with the structures of theta0 and opt_state0.

        Raises:
            ValueError: no checkpoint at the path, or one written by a different scenario or [tuning] section.
        """
        z = checkpoints.load(self.path, self.fingerprint, "checkpoint", "run without --resume to start, or pass --checkpoint",
                          "was written by a different scenario or [tuning] section; resume with the same settings, or "
                          "start afresh without --resume")  # fmt: skip
        try:
            theta = {k: jnp.asarray(z[f"theta/{k}"]) for k in theta0}
            leaves, treedef = jax.tree.flatten(opt_state0)
            opt_state = jax.tree.unflatten(treedef, [jnp.asarray(z[f"opt/{i}"]) for i in range(len(leaves))])
            step, history = int(z["step"]), json.loads(str(z["history"]))
        except (KeyError, ValueError) as e:
            raise ValueError(f"the checkpoint {self.path} is incomplete ({e}); delete it and start afresh without "
                             "--resume") from None  # fmt: skip
        return step, theta, opt_state, history


def _step_seed(cfg: TuningConfig, step: int) -> int:
    """The seed of step's training batch with resample (a function of seed and step only, so resume redraws it)."""
    return int(jax.random.randint(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), step), (), 0, 2**31 - 1))


def fingerprint(scenario: Problem, cfg: TuningConfig) -> str:
    """A hash of everything that decides the run's numbers (the resolved scenario with [tuning]), for resume. The
    budgets decide only where a run stops: a run they stopped resumes with a larger one."""
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("budget_rollouts", "budget_seconds")}
    scenario_only = {k: v for k, v in scenario.resolved.items() if k != "tuning"}
    return checkpoints.fingerprint({"scenario": scenario_only, "tuning": settings})


def descend(
    scenario: Problem, cfg: TuningConfig, checkpoint: str | os.PathLike | None = None, resume: bool = False,
    progress: bool = True, on_step: Callable[[int, dict], None] | None = None,
    program_folder: str | os.PathLike | None = None,
) -> TuningResult:  # fmt: skip
    """Tune by adam for cfg.steps steps or its budget (run.tune's contract; it calls this for method adam)."""
    from tqdm.auto import tqdm

    objective = make_objective(scenario, cfg)
    settings = OptimizerSettings.of(cfg)
    optimizer = make_optimizer(settings)
    schedule = learning_rate(settings)
    theta0 = objective.gain_map.theta0()
    theta, opt_state, history, start = theta0, optimizer.init(theta0), [], 0
    ckpt = Checkpoint(checkpoint, fingerprint(scenario, cfg)) if checkpoint is not None else None
    if resume:
        if ckpt is None:
            raise ValueError("resume needs a checkpoint path")
        start, theta, opt_state, history = ckpt.load(theta0, opt_state)
    theta0, theta, opt_state = replicated((theta0, theta, opt_state))  # as train_step returns them: one compile
    validation = draw_batch(scenario, cfg, cfg.validation_batch, cfg.validation_seed)
    fixed_train = None if cfg.resample else draw_batch(scenario, cfg, cfg.batch, cfg.seed)
    first_train = fixed_train if fixed_train is not None else draw_batch(scenario, cfg, cfg.batch, _step_seed(cfg, start))
    update = compile_program(train_step, (objective, settings, theta, opt_state, first_train), folder=program_folder)
    validate = compile_program(per_member_metrics, (objective, theta0, validation), folder=program_folder)
    t_start = time.perf_counter()
    validation_initial = validate.run((objective, theta0, validation))
    spent = Spent.of(history)
    bar = tqdm(total=cfg.steps, initial=start, desc=f"tune {scenario.name}", disable=not progress, unit="step")
    step = start
    try:
        for step in range(start, cfg.steps):
            stop_if_interrupted()
            if spent.stop(cfg, cfg.batch):
                break
            record: dict = {"step": step, "learning_rate": float(schedule(step))}
            if step % cfg.validate_every == 0:
                record["validation"] = batch_figures(validate.run((objective, theta, validation)))
            t0 = time.perf_counter()
            train = fixed_train if fixed_train is not None else draw_batch(scenario, cfg, cfg.batch, _step_seed(cfg, step))
            theta, opt_state, per_member, grad_norm, feasible = update.run((objective, settings, theta, opt_state, train))
            record["grad_norm"] = float(grad_norm) if np.isfinite(grad_norm) else None
            record["train"] = batch_figures(per_member)
            spent.add(record, cfg.batch, time.perf_counter() - t0, bool(feasible))
            history.append(record)
            bar.update(1)
            bar.set_postfix(loss=f"{record['train']['objective']:.4g}", err=record["train"]["mean_position_error"],
                            diverged=record["train"]["diverged"])  # fmt: skip
            if ckpt is not None and (step + 1) % cfg.checkpoint_every == 0:
                ckpt.save(step + 1, theta, opt_state, history)
            if on_step is not None:
                on_step(step, record)
        else:
            step = cfg.steps
    except KeyboardInterrupt:
        if ckpt is not None:
            ckpt.save(len(history), theta, opt_state, history)
        raise
    finally:
        bar.close()
    if ckpt is not None:
        ckpt.save(step, theta, opt_state, history)
    evaluations = [{"evaluation": i, "step": r["step"], "rollouts": r["rollouts"], "wall_s": r["wall_s"],
                    "objective": r["train"]["objective"], "true_objective": r["train"]["true_objective"],
                    "diverged": r["train"]["diverged"]} for i, r in enumerate(h for h in history if "train" in h)]  # fmt: skip
    return finish(scenario, cfg, objective, theta, step, start, history, evaluations, spent, int(opt_state.total_notfinite),
                  validate, validation, validation_initial, t_start, {"update": update})  # fmt: skip


def finish(scenario: Problem, cfg: TuningConfig, objective: Objective, theta: dict, step: int, start: int,
           history: list[dict], evaluations: list[dict], spent: Spent, skipped_updates: int, validate, validation,
           validation_initial: dict, t_start: float, programs: dict) -> TuningResult:  # fmt: skip
    """The result of any method's run at its tuned theta after `step` steps (`start` of them done by an earlier
    session): validation of theta beside validation_initial, the history's last record, the timing of the training
    programs (name -> compiled) and the validation program."""
    validation_tuned = validate.run((objective, theta, validation))
    summary = {"initial": batch_figures(validation_initial), "tuned": batch_figures(validation_tuned)}
    programs = {**programs, "validation": validate}
    return TuningResult(
        theta=theta,
        steps_done=step,
        initial_gains=gain_table(scenario.params.gains),
        tuned_gains=gain_table(objective.gain_map(theta)),
        history=[*history, {"step": step, "validation": summary["tuned"]}],
        validation=summary,
        skipped_updates=skipped_updates,
        timing={"wall_s": time.perf_counter() - t_start, "steps_this_session": step - start,
                "devices": len(jax.devices()), "compile_s": sum(p.timing.compile_s for p in programs.values()),
                "programs": {name: p.timing.as_dict() for name, p in programs.items()}},  # fmt: skip
        per_member={k: {n: np.asarray(v[n]).tolist() for n in MEMBER_METRICS} for k, v in
                    (("initial", validation_initial), ("tuned", validation_tuned))},  # fmt: skip
        method=cfg.method,
        evaluations=evaluations,
        proposals=spent.proposals(),
        budget=spent.budget(cfg),
    )


@dataclasses.dataclass
class Spent:
    """What a run has spent on training so far (restored from its history on resume), and whether its budget is up."""

    rollouts: int = 0
    seconds: float = 0.0
    candidates: int = 0
    infeasible: int = 0
    nan: int = 0
    stopped_by: str = "steps"

    @classmethod
    def of(cls, history: list[dict]) -> Spent:
        trained = [r for r in history if "rollouts" in r]
        if not trained:
            return cls()
        last = trained[-1]
        return cls(rollouts=last["rollouts"], seconds=last["wall_s"], candidates=sum(r["candidates"] for r in trained),
                   infeasible=sum(r["infeasible"] for r in trained), nan=sum(r["nan"] for r in trained))  # fmt: skip

    def stop(self, cfg: TuningConfig, next_rollouts: int) -> bool:
        """Whether the budget forbids the next iteration, of next_rollouts rollouts (and why, in stopped_by)."""
        if cfg.budget_rollouts is not None and self.rollouts + next_rollouts > cfg.budget_rollouts:
            self.stopped_by = "budget_rollouts"
        elif cfg.budget_seconds is not None and self.seconds >= cfg.budget_seconds:
            self.stopped_by = "budget_seconds"
        else:
            return False
        return True

    def add(self, record: dict, rollouts: int, seconds: float, feasible, objectives=None) -> None:
        """Count an iteration of rollouts rollouts and seconds of training into record: "rollouts" and "wall_s"
        (cumulative), "candidates", "infeasible" and "nan" (this iteration's)."""
        feasible = np.atleast_1d(np.asarray(feasible))
        objectives = np.atleast_1d(np.asarray(record["train"]["objective"] if objectives is None else objectives))
        self.rollouts += rollouts
        self.seconds += seconds
        record |= {"rollouts": self.rollouts, "wall_s": self.seconds, "candidates": int(feasible.size),
                   "infeasible": int(np.sum(~feasible)), "nan": int(np.sum(np.isnan(objectives)))}  # fmt: skip
        self.candidates += record["candidates"]
        self.infeasible += record["infeasible"]
        self.nan += record["nan"]

    def proposals(self) -> dict:
        return {"candidates": self.candidates, "infeasible": self.infeasible, "nan": self.nan}

    def budget(self, cfg: TuningConfig) -> dict:
        return {"budget_rollouts": cfg.budget_rollouts, "budget_seconds": cfg.budget_seconds, "rollouts": self.rollouts,
                "seconds": self.seconds, "stopped_by": self.stopped_by}  # fmt: skip
