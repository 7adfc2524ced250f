"""The scripts in examples/ run, at short horizons, and do what they say."""

import importlib.util
import os

import numpy as np

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")


def _example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_example_is_tested():
    tested = {"batch_and_plot", "gradient_steps", "custom_path_mismatched_plant"}
    assert {f[:-3] for f in os.listdir(EXAMPLES) if f.endswith(".py")} == tested


def test_batch_and_plot(tmp_path):
    out = _example("batch_and_plot").main(duration=2.0, out=str(tmp_path))
    assert out["mean_position_error"].shape == (64,) and not np.any(out["diverged"])
    assert os.path.getsize(out["plot"]) > 10_000


def test_gradient_steps():
    """The adam steps on the gradient lower the batch's mean position error at every step, and the program compiles
    once: theta starts placed as the gradient comes back (jq.replicated), not once more at the second step."""
    ex = _example("gradient_steps")
    value_and_grad, theta = ex.problem(duration=2.0)
    history = ex.descend(value_and_grad, theta, steps=3)
    assert all(b < a for a, b in zip(history, history[1:], strict=False)), history
    assert value_and_grad._cache_size() == 1  # 2 with theta left on one device


def test_custom_path_with_a_mismatched_plant():
    """Tracking is exact in the limit with the nominal plant; the heavier plant keeps an altitude offset (the PD law
    has no integral action: (4.11) balances the missing weight with a position error)."""
    r = _example("custom_path_mismatched_plant").main(duration=5.0)
    assert r["nominal plant"]["final_error"] < 1e-3
    assert r["heavier plant"]["final_error"] > 0.05


def test_the_readme_notebook_path_runs_in_ten_lines():
    """The README's Python block (a dict scenario, a batch, a gradient, a figure), at a 2 s horizon."""
    import re

    from matplotlib.figure import Figure

    readme = open(os.path.join(os.path.dirname(__file__), "..", "README.md")).read()
    (code,) = re.findall(r"```python\n(.*?)```", readme, re.S)
    lines = [line for line in code.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert len(lines) <= 11, lines
    assert '"duration": 10.0' in code
    scope: dict = {}
    exec(code.replace('"duration": 10.0', '"duration": 2.0'), scope)
    assert isinstance(scope["fig"], Figure)
    assert scope["run"].batch_size == 64
