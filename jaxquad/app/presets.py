"""The built-in scenarios named after the thesis, one TOML file each in jaxquad/app/presets/."""

from __future__ import annotations

import importlib.resources
import tomllib

from jaxquad.app.schema import merge

PRESET_FOLDER = importlib.resources.files("jaxquad.app") / "presets"
"""The built-in scenarios, one TOML file each: `description`, optionally `extends` (another preset laid under it),
and the sections and keys that differ from the defaults."""


def _read_presets() -> dict[str, tuple[str, dict]]:
    files = {f.name.removesuffix(".toml"): f for f in PRESET_FOLDER.iterdir() if f.name.endswith(".toml")}
    raw = {name: tomllib.loads(f.read_text()) for name, f in sorted(files.items())}
    out: dict[str, tuple[str, dict]] = {}

    def resolve_preset(name: str, seen: tuple[str, ...] = ()) -> dict:
        doc = dict(raw[name])
        doc.pop("description")
        base = doc.pop("extends", None)
        if base in seen + (name,):
            raise RuntimeError(f"preset {name} extends itself through {seen}")
        return merge(resolve_preset(base, seen + (name,)), doc) if base else doc

    for name, doc in raw.items():
        out[name] = (doc["description"], resolve_preset(name))
    return out


PRESETS: dict[str, tuple[str, dict]] = _read_presets()
"""Built-in scenarios: (description, the keys that differ from DEFAULTS)."""
