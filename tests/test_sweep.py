"""Gain sweeps and the saturation comparison: per-point numbers equal direct rollouts, resume, bad input, the
thesis' Sec. 4.2 claim."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxquad
from jaxquad.app.cli import main
from jaxquad.app.compare import comparison_scenarios, sweep_comparison, thesis_comparison, tuned_comparison, tuned_table
from jaxquad.app.plotting import plot_sweep, save_figure
from jaxquad.app.scenario import ScenarioError, load
from jaxquad.model.reference import InfeasiblePathError
from jaxquad.sim.batch import simulate_batch
from jaxquad.sim.settings import LoopParams
from jaxquad.studies.sweep import run_sweep, with_gains

sweep_module = sys.modules["jaxquad.studies.sweep"]
chunks_module = sys.modules["jaxquad.studies.chunks"]

SWEEP_TOML = """
name = "small-sweep"
[gains]
k0 = 10.0
[simulation]
solver = "rk4"
dt = 0.025
duration = 2.0
output_dt = 0.05
[batch]
size = 3
position = 0.5
attitude = 0.2
[sweep]
chunk = 5
[sweep.gains]
k_rho = [1.0, 1.8]
k_nu = [0.7, 1.0]
K_omega = [1.0, 2.0]
"""


@pytest.fixture
def sweep_file(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP_TOML)
    return str(path)


def test_sweep_points_equal_direct_rollouts(sweep_file, tmp_path):
    """Each point's statistics equal a batch of direct rollouts with those gains (the chunking, the wrap-around of
    the last chunk and the (point, member) bookkeeping change nothing)."""
    sc = load(sweep_file)
    spec = sc.sweep()
    assert spec.values.shape == (8, 3) and spec.chunk == 5  # 24 rollouts: 5 chunks, the last one wraps
    doc = run_sweep(sc, spec, str(tmp_path / "out"), progress=False)
    x0 = sc.initial_batch()
    for row, values in zip(doc["points"], spec.values, strict=True):
        gains = with_gains(sc.params.gains, spec.names, jax.numpy.asarray(values))
        assert float(gains.K_omega[0]) == pytest.approx(values[2] * float(sc.params.gains.K_omega[0]))
        params = LoopParams(gains=gains, plant=sc.params.plant, model=sc.params.model, reference=sc.params.reference)
        m = simulate_batch(sc.controller, sc.simulation, params, x0).metrics
        err = np.asarray(m.mean_position_error)
        np.testing.assert_allclose(row["mean_position_error_mean"], err.mean(), rtol=1e-12)
        np.testing.assert_allclose(row["mean_position_error_max"], err.max(), rtol=1e-12)
        np.testing.assert_allclose(row["settling_time_p50"], np.percentile(np.asarray(m.settling_time), 50), rtol=1e-12)
        assert row["diverged"] == 0 and row["members"] == 3


def test_sweep_resumes_after_an_interruption(sweep_file, tmp_path, monkeypatch):
    sc = load(sweep_file)
    spec = sc.sweep()
    whole = run_sweep(sc, spec, str(tmp_path / "whole"), progress=False)
    calls = {"n": 0}
    real = chunks_module.gather  # called once per chunk, on its results

    def interrupted(*args):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(chunks_module, "gather", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(sc, spec, str(tmp_path / "part"), progress=False)
    monkeypatch.setattr(chunks_module, "gather", real)
    assert int(np.load(tmp_path / "part" / "progress.npz")["chunks_done"]) == 2
    resumed = run_sweep(sc, spec, str(tmp_path / "part"), resume=True, progress=False)
    assert resumed["points"] == whole["points"]
    other = load(sweep_file, ["batch.size=4"])
    with pytest.raises(ValueError, match="belongs to another sweep"):
        run_sweep(other, other.sweep(), str(tmp_path / "part"), resume=True, progress=False)


def test_a_ctrl_c_dropped_inside_a_callback_stops_the_sweep_at_the_next_chunk(
    sweep_file, tmp_path, monkeypatch, swallowed_ctrl_c
):
    """A Ctrl-C that Python raised inside a callback and dropped, during the second chunk: that chunk is saved, and
    the sweep stops before the third (before the mend it flew on to the end)."""
    sc = load(sweep_file)
    calls = {"n": 0}
    real = chunks_module.gather

    def dropped_on_the_second(*args):
        calls["n"] += 1
        if calls["n"] == 2:
            swallowed_ctrl_c()
        return real(*args)

    monkeypatch.setattr(chunks_module, "gather", dropped_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(sc, sc.sweep(), str(tmp_path / "part"), progress=False)
    assert calls["n"] == 2 and int(np.load(tmp_path / "part" / "progress.npz")["chunks_done"]) == 2


def test_sweep_over_two_devices_equals_one(sweep_file, tmp_path):
    """The same sweep with each chunk split over both CPU devices or kept on one: the same numbers to round-off.

    Not bitwise: each device vmaps 3 members instead of 5, and XLA vectorises the two widths differently (measured:
    differences of 1-3 ulp, relative 5e-16)."""
    if len(jax.local_devices()) < 2:
        pytest.skip("needs 2 JAX devices (jax_num_cpu_devices)")
    sc = load(sweep_file)
    one = jaxquad.sweep(sc, sc.resolved["sweep"], progress=False, devices=1)  # a dict, no progress file
    two = run_sweep(sc, sc.sweep(), str(tmp_path / "two"), progress=False, devices=2)
    assert not (tmp_path / "one").exists()
    for a, b in zip(one["points"], two["points"], strict=True):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-14, abs=0), k
    with pytest.raises(ValueError, match="devices = 3"):
        run_sweep(sc, sc.sweep(), str(tmp_path / "three"), progress=False, devices=3)


@pytest.mark.slow
def test_sweep_over_two_processes_equals_one(sweep_file, tmp_path):
    """Two processes joined by jax.distributed (JAXQUAD_COORDINATOR, one CPU device each, as two hosts would be)
    split every chunk between them; the first writes the result, which equals a one-process run to round-off."""
    port = 20000 + os.getpid() % 20000
    env = {
        **os.environ,
        "JAXQUAD_COORDINATOR": f"127.0.0.1:{port}",
        "JAXQUAD_NUM_PROCESSES": "2",
        "JAXQUAD_CPU_DEVICES": "1",
    }
    out = tmp_path / "two-processes"
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "jaxquad", "sweep", sweep_file, "--out", str(out)],
            env=env | {"JAXQUAD_PROCESS_ID": str(i)},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        for i in (0, 1)
    ]
    logs = [p.communicate(timeout=600)[0].decode() for p in procs]
    assert all(p.returncode == 0 for p in procs), logs
    sc = load(sweep_file)
    one = run_sweep(sc, sc.sweep(), str(tmp_path / "one"), progress=False)
    two = json.loads((out / "sweep.json").read_text())
    for a, b in zip(one["points"], two["points"], strict=True):
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-14, abs=0), k


def test_trajectory_and_spread_points_equal_direct_rollouts(sweep_file, tmp_path):
    """A point over a gain, a trajectory parameter and a [batch] spread equals the scenario built with those values
    (its own f_min, so its own k_inf, and the batch drawn at that spread), flown directly; the parallel-coordinates
    plot of the three names is written."""
    sc = load(
        sweep_file,
        [
            "sweep.gains={k_rho = [1.0, 1.8]}",
            "sweep.trajectory={rate = [0.7, 1.3]}",
            "sweep.initial={attitude = [0.0, 0.4]}",
        ],
    )
    spec = sc.sweep()
    assert spec.names == ("k_rho", "trajectory.rate", "initial.attitude") and spec.values.shape == (8, 3)
    doc = run_sweep(sc, spec, str(tmp_path / "out"), progress=False)
    assert doc["base_point"] == {"k_rho": 1.8, "trajectory.rate": 1.0, "initial.attitude": 0.2}
    for row, (k_rho, rate, attitude) in zip(doc["points"], spec.values, strict=True):
        direct = load(sweep_file, [f"gains.k_rho={k_rho}", f"trajectory.rate={rate}", f"batch.attitude={attitude}"])
        m = simulate_batch(direct.controller, direct.simulation, direct.params, direct.initial_batch()).metrics
        np.testing.assert_allclose(row["mean_position_error_mean"], np.mean(m.mean_position_error), rtol=1e-12)
        np.testing.assert_allclose(row["max_position_error_max"], np.max(m.max_position_error), rtol=1e-12)
    rates = {r["trajectory.rate"]: r["mean_position_error_mean"] for r in doc["points"] if r["k_rho"] == 1.8}
    assert rates[0.7] != rates[1.3]
    save_figure(plot_sweep(doc), str(tmp_path / "parallel.png"))
    assert (tmp_path / "parallel.png").stat().st_size > 0


OUTPUT_TRAJECTORY_SWEEP = """
name = "of-trajectory-sweep"
[controller]
kind = "output"
[gains]
K_omega = [1.749e-3, 2.151e-3, 3.0e-3]
C_omega = [1.749e-3, 2.151e-3, 3.0e-3]
k = [3.6e-3, 5.4e-3, 7.2e-3]
c_R = 100.0
[simulation]
duration = 0.5
output_dt = 0.05
[sampling]
[batch]
size = 2
attitude = 0.1
[sweep]
chunk = 3
[sweep.trajectory]
rate = [0.8, 1.2]
"""


def test_output_feedback_trajectory_point_starts_its_own_estimator(tmp_path):
    """Output feedback in the 5 ms loop: R_hat(0) = R_r(0)^T R(0) and omega_hat(0) depend on the path, so a
    trajectory point starts the estimator as the scenario built with that path does (same numbers as flying it)."""
    path = tmp_path / "of.toml"
    path.write_text(OUTPUT_TRAJECTORY_SWEEP)
    sc = load(str(path))
    doc = run_sweep(sc, sc.sweep(), str(tmp_path / "out"), progress=False)
    for row in doc["points"]:
        direct = load(str(path), [f"trajectory.rate={row['trajectory.rate']}"])
        fn, args = direct.rollout_program(direct.params, direct.initial_batch())
        m = fn(*args, c0=direct.controller_initial_batch()).metrics
        np.testing.assert_allclose(row["mean_position_error_mean"], np.mean(m.mean_position_error), rtol=1e-12)


@pytest.mark.parametrize(
    "override, match",
    [
        ("sweep.gains.k_rho=[]", "empty grid"),
        ("sweep.gains.k_pos=[1.0]", "unknown gain 'k_pos'"),
        ("sweep.chunk=0", "chunk must be a positive integer"),
        ("sweep.gains.k_nu=[-1.0, 1.0]", "positive and finite"),
        ("sweep.kind='latin'", "kind = 'latin' is unknown"),
        ("sweep.trajectory={radius_x = [1.0]}", "unknown parameter 'radius_x' in \\[sweep.trajectory\\]"),
        ("sweep.trajectory={rate = [0.0]}", "rate = 0: every value must be > 0"),
        ("sweep.initial={attitude = [-0.1]}", "attitude = -0.1: every value must be >= 0"),
        ("sweep.initial={yaw = [0.1]}", "unknown parameter 'yaw' in \\[sweep.initial\\]"),
        ("sweep.other=1", "unknown key"),
    ],
)
def test_bad_sweep_input(sweep_file, override, match):
    with pytest.raises(ScenarioError, match=match):
        load(sweep_file, [override])


def test_initial_spread_sweep_needs_a_batch(sweep_file, tmp_path):
    text = SWEEP_TOML.replace("[batch]\nsize = 3\nposition = 0.5\nattitude = 0.2\n", "")
    assert "[batch]" not in text
    (tmp_path / "nobatch.toml").write_text(text + "[sweep.initial]\nattitude = [0.1]\n")
    with pytest.raises(ScenarioError, match="add a \\[batch\\] section"):
        load(str(tmp_path / "nobatch.toml"))


def test_infeasible_trajectory_point_is_named(sweep_file, tmp_path):
    """radius 0, z amplitude 1 at rate 4: the path falls faster than g (b w^2 = 16 > g), which needs r33 = -1."""
    sc = load(sweep_file, ["trajectory.radius=0.0", "sweep.trajectory={rate = [1.0, 4.0]}"])
    with pytest.raises(InfeasiblePathError, match=r"the sweep point \{.*'trajectory.rate': 4.0\}: infeasible path"):
        run_sweep(sc, sc.sweep(), str(tmp_path / "out"), progress=False)


def test_sweep_cli_writes_table_json_and_heatmap(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text(SWEEP_TOML.replace("K_omega = [1.0, 2.0]\n", ""))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 0
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["timing"]["compile_s"] > 0 and doc["timing"]["chunks_this_session"] >= 1
    assert doc["names"] == ["k_rho", "k_nu"] and len(doc["points"]) == 4
    header = (out / "sweep.csv").read_text().splitlines()[0].split(",")
    assert {
        "k_rho",
        "k_nu",
        "mean_position_error_mean",
        "mean_position_error_p90",
        "settling_time_mean",
        "diverged",
    } <= set(header)
    assert (out / "sweep.png").stat().st_size > 0


def test_saturation_comparison_reproduces_sec_4_2(thesis_reference):
    """At once settles faster and tracks closer than separately: 2.11 s against 2.52 s at k0 = 10 and 8.44 s against
    8.59 s at k0 = 1; every number within 0.5 % of the independent reference."""
    refs = {
        ("thesis-4.2", "joint"): "sf_circle_k0_10_once",
        ("thesis-4.2", "separate"): "sf_circle_k0_10_sep",
        ("thesis-6.1", "joint"): "sf_circle_k0_1_once",
        ("thesis-6.1", "separate"): "sf_circle_k0_1_sep",
    }
    rows = {(r["scenario"], r["saturation"]): r for r in thesis_comparison()}
    for key, name in refs.items():
        ref = thesis_reference["runs"][name]
        assert rows[key]["settling_time"] == pytest.approx(ref["settling_time_2pct"], rel=5e-3)
        assert rows[key]["mean_position_error"] == pytest.approx(ref["mean_pos_err"], rel=5e-3)
    thesis = {
        ("thesis-4.2", "joint"): 2.11,
        ("thesis-4.2", "separate"): 2.52,
        ("thesis-6.1", "joint"): 8.44,
        ("thesis-6.1", "separate"): 8.59,
    }
    for key, claimed in thesis.items():
        assert rows[key]["settling_time"] == pytest.approx(claimed, rel=5e-3)


def test_saturation_sweep_compares_point_by_point(sweep_file, tmp_path):
    doc = sweep_comparison(comparison_scenarios(sweep_file), str(tmp_path), progress=False)
    assert len(doc["points"]) == 8 and doc["members"] == 3
    for r in doc["points"]:
        j, s = r["joint_mean_position_error"], r["separate_mean_position_error"]
        assert r["error_winner"] == ("joint" if j < s else "separate")
    assert sum(doc["wins"]["error_winner"].values()) == 8
    assert doc["compile_s"] > 0  # both variants' sweep programs (compare-saturation's timing.compile_s adds them up)


def test_tuned_comparison_tunes_each_variant_alike(tmp_path, monkeypatch):
    """The fair comparison tunes both variants with one [tuning] (same batches, seeds, steps), each with its own
    saturation and k_inf, and tabulates their validation figures."""
    import types

    import jaxquad.studies.tuning

    calls = []

    def fake_tune(scenario, cfg, checkpoint, progress):
        calls.append((scenario.resolved["controller"], cfg, checkpoint))
        figures = {"objective": 1.0, "mean_position_error": 0.5, "settling_time": 2.0, "diverged": 0}
        return types.SimpleNamespace(
            tuned_gains={"k_rho": 2.0}, validation={"initial": figures, "tuned": figures}, timing={"compile_s": 1.0}
        )

    monkeypatch.setattr(jaxquad.studies.tuning, "tune", fake_tune)
    rows = tuned_comparison(str(tmp_path), preset="tune-of", steps=3, progress=False)
    assert [r["saturation"] for r in rows] == ["joint", "separate"]
    assert [c[0]["saturation"] for c in calls] == ["joint", "separate"]
    assert [c[0]["kinf_factor"] for c in calls] == [0.9, 0.45] and {c[0]["kind"] for c in calls} == {"output"}
    assert calls[0][1] == calls[1][1] and calls[0][1].steps == 3
    assert calls[0][2] != calls[1][2]
    assert "separate" in tuned_table(rows)


@pytest.mark.parametrize("name, shape", [("k-rho-k-nu", (30, 2)), ("gains-path-spread", (96, 5))])
def test_shipped_sweep_files_are_valid(name, shape):
    path = os.path.join(os.path.dirname(__file__), "..", "tuning", "sweeps", f"{name}.toml")
    assert load(path).sweep().values.shape == shape
