"""What a tuning run spends and returns: the batch figures, the budget spent, and the result that every method's run
ends in (gains, history, validation before and after, timing)."""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from jaxquad.core.programs import Compiled
from jaxquad.sim.metrics import over_survivors
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.gain_map import gain_table
from jaxquad.studies.tuning.objective import MEMBER_METRICS, REPORTED_METRICS, Objective, TuningBatch, cvar

RISK_FIGURES = {"mean": "objective", "cvar": "objective_cvar", "worst": "objective_worst"}
"""[tuning] risk -> the batch figure it is (batch_figures)."""


def batch_figures(per_member: dict, alpha: float) -> dict:
    """Batch figures: the mean objective over all members, their CVaR at alpha and their largest; position error,
    settling times, largest error, the effort metrics and a formation's error (REPORTED_METRICS, those present) over
    the members that did not diverge; the diverged count."""
    m = {k: np.asarray(v) for k, v in per_member.items()}
    d = m["diverged"]
    return {
        "objective": float(np.mean(m["objective"])),
        "objective_cvar": float(cvar(m["objective"], alpha)),
        "objective_worst": float(np.max(m["objective"])),
        "true_objective": float(np.mean(m["true_objective"])),
        "mean_position_error": over_survivors(m["mean_position_error"], d),
        "settling_time": over_survivors(m["settling_time"], d),
        "settling_surrogate": over_survivors(m["settling_surrogate"], d),
        "max_position_error": over_survivors(m["max_position_error"], d, np.max),
        "diverged": int(np.sum(d)),
    } | {k: _effort(m[k], d) for k in REPORTED_METRICS if k in m}


def _effort(values: np.ndarray, diverged: np.ndarray):
    """An effort metric's mean over the members that did not diverge (per axis for the torques); None if all did."""
    v = values[~diverged.astype(bool)]
    if not v.size:
        return None
    return np.mean(v, axis=0).tolist() if v.ndim > 1 else float(np.mean(v))


def candidate(figures: dict) -> dict:
    """A candidate's fields of an evaluation record, from its batch figures."""
    return {k: figures[k] for k in ("objective", "true_objective", "diverged")}


def evaluations_of(first: int, record: dict, flown: list[dict]) -> list[dict]:
    """A step's candidates as evaluation records numbered from first: {"evaluation", "step", "rollouts", "wall_s"}
    (of the step's record, after Spent.add) and each candidate's own fields."""
    return [
        {
            "evaluation": first + i,
            "step": record["step"],
            "rollouts": record["rollouts"],
            "wall_s": record["wall_s"],
            **c,
        }
        for i, c in enumerate(flown)
    ]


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
        return cls(
            rollouts=last["rollouts"],
            seconds=last["wall_s"],
            candidates=sum(r["candidates"] for r in trained),
            infeasible=sum(r["infeasible"] for r in trained),
            nan=sum(r["nan"] for r in trained),
        )

    def stop(self, cfg: TuningConfig, next_rollouts: int) -> bool:
        """Whether the budget forbids the next iteration, of next_rollouts rollouts (and why, in stopped_by)."""
        if cfg.budget_rollouts is not None and self.rollouts + next_rollouts > cfg.budget_rollouts:
            self.stopped_by = "budget_rollouts"
        elif cfg.budget_seconds is not None and self.seconds >= cfg.budget_seconds:
            self.stopped_by = "budget_seconds"
        else:
            return False
        return True

    def share(self, cfg: TuningConfig, step: int) -> float:
        """The share of the budget spent before step `step`: of the steps, budget_rollouts or budget_seconds,
        whichever is furthest along."""
        shares = [step / cfg.steps]
        if cfg.budget_rollouts is not None:
            shares.append(self.rollouts / cfg.budget_rollouts)
        if cfg.budget_seconds is not None:
            shares.append(self.seconds / cfg.budget_seconds)
        return max(shares)

    def add(self, record: dict, rollouts: int, seconds: float, feasible, objectives) -> None:
        """Count an iteration of rollouts rollouts and seconds of training into record: "rollouts" and "wall_s"
        (cumulative), "candidates", "infeasible" and "nan" (this iteration's)."""
        feasible = np.atleast_1d(np.asarray(feasible))
        objectives = np.atleast_1d(np.asarray(objectives))
        self.rollouts += rollouts
        self.seconds += seconds
        record |= {
            "rollouts": self.rollouts,
            "wall_s": self.seconds,
            "candidates": int(feasible.size),
            "infeasible": int(np.sum(~feasible)),
            "nan": int(np.sum(np.isnan(objectives))),
        }
        self.candidates += record["candidates"]
        self.infeasible += record["infeasible"]
        self.nan += record["nan"]

    def proposals(self) -> dict:
        return {"candidates": self.candidates, "infeasible": self.infeasible, "nan": self.nan}

    def budget(self, cfg: TuningConfig) -> dict:
        return {
            "budget_rollouts": cfg.budget_rollouts,
            "budget_seconds": cfg.budget_seconds,
            "rollouts": self.rollouts,
            "seconds": self.seconds,
            "stopped_by": self.stopped_by,
        }


@dataclasses.dataclass(frozen=True)
class Validation:
    """The validation batch (never trained on), its compiled program and the starting gains' metrics on it."""

    program: Compiled
    batch: TuningBatch
    initial: dict
    """Per-member metrics at the starting gains."""

    def members(self, objective: Objective, theta: dict) -> dict:
        return self.program.run((objective, theta, self.batch))


@dataclasses.dataclass(frozen=True)
class Trained:
    """What the training steps left: the returned theta and its validation, the last iterate's validation, the step
    records, the candidates flown, the budget spent."""

    theta: dict
    """The returned theta ([tuning] select: the best validated, or the last iterate)."""
    final: dict
    """The last iterate's validation figures (the history's closing record)."""
    tuned: dict
    """Per-member validation metrics at theta."""
    selection: dict
    """How theta was chosen (Selection.as_dict)."""
    history: list[dict]
    evaluations: list[dict]
    spent: Spent
    skipped_updates: int
    start: int
    """Steps an earlier session had done (resume)."""
    programs: dict[str, Compiled]
    """The training programs by name."""


@dataclasses.dataclass
class TuningResult:
    """What a finished (or interrupted) run has: the gains, the history, validation before and after."""

    theta: dict
    """The returned parameters {tuned name: array}, 0 at the starting gains (jaxquad.studies.tuning.gain_map)."""
    steps_done: int
    """Training steps in the history (an earlier session's included, on resume)."""
    initial_gains: dict
    """The starting gains as [gains] keys {name: number or list} (gain_map.gain_table)."""
    tuned_gains: dict
    """The gains at theta, as [gains] keys."""
    history: list[dict]
    """One record per step: {"step", "train": batch_figures(...), "rollouts", "wall_s", ...} (adam adds
    "learning_rate" and "grad_norm"), with "validation" at the start, every validate_every steps and at the end."""
    validation: dict
    """{"initial": batch_figures(...) at the starting gains, "tuned": at the tuned gains} on the validation batch."""
    skipped_updates: int
    """Updates skipped because their gradient was not finite (optax.apply_if_finite)."""
    timing: dict
    """{"wall_s", "steps_this_session", "devices", "compile_s" (every program's), "programs": {name:
    ProgramTiming.as_dict()}}, times [s]."""
    per_member: dict
    """Per-member validation metrics {"initial": {...}, "tuned": {...}} (lists)."""
    method: str = "adam"
    """[tuning] method."""
    estimator: dict | None = None
    """{"initial": {...}, "tuned": {...}}: the estimator's constants as [estimator] keys at the start and at theta,
    where some are tuned; None otherwise."""
    gain_schedule: dict | None = None
    """A [tuning] gain_schedule's result: {"over", "periodic", "span_s", "knot_times_s", "values": {gain: the gain at
    each knot}} (the tuned_gains entry of a scheduled gain is its value before the factor); None without one."""
    evaluations: list[dict] = dataclasses.field(default_factory=list)
    """One record per candidate flown on the training batch: {"evaluation", "step", "rollouts", "wall_s",
    "objective", "true_objective", "diverged"} (and its "theta" for a search), rollouts and wall_s cumulative
    (training only)."""
    proposals: dict = dataclasses.field(default_factory=dict)
    """{"candidates": gains sets flown in training, "infeasible": of them violating their conditions, "nan": of them
    with a NaN objective}."""
    budget: dict = dataclasses.field(default_factory=dict)
    """{"budget_rollouts", "budget_seconds" (as configured), "rollouts", "seconds" (spent), "stopped_by": "steps",
    "budget_rollouts", "budget_seconds", "patience" or the method's own reason}."""
    selection: dict = dataclasses.field(default_factory=dict)
    """{"select", "risk", "figure" (the validation figure compared), "best_step" (the step whose gains theta is),
    "best_value", "validations" (made, the start's and the end's included), "patience"}."""

    @classmethod
    def of(
        cls,
        scenario: Problem,
        cfg: TuningConfig,
        objective: Objective,
        trained: Trained,
        validation: Validation,
        t_start: float,
    ) -> TuningResult:
        """The result at the returned theta: its validation beside the start's, the history closed by the last
        iterate's validation, the timing of the training and validation programs since t_start."""
        tuned = trained.tuned
        summary = {
            "initial": batch_figures(validation.initial, cfg.risk_alpha),
            "tuned": batch_figures(tuned, cfg.risk_alpha),
        }
        programs = {**trained.programs, "validation": validation.program}
        steps = len(trained.history)
        return cls(
            theta=trained.theta,
            steps_done=steps,
            initial_gains=gain_table(scenario.params.gains),
            tuned_gains=gain_table(objective.gain_map(trained.theta)),
            history=[*trained.history, {"step": steps, "validation": trained.final}],
            validation=summary,
            skipped_updates=trained.skipped_updates,
            timing={
                "wall_s": time.perf_counter() - t_start,
                "steps_this_session": steps - trained.start,
                "devices": len(jax.devices()),
                "compile_s": sum(p.timing.compile_s for p in programs.values()),
                "programs": {name: p.timing.as_dict() for name, p in programs.items()},
            },
            per_member={
                k: {n: np.asarray(v[n]).tolist() for n in (*MEMBER_METRICS, *REPORTED_METRICS) if n in v}
                for k, v in (("initial", validation.initial), ("tuned", tuned))
            },
            method=cfg.method,
            estimator=_estimator_tables(objective, trained.theta),
            gain_schedule=_schedule_table(objective, trained.theta),
            evaluations=trained.evaluations,
            proposals=trained.spent.proposals(),
            budget=trained.spent.budget(cfg),
            selection=trained.selection,
        )


def _estimator_tables(objective: Objective, theta: dict) -> dict | None:
    """TuningResult.estimator: the estimator's constants as [estimator] keys, at theta = 0 and at theta."""
    gm = objective.gain_map
    if gm.estimator is None:
        return None
    table = lambda c: {f.name: float(getattr(c, f.name)) for f in dataclasses.fields(c)}  # noqa: E731
    return {"initial": table(gm.estimator), "tuned": table(gm.estimator_constants(theta))}


def _schedule_table(objective: Objective, theta: dict) -> dict | None:
    """TuningResult.gain_schedule: each scheduled gain's value at its knots, g0 exp(theta_j), and where they are."""
    sch = objective.gain_map.schedule
    if sch is None:
        return None
    span = float(sch.span)
    K = next(iter(sch.knots.values())).shape[0]
    times = np.arange(K) * span / K if sch.periodic else np.linspace(0.0, span, K)
    g0 = objective.gain_map.initial
    return {
        "over": "phase" if sch.periodic else "time",
        "periodic": sch.periodic,
        "span_s": span,
        "knot_times_s": times.tolist(),
        "values": {n: (float(getattr(g0, n)) * np.exp(np.asarray(theta[n]))).tolist() for n in sch.knots},
    }
