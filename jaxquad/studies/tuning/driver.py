"""The one run of every tuning method: steps until the step count, the budget or the method stops it, with
validation, progress, step records, checkpoints, interruption and the result done the same way for each.

A step's state, record and candidates are committed together once the step is whole, so that an interruption at any
point keeps whole steps: the checkpoint it writes resumes to the result an uninterrupted run ends with.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from jaxquad.core.errors import JaxquadError
from jaxquad.core.interrupts import Interrupted, deferred, stop_if_interrupted
from jaxquad.core.parallel import replicated
from jaxquad.core.programs import compile_program
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.adam import Adam
from jaxquad.studies.tuning.batches import Batches
from jaxquad.studies.tuning.checkpoint import Checkpoint, fingerprint
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.hybrid import Hybrid
from jaxquad.studies.tuning.injection import InjectedSearch
from jaxquad.studies.tuning.lbfgs import Lbfgs
from jaxquad.studies.tuning.lm import LevenbergMarquardt
from jaxquad.studies.tuning.method import Method
from jaxquad.studies.tuning.objective import make_objective, per_member_metrics
from jaxquad.studies.tuning.result import Spent, Trained, TuningResult, Validation, batch_figures, evaluations_of
from jaxquad.studies.tuning.search import Search
from jaxquad.studies.tuning.selection import Selection

METHOD_CLASSES: dict[str, type[Method]] = {
    "adam": Adam,
    "cmaes": Search,
    "sep-cmaes": Search,
    "bo": Search,
    "random": Search,
    "lm": LevenbergMarquardt,
    "lbfgs": Lbfgs,
    "hybrid": Hybrid,
    "cmaes-grad": InjectedSearch,
}
"""[tuning] method -> the Method that runs it."""


def run(
    scenario: Problem,
    cfg: TuningConfig,
    *,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    on_step: Callable[[int, dict], None] | None = None,
    program_folder: str | os.PathLike | None = None,
) -> TuningResult:
    """Tune by cfg.method for cfg.steps steps or its budget (jaxquad.studies.tuning.tune's contract).

    Raises:
        Interrupted: Ctrl-C or SIGTERM, with what the checkpoint keeps (the whole steps done, or nothing yet).
    """
    ckpt = Checkpoint(checkpoint, fingerprint(scenario, cfg)) if checkpoint is not None else None
    disk = _OnDisk(ckpt, resume)
    try:
        return _run(scenario, cfg, disk, resume, progress, on_step, program_folder)
    except KeyboardInterrupt:
        raise Interrupted(disk.kept()) from None


class _OnDisk:
    """The checkpoint and the steps it holds: written whole (an interrupt during the write waits for its end), and
    told truthfully after an interrupt."""

    def __init__(self, ckpt: Checkpoint | None, resume: bool):
        self.ckpt, self.resume = ckpt, resume
        self.steps: int | None = None
        """The steps the checkpoint holds, once known (read on resume, or written here)."""

    def save(self, history: list[dict], evaluations: list[dict], arrays: dict) -> None:
        if self.ckpt is not None:
            with deferred("checkpoint write"):
                self.ckpt.save(history, evaluations, arrays)
                self.steps = len(history)

    def kept(self) -> str:
        """What is kept, as a sentence true of the disk."""
        if self.ckpt is None:
            return "nothing was saved (no checkpoint was given)"
        if self.steps is None and self.resume:
            return f"nothing new was saved; {self.ckpt.path} is as it was (run the same command to continue)"
        if self.steps is None:
            return f"nothing was saved yet (it stopped before its first step); {self.ckpt.path} was not written"
        steps = f"{self.steps} step{'' if self.steps == 1 else 's'}"
        return f"{steps} saved in {self.ckpt.path}; run the same command with --resume to continue"


def _run(scenario, cfg, disk: _OnDisk, resume, progress, on_step, program_folder) -> TuningResult:
    """run's work, its checkpoint in disk: the method and its state (resumed from disk if asked), the compile, the
    validation and the steps."""
    from tqdm.auto import tqdm

    ckpt = disk.ckpt
    objective = make_objective(scenario, cfg)
    batches = Batches.of(scenario, cfg)
    method = METHOD_CLASSES[cfg.method](objective, cfg, batches)
    state, history, evaluations, saved = method.init(), [], [], None
    if resume:
        if ckpt is None:
            raise JaxquadError("resume needs a checkpoint path")
        saved = ckpt.load()
        try:
            state = method.restore(saved.arrays, ckpt.path)
        except KeyError as e:
            raise ckpt.incomplete(e) from None
        history, evaluations = saved.history, saved.evaluations
        disk.steps = len(history)
    start = len(history)
    theta0 = replicated(objective.gain_map.theta0())
    programs = method.compile(program_folder, start)
    validate = compile_program(
        per_member_metrics, (objective, theta0, batches.validation), folder=program_folder, dtype=objective.dtype
    )
    t_start = time.perf_counter()
    validation = Validation(validate, batches.validation, validate.run((objective, theta0, batches.validation)))
    figures = lambda members: batch_figures(members, cfg.risk_alpha)  # noqa: E731
    initial = figures(validation.initial)
    selection = (
        Selection.start(cfg, theta0, initial)
        if saved is None
        else Selection.resumed(cfg, theta0, initial, history, saved.arrays)
    )
    last: tuple[int, dict] | None = None  # the latest validation: (steps done, per-member metrics)
    spent = Spent.of(history)

    def save() -> None:
        disk.save(history, evaluations, method.arrays(state) | selection.arrays())

    bar = tqdm(
        total=cfg.steps,
        initial=start,
        desc=f"tune {scenario.name}{method.label}",
        disable=None if progress else True,
        unit="step",
    )
    try:
        for step in range(start, cfg.steps):
            stop_if_interrupted()
            state = method.moved_on(state, spent.share(cfg, step))
            reason = method.stopped(state)
            if reason is not None:
                spent.stopped_by = reason
                break
            if spent.stop(cfg, method.rollouts(state)):
                break
            record: dict = {"step": step, **method.record(step)}
            if step % cfg.validate_every == 0:  # step 0's gains are the start's, validated already
                last = (step, validation.initial if step == 0 else validation.members(objective, method.theta(state)))
                record["validation"] = figures(last[1])
                if step > 0:  # step 0's is the start's
                    selection.offer(step, method.theta(state), record["validation"])
                if selection.patience_out(cfg):
                    spent.stopped_by = "patience"
                    break
            t0 = time.perf_counter()
            next_state, outcome = method.update(state, step)
            record |= {**outcome.fields, "train": outcome.train}
            spent.add(record, outcome.rollouts, time.perf_counter() - t0, outcome.feasible, outcome.objectives)
            flown = evaluations_of(len(evaluations), record, outcome.flown)
            state, history, evaluations = next_state, [*history, record], [*evaluations, *flown]  # the step, whole
            bar.update(1)
            bar.set_postfix(outcome.postfix)
            if len(history) % cfg.checkpoint_every == 0:
                save()
            if on_step is not None:
                on_step(step, record)
    except KeyboardInterrupt:
        save()
        raise
    finally:
        bar.close()
    save()
    steps = len(history)
    final = last[1] if last is not None and last[0] == steps else validation.members(objective, method.theta(state))
    if last is None or last[0] != steps:
        selection.offer(steps, method.theta(state), figures(final))
    theta = selection.theta if cfg.select == "best" else method.theta(state)
    if cfg.select == "last" or selection.step == steps:
        tuned = final
    else:
        tuned = validation.initial if selection.step == 0 else validation.members(objective, theta)
    trained = Trained(
        theta=theta,
        final=figures(final),
        tuned=tuned,
        selection=selection.as_dict(cfg),
        history=history,
        evaluations=evaluations,
        spent=spent,
        skipped_updates=method.skipped_updates(state),
        start=start,
        programs=programs,
    )
    return TuningResult.of(scenario, cfg, objective, trained, validation, t_start)
