"""The command line: `jaxquad simulate` with a scenario file, its JSON contract and its plot."""

import json

import pytest

from jaxquad.app.cli import main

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


def test_simulate_writes_the_json_contract_and_a_plot(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    out, png = tmp_path / "out.json", tmp_path / "out.png"
    assert main(["simulate", str(f), "--json", str(out), "--plot", str(png), "--stiffness"]) == 0
    printed = capsys.readouterr().out
    assert "mean position error" in printed and "short-batch" in printed and "forward Euler step bound" in printed
    doc = json.loads(out.read_text())
    assert {"scenario", "t", "position_error", "error_measure", "metrics", "initial_errors", "timing"} <= set(doc)
    assert {"mean_position_error", "settling_time", "final_position_error", "max_rotation_defect"} <= set(
        doc["metrics"]
    )
    assert set(doc["initial_errors"]) == {"rho_e", "nu_e", "R_e", "omega_e"}
    assert {"compile_s", "run_s", "sim_seconds_per_wall_second"} <= set(doc["timing"])
    assert doc["scenario"]["controller"]["kinf_factor"] == 0.45  # the per-term default (4.15)
    assert len(doc["t"]) == len(doc["position_error"]) == 41
    assert len(doc["metrics"]["per_member"]["mean_position_error"]) == 4
    assert doc["timing"]["batch_size"] == 4
    assert png.stat().st_size > 10_000
    # State feedback is not stiff: its fastest eigenvalue is about -24 1/s (docs/model.md section 9.7).
    assert [r["t"] for r in doc["stiffness"]] == [0.0, 2.0]
    assert 0.02 < doc["stiffness"][0]["forward_euler_step_bound_s"] < 1.0


def test_presets_and_errors(capsys):
    assert main(["presets"]) == 0
    assert "thesis-6.1-separate" in capsys.readouterr().out
    assert main(["simulate", "thesis-6.1", "--set", "gains.k0=-1.0"]) == 2
    assert "k0 must be positive" in capsys.readouterr().err


def test_output_feedback_run_reports_lyapunov(tmp_path, capsys):
    out = tmp_path / "of.json"
    argv = ["simulate", "thesis-5.3", "--set", "simulation.duration=1.0", "--json", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "output feedback, torque thesis" in printed and "V_5_27 (above floor)" in printed
    doc = json.loads(out.read_text())
    assert doc["scenario"]["controller"]["kind"] == "output"
    assert doc["scenario"]["initial"]["omega_hat"] == [-0.1, 0.2, 0.05]
    assert {"V_5_9", "V_5_27", "dV_5_9", "dV_5_27", "B_1", "B_2", "angle_R_tilde"} <= set(doc["diagnostics"])
    assert doc["lyapunov"]["V_5_9"]["above_floor"]["first_increase_t"] == pytest.approx(0.61, abs=0.011)
    assert doc["lyapunov"]["V_5_27"]["above_floor"]["monotone_nonincreasing"]


def test_reduced_altitude_preset(tmp_path, capsys, thesis_reference):
    out, png = tmp_path / "alt.json", tmp_path / "alt.png"
    assert main(["simulate", "thesis-5.2", "--json", str(out), "--plot", str(png)]) == 0
    assert "reduced altitude error system" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    ref = thesis_reference["error_systems"]["err_of_table_5_1"]
    assert doc["metrics"]["mean_position_error"] == pytest.approx(ref["mean_rho_e_norm_0_30"], rel=1e-5)
    assert doc["metrics"]["settling_time"] == pytest.approx(ref["settling_time_2pct"], abs=2e-3)
    assert doc["initial_errors"]["rho_e"] == [0.84, 0.0, 1.59]
    assert doc["lyapunov"]["V_5_9"]["above_floor"]["monotone_nonincreasing"]
    assert doc["lyapunov"]["V_5_9"]["max_abs_dV_minus_B_1"] < 1e-8 * doc["lyapunov"]["V_5_9"]["V0"]
    assert png.stat().st_size > 10_000
    assert main(["simulate", "thesis-5.2", "--stiffness"]) == 2
    assert "full closed loop" in capsys.readouterr().err


def test_show_prints_a_scenario_that_reads_back_to_itself_and_files_extend_presets_and_files(tmp_path, capsys):
    """`show` of every preset, as given and --resolved, is TOML that resolves to the preset's own scenario; a file
    that extends a file that extends a preset is that preset with both files' keys laid over it, table by table; a
    cycle and an unknown base are refused by name."""
    import tomllib

    from jaxquad.app.presets import PRESETS
    from jaxquad.app.scenario import load
    from jaxquad.app.schema import resolve

    for name, (_, raw) in PRESETS.items():
        for flags in ([], ["--resolved"]):
            assert main(["show", name, *flags]) == 0
            shown = tomllib.loads(capsys.readouterr().out)
            assert shown.pop("description") == PRESETS[name][0]
            assert resolve(shown) == resolve(raw), (name, flags)
    (tmp_path / "a.toml").write_text('extends = "thesis-6.1"\n[trajectory]\nradius = 0.7\n[gains]\nk_nu = 1.5\n')
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.toml").write_text('extends = "../a.toml"\n[gains]\nk_rho = 2.0\n')
    b = load(str(tmp_path / "sub" / "b.toml")).resolved
    expected = load("thesis-6.1", ["trajectory.radius=0.7", "gains.k_nu=1.5", "gains.k_rho=2.0"]).resolved
    assert b == expected and b["gains"]["k0"] == 1.0  # thesis-6.1's own k0 kept under the files'
    assert main(["show", str(tmp_path / "sub" / "b.toml"), "--set", "gains.k0=3.0"]) == 0
    assert tomllib.loads(capsys.readouterr().out)["gains"] == {"k0": 3.0, "k_nu": 1.5, "k_rho": 2.0}
    (tmp_path / "a.toml").write_text('extends = "sub/b.toml"\n')
    assert main(["show", str(tmp_path / "a.toml")]) == 2
    assert "leads back to" in capsys.readouterr().err
    (tmp_path / "c.toml").write_text('extends = "thesis-9.9"\n')
    assert main(["simulate", str(tmp_path / "c.toml")]) == 2
    assert "extends = 'thesis-9.9' is neither a preset nor a file" in capsys.readouterr().err
    assert main(["show", "thesis-4.2", "--set", "gains.k0=-1"]) == 2  # checked as the flying verbs check it


def test_a_batch_that_does_not_settle_says_so():
    """Two starts of thesis-6.1 over 2 s: neither is within 2 % by the end, so the settling time is null (not the
    horizon), per member too, and the summary says so with the count."""
    from jaxquad import load
    from jaxquad.app.report import run_scenario, summary_table, to_json

    short = ["simulation.duration=2.0", "simulation.solver='rk4'", "simulation.dt=0.01", "simulation.output_dt=0.05"]
    doc = to_json(run_scenario(load("thesis-6.1", [*short, "batch.size=2"])))
    m = doc["metrics"]
    assert m["settled"] == 0 and m["settling_time"] is None and m["per_member"]["settling_time"] == [None, None]
    assert m["mean_position_error"] > 0.1  # the other means are still over every member
    assert "not settled (none of 2 within 2 % by the end)" in summary_table(doc)
