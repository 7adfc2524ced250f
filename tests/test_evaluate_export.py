"""`jaxquad export` (a MATLAB script that reads back to every number, a [gains] block) and `jaxquad evaluate` (a gain
set beside a scenario's own on its validation batch, checked against single rollouts)."""

import json
import re
import tomllib

import numpy as np
import pytest

from jaxquad.app.cli import main
from jaxquad.app.scenario import load, load_with_gains

TUNED = {
    "k_rho": 2.952336365298136,
    "k_nu": 0.875857207271589,
    "k0": 16.53030114203701,
    "k": [2.8038335558337204, 2.8590430787786385, 3.3384901383514034],
    "K_omega": [0.0007734316105939021, 0.0008295498742862065, 0.005204793199844051],
    "K_R": [0.011722743170607834, 0.015620480751330818, 0.003585477292151365],
    "k_int": 0.31415926535897931,
}
"""Gains as `jaxquad tune` writes them (tune-sf's tuned gains, and a k_int)."""

SHORT = ["simulation.duration=3.0", "tuning.validation_batch=4", "controller.integral='position'", "gains.k_int=0.5"]


def tune_json(tmp_path) -> str:
    """A tune JSON for thesis-4.2 with integral action: the keys export and evaluate read."""
    sc = load("tune-sf", SHORT)
    doc = {
        "method": "adam",
        "scenario": {k: v for k, v in sc.resolved.items() if k != "tuning"} | {"name": sc.name},
        "tuning": {"tuned": list(TUNED), "validation_batch": 64, "validation_seed": 1},
        "initial_gains": {},
        "tuned_gains": TUNED,
        "validation": {"initial": {"objective": 0.0728, "diverged": 0}, "tuned": {"objective": 0.0497, "diverged": 0}},
    }
    path = tmp_path / "tune.json"
    path.write_text(json.dumps(doc))
    return str(path)


def read_matlab(text: str) -> dict:
    """name = value; lines of a MATLAB script: a number, [a b c] or diag([a b c]); comments skipped."""
    out = {}
    for line in text.splitlines():
        code = line.split("%", 1)[0].strip()
        if not code:
            continue
        m = re.fullmatch(r"(\w+) = (diag\(\[(?P<d>[^\]]*)\]\)|\[(?P<v>[^\]]*)\]|(?P<s>[-+0-9.eE]+));", code)
        assert m, line
        if m["s"] is not None:
            out[m[1]] = float(m["s"])
        else:
            out[m[1]] = (
                ("diag", [float(x) for x in m["d"].split()])
                if m["d"] is not None
                else [float(x) for x in m["v"].split()]
            )
    return out


def test_export_writes_a_matlab_script_that_reads_back_to_every_number(tmp_path, capsys):
    src = tune_json(tmp_path)
    m, t = tmp_path / "gains.m", tmp_path / "gains.toml"
    assert main(["export", src, "--matlab", str(m), "--toml", str(t)]) == 0
    text = m.read_text()
    assert "tune-sf" in text and "objective: 0.0728 at the starting gains, 0.0497 tuned" in text
    got = read_matlab(text)
    for name, value in TUNED.items():
        want = ("diag", value) if name in ("K_omega", "K_R") else value
        assert got.pop(name) == want, name  # float64 round trip: 17 significant digits
    assert got == {"kinf_factor": 0.9, "integral_limit": 10.0}
    assert tomllib.loads(t.read_text()) == {"gains": TUNED}
    assert main(["export", src]) == 2 and "writes nothing without --matlab" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text('{"gains": {}}')
    assert main(["export", str(tmp_path / "bad.json"), "--toml", str(t)]) == 2
    assert "is not the JSON of `jaxquad tune`" in capsys.readouterr().err


def test_evaluate_flies_both_gain_sets_on_the_validation_batch(tmp_path, capsys):
    """The exported [gains] TOML and the tune JSON give the same figures; member 0 of each equals a plain rollout of
    that start with those gains (a second code path); the scenario's own column is the scenario's gains."""
    import jax

    from jaxquad.sim.batch import simulate
    from jaxquad.studies.tuning import draw_batch

    src = tune_json(tmp_path)
    toml = tmp_path / "gains.toml"
    assert main(["export", src, "--toml", str(toml)]) == 0
    out = {}
    for gains in (src, str(toml)):
        path = tmp_path / f"{len(out)}.json"
        assert main(["evaluate", gains, "tune-sf", *sum((["--set", s] for s in SHORT), []), "--json", str(path)]) == 0
        out[gains] = json.loads(path.read_text())
    printed = capsys.readouterr().out
    held_out = "starts of seed 2 (held out: the tuning trained on seed 0, validated on 1; position 0.5, velocity 0.2"
    assert held_out in printed and "mean_position_error" in printed
    a, b = out.values()
    assert a["validation"] == b["validation"] and a["gains"]["evaluated"] == TUNED
    assert a["held_out"] and a["tuning"]["validation_seed"] == 2
    own = tmp_path / "own.json"
    assert (
        main(["evaluate", src, "tune-sf", *sum((["--set", s] for s in SHORT), []), "--seed", "1", "--json", str(own)])
        == 0
    )
    assert "starts of seed 1 (the tuning's validation draws;" in capsys.readouterr().out
    own_doc = json.loads(own.read_text())
    assert not own_doc["held_out"] and own_doc["validation"] != a["validation"]
    assert a["gains"]["scenario"]["k_int"] == 0.5 and set(a) >= {"scenario", "gains_file", "tuning", "per_member"}
    base = load("tune-sf", SHORT)
    cfg = base.tuning()
    x0 = jax.tree.map(lambda leaf: leaf[0], draw_batch(base, cfg, 4, 2).x0)  # the held-out seed
    for column, sc in (("scenario", base), ("evaluated", load_with_gains("tune-sf", SHORT, src))):
        r = simulate(sc.controller, sc.simulation, sc.params, x0)
        assert a["per_member"][column]["mean_position_error"][0] == pytest.approx(
            float(r.metrics.mean_position_error), rel=1e-12
        )
    assert np.all(np.isfinite(a["per_member"]["evaluated"]["objective"]))


def test_evaluate_names_a_gains_file_it_cannot_use(tmp_path, capsys):
    (tmp_path / "g.toml").write_text("[gains]\nL = [1.0, 1.0, 3.0]\n")
    assert main(["evaluate", str(tmp_path / "g.toml"), "tune-sf"]) == 2
    assert "unknown key(s) ['L'] in [gains]" in capsys.readouterr().err
    (tmp_path / "h.toml").write_text("[model]\nmass = 0.07\n")
    assert main(["evaluate", str(tmp_path / "h.toml"), "tune-sf"]) == 2
    assert "has no [gains] table" in capsys.readouterr().err


def test_a_run_on_plants_the_controller_does_not_know_is_also_validated_on_the_nominal_plant():
    """tune-sf-robust's report flies both gain sets on the nominal rigid-body plant too: no [plant], still air, no
    plant spreads (the sensor noise of the 5 ms loop is not the plant's, and stays); tune-sf, nominal already, has
    none."""
    from types import SimpleNamespace

    from jaxquad.app.tuning_report import NOMINAL_SPREADS, nominal_scenario, nominal_validation
    from jaxquad.studies.tuning import make_objective

    assert nominal_scenario(load("tune-sf"), load("tune-sf").tuning()) is None
    robust = load("tune-sf-robust", ["simulation.duration=2.0", "tuning.validation_batch=2"])
    cfg = robust.tuning()
    base, cfg0 = nominal_scenario(robust, cfg)
    assert base.params.plant.aero is None and base.params.plant.propulsion is None
    assert float(base.params.plant.m) == float(base.params.model.m)
    assert all(getattr(cfg0, k) == 0 for k in NOMINAL_SPREADS) and "noise" not in NOMINAL_SPREADS
    assert base.params.gains == robust.params.gains and base.controller == robust.controller
    start = make_objective(robust, cfg).gain_map.theta0()
    v = nominal_validation(robust, cfg, SimpleNamespace(theta=start))
    assert v["initial"] == v["tuned"] and v["initial"]["diverged"] == 0
