"""A scenario as TOML text (`jaxquad show`): tables, arrays of tables, and inline values written as JSON writes
them, which TOML reads the same (numbers, strings, booleans and nested arrays; JSON's escapes are TOML's)."""

from __future__ import annotations

import json
import math


def toml_text(doc: dict) -> str:
    """doc (a scenario's sections and keys) as TOML that tomllib reads back to doc, less its keys of value None
    (a key left unset, which reads back as unset).

    Raises:
        ValueError: a value TOML cannot hold (None in an array, NaN or infinity) or a key that is not a string.
    """
    return "".join(_table(doc, ())).lstrip("\n")


def _table(table: dict, name: tuple[str, ...], header: str = "[{}]") -> list[str]:
    scalars = {k: v for k, v in table.items() if v is not None and not _is_table(v) and not _is_array_of_tables(v)}
    shown = scalars or not table or header != "[{}]"  # a table of tables alone needs no header of its own
    lines = [f"\n{header.format('.'.join(map(_key, name)))}\n"] if name and shown else []
    lines += [f"{_key(k)} = {_value(v, (*name, k))}\n" for k, v in scalars.items()]
    for k, v in table.items():
        if _is_table(v):
            lines += _table(v, (*name, k))
        elif _is_array_of_tables(v):
            for item in v:
                lines += _table(item, (*name, k), "[[{}]]")
    return lines


def _is_table(v) -> bool:
    return isinstance(v, dict)


def _is_array_of_tables(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _key(k) -> str:
    if not isinstance(k, str):
        raise ValueError(f"a TOML key is a string, got {k!r}")
    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def _value(v, where: tuple[str, ...]) -> str:
    flat = v if isinstance(v, list) else [v]
    while any(isinstance(x, list) for x in flat):
        flat = [y for x in flat for y in (x if isinstance(x, list) else [x])]
    for x in flat:
        if x is None or (isinstance(x, float) and not math.isfinite(x)) or isinstance(x, dict):
            raise ValueError(f"{'.'.join(where)} = {v!r}: TOML has no such value")
    return json.dumps(v, ensure_ascii=False)
