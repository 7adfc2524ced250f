"""The command line: `jaxquad simulate` with a scenario file, its JSON contract and its plot."""

import json

import pytest

from jaxquad.cli import main

SCENARIO = """
name = "short-batch"
[trajectory]
kind = "circle"
z_sign = -1.0
[controller]
kind = "state"
saturation = "separate"
[gains]
k0 = 1.0
[simulation]
duration = 2.0
solver = "rk4"
dt = 0.01
output_dt = 0.05
[batch]
size = 4
seed = 3
position = 0.3
attitude = 0.2
"""


@pytest.fixture(autouse=True)
def _cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXQUAD_CACHE_DIR", str(tmp_path / "xla"))


def test_simulate_writes_the_json_contract_and_a_plot(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    out, png = tmp_path / "out.json", tmp_path / "out.png"
    assert main(["simulate", str(f), "--json", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "mean position error" in printed and "short-batch" in printed
    doc = json.loads(out.read_text())
    assert {"scenario", "t", "position_error", "error_measure", "metrics", "initial_errors", "timing"} <= set(doc)
    assert {"mean_position_error", "settling_time", "final_position_error", "max_rotation_defect"} <= set(doc["metrics"])
    assert set(doc["initial_errors"]) == {"rho_e", "nu_e", "R_e", "omega_e"}
    assert {"compile_s", "run_s", "sim_seconds_per_wall_second"} <= set(doc["timing"])
    assert doc["scenario"]["controller"]["kinf_factor"] == 0.45  # the per-term default (4.15)
    assert len(doc["t"]) == len(doc["position_error"]) == 41
    assert len(doc["metrics"]["per_member"]["mean_position_error"]) == 4
    assert doc["timing"]["batch_size"] == 4
    assert png.stat().st_size > 10_000


def test_presets_and_errors(capsys):
    assert main(["presets"]) == 0
    assert "thesis-6.1-separate" in capsys.readouterr().out
    assert main(["simulate", "thesis-6.1", "--set", "gains.k0=-1.0"]) == 2
    assert "k0 must be positive" in capsys.readouterr().err
