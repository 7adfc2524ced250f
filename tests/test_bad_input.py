"""Bad input gets a clear error that names the value and the fix."""

import pytest

from jaxquad.app.scenario import ScenarioError, load
from jaxquad.control.state_feedback import state_feedback_gains
from jaxquad.model.params import make_model
from jaxquad.model.reference import InfeasiblePathError

GOOD = dict(
    k_rho=1.8, k_nu=1.0, k0=10.0, kinf_factor=0.9, k=(0.9, 1.0, 1.1), K_omega=(1.0, 1.0, 1.0), K_R=(1.0, 1.0, 1.0)
)


@pytest.mark.parametrize(
    "change,match",
    [
        (dict(k_rho=-1.8), r"k_rho must be positive .*-1.8"),
        (dict(k0=0.0), r"k0 must be positive .*0.0"),
        (dict(K_R=(1.0, -2.0, 1.0)), r"K_R must be positive .*-2.0"),
        (dict(k=(1.0, 1.0)), r"gain k must have shape \(3,\)"),
        (dict(kinf_factor=1.2), r"kinf_factor = 1.2 must be < 1"),
        (dict(k_nu=float("nan")), r"k_nu must be positive and finite"),
    ],
)
def test_bad_gains(change, match):
    with pytest.raises(ValueError, match=match):
        state_feedback_gains(**(GOOD | change))


def test_bad_model():
    with pytest.raises(ValueError, match="mass must be positive, got m = -0.1"):
        make_model(-0.1, (1e-4, 1e-4, 1e-4), 9.81)
    with pytest.raises(ValueError, match="symmetric positive definite"):
        make_model(0.063, (1e-4, -1e-4, 1e-4), 9.81)


@pytest.mark.parametrize(
    "overrides,error,match",
    [
        (["gains.k_rho=-1.0"], ScenarioError, r"k_rho must be positive .*-1.0"),
        (["gains.K_omega=[1.0, 2.0]"], ScenarioError, r"K_omega must have shape \(3,\)"),
        (["initial.R=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.1, 1.0]]"], ScenarioError, "not a rotation matrix"),
        (["initial.rho=[0.0, 0.0]"], ScenarioError, r"\[initial\] rho must have shape \(3,\)"),
        (["gains.kp=1.0"], ScenarioError, r"unknown key\(s\) \['kp'\] in \[gains\]"),
        (["trajectory.kind='spiral'"], ScenarioError, "kind = 'spiral' is unknown"),
        (["controller.saturation='both'"], ScenarioError, "saturation = 'both' is unknown"),
        (["simulation.solver='euler'"], ScenarioError, "unknown solver 'euler'"),
        (["simulation.stiff_states=[3]"], ScenarioError, "stiff_states must be 'all' or state leaf names, got \\[3\\]"),
        (
            ["simulation.solver='ros2'", "simulation.jacobian_dt=0.0"],
            ScenarioError,
            "jacobian_dt must be a positive, finite number",
        ),
        (["simulation.solver='ros2'", "simulation.dt=0.003"], ScenarioError, "not a whole number of ros2 steps"),
        (["batch.size=0"], ScenarioError, "size must be a positive integer"),
        (["batch.size=4", "batch.position=-1.0"], ScenarioError, "position is a spread and must be >= 0"),
        (
            ["simulation.solver='ros2'", "simulation.stiff_states=['omega', 'omgea_hat']"],
            ScenarioError,
            r"stiff_states: unknown state name\(s\) \['omgea_hat'\]; choose among",
        ),
        (["batch.size=4", "batch.seed=1.5"], ScenarioError, r"\[batch\] seed must be an integer, got 1.5"),
        (["tuning.learning_rate=inf"], ScenarioError, r"learning_rate must be positive and finite, got inf"),
        (["tuning.position=nan"], ScenarioError, r"\[tuning\] position must be >= 0 and finite, got nan"),
        # A vertical bob of 1 m at 4 rad/s accelerates downwards at up to 16 m/s^2 > g: its thrust reaches 0 where
        # the downward acceleration passes g, first at 4 t = arcsin(g / 16), and it then needs upside-down flight.
        (["trajectory.radius=0.0", "trajectory.rate=4.0"], InfeasiblePathError, r"f_r = 0 N <= 0 at t = 0.165003 s"),
    ],
)
def test_bad_scenarios(overrides, error, match):
    with pytest.raises(error, match=match):
        load("thesis-6.1", overrides)


def test_unknown_preset_or_file():
    with pytest.raises(ScenarioError, match=r"'thesis-9.9' is neither a preset nor a file; presets: \["):
        load("thesis-9.9")


def test_bad_toml(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[gains]\nk_rho = \n")
    with pytest.raises(ScenarioError, match="bad.toml"):
        load(str(f))
    f.write_text("[gaines]\nk_rho = 1.0\n")
    with pytest.raises(ScenarioError, match=r"unknown key\(s\) \['gaines'\] in \[scenario\]"):
        load(str(f))


@pytest.mark.parametrize(
    "overrides,match",
    [
        (["gains.L=[1.0, 1.0, 2.0]"], r"L = \[1.0, 1.0, 2.0\] violate L3 > 2 L2 / L1 = 2"),
        (["gains.c_R=-1.0"], r"c_R must be positive .*-1.0"),
        (["gains.C_omega=[1.0, 0.0, 1.0]"], r"C_omega must be positive"),
        (["gains.K_R=[1.0, 1.0, 1.0]"], r"unknown key\(s\) \['K_R'\] in \[gains\] for controller kind 'output'"),
        (
            ["controller.torque='approximate'"],
            r"torque = 'approximate' is unknown; choose one of \('thesis', 'exact'\)",
        ),
        (["controller.nuhat_input='nu'"], r"nuhat_input = 'nu' is unknown"),
        (["controller.saturation='per-term'"], r"saturation = 'per-term' is unknown"),
        (["controller.directions=[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]"], "all parallel"),
        (["controller.directions=[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]"], "all parallel"),
        (["controller.directions=[[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]"], "unit vectors"),
        (["initial.omega_hat=[0.1, 0.2]"], r"\[initial\] omega_hat must have shape \(3,\)"),
        # (5.25c) as printed is not orthonormal: refused, with the projection named as the fix.
        (
            ["initial.R_hat=[[0.995, 0.0, 0.101], [0.0, 1.0, 0.0], [-0.101, 0.0, 0.995]]"],
            r"\[initial\] R_hat is not a rotation matrix: .* project it with jaxquad.so3.project",
        ),
    ],
)
def test_bad_output_feedback_scenarios(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        load("thesis-6.2", overrides)


def test_estimator_keys_need_the_output_controller():
    with pytest.raises(ScenarioError, match=r"unknown key\(s\) \['R_hat'\] in \[initial\] for controller kind 'state'"):
        load("thesis-6.1", ["initial.R_hat=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]"])
