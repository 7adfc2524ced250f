"""The benchmark scripts run (at toy sizes): benchmarks nobody runs rot."""

import importlib.util
import json
import os
import sys

import pytest


def _script(name: str):
    """A benchmark script loaded as a module."""
    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"{name}_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # where dataclasses look up a module's annotations
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_rollout_benchmark_quick(tmp_path):
    module = _script("rollout")
    out = tmp_path / "rollout.json"
    # One state-loop program (the solvers and dtypes share bench_jaxquad; each would be a compile of its own).
    rows = module.main(["--quick", "--batch-sizes", "2", "--modes", "rk4", "--dtypes", "float64", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert doc["rows"] == json.loads(json.dumps(rows))
    peers = {r["peer"] for r in rows}
    assert peers == {
        "jaxquad",
        "jaxquad (output)",
        "scipy solve_ivp RK45",
        "scipy solve_ivp Radau",
        "scipy solve_ivp LSODA",
    }
    assert all(r["diverged"] == 0 and r["sim_s_per_wall_s"] > 0 for r in rows)
    assert {(r["mode"], r["dtype"]) for r in rows if r["peer"] == "jaxquad"} == {("rk4", "float64")}


@pytest.mark.slow
def test_tuning_benchmark_quick(tmp_path):
    module = _script("tuning")
    out = tmp_path / "tuning.json"
    rows = module.main(["--quick", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == json.loads(json.dumps(rows))
    assert [r["checkpoint_steps"] for r in rows] == [True]
    assert all(r["step_s"] > 0 and r["forward_s"] > 0 and r["step_memory_mib"] > 0 for r in rows)


@pytest.fixture(scope="module")
def composed(tmp_path_factory):
    """A folder laid out as run_all's (results.json beside results/NAME-quick.json): the sampled benchmark's smoke
    test writes its JSON there, and run_all's reuses it (--resume) instead of running it again."""
    folder = tmp_path_factory.mktemp("benchmarks")
    (folder / "results").mkdir()
    return folder


@pytest.mark.slow
def test_sampled_benchmark_quick(composed):
    module = _script("sampled")
    out = composed / "results" / "sampled-quick.json"
    module.main(["--quick", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert {(r["sensors"], r["plant"], r["batch"]) for r in doc["throughput"]} == {
        ("ideal", "rigid", 8),
        ("mambo", "rigid", 8),
        ("mambo", "richer", 8),
    }
    assert all(r["diverged"] == 0 and r["sim_seconds_per_wall_second"] > 0 for r in doc["throughput"])
    assert set(doc["stage_us_per_member_sample"]) == {"sensors", "estimator", "controller", "plant (4 RK4 substeps)"}


@pytest.mark.slow
def test_run_all_composes_the_results(composed):
    module = _script("run_all")
    out = composed / "results.json"
    doc = module.main(["--quick", "--only", "sampled", "sweep", "--resume", "--out", str(out)])
    assert json.loads(out.read_text())["comparison"] == json.loads(json.dumps(doc["comparison"]))
    assert {r["batch"] for r in doc["comparison"]} == {8}
    md = (composed / "results.md").read_text()
    assert "| peer | mode | dtype | B | sim s / wall s |" in md and "30-s rollouts per hour" in md
    (sweep,) = doc["benchmarks"]["sweep"]["rows"]
    assert sweep["rollouts"] == 4 * 4 * 32 and sweep["rollouts_per_hour"] > 0 and sweep["diverged"] == 0
    # docs/benchmarks.md's generator renders what run_all wrote: every benchmark, with its provenance
    results = json.loads(out.read_text())
    text = _script("report").markdown(results)
    assert (
        "A quick (smoke-test) run" in text and "## The 5 ms sampled-data loop" in text and "## Sweep throughput" in text
    )
    assert f"({results['device_count']} devices)" in text and results["date"] in text
    # --update replaces the benchmarks run and keeps the others, the file's provenance and its comparison
    updated = module.main(["--quick", "--only", "sampled", "--resume", "--update", "--out", str(out)])
    again = json.loads(out.read_text())
    assert set(updated["benchmarks"]) == {"sampled", "sweep"} and again["date"] == results["date"]
    assert (
        again["updated"][-1]["benchmarks"] == ["sampled"]
        and again["benchmarks"]["sweep"] == results["benchmarks"]["sweep"]
    )


def test_compile_benchmark_quick(tmp_path):
    """One small program traced, lowered and compiled in a process of its own, its size and memory measured."""
    module = _script("compile")
    out = tmp_path / "compile.json"
    rows = module.main(["--quick", "--no-commands", "--out", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    assert row == json.loads(json.dumps(rows[0]))
    assert row["trace_s"] > 0 and row["compile_s"] > 0 and row["total_s"] >= row["trace_s"] + row["compile_s"]
    assert row["stablehlo_ops"] > 100 and row["jaxpr_eqns"] > 100 and row["peak_rss_mib"] >= row["rss_before_mib"]


def test_jets_benchmark_quick(tmp_path):
    """Both derivative chains on the output-feedback law with integral action, forward and under reverse mode."""
    module = _script("jets")
    out = tmp_path / "jets.json"
    module.main(["--quick", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert {(r["chains"], r["pass"]) for r in rows} == {(c, p) for c in module.MODES for p in ("forward", "gradient")}
    assert all(r["stablehlo_ops"] > 100 and r["compile_s"] > 0 and r["ns_per_member_evaluation"] > 0 for r in rows)


def test_field_benchmark_quick(tmp_path):
    """Every part of the closed-loop field timed inside its loop, with the compiled program's counts."""
    module = _script("field")
    out = tmp_path / "field.json"
    rows = module.main(["--quick", "--out", str(out)])
    assert [r["part"] for r in rows] == ["field", "field, own t", "reference", "law", "plant"]
    assert all(r["us_per_member"] > 0 and r["hlo_instructions"] > r["fusions"] > 0 for r in rows)
    assert json.loads(out.read_text())["rows"] == rows


def test_tuners_benchmark_quick(tmp_path):
    """Every method on two seeds of the short thesis-4.2 loop at two budgets: the runs, the summary at each budget
    (over training time, and with the compile counted), the claims and the curves."""
    module = _script("tuners")
    out = tmp_path / "tuners.json"
    module.main(["--quick", "--default", "lm", "--out", str(out)])
    doc = json.loads(out.read_text())
    flown = {
        (m, s, b) for m in module.METHODS for s in (0, 2) for b in ((0.5, 1.0) if m in module.PER_BUDGET else [1.0])
    }
    assert {(r["method"], r["seed"], r["budget_s"]) for r in doc["runs"]} == flown
    assert all(r["infeasible"] == 0 and r["nan"] == 0 and r["candidates"] > 0 for r in doc["runs"])
    assert all(r["stopped_by"] in ("budget_seconds", "cmaes: tolx") and not r["worse_than_start"] for r in doc["runs"])
    rows = {(r["method"], r["budget_s"]): r for r in doc["summary"]}
    assert set(rows) == {(m, b) for m in module.METHODS for b in (0.5, 1.0)}
    for (m, _), r in rows.items():  # the incumbent only improves with time; counting the compile can only delay it
        if m not in module.PER_BUDGET:  # (whose budgets are read from runs of their own)
            assert rows[m, 1.0]["objective_mean"] <= rows[m, 0.5]["objective_mean"]
        assert rows[m, 0.5]["objective_mean"] <= r["start_objective"]
        assert r["objective_mean"] <= r["with_compile_mean"] <= r["start_objective"]
    assert [(c["budget_s"], c["counting"]) for c in doc["claims"]] == [
        (0.5, "training time"),
        (0.5, "training and compile time"),
        (1.0, "training time"),
        (1.0, "training and compile time"),
        (0.5, "training time"),
    ]
    assert all(isinstance(c["holds"], bool) and c["seeds"] == 2 for c in doc["claims"])
    assert (tmp_path / "tuners.png").stat().st_size > 10_000 and (tmp_path / "tuners-curves.json").exists()
    text = "\n".join(_script("report").tuner_verdicts(doc))
    assert "* **thesis-4.2**, 0.5 s of training time: lm at or below CMA-ES" in text
    (tmp_path / "tuners-curves.json").unlink()  # the curves gone: the runs are summarised from their readings
    module.main(["--quick", "--default", "lm", "--summarize", "--out", str(out)])
    again = json.loads(out.read_text())
    assert again["summary"] == doc["summary"] and all(set(r["at"]) for r in again["runs"])
    assert again["claims"][:-1] == doc["claims"][:-1]  # from the summary's rows, which the readings reproduce
    speed, before = again["claims"][-1], doc["claims"][-1]
    assert speed["lm_within"] == before["lm_within"] and speed["holds"] == before["holds"] == all(speed["lm_within"])
    assert speed["lm_s_to_target"] == [None, None] and speed["lm_from_reading"] == [True, True]  # times: curves'


@pytest.mark.slow
def test_ladder_benchmark_quick(tmp_path):
    """One rung (two knots per scheduled gain: d = 15) of a gradient method and a CMA-ES variant: the dimension, a
    row per method, the rung's claim, the crossover, the curves and the figure; --add keeps the runs it does not
    repeat."""
    module = _script("ladder")
    out = tmp_path / "ladder.json"
    module.main(["--quick", "--knots", "2", "--methods", "adam", "sep-cmaes", "--seeds", "0", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert [(r["knots"], r["d"], r["method"]) for r in doc["summary"]] == [(2, 15, "adam"), (2, 15, "sep-cmaes")]
    assert all(r["objective_max"] <= r["start_objective"] for r in doc["summary"])
    assert [(c["d"], c["gradient"], c["cma"]) for c in doc["claims"]] == [(15, "adam", "sep-cmaes")]
    assert all(isinstance(c[k], bool) for c in doc["claims"] for k in ("holds", "cma_improved"))
    assert doc["crossover_d"] in (None, 15) and (tmp_path / "ladder.png").stat().st_size > 10_000
    assert all(r["date"] <= doc["date"] for part in ("runs", "summary", "claims") for r in doc[part])  # flown first
    # a document written before runs had dates: its runs take its own date, the runs flown now today's
    old = "2000-01-01 00:00 UTC"
    undated = {
        **doc,
        "date": old,
        **{p: [{k: v for k, v in r.items() if k != "date"} for r in doc[p]] for p in ("runs", "summary", "claims")},
    }
    out.write_text(json.dumps(undated))
    module.main(["--quick", "--knots", "2", "--methods", "sep-cmaes", "--seeds", "0", "--out", str(out), "--add"])
    again = json.loads(out.read_text())
    assert [(r["knots"], r["method"]) for r in again["runs"]] == [(r["knots"], r["method"]) for r in doc["runs"]]
    assert [r["date"] == old for r in again["runs"]] == [True, False]  # adam kept, sep-cmaes flown again
    assert again["claims"][0]["date"] == f"{old} to {again['runs'][1]['date']}"
    assert len(json.loads((tmp_path / "ladder-curves.json").read_text())["curves"]) == 2
    module.main(["--quick", "--knots", "--out", str(out), "--add"])  # flies nothing: the kept rung summarised once
    once = json.loads(out.read_text())
    assert [c["d"] for c in once["claims"]] == [15] and [r["method"] for r in once["summary"]] == ["adam", "sep-cmaes"]


@pytest.mark.slow
def test_formation_benchmark_quick(tmp_path):
    """Formations of four against the same drones alone, in one run."""
    module = _script("formation")
    out = tmp_path / "formation.json"
    rows = module.main(["--quick", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == json.loads(json.dumps(rows))
    assert [(r["peer"], r["batch"], r["drones"]) for r in rows] == [
        ("jaxquad formation", 2, 8),
        ("jaxquad, drones alone", 8, 8),
    ]
    assert all(r["diverged"] == 0 and r["sim_s_per_wall_s"] > 0 and r["compile_s"] > 0 for r in rows)
    assert rows[0]["drone_sim_s_per_wall_s"] == 4 * rows[0]["sim_s_per_wall_s"] and rows[0]["mean_formation_error"] > 0


def test_gradients_benchmark_quick(tmp_path):
    """The gradient's cost against a forward pass and its quality on the short thesis-4.2 loop: it agrees with
    central differences and predicts the descent of a small step; lm's step and its parts, timed."""
    out = tmp_path / "gradients.json"
    _script("gradients").main(["--quick", "--out", str(out)])
    doc = json.loads(out.read_text())
    (cost,) = doc["cost"]
    assert cost["value_and_grad_s"] > 0 and cost["forward_s"] > 0 and cost["value_and_grad_over_forward"] > 1
    (quality,) = doc["quality"]
    assert quality["cos_fd"] > 0.99 and 0.5 <= quality["descent_ratio_0.001"] <= 2.0
    assert doc["verdicts"]
    (step,) = doc["lm_step"]
    assert step["batch"] == 2 and step["theta_entries"] == 12 and step["residuals"] % 2 == 0
    assert all(step[f"{part}_s"] > 0 and step[f"{part}_compile_s"] > 0 for part in ("forward", "jacobian", "trials"))
    assert step["jacobian_over_forward"] == step["jacobian_s"] / step["forward_s"] and step["step_s"] > 0


@pytest.mark.slow
def test_parametrization_benchmark_quick(tmp_path):
    """The circle's pair (a schedule of 2 knots against constant gains, 2 adam steps): both sides from the same start
    on the same validation batch, their dimensions, the claim, the curves and the figure."""
    out = tmp_path / "parametrization.json"
    doc = _script("parametrization").main(["--quick", "--out", str(out)])
    assert json.loads(out.read_text())["claims"] == json.loads(json.dumps(doc["claims"]))
    rows = doc["summary"]
    assert [(r["case"], r["side"], r["d"]) for r in rows] == [
        ("circle", "constant gains", 12),
        ("circle", "schedule, 2 knots", 15),
    ]
    assert rows[0]["start_objective"] == rows[1]["start_objective"]
    assert all(r["tuned_objective"] <= r["start_objective"] and r["steps"] == 2 for r in rows)
    (claim,) = doc["claims"]
    assert claim["holds"] == (rows[1]["tuned_objective"] <= rows[0]["tuned_objective"])
    assert len(json.loads((tmp_path / "parametrization-curves.json").read_text())["curves"]) == 2
    assert (tmp_path / "parametrization.png").stat().st_size > 10_000
