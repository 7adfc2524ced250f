"""The built-in presets are TOML data (jaxquad/app/presets): each loads, and the derived numbers they carry are what
they say they are."""

import tomllib

import numpy as np
import pytest

from jaxquad.app.presets import PRESET_FOLDER, PRESETS
from jaxquad.app.schema import resolve
from jaxquad.core import so3
from jaxquad.model.params import MAMBO_THESIS


def _file(name):
    return tomllib.loads((PRESET_FOLDER / f"{name}.toml").read_text())


def test_every_file_is_a_preset_with_a_description():
    names = sorted(f.name.removesuffix(".toml") for f in PRESET_FOLDER.iterdir() if f.name.endswith(".toml"))
    assert names == sorted(PRESETS) and len(names) >= 15
    for name in names:
        assert _file(name)["description"].strip()
        assert set(_file(name)) <= {
            "description",
            "extends",
            "controller",
            "gains",
            "initial",
            "simulation",
            "sampling",
            "tuning",
            "trajectory",
            "model",
            "plant",
            "wind",
            "batch",
            "convergence",
            "formation",
        }


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_each_preset_resolves(name):
    resolve(PRESETS[name][1])


def test_extends_lays_the_base_under_the_file():
    assert PRESETS["tune-of-5ms"][1]["initial"] == PRESETS["thesis-6.2"][1]["initial"]
    assert PRESETS["tune-of-5ms"][1]["gains"] == PRESETS["mambo-6.2-scaled"][1]["gains"]
    assert PRESETS["tune-of-5ms"][1]["sampling"] == {"sensors": "mambo", "rotors": True}
    assert PRESETS["mambo-6.2"][1]["sampling"] == {}
    assert "extends" not in PRESETS["thesis-5.3"][1] and PRESETS["thesis-5.3"][1]["simulation"] == {"duration": 10.0}


def test_the_projected_5_25c_is_the_nearest_rotation_to_the_printed_one():
    printed = [[0.995, 0.0, 0.101], [0.0, 1.0, 0.0], [-0.101, 0.0, 0.995]]
    assert _file("thesis-6.2")["initial"]["R_hat"] == so3.project(printed).tolist()
    assert np.linalg.norm(np.asarray(printed)[:, 0]) == pytest.approx(1.000113, abs=1e-6)


def test_the_scaled_attitude_gains_are_30_J():
    gains = _file("mambo-6.2-scaled")["gains"]
    J = np.asarray(MAMBO_THESIS["J"])
    assert gains["K_omega"] == (30.0 * J).tolist() and gains["C_omega"] == (30.0 * J).tolist()
    assert gains["k"] == pytest.approx((1.8e-3 * np.array([2.0, 3.0, 4.0])).tolist(), rel=1e-15)
