"""Programs kept across processes (jaxquad.core.programs): a second process loads the saved program instead of tracing
it, gets the same numbers, and never trusts a stale, damaged or foreign entry."""

import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.core.jets import time_derivatives
from jaxquad.core.programs import compile_program
from jaxquad.model.reference import circle


def derivatives(path, order):
    """(fn, args) of the program under test: the path's position and its first `order` time derivatives at t (order
    static, the path's parameters and t arrays)."""
    return time_derivatives, (path.position, jnp.asarray(0.3), order)


CIRCLE = circle()


def test_a_saved_program_is_loaded_and_gives_the_same_numbers(tmp_path):
    first = compile_program(*derivatives(CIRCLE, 2), folder=tmp_path)
    assert (first.timing.program, first.timing.cache) == ("traced", "miss")
    assert len(list(tmp_path.glob("*.program"))) == 1
    other = circle(radius=2.0, rate=0.5)  # other values, same shapes
    again = compile_program(*derivatives(other, 2), folder=tmp_path)
    assert (again.timing.program, again.timing.cache, again.timing.trace_s) == ("loaded", "hit", 0.0)
    direct = eqx.filter_jit(time_derivatives)(other.position, jnp.asarray(0.3), 2)
    assert jax.tree.all(jax.tree.map(np.array_equal, again(), direct))
    np.testing.assert_allclose(again()[2][0], -2.0 * 0.25 * np.cos(0.5 * 0.3), rtol=1e-14)  # d2/dt2 of a cos(w t)
    assert again.timing.as_dict()["compile_s"] == again.timing.load_s + again.timing.xla_compile_s


def test_other_static_settings_or_shapes_are_other_programs(tmp_path):
    compile_program(*derivatives(CIRCLE, 2), folder=tmp_path)
    assert compile_program(*derivatives(CIRCLE, 3), folder=tmp_path).timing.cache == "miss"
    fn, (f, t, order) = derivatives(CIRCLE, 2)
    assert compile_program(fn, (f, jnp.full(2, 0.3), order), folder=tmp_path).timing.cache == "miss"
    assert compile_program(fn, (f, jnp.asarray(0.3, jnp.float32), order), folder=tmp_path).timing.cache == "miss"
    assert len(list(tmp_path.glob("*.program"))) == 4


def test_damaged_or_foreign_entries_are_rebuilt_never_trusted(tmp_path):
    own = tmp_path / "own"
    compile_program(*derivatives(CIRCLE, 2), folder=own)
    (entry,) = own.glob("*.program")
    expected = compile_program(*derivatives(CIRCLE, 2))()
    data = entry.read_bytes()
    other = tmp_path / "other"
    compile_program(*derivatives(CIRCLE, 3), folder=other)
    (foreign,) = other.glob("*.program")
    cases = {
        "incomplete or damaged": data[:-100],  # truncated
        "incomplete or damaged ": data[:-1] + bytes([data[-1] ^ 1]),  # one bit flipped in the payload
        "not a jaxquad program": b"garbage",
        "holds another program": foreign.read_bytes(),  # another program's entry under this name
        "damaged header": data[: data.index(b"\n") + 5],
    }
    for why, content in cases.items():
        entry.write_bytes(content)
        run = compile_program(*derivatives(CIRCLE, 2), folder=own)
        assert (
            run.timing.program == "traced" and run.timing.cache.startswith("stale") and why.strip() in run.timing.cache
        )
        assert jax.tree.all(jax.tree.map(np.array_equal, run(), expected))
        assert compile_program(*derivatives(CIRCLE, 2), folder=own).timing.cache == "hit"  # rewritten whole


def test_a_program_split_over_the_devices_takes_arguments_on_one(tmp_path):
    """A batch split over the devices (sharding constraints inside) exports for every device; called with arguments
    that sit on one device (not placed on the mesh, as a caller that did not place them), it is traced, saved,
    loaded and run, with the same numbers as jit, instead of jax.export refusing the call."""
    from jaxquad.core import so3
    from jaxquad.core.parallel import sharded_vmap

    if len(jax.devices()) < 2:
        pytest.skip("needs 2 JAX devices (jax_num_cpu_devices)")
    x = jnp.asarray(np.random.default_rng(0).normal(size=(4, 3)))
    args = (so3.exp, (x,), (0,))
    want = np.asarray(jax.jit(sharded_vmap, static_argnums=(0, 2))(*args))
    for program in ("traced", "loaded"):
        c = compile_program(sharded_vmap, args, folder=tmp_path)
        assert c.timing.program == program
        np.testing.assert_array_equal(np.asarray(c.run(args)), want)


def test_arguments_without_a_stable_description_are_never_saved(tmp_path):
    def own_function(x):  # defined here, outside jaxquad: its source is not part of the key
        return x

    for fn, args in ((time_derivatives, (own_function, jnp.ones(()), 1)), (own_function, (jnp.ones(2),))):
        run = compile_program(fn, args, folder=tmp_path)
        assert run.timing.cache.startswith("not saved") and not list(tmp_path.glob("*.program"))
        np.testing.assert_array_equal(jax.tree.leaves(run())[0], 1.0)
    assert compile_program(*derivatives(CIRCLE, 1)).timing.cache == "off"


def _simulate(tmp_path, out):
    env = {**os.environ, "JAXQUAD_CACHE_DIR": str(tmp_path / "xla"), "JAXQUAD_PROGRAM_DIR": str(tmp_path / "programs")}
    cmd = [
        sys.executable,
        "-m",
        "jaxquad",
        "simulate",
        "thesis-4.2",
        "--set",
        "simulation.duration=1.0",
        "--set",
        "simulation.output_dt=0.05",
        "--json",
        str(out),
    ]
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=300)
    return json.loads(out.read_text())


def test_a_second_process_skips_tracing_and_a_damaged_entry_is_traced_again(tmp_path):
    cold = _simulate(tmp_path, tmp_path / "cold.json")
    warm = _simulate(tmp_path, tmp_path / "warm.json")
    c, w = cold["timing"]["program"], warm["timing"]["program"]
    assert (c["program"], c["cache"]) == ("traced", "miss") and c["trace_s"] > 0
    assert (w["program"], w["cache"], w["trace_s"]) == ("loaded", "hit", 0.0)
    assert w["compile_s"] < c["compile_s"]
    assert warm["metrics"] == cold["metrics"] and warm["position_error"] == cold["position_error"]
    assert warm["initial_errors"] == cold["initial_errors"]
    (entry,) = (tmp_path / "programs").glob("*.program")
    entry.write_bytes(entry.read_bytes()[:1000])
    rebuilt = _simulate(tmp_path, tmp_path / "rebuilt.json")
    assert rebuilt["timing"]["program"]["cache"].startswith("stale") and rebuilt["metrics"] == cold["metrics"]
