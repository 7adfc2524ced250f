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
            "vehicle",
            "excitation",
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


def test_the_default_attitude_gains_follow_the_inertia_the_controller_knows():
    """(4.32) on [model]'s J: 30 J and 70 J of a Crazyflie 2.1's inertia (written out), a gain that [gains] gives
    kept as given, output feedback's (5.26) untouched, and on the thesis' J the Table 4.2 values (1.749e-3, 2.151e-3,
    3e-3 and 4.081e-3, 5.019e-3, 7e-3), as every state-feedback Mambo preset flies them."""
    from jaxquad.control.output_feedback import THESIS_OUTPUT_GAINS

    crazyflie = {"inertia": [1.4e-5, 1.4e-5, 2.17e-5], "mass": 0.027}
    g = resolve({"model": crazyflie})["gains"]
    np.testing.assert_allclose(g["K_omega"], [4.2e-4, 4.2e-4, 6.51e-4], rtol=1e-15)
    np.testing.assert_allclose(g["K_R"], [9.8e-4, 9.8e-4, 1.519e-3], rtol=1e-15)
    given = resolve({"model": crazyflie, "gains": {"K_R": [1.0, 2.0, 3.0]}})["gains"]
    assert given["K_R"] == [1.0, 2.0, 3.0] and given["K_omega"] == g["K_omega"]
    output = resolve({"model": crazyflie, "controller": {"kind": "output"}})["gains"]
    assert output["K_omega"] == list(THESIS_OUTPUT_GAINS["K_omega"])
    mambo = resolve({})["gains"]
    np.testing.assert_allclose(mambo["K_omega"], [1.749e-3, 2.151e-3, 3e-3], rtol=1e-15)
    np.testing.assert_allclose(mambo["K_R"], [4.081e-3, 5.019e-3, 7e-3], rtol=1e-15)
    for name, (_, raw) in PRESETS.items():
        r = resolve(raw)
        if r["controller"]["kind"] == "state" and "formation" not in r and "model" not in raw:
            own = mambo if r["vehicle"]["name"] == "mambo" else {"K_omega": g["K_omega"], "K_R": g["K_R"]}
            for key in ("K_omega", "K_R"):
                assert r["gains"][key] == raw.get("gains", {}).get(key, own[key]), (name, key)
    assert resolve(PRESETS["crazyflie-circle"][1])["gains"]["K_omega"] == g["K_omega"]  # its own J, by its vehicle
