"""Scenarios: a preset name, a TOML file or a dict, resolved against the schema (jaxquad.app.schema) and built into
the pytrees the simulator runs on (Scenario: a problem, in the sense of jaxquad.studies.problem)."""

from __future__ import annotations

import copy
import dataclasses
import os
import tomllib
from pathlib import Path as FilePath
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.analysis.error_systems import AltitudeErrorState
from jaxquad.app.identified import anchor, read_prior, with_identified_plant
from jaxquad.app.presets import PRESETS
from jaxquad.app.schema import ESTIMATOR_KEYS, STUDY_SECTIONS, ScenarioError, checked_vector, merge, resolve
from jaxquad.control.formation import FormationController, adjacency, sample_formation_states
from jaxquad.control.output_feedback import (
    EstimatorState,
    OutputFeedback,
    OutputFeedbackGains,
    output_feedback_gains,
)
from jaxquad.control.schedule import GainSchedule
from jaxquad.control.state_feedback import StateFeedback, StateFeedbackGains, state_feedback_gains
from jaxquad.core import so3
from jaxquad.core.errors import cut
from jaxquad.identification.prior import PlantPrior
from jaxquad.model.aerodynamics import Aerodynamics
from jaxquad.model.dynamics import PlantState
from jaxquad.model.estimators import estimator_constants
from jaxquad.model.initial_conditions import BatchSpec, sample_initial_states
from jaxquad.model.params import MAMBO_THESIS, MODEL_SOURCES, QuadrotorModel, make_model
from jaxquad.model.propulsion import propulsion
from jaxquad.model.reference import (
    InfeasiblePathError,
    Reference,
    circle,
    hover,
    lemniscate,
    make_reference,
    offset_path,
    reference_state,
)
from jaxquad.model.sensors import exact_measurement
from jaxquad.model.turbulence import Turbulence
from jaxquad.model.vehicle import VEHICLES, Vehicle, vehicle
from jaxquad.sim.batch import run_batch
from jaxquad.sim.excitation import excitation
from jaxquad.sim.fleet import ONE, Fleet
from jaxquad.sim.loop import Loop, control_args
from jaxquad.sim.rollout import make_loop
from jaxquad.sim.settings import Hardware, LoopParams, Sampling, Simulation, mambo_hardware
from jaxquad.studies.convergence import ConvergenceSpec
from jaxquad.studies.sweep import SweepSpec
from jaxquad.studies.tuning.config import TuningConfig


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A resolved, checked scenario: everything a rollout needs."""

    name: str
    """The preset's name, else the scenario's `name` key (without one: a file's stem, a dict's "scenario")."""
    resolved: dict
    """The scenario as plain values with every default filled in (what a JSON output records)."""
    controller: StateFeedback | OutputFeedback | FormationController
    """[controller]'s controller (a formation's FormationController over its drones)."""
    params: LoopParams
    """Gains, plant, nominal model and reference (a formation's: a leading drone axis on each)."""
    initial: PlantState
    """The nominal start, [initial] (a formation's: a leading drone axis)."""
    controller_initial: EstimatorState | None
    """The output-feedback estimator at t = 0 (None for state feedback)."""
    altitude_initial: AltitudeErrorState | None
    """The reduced altitude system's start, for [controller] loop = 'altitude' (None otherwise)."""
    simulation: Simulation
    """[simulation]."""
    batch: BatchSpec | None
    """[batch] (None: one run from initial)."""
    sampling: Sampling | None = None
    """The sampled-data loop of [sampling] (None: continuous time)."""
    hardware: Hardware | None = None
    """Sensors, estimator calibration and rotors of the sampled-data loop."""
    fleet: Fleet = ONE
    """The drones flown: one, or [formation]'s N."""
    vehicle: Vehicle = VEHICLES["mambo"]
    """[vehicle]: the rotors and their limits (jaxquad.model.vehicle)."""
    plant_prior: PlantPrior | None = None
    """[tuning] plant_from's spread of the identified plant (None: no identified plant, or plant_sigmas = 0)."""

    def sweep(self, section: dict | None = None) -> SweepSpec:
        """The [sweep] section checked: section (a dict of [sweep] keys) if given, else the scenario's own.

        Raises:
            ScenarioError: no [sweep] section, or a bad key or value in it.
        """
        r = self.resolved
        if section is None:
            if "sweep" not in r:
                raise ScenarioError(
                    f"{self.name} has no [sweep] section: add one with [sweep.gains] (see `jaxquad sweep -h`)"
                )
            section = r["sweep"]
        return self.study_section("sweep", _plain(section))

    def convergence(self, overrides: dict | None = None) -> ConvergenceSpec:
        """The [convergence] section (CONVERGENCE_DEFAULTS where absent), with overrides (e.g. from the command
        line) over it.

        Raises:
            ScenarioError: a bad [convergence] key or value (the message names it).
        """
        return self.study_section("convergence", {**self.resolved.get("convergence", {}), **_plain(overrides or {})})

    def study_section(self, name: str, section: dict):
        """A study's section checked by the study's own check (jaxquad.app.schema.STUDY_SECTIONS) against this
        scenario: the study's settings object.

        Raises:
            ScenarioError: a bad key or value (the message names it).
        """
        try:
            return STUDY_SECTIONS[name].check(section, self.resolved)
        except ValueError as e:
            raise ScenarioError(str(e)) from None

    @property
    def loop(self) -> Loop:
        """The closed loop: the sampled-data loop with [sampling], else the continuous-time one (make_loop)."""
        return make_loop(
            self.controller,
            self.simulation,
            self.sampling,
            self.hardware,
            fleet=self.fleet,
            rotors=self.vehicle.rotors(),
        )

    def rollout_arguments(self, params: LoopParams, x0: PlantState, keys: jax.Array | None = None) -> tuple:
        """The positional arguments of jaxquad.sim.batch.batch_rollout that fly the batch x0 with params on this loop
        (noise keys by default from noise_keys where the loop has noise). It takes keep_states, c0 and observer by
        keyword."""
        if self.sampling is not None and keys is None:
            keys = self.noise_keys()
        return self.loop, params, x0, keys

    def rollout_program(self, params: LoopParams, x0: PlantState, keys: jax.Array | None = None):
        """(the jitted batch function jaxquad.sim.batch.run_batch, its positional arguments: rollout_arguments)."""
        return run_batch, self.rollout_arguments(params, x0, keys)

    @property
    def members(self) -> int:
        """The size of the batch ([batch] size; 1 without [batch])."""
        return 1 if self.batch is None else self.batch.size

    def noise_keys(self) -> jax.Array:
        """One noise key per batch member, from [sampling] seed."""
        return jax.random.split(jax.random.key(self.resolved["sampling"]["seed"]), self.members)

    def tuning(self, overrides: dict | None = None) -> TuningConfig:
        """The [tuning] section (TUNING_DEFAULTS where absent), with overrides (e.g. from the command line) over it.

        Raises:
            ScenarioError: a bad [tuning] key or value (the message names it).
        """
        cfg = self.study_section("tuning", {**self.resolved.get("tuning", {}), **_plain(overrides or {})})
        if (cfg.drag or cfg.wind) and self.params.plant.aero is None:
            key = "drag" if cfg.drag else "wind"
            raise ScenarioError(
                f"[tuning] {key} = {getattr(cfg, key)} randomises the plant's air, which acts through its "
                "drag: give [plant] rotor_drag (or body_drag)"
            )
        plant = self.params.plant
        if cfg.motor_time_constant:
            if plant.propulsion is None or not plant.propulsion.lag:
                raise ScenarioError(
                    f"[tuning] motor_time_constant = {cfg.motor_time_constant} randomises the motor "
                    "lag: give [plant] motor_time_constant > 0"
                )
            tau_min = float(plant.propulsion.time_constant) * (1.0 - cfg.motor_time_constant)
            check_lag_step(
                self.simulation,
                self.sampling,
                tau_min,
                f"its least draw under [tuning] motor_time_constant = {cfg.motor_time_constant}",
            )
        if cfg.turbulence and (plant.aero is None or plant.aero.turbulence is None):
            raise ScenarioError(
                f"[tuning] turbulence = {cfg.turbulence} randomises the gusts' intensity: set [wind] "
                "kind = 'turbulence'"
            )
        if cfg.noise and (self.sampling is None or self.sampling.sensors != "mambo"):
            raise ScenarioError(
                f"[tuning] noise = {cfg.noise} randomises sensor noise: it needs [sampling] sensors = 'mambo'"
            )
        return cfg

    def initial_batch(self) -> PlantState:
        """The batch of initial states drawn around [initial] (a batch of one without [batch])."""
        if self.batch is None:
            return jax.tree.map(lambda a: a[None], self.initial)
        if self.fleet.size:
            return sample_formation_states(self.initial, self.batch)
        return sample_initial_states(self.initial, self.batch)

    def controller_initial_batch(self) -> EstimatorState | None:
        """The estimator start, the same for every member of the batch (None for state feedback)."""
        if self.controller_initial is None:
            return None
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (self.members, *a.shape)), self.controller_initial)


def _numbers(value) -> bool:
    """Whether value is a number (not a bool) or a (nested) list of them."""
    if isinstance(value, list):
        return all(_numbers(v) for v in value)
    return isinstance(value, int | float) and not isinstance(value, bool)


def _vector(section: str, key: str, value, shape) -> np.ndarray:
    return checked_vector(f"[{section}] {key}", value, shape)


def _model(section: str, spec: dict, base: dict) -> tuple[QuadrotorModel, dict]:
    """The model of [model] or [plant], and its numbers (a [plant] without source starts from the nominal model)."""
    source = spec.get("source", "thesis")
    if source not in MODEL_SOURCES:
        raise ScenarioError(f"[{section}] source = {source!r} is unknown; choose one of {sorted(MODEL_SOURCES)}")
    vals = dict(MODEL_SOURCES[source]) if "source" in spec else dict(base)
    for key, name in (("mass", "m"), ("inertia", "J"), ("gravity", "g")):
        if key in spec:
            vals[name] = spec[key]
    try:
        return make_model(**vals), vals
    except ValueError as e:
        raise ScenarioError(f"[{section}] {e}") from None


def _with_air(plant: QuadrotorModel, spec: dict, wind: dict) -> QuadrotorModel:
    """The plant with its drag and wind (jaxquad.model.aerodynamics); unchanged in still air without drag. The [wind]
    values were checked by resolve (jaxquad.app.schema.WIND_KEYS).

    Raises:
        ScenarioError: a drag that is not three numbers >= 0.
    """
    drag = {k: _vector("plant", k, spec.get(k, [0.0, 0.0, 0.0]), (3,)) for k in ("rotor_drag", "body_drag")}
    for key, d in drag.items():
        if np.any(d < 0):
            raise ScenarioError(f"[plant] {key} = {spec[key]!r} must be >= 0 (a drag coefficient per body axis)")
    velocity = np.asarray(wind["velocity"], np.float64)
    if wind["kind"] == "none" and not any(np.any(d) for d in drag.values()):
        return plant
    turbulence = None
    if wind["kind"] == "turbulence":
        sigma, L, seed = (wind[k] for k in ("intensity", "length_scale", "seed"))
        turbulence = Turbulence(
            intensity=jnp.asarray(float(sigma)), length_scale=jnp.asarray(float(L)), key=jax.random.PRNGKey(seed)
        )
    aero = Aerodynamics(
        rotor_drag=jnp.asarray(drag["rotor_drag"]),
        body_drag=jnp.asarray(drag["body_drag"]),
        wind=jnp.asarray(velocity),
        turbulence=turbulence,
    )
    return dataclasses.replace(plant, aero=aero)


def check_lag_step(sim: Simulation, sampling: Sampling | None, tau_m: float, where: str) -> None:
    """An explicit fixed step must resolve the motor lag: step <= tau_m (RK4 is unstable past 2.79 tau_m, and 2 %
    off the lag's decay per step at step = tau_m). The sampled loop's plant substeps are RK4; ros2 with w in
    stiff_states and the adaptive solvers need nothing.

    Raises:
        ScenarioError: a coarser step, naming both values and the fixes.
    """
    if sampling is not None:
        step, name = sampling.Ts / sampling.plant_substeps, "[sampling] Ts / plant_substeps"
        fix = f"raise sampling.plant_substeps to at least {int(np.ceil(sampling.Ts / tau_m))}"
    elif sim.solver == "rk4" or (sim.solver == "ros2" and sim.stiff_states != "all" and "w" not in sim.stiff_states):
        step, name = sim.dt, "[simulation] dt"
        fix = f'set simulation.dt <= {tau_m:g}, fly an adaptive solver (dopri5), or add "w" to ros2\'s stiff_states'
    else:
        return
    if step > tau_m:
        raise ScenarioError(
            f"{name} = {step:g} s is coarser than the motor lag's time constant {tau_m:g} s ({where}): "
            f"the RK4 step cannot follow it; {fix}"
        )


def motor_time_constant(resolved: dict) -> float:
    """The plant's motor lag tau_m [s]: [plant] motor_time_constant, else the vehicle's."""
    return resolved["plant"].get("motor_time_constant", resolved["vehicle"]["motor_time_constant"])


def _with_propulsion(plant: QuadrotorModel, resolved: dict, vehicle: Vehicle) -> QuadrotorModel:
    """The plant with the vehicle's rotors (jaxquad.model.propulsion) where it has a motor lag (the vehicle's, or
    [plant]'s), blade flapping or rotor_limits, the rotors' own thrust_coefficient and torque_to_thrust where [plant]
    gives them (the commands keep the vehicle's); unchanged (ideal rotors) otherwise.

    Raises:
        ScenarioError: a motor_time_constant that is not a number >= 0, a blade_flapping or rotor_limits that is not a
            boolean, flapping on a vehicle without its blade constants, or rotor constants that are not positive or
            have no modelled rotors.
    """
    spec = resolved["plant"]
    tau_m, flapping = motor_time_constant(resolved), spec.get("blade_flapping", False)
    limits = spec.get("rotor_limits", False)
    if not (_numbers(tau_m) and np.ndim(tau_m) == 0 and 0 <= tau_m < np.inf):
        raise ScenarioError(f"[plant] motor_time_constant = {tau_m!r} must be a number >= 0 [s] (0: no motor lag)")
    for key, value in (("blade_flapping", flapping), ("rotor_limits", limits)):
        if not isinstance(value, bool):
            raise ScenarioError(f"[plant] {key} = {value!r} must be true or false")
    own = {k: spec[k] for k in ("thrust_coefficient", "torque_to_thrust") if k in spec}
    for key, value in own.items():
        if not (_numbers(value) and np.ndim(value) == 0 and 0 < value < np.inf):
            raise ScenarioError(f"[plant] {key} = {value!r} must be a number > 0")
    if tau_m == 0 and not flapping and not limits:
        if own:
            raise ScenarioError(
                f"[plant] {', '.join(own)}: the plant's own rotor constants act through modelled rotors; give "
                "[plant] motor_time_constant > 0, blade_flapping = true or rotor_limits = true"
            )
        return plant
    try:
        p = propulsion(vehicle, float(tau_m), flapping)
    except ValueError as e:
        raise ScenarioError(f"[plant] {e}") from None
    if "thrust_coefficient" in own:
        p = dataclasses.replace(p, b=jnp.asarray(float(own["thrust_coefficient"])))
    if "torque_to_thrust" in own:
        spin = jnp.asarray(np.asarray(vehicle.spin, dtype=np.float64))
        p = dataclasses.replace(p, mixer=p.mixer.at[3].set(float(own["torque_to_thrust"]) * spin))
    return dataclasses.replace(plant, propulsion=p)


def _initial_state(ini: dict) -> PlantState:
    rho = _vector("initial", "rho", ini["rho"], (3,))
    nu = _vector("initial", "nu", ini["nu"], (3,))
    omega = _vector("initial", "omega", ini["omega"], (3,))
    if "euler" in ini:
        e = _vector("initial", "euler", ini["euler"], (3,))
        R = np.asarray(so3.from_euler(*(jnp.asarray(v) for v in e)))
    else:
        R = ini.get("R", np.eye(3).tolist())
        try:
            R = so3.check_rotation(R, name="[initial] R")
        except ValueError as err:
            raise ScenarioError(str(err)) from None
    return PlantState(rho=jnp.asarray(rho), nu=jnp.asarray(nu), R=jnp.asarray(R), omega=jnp.asarray(omega))


def _controller_initial(controller, params: LoopParams, x0: PlantState, ini: dict):
    """The controller's start at t = 0 with the [initial] estimator keys over init's (controller.start); None where
    it takes none (the loop then starts from init)."""
    given = {}
    for key in ESTIMATOR_KEYS:
        if key in ini:
            if key == "R_hat":
                try:
                    given[key] = jnp.asarray(so3.check_rotation(ini[key], name="[initial] R_hat"))
                except ValueError as err:
                    raise ScenarioError(str(err)) from None
            else:
                given[key] = jnp.asarray(_vector("initial", key, ini[key], (3,)))
    return controller.start(control_args(params), exact_measurement(jnp.zeros(()), x0), given)


def _altitude_initial(params: LoopParams, x0: PlantState, c0: EstimatorState, resolved: dict) -> AltitudeErrorState:
    """[initial] rho_e, nu_e (default: (4.4) at the drone's initial state) and the estimator's translational start."""
    ini = resolved["initial"]
    ref = reference_state(params.reference.path, params.model, jnp.zeros(()))
    default = {"rho_e": ref.position_error(x0.rho), "nu_e": ref.velocity_error(x0.R, x0.nu)}
    e = {k: jnp.asarray(_vector("initial", k, ini[k], (3,))) if k in ini else default[k] for k in default}
    return AltitudeErrorState(rho_e=e["rho_e"], nu_e=e["nu_e"], rho_e_hat=c0.rho_e_hat, nu_e_hat=c0.nu_e_hat, z=c0.z)


def _path(traj: dict):
    kind = traj["kind"]
    args = {k: v for k, v in traj.items() if k != "kind"}
    if "center" in args:
        _vector("trajectory", "center", args["center"], (2,))
    if kind == "hover":
        return hover(_vector("trajectory", "position", args["position"], (3,)))
    return (circle if kind == "circle" else lemniscate)(**args)


def build(resolved: dict, name: str = "scenario") -> Scenario:
    """The pytrees and settings of a resolved scenario.

    Raises:
        ScenarioError: a value that cannot be used (the message names it); InfeasiblePathError for a path that
            needs f_r <= 0 or upside-down flight.
    """
    try:
        sim = Simulation(**resolved["simulation"])
    except (TypeError, ValueError) as e:
        raise ScenarioError(f"[simulation] {e}") from None
    if sim.stiff_states != "all":
        known = {f.name for f in dataclasses.fields(PlantState)} | {f.name for f in dataclasses.fields(EstimatorState)}
        unknown = sorted(set(sim.stiff_states) - known)
        if unknown:
            raise ScenarioError(
                f"[simulation] stiff_states: unknown state name(s) {unknown}; choose among "
                f'{sorted(known)}, or give "all"'
            )
    vehicle = _vehicle(resolved["vehicle"])
    model, nominal = _model("model", resolved["model"], MAMBO_THESIS)
    plant, _ = _model("plant", resolved["plant"], nominal)
    plant = _with_propulsion(_with_air(plant, resolved["plant"], resolved["wind"]), resolved, vehicle)
    g = resolved["gains"]
    ctrl = resolved["controller"]
    for section, values in (("gains", g), ("trajectory", resolved["trajectory"])):
        for key, value in values.items():
            if key != "kind" and not _numbers(value):
                raise ScenarioError(f"[{section}] {key} = {value!r} must be a number or a list of numbers")
    integral = {k: ctrl[k] for k in ("integral", "integral_limit") if k in ctrl}  # the limit only with an integral
    controller: StateFeedback | OutputFeedback | FormationController
    gains: StateFeedbackGains | OutputFeedbackGains
    try:
        if ctrl["kind"] == "state":
            controller = StateFeedback(saturation=ctrl["saturation"], **integral)
            gains = state_feedback_gains(kinf_factor=ctrl["kinf_factor"], **g)
        else:
            controller = OutputFeedback(
                torque=ctrl["torque"],
                nuhat_input=ctrl["nuhat_input"],
                directions=ctrl["directions"],
                saturation=ctrl["saturation"],
                **integral,
            )
            gains = output_feedback_gains(kinf_factor=ctrl["kinf_factor"], **g)
        path = _path(resolved["trajectory"])
    except (ValueError, TypeError) as e:
        raise ScenarioError(f"[gains]/[controller]/[trajectory]: {e}") from None
    initial = _initial_state(resolved["initial"])
    if "formation" in resolved:
        assert isinstance(controller, StateFeedback)  # [formation] requires [controller] kind = 'state' (schema)
        controller, params, initial = _build_formation(resolved, controller, path, sim, initial, vehicle)
    else:
        reference: Reference = make_reference(path, model, sim.duration, vehicle.max_total_thrust)
        params = LoopParams(gains=gains, plant=plant, model=model, reference=reference)
    batch = None
    if "batch" in resolved:
        try:
            batch = BatchSpec(**resolved["batch"])
        except ValueError as e:  # BatchSpec's checks, named as the section: "batch size ..." -> "[batch] size ..."
            raise ScenarioError("[batch] " + str(e).removeprefix("batch ")) from None
    c0 = _controller_initial(controller, params, initial, resolved["initial"])
    sampling = hardware = None
    if "sampling" in resolved:
        smp = {k: v for k, v in resolved["sampling"].items() if k not in ("seed", "plant_dt")}
        if not isinstance(resolved["sampling"]["seed"], int):
            raise ScenarioError(f"[sampling] seed must be an integer, got {resolved['sampling']['seed']!r}")
        try:
            sampling = Sampling(**smp)
            for interval in ("output_dt", "duration"):
                sampling.samples_per(getattr(sim, interval), f"[simulation] {interval}")
        except (TypeError, ValueError) as e:
            raise ScenarioError(f"[sampling] {e}") from None
        estimator = estimator_constants(**resolved["estimator"]) if "estimator" in resolved else None
        experiment = excitation(**resolved["excitation"]) if "excitation" in resolved else None
        hardware = mambo_hardware(sampling, vehicle.rotors(), estimator, experiment)
    if plant.propulsion is not None and plant.propulsion.lag:
        where = "[plant]" if "motor_time_constant" in resolved["plant"] else f"[vehicle] {vehicle.name}'s"
        check_lag_step(sim, sampling, motor_time_constant(resolved), f"{where} motor_time_constant")
        top = vehicle.max_rotor_speed
        if sim.escape_bound <= top:  # the rotor speeds are plant states: the escape guard watches them
            raise ScenarioError(
                f"[simulation] escape_bound = {sim.escape_bound:g} would take the lagged rotor speeds "
                f"(up to {top:.0f} rad/s) for an escape: raise it above that"
            )
    identified = resolved.get("tuning", {})
    prior = None
    if identified.get("plant_from") and identified.get("plant_sigmas", 1.0) > 0:
        prior = read_prior(identified["plant_from"])
    return Scenario(
        name=name,
        resolved=resolved,
        controller=controller,
        params=params,
        initial=initial,
        controller_initial=c0,
        altitude_initial=_altitude_initial(params, initial, c0, resolved) if ctrl.get("loop") == "altitude" else None,
        simulation=sim,
        batch=batch,
        sampling=sampling,
        hardware=hardware,
        fleet=Fleet(resolved["formation"]["drones"]) if "formation" in resolved else ONE,
        vehicle=vehicle,
        plant_prior=prior,
    )


def _vehicle(spec: dict) -> Vehicle:
    """The Vehicle of a resolved [vehicle] (checked by resolve): its preset with every key given."""
    return vehicle(spec["name"], **{k: tuple(v) if isinstance(v, list) else v for k, v in spec.items() if k != "name"})


def _stack(trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _build_formation(
    resolved: dict, drone: StateFeedback, path, sim: Simulation, initial: PlantState, vehicle: Vehicle
):
    """(the FormationController, the drones' stacked LoopParams, their stacked start) of a resolved [formation]:
    drone i flies the path moved by its offset (jaxquad.model.reference.OffsetPath) with its own model, plant,
    gains and start.

    Raises:
        ScenarioError: a drone's gains or numbers that cannot be used; InfeasiblePathError (naming the drone) for a
            drone whose path needs f_r <= 0 or upside-down flight at its mass.
    """
    f, g = resolved["formation"], resolved["model"].get("gravity", MAMBO_THESIS["g"])
    models, plants, gains, references, starts = [], [], [], [], []
    for i, (d, spec) in enumerate(zip(f["offsets"], f["drone"], strict=True)):
        try:
            model = make_model(spec["mass"], spec["inertia"], g)
            gains.append(state_feedback_gains(kinf_factor=resolved["controller"]["kinf_factor"], **spec["gains"]))
        except (ValueError, TypeError) as e:
            raise ScenarioError(f"[[formation.drone]] {i}: {e}") from None
        models.append(model)
        plants.append(_with_propulsion(_with_air(model, resolved["plant"], resolved["wind"]), resolved, vehicle))
        try:
            references.append(make_reference(offset_path(path, d, g), model, sim.duration, vehicle.max_total_thrust))
        except InfeasiblePathError as e:
            raise InfeasiblePathError(f"drone {i} (offset {d}, mass {spec['mass']} kg): {e}") from None
        starts.append(
            PlantState(rho=jnp.asarray(spec["rho"]), nu=jnp.asarray(spec["nu"]), R=initial.R, omega=initial.omega)
        )
    A = adjacency(f["drones"], edges=f["edges"]) if "edges" in f else adjacency(f["drones"], graph=f["graph"])
    controller = FormationController(drone=drone, A=jnp.asarray(A), feedforward=f["feedforward"])
    params = LoopParams(gains=_stack(gains), plant=_stack(plants), model=_stack(models), reference=_stack(references))
    return controller, params, _stack(starts)


def _parse_override(item: str) -> tuple[list[str], Any]:
    if not isinstance(item, str) or "=" not in item:
        raise ScenarioError(f"--set takes section.key=value, e.g. gains.k0=2.0; got {cut(repr(item))}")
    key, value = item.split("=", 1)
    keys = key.strip().split(".")
    if not all(k.strip() for k in keys):
        raise ScenarioError(
            f"--set {cut(repr(item))}: the key {key.strip()!r} has an empty part; write section.key=value, e.g. "
            "gains.k0=2.0"
        )
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value  # a bare word: a string
    return [k.strip() for k in keys], parsed


def _plain(value):
    """A dict scenario's values as TOML would give them: arrays and tuples as lists, NumPy/JAX scalars as numbers."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray | jax.Array | np.generic):
        return np.asarray(value).tolist()
    return value


def read_toml(source: str | os.PathLike, seen: tuple[FilePath, ...] = ()) -> dict:
    """A scenario file's sections and keys, laid over those of the preset or file its `extends` names (a file path
    relative to this file's folder; `seen`: the files extending it, so that a cycle is refused).

    Raises:
        ScenarioError: not a file (nor a preset), a folder, not UTF-8 text, a TOML syntax error, or an `extends`
            that names no preset or file, or leads back to this file.
    """
    path = FilePath(source)
    doc = _read_file(source, path)
    base = doc.pop("extends", None)
    if base is None:
        return doc
    if not isinstance(base, str) or not base:
        raise ScenarioError(f"{source}: extends = {cut(repr(base))} must name a preset or a scenario file")
    if base in PRESETS:
        return merge(copy.deepcopy(PRESETS[base][1]), doc)
    under = path.parent / base
    chain = (*seen, path.resolve())
    if under.resolve() in chain:
        raise ScenarioError(
            f"{source}: extends = {base!r} leads back to {under} ({' -> '.join(map(str, chain))}); break the cycle"
        )
    if not under.is_file():
        raise ScenarioError(
            f"{source}: extends = {base!r} is neither a preset nor a file ({under}); presets: {sorted(PRESETS)}"
        )
    return merge(read_toml(under, chain), doc)


def _read_file(source: str | os.PathLike, path: FilePath) -> dict:
    """The TOML file's own sections and keys (read_toml's errors)."""
    if path.is_dir():
        raise ScenarioError(f"{source} is a folder; give a scenario TOML file or a preset (see `jaxquad presets`)")
    if not path.is_file():
        raise ScenarioError(
            f"{str(source)!r} is neither a preset nor a file; presets: {sorted(PRESETS)} (see `jaxquad presets`)"
        )
    try:
        return tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a byte-order mark is read past
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: {e}") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(
            f"{source} is not a text file (byte {e.start}: {e.reason}): a scenario file is TOML text in UTF-8"
        ) from None


def load(source: str | dict, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """A preset by name, a TOML file by path, or a dict with a TOML file's sections and keys (the same checks and
    defaults), with optional 'section.key=value' overrides (TOML values; one string is taken as one override).

    Raises:
        ScenarioError: an unknown preset or file, a TOML syntax error, or any bad key or value.
    """
    raw, name = raw_scenario(source, overrides)
    return build(resolve(raw), name=name)


def raw_scenario(source: str | dict, overrides: list[str] | tuple[str, ...] = ()) -> tuple[dict, str]:
    """(the sections and keys, the name) of load's scenario before defaults and checks: a preset's keys that differ
    from the defaults, or a file's over what it extends, with the overrides applied (`jaxquad show`).

    Raises:
        ScenarioError: an unknown preset or file, a TOML syntax error, or a bad override.
    """
    if isinstance(source, dict):
        raw = _plain(source)
        name = raw.get("name", "scenario")
    elif not isinstance(source, str | os.PathLike):
        raise ScenarioError(
            f"a scenario is a preset name, a TOML file path or a dict of sections, got {type(source).__name__}"
        )
    elif source in PRESETS:
        raw, name = copy.deepcopy(PRESETS[source][1]), source
    else:
        raw = read_toml(source)
        anchor(raw, FilePath(source).parent)
        name = raw.get("name", FilePath(source).stem)
    if isinstance(overrides, str):
        overrides = (overrides,)
    for item in overrides:
        keys, value = _parse_override(item)
        node = raw
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ScenarioError(f"--set {cut(repr(item))}: {k} is not a section")
        node[keys[-1]] = value
    return with_identified_plant(raw), name


def missing_tables(doc) -> list[str]:
    """The tables a `jaxquad tune` JSON must hold (tuned_gains, scenario) that doc lacks."""
    return [k for k in ("tuned_gains", "scenario") if not (isinstance(doc, dict) and isinstance(doc.get(k), dict))]


def load_with_gains(source: str | dict, overrides: list[str] | tuple[str, ...], gains_file: str) -> Scenario:
    """load(source, overrides) with its [gains] replaced by those of gains_file: the tuned gains of a `jaxquad tune`
    JSON (its gain schedule and its tuned [estimator] constants, where it has them), or the [gains] table of a TOML
    file (a scenario file, or what `jaxquad export --toml` writes).

    Raises:
        ScenarioError: a file that is neither, a tune JSON tuned for the other controller kind, a gain schedule
            _schedule_of refuses, or a gain the scenario does not take.
    """
    import json
    import tomllib

    base = load(source, overrides)
    if FilePath(gains_file).suffix == ".toml":
        try:
            with open(gains_file, "rb") as fh:
                table = tomllib.load(fh)
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ScenarioError(f"{gains_file} is not a readable TOML file ({type(e).__name__}: {e})") from None
        gains = table.get("gains")
        if not isinstance(gains, dict) or not gains:
            raise ScenarioError(
                f"{gains_file} has no [gains] table: give the gains as [gains] k_rho = ..., or a `jaxquad tune` JSON"
            )
    else:
        try:
            with open(gains_file, encoding="utf-8") as fh:
                doc = json.load(fh)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ScenarioError(f"{gains_file} is not a readable JSON file ({type(e).__name__}: {e})") from None
        missing = missing_tables(doc)
        if missing:
            raise ScenarioError(
                f"{gains_file} is not the JSON of `jaxquad tune` (it has no {' and no '.join(missing)} table)"
            )
        scenario = doc.get("scenario")
        controller = scenario.get("controller") if isinstance(scenario, dict) else None
        kind = controller.get("kind") if isinstance(controller, dict) else None
        if kind != base.resolved["controller"]["kind"]:
            raise ScenarioError(
                f"{gains_file} holds gains tuned for {kind!r} feedback, but {base.name} flies "
                f"{base.resolved['controller']['kind']!r} feedback"
            )
        gains = doc["tuned_gains"]
        estimator = doc.get("estimator", {}).get("tuned", {})  # the estimator's constants where they were tuned
        overrides = [*overrides, *(f"estimator.{k}={json.dumps(v)}" for k, v in estimator.items())]
    tuned = load(source, [*overrides, *(f"gains.{k}={json.dumps(v)}" for k, v in gains.items())])
    if FilePath(gains_file).suffix != ".toml" and "gain_schedule" in doc:
        scheduled = dataclasses.replace(tuned.params.gains, schedule=_schedule_of(doc, tuned, gains_file))
        tuned = dataclasses.replace(tuned, params=dataclasses.replace(tuned.params, gains=scheduled))
    return dataclasses.replace(tuned, name=f"{base.name} with the gains of {FilePath(gains_file).name}")


def _schedule_of(doc: dict, scenario: Scenario, gains_file: str) -> GainSchedule:
    """The GainSchedule of a tune JSON's gain_schedule on the scenario's constant gains: each scheduled gain's knots
    log(value_j / gain), so that gains.at(t) passes through the tuned values at the knots (jaxquad.control.schedule).

    Raises:
        ScenarioError: a schedule on output-feedback gains, or one that is not the table tune writes.
    """
    sch = doc["gain_schedule"]
    gains = scenario.params.gains
    if not isinstance(gains, StateFeedbackGains) or scenario.fleet.size:
        raise ScenarioError(f"{gains_file} holds a gain schedule: it schedules one drone's state-feedback gains")
    try:
        values = {n: np.asarray(v, dtype=np.float64) for n, v in sch["values"].items()}
        knots = {n: jnp.log(jnp.asarray(v) / getattr(gains, n)) for n, v in values.items()}
        span, periodic = float(sch["span_s"]), bool(sch["periodic"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ScenarioError(f"{gains_file}: gain_schedule is not the table `jaxquad tune` writes ({e})") from None
    if not all(v.ndim == 1 and v.size >= 1 and np.all(v > 0) for v in values.values()) or not span > 0:
        raise ScenarioError(f"{gains_file}: gain_schedule needs positive knot values of each gain and a span > 0")
    return GainSchedule(knots=knots, span=jnp.asarray(span), periodic=periodic)
