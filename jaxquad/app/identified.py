"""[tuning] plant_from: the identified plant of `jaxquad identify --out DIR` laid into a scenario (identified.toml's
[plant] keys over the scenario's), and the spread its tuning draws from (identification.json's covariance beside it)
(docs/identification.md, Tuning on it)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from jaxquad.app.schema import ScenarioError
from jaxquad.core.errors import JaxquadError
from jaxquad.identification.prior import PlantPrior, plant_prior

DOCUMENT = "identification.json"
"""The fit's document beside identified.toml."""


def anchor(raw: dict, folder: Path) -> None:
    """A plant_from given in a scenario file, taken relative to the file's folder (in place)."""
    section = raw.get("tuning")
    if isinstance(section, dict) and isinstance(section.get("plant_from"), str):
        path = Path(section["plant_from"])
        if not path.is_absolute():
            section["plant_from"] = str((folder / path).resolve())


def with_identified_plant(raw: dict) -> dict:
    """raw with identified.toml's [plant] keys over its own where [tuning] plant_from names one.

    Raises:
        ScenarioError: plant_from naming no file, or a file that is not TOML or has no [plant] table.
    """
    section = raw.get("tuning")
    path = section.get("plant_from") if isinstance(section, dict) else None
    if not isinstance(path, str) or not path:
        return raw
    file = Path(path)
    if not file.is_file():
        raise ScenarioError(
            f"[tuning] plant_from = {path!r} is not a file: give the identified.toml that `jaxquad identify --out DIR` "
            "wrote"
        )
    try:
        doc = tomllib.loads(file.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError(f"[tuning] plant_from = {path!r}: {e}") from None
    plant = doc.get("plant")
    if not isinstance(plant, dict):
        raise ScenarioError(f"[tuning] plant_from = {path!r} has no [plant] table (is it identify's identified.toml?)")
    own = raw.get("plant")
    return {**raw, "plant": {**(own if isinstance(own, dict) else {}), **plant}}


def read_prior(path: str) -> PlantPrior:
    """The spread of the plant identified in path's folder (its identification.json).

    Raises:
        ScenarioError: no identification.json beside it, or one without a usable "covariance".
    """
    doc_path = Path(path).parent / DOCUMENT
    where = f"[tuning] plant_from = {path!r}: {doc_path}"
    if not doc_path.is_file():
        raise ScenarioError(
            f"{where} is missing; the draws are spread by its covariance. Keep identify's folder whole, or set "
            "[tuning] plant_sigmas = 0 to tune on the identified plant alone"
        )
    try:
        doc = json.loads(doc_path.read_text(encoding="utf-8"))
        cov = doc["covariance"]
        return plant_prior(list(cov["names"]), cov["matrix"], where)
    except JaxquadError as e:
        raise ScenarioError(str(e)) from None
    except (ValueError, KeyError, TypeError) as e:
        raise ScenarioError(f"{where} has no covariance of the fit ({e}); run jaxquad identify again") from None
