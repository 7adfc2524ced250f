"""A tuning run's checkpoint: the steps done, their records and the candidates flown, beside the method's own state
(jaxquad.studies.tuning.method), in one .npz written atomically and read back only by a run with the same
fingerprint."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from jaxquad.core.errors import JaxquadError
from jaxquad.studies import checkpoints
from jaxquad.studies.problem import Problem
from jaxquad.studies.tuning.config import TuningConfig
from jaxquad.studies.tuning.result import candidate, evaluations_of


def fingerprint(scenario: Problem, cfg: TuningConfig) -> str:
    """A hash of everything that decides the run's numbers (the resolved scenario with [tuning]), for resume. The
    budgets and patience decide only where a run stops (a run they stopped resumes with larger ones), select only
    which validated set it returns; risk, risk_alpha, max_error (the kept set is in the checkpoint), hybrid's
    search_share and polish, per_drone and gain_schedule enter where they are set, so that a checkpoint written
    before they existed still resumes."""
    stops = ("budget_rollouts", "budget_seconds", "patience", "select")
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in stops}
    if cfg.risk == "mean":
        del settings["risk"]
    if cfg.risk != "cvar":
        del settings["risk_alpha"]
    if cfg.max_error is None:
        del settings["max_error"]
    if cfg.method != "hybrid":
        del settings["search_share"], settings["polish"]
    if not cfg.per_drone:
        del settings["per_drone"]
    if cfg.gain_schedule is None:
        del settings["gain_schedule"]
    scenario_only = {k: v for k, v in scenario.resolved.items() if k != "tuning"}
    return checkpoints.fingerprint({"scenario": scenario_only, "tuning": settings})


@dataclasses.dataclass(frozen=True)
class Saved:
    """What a checkpoint holds: the steps done, one record per step, one per candidate flown, the method's arrays."""

    step: int
    history: list[dict]
    evaluations: list[dict]
    arrays: dict[str, np.ndarray]


class Checkpoint:
    """A tuning run's .npz: step, history and evaluations (JSON) beside the method's arrays; written atomically,
    checked against the run's fingerprint."""

    def __init__(self, path: str | os.PathLike, fingerprint: str):
        self.path = Path(path)
        self.fingerprint = fingerprint

    def save(self, history: list[dict], evaluations: list[dict], arrays: dict[str, np.ndarray]) -> None:
        checkpoints.save(
            self.path,
            self.fingerprint,
            step=len(history),
            history=json.dumps(history),
            evaluations=json.dumps(evaluations),
            **arrays,
        )

    def load(self) -> Saved:
        """The saved run (a checkpoint of an earlier version without evaluations: one per step's training record).

        Raises:
            JaxquadError: no checkpoint at the path, one written by a different scenario or [tuning] section, or an
                incomplete one.
        """
        z = checkpoints.load(
            self.path,
            self.fingerprint,
            "checkpoint",
            "run without --resume to start, or pass --checkpoint",
            "was written by a different scenario or [tuning] section; resume with the same settings, "
            "or start afresh without --resume",
        )
        try:
            history = json.loads(str(z["history"]))
            if "evaluations" in z:
                evaluations = json.loads(str(z["evaluations"]))
            else:
                trained = [r for r in history if "train" in r]  # adam's: one candidate a step
                evaluations = [e for i, r in enumerate(trained) for e in evaluations_of(i, r, [candidate(r["train"])])]
            arrays = {k: v for k, v in z.items() if k not in ("fingerprint", "step", "history", "evaluations")}
            return Saved(int(z["step"]), history, evaluations, arrays)
        except (KeyError, ValueError) as e:
            raise self.incomplete(e) from None

    def incomplete(self, e: Exception) -> JaxquadError:
        return JaxquadError(
            f"the checkpoint {self.path} is incomplete ({e}); delete it and start afresh without --resume"
        )
