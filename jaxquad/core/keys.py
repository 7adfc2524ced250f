"""Scenario keys declared once: a dataclass field whose default is the key's, and whose metadata holds the rest of the
key (Key: its type, unit, meaning and check). The class that holds a section's settings declares the section, so its
defaults, its checks and its documentation (jaxquad.app.keys, docs/scenarios.md) come from the one declaration."""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any

from jaxquad.core.errors import JaxquadError

Check = Callable[[str, Any], None]
"""check(key, value), key as a message names it ("[tuning] batch"): None, or a ValueError in one line that names
the key, the value found and the fix."""

MISSING = dataclasses.MISSING
"""The default of a key without one: a required key ([batch] size), or one absent unless given ([sampling] plant_dt)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Key:
    """A scenario key, but for its name."""

    default: Any
    """MISSING: none."""
    doc: str
    """Its meaning, a sentence or two (a cell of docs/scenarios.md)."""
    type: str = "number"
    """As docs/scenarios.md writes it: "number", "integer", "boolean", "string", "3 numbers", ..."""
    unit: str = ""
    check: Check | None = None
    """Its own check (None: checked with the others, where the settings are built)."""


def key(default: Any = MISSING, *, doc: str, type: str = "number", unit: str = "", check: Check | None = None) -> Any:
    """A dataclass field that declares the key of its name: its default, and its Key in metadata["key"]."""
    return dataclasses.field(
        default=default, metadata={"key": Key(default=default, doc=doc, type=type, unit=unit, check=check)}
    )


def derived(**keys: Key) -> Any:
    """A dataclass field without a key of its own, computed from the keys given here (metadata["keys"])."""
    return dataclasses.field(metadata={"keys": keys})


def declared(cls) -> dict[str, Key]:
    """The keys a dataclass declares, in field order: each field's own (key) and those it is computed from (derived)."""
    out: dict[str, Key] = {}
    for f in dataclasses.fields(cls):
        out |= f.metadata.get("keys", {})
        if "key" in f.metadata:
            out[f.name] = f.metadata["key"]
    return out


def defaults(keys: dict[str, Key]) -> dict[str, Any]:
    """{name: default} of the keys (None where a key has none), each a copy."""
    return {name: None if k.default is MISSING else copy.deepcopy(k.default) for name, k in keys.items()}


def check(keys: dict[str, Key], where: str, values: dict) -> None:
    """Each key's own check on its entry of values, in declaration order, the key named as "{where} {name}".

    Raises:
        JaxquadError: the first value refused (its check's message).
    """
    for name, k in keys.items():
        if k.check is not None and name in values:
            k.check(f"{where} {name}", values[name])


def is_number(value) -> bool:
    """A real number (an int or a float, not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def is_integer(value) -> bool:
    """An int, not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def rule(ok: Callable[[Any], bool], message: str) -> Check:
    """A check: ok(value), else a ValueError of message, a template of {key} and {value} ("{key} must be ..., got
    {value!r}")."""

    def one(name: str, value) -> None:
        if not ok(value):
            raise JaxquadError(message.format(key=name, value=value))

    return one


def every(*checks: Check) -> Check:
    """A check: each of checks in turn."""

    def one(name: str, value) -> None:
        for c in checks:
            c(name, value)

    return one


def choice(options: tuple, hint: str = "") -> Check:
    """A check: one of options (hint: what the message adds, e.g. the command-line flag)."""

    def one(name: str, value) -> None:
        if value not in options:
            raise JaxquadError(f"{name} = {value!r} is unknown; choose one of {options}{hint}")

    return one


positive = rule(lambda v: is_number(v) and 0 < v < math.inf, "{key} must be positive and finite, got {value!r}")
non_negative = rule(lambda v: is_number(v) and 0 <= v < math.inf, "{key} must be >= 0 and finite, got {value!r}")
positive_integer = rule(lambda v: is_integer(v) and v >= 1, "{key} must be a positive integer, got {value!r}")
non_negative_integer = rule(lambda v: is_integer(v) and v >= 0, "{key} must be a non-negative integer, got {value!r}")
integer = rule(is_integer, "{key} must be an integer, got {value!r}")
boolean = rule(lambda v: isinstance(v, bool), "{key} must be true or false, got {value!r}")
spread = rule(
    lambda v: is_number(v) and 0 <= v < math.inf, "{key} is a spread and must be >= 0 and finite, got {value!r}"
)
relative_spread = every(
    non_negative, rule(lambda v: v < 1, "{key} is a relative spread and must be < 1 (a positive factor), got {value!r}")
)
"""A factor's spread u in (1 + u): >= 0, finite and below 1, so that 1 - u stays positive."""
