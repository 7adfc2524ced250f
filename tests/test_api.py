"""The Python API a notebook reaches for: dict scenarios, the horizon given once, the fast gradient path, Figures
that leave the backend alone, and the import-time configuration."""

import json
import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxquad as jq

CIRCLE_TOML = """
name = "dict-or-toml"
[gains]
k0 = 1.0
[batch]
size = 3
position = 0.5
[simulation]
solver = "rk4"
dt = 0.025
output_dt = 0.05
duration = 2.0
"""
CIRCLE_DICT = {
    "name": "dict-or-toml",
    "gains": {"k0": 1.0},
    "batch": {"size": 3, "position": 0.5},
    "simulation": {"solver": "rk4", "dt": 0.025, "output_dt": 0.05, "duration": 2.0},
}


def test_a_dict_scenario_is_the_toml_scenario(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(CIRCLE_TOML)
    from_toml, from_dict = jq.load(str(path)), jq.load(CIRCLE_DICT)
    assert from_dict.resolved == from_toml.resolved and from_dict.name == from_toml.name == "dict-or-toml"
    # NumPy and JAX values are taken as TOML would give them, and the resolved scenario stays JSON.
    arrays = jq.load({**CIRCLE_DICT, "initial": {"rho": np.zeros(3), "omega": jnp.zeros(3)}})
    assert arrays.resolved["initial"]["rho"] == [0.0, 0.0, 0.0]
    json.dumps(arrays.resolved)
    assert CIRCLE_DICT["batch"] == {"size": 3, "position": 0.5}  # the caller's dict is not changed


@pytest.mark.parametrize(
    "source, message",
    [
        ({"gains": {"k_rh": 1.0}}, r"unknown key\(s\) \['k_rh'\] in \[gains\]"),
        ({"batch": {"position": 0.5}}, r"\[batch\] needs size"),
        ({"simulation": {"duration": -1.0}}, r"duration must be a positive, finite number"),
        (42, r"a preset name, a TOML file path or a dict of sections, got int"),
    ],
)
def test_a_bad_dict_scenario_names_the_key(source, message):
    with pytest.raises(jq.ScenarioError, match=message):
        jq.load(source)


def test_a_flight_longer_than_its_reference_is_refused():
    model = jq.mambo()
    reference = jq.make_reference(jq.circle(), model, 5.0)
    params = jq.LoopParams(gains=jq.thesis_gains(), plant=model, model=model, reference=reference)
    x0 = jq.PlantState(rho=jnp.zeros(3), nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3))
    with pytest.raises(ValueError, match=r"lasts 10.0 s but its reference .* horizon=10.0"):
        jq.simulate(jq.StateFeedback(), jq.Simulation(duration=10.0), params, x0)


def test_the_gradient_over_shared_gains_matches_finite_differences():
    """simulate_batch with gains shared by all members (the fast path: one copy per member inside) gives the
    gradient of the batch-mean error that central differences give."""
    sc = jq.load(CIRCLE_DICT)
    x0 = sc.initial_batch()

    @jax.jit
    def value_and_grad(k_rho):
        def loss(k_rho):
            gains = sc.params.gains.__class__(**{**vars(sc.params.gains), "k_rho": k_rho})
            run = jq.simulate_batch(sc.controller, sc.simulation, sc.params.with_gains(gains), x0)
            return jnp.mean(run.metrics.mean_position_error)

        return jax.value_and_grad(loss)(k_rho)

    k, h = 1.8, 1e-5
    value, grad = value_and_grad(jnp.asarray(k))
    fd = (value_and_grad(jnp.asarray(k + h))[0] - value_and_grad(jnp.asarray(k - h))[0]) / (2 * h)
    assert float(grad) < 0  # a stiffer position loop tracks this circle better
    np.testing.assert_allclose(float(grad), float(fd), rtol=1e-6)


def test_plots_are_figures_and_leave_the_backend_alone():
    """In a fresh process: `import jaxquad` imports no matplotlib and starts no JAX backend (so configure can still
    choose the devices), asks XLA for its classic CPU fusion emitters unless XLA_FLAGS names them, and plotting
    returns Figures without importing pyplot (which would pick a backend)."""
    code = (
        "import sys, jaxquad as jq\n"
        "from jax._src import xla_bridge\n"
        "assert 'matplotlib' not in sys.modules and not xla_bridge.backends_are_initialized()\n"
        "import os\n"
        "assert os.environ['XLA_FLAGS'] == '--xla_cpu_use_fusion_emitters=false', os.environ['XLA_FLAGS']\n"
        "jq.configure(cpu_devices=1)\n"
        "import jax\n"
        "assert jax.local_device_count() == 1  # configure after import still takes effect\n"
        "from matplotlib.figure import Figure\n"
        "doc = {'grid': [1e-4, 1e-3], 'stability_tol': 1e-9, 'results': [{'controller_integrator': 'euler', "
        "'sensors': 'ideal', 'spectral_radius': [0.9, 1.1]}]}\n"
        "fig = jq.plot_sample_time(doc)\n"
        "assert isinstance(fig, Figure), type(fig)\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "print('ok')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"}, timeout=120
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    # A user's own choice of fusion emitters is left as it is.
    given = "--xla_cpu_use_fusion_emitters=true --xla_cpu_enable_fast_math=false"
    code = "import os, jaxquad\nprint(os.environ['XLA_FLAGS'])\n"
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin:/bin", "XLA_FLAGS": given},
        timeout=120,
    )
    assert out.returncode == 0 and out.stdout.strip() == given, out.stderr


@pytest.mark.skipif(
    "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""),
    reason="XLA_FLAGS sets the device count: configure leaves it alone",
)
def test_configure_warns_when_the_device_count_cannot_change():
    """JAX is running in this process: a different CPU device count cannot take effect, and configure says so."""
    have = jax.local_device_count()
    with pytest.warns(
        RuntimeWarning, match=rf"already running with {have} CPU device\(s\).*configure\(cpu_devices={have + 1}\)"
    ):
        jq.configure(cpu_devices=have + 1)
    assert jax.local_device_count() == have
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jq.configure(cpu_devices=have)  # what JAX has: nothing to say
    with pytest.raises(ValueError, match="cpu_devices = 0"):
        jq.configure(cpu_devices=0)


def test_batch_spec_defaults_and_checks():
    spec = jq.BatchSpec(size=4, position=0.5)
    assert (spec.seed, spec.velocity, spec.attitude, spec.rate) == (0, 0.0, 0.0, 0.0)
    x0 = jq.sample_initial_states(
        jq.PlantState(rho=jnp.zeros(3), nu=jnp.zeros(3), R=jnp.eye(3), omega=jnp.zeros(3)), spec
    )
    assert x0.rho.shape == (4, 3) and float(jnp.max(jnp.linalg.norm(x0.rho, axis=1))) <= 0.5
    with pytest.raises(ValueError, match="batch size must be a positive integer, got 0"):
        jq.BatchSpec(size=0)
    with pytest.raises(ValueError, match="batch attitude is a spread .* got -0.1"):
        jq.BatchSpec(size=2, attitude=-0.1)
