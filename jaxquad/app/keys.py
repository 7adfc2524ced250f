"""What every scenario key means: its type, unit and meaning, beside the defaults that the schema holds.

The defaults and the set of keys come from jaxquad.app.schema.schema() (the tables resolve() checks against), and so
do the descriptions of the sections declared key by key (jaxquad.core.keys); markdown() joins them with KEY_DOCS into
docs/scenarios.md and refuses a key without a description, or a description of a key that does not exist.
"""

from __future__ import annotations

import json

from jaxquad.app.schema import DECLARED, NO_DEFAULT, SUBTABLES, schema

SECTIONS = {
    "": "Top-level keys of a scenario file.",
    "trajectory": "The reference path rho_r(t) (3.7)-(3.16), NED. Its keys depend on `kind`.",
    "controller": "Which controller flies the drone and its variants.",
    "gains": "The controller's gains, SI units; diagonal matrices as 3-vectors. Defaults: Table 4.2 with (4.32) for "
    "state feedback (K_omega = 30 J and K_R = 70 J on [model]'s own J, so that they follow a new inertia), Table 5.2 "
    "and (5.26) for output feedback.",
    "initial": "The drone's state at t = 0 and, for output feedback, the estimator's.",
    "simulation": "The rollout: horizon, solver and output grid (part of the compiled program).",
    "model": "The controller's nominal model of the vehicle (and the plant's, unless [plant] says otherwise).",
    "plant": "Optional: a simulated vehicle that differs from the controller's model. Without `source`, each key "
    "changes the nominal model's value; drag and rotor dynamics are the plant's alone.",
    "wind": "The air the plant flies in (the controller does not know it): still, a constant wind, or Dryden gusts.",
    "vehicle": "The quadrotor's rotors and airframe (docs/model.md section 14): a preset by `name`, any key replacing "
    "its value. It gives [model]'s default source (the nominal mass and inertia), the rotors of the sampled loop and "
    "of the plant's rotor block, and the limits that feasibility and the effort metrics count; every key defaults to "
    "the named vehicle's (the table shows the Mambo's).",
    "batch": "Optional: `size` initial conditions drawn around [initial] (unit-ball offsets scaled by the spreads).",
    "sampling": "Optional: present, the run is the Mambo's sampled-data flight loop instead of continuous time.",
    "estimator": 'Optional, with [sampling] sensors = "mambo" (filled in there): the Mambo estimator\'s constants '
    "(estimatorVars.m; docs/sampled-loop.md), each tunable by naming it in [tuning] tune.",
    "excitation": "Optional, with [sampling]: an identification experiment's random-phase multisines, added to the "
    "controller's thrust and torques before the rotors, so that a logged flight (`jaxquad simulate --log`) moves "
    "every axis (docs/identification.md).",
    "tuning": "Optional: gradient-based gain tuning (`jaxquad tune`, `jaxquad.tune`).",
    "convergence": "Optional: the convergence study (`jaxquad study convergence`): its starts around the reference "
    "at t = 0 and its criterion (docs/convergence.md).",
    "sweep": "Optional: a grid or random set of points (`jaxquad sweep`, `jaxquad.sweep`); at least one of the "
    "sub-tables below must name something.",
    "formation": "Optional: present, the scenario flies N drones on one path, each on its offset and under its own "
    "state feedback, coupled on a communication graph (docs/model.md, Formations).",
    "formation.drone": "Optional [[formation.drone]] tables, none or one per drone, in drone order: each drone's own "
    "numbers (the rest as the scenario's).",
} | {section: k.doc for section, k in SUBTABLES.items()}
"""One line per section (a declared sub-table's: its Key's doc, jaxquad.app.schema.SUBTABLES)."""

_V3 = "3 numbers"
KEY_DOCS: dict[str, dict[str, tuple[str, str, str]]] = {
    "": {
        "name": (
            "string",
            "",
            "The scenario's name in outputs and plots (default: the file's stem, or `scenario` for a dict).",
        ),
        "description": ("string", "", "Free text, kept in the resolved scenario."),
        "extends": (
            "string",
            "",
            "A file only: the preset, or the scenario file (a path relative to this one), whose keys this file's "
            "are laid over, table by table (`jaxquad show FILE.toml` prints the result).",
        ),
    },
    "trajectory": {
        "kind": ("string", "", '"circle" (3.8) | "hover" | "lemniscate".'),
        "center": ("2 numbers", "m", "Centre (c_x, c_y) of the path."),
        "radius": ("number", "m", "Radius a of the circle, half-width of the lemniscate (>= 0)."),
        "rate": ("number", "rad/s", "Angular rate w of the path parameter (> 0)."),
        "altitude": ("number", "m", "Altitude h above the origin."),
        "z_amplitude": ("number", "m", "Amplitude b of the altitude oscillation h + b sin(w t) (>= 0)."),
        "z_sign": ("number", "", "-1: the printed (3.8), flying above the origin (NED); +1 reproduces Table 4.1."),
        "position": (_V3, "m", "Hover point, NED."),
    },
    "controller": {
        "kind": (
            "string",
            "",
            '"state": Section 4, measures the full state; "output": Section 5, measures rho, R and omega only.',
        ),
        "saturation": (
            "string",
            "",
            '"joint": the PD saturated at once (4.11)/(5.3); "separate": P and D saturated per term (4.12).',
        ),
        "kinf_factor": (
            "number",
            "",
            "k_inf = kinf_factor f_min / m (4.14)/(4.15), in (0, 1); default 0.9 joint, 0.45 separate.",
        ),
        "torque": (
            "string",
            "",
            '"thesis": the literal torque (5.22); "exact": (5.22) + Delta, so that (5.16), '
            "(5.21b) and (B.2) hold exactly.",
        ),
        "nuhat_input": (
            "string",
            "",
            'Input of the nu_e observer: "u", the virtual control (5.5b); "actual", Q (f/m) e3 - (f_r/m) e3 (A.8).',
        ),
        "directions": ("3 x 3 numbers", "", "The directions v1, v2, v3 of the attitude observer (5.24), inertial."),
        "loop": (
            "string",
            "",
            '"full": plant (3.24) and the whole controller; "altitude": the reduced error system '
            "(4.6) with (5.3), (5.5) of Sec. 5.2.",
        ),
        "integral": (
            "string",
            "",
            '"none": the thesis\' PD law; "altitude" or "position": integral action on the z '
            "entry or all of rho_e (a PID law; needs [gains] k_int; docs/model.md, Integral action).",
        ),
        "integral_limit": (
            "number",
            "m s",
            "xi_max: each entry of the integral xi stays below it (anti-windup); "
            "default 10 with integral action, not allowed without.",
        ),
    },
    "gains": {
        "k_rho": ("number", "1/s^2", "Position gain of the PD virtual control (4.11)/(5.3)."),
        "k_nu": ("number", "1/s", "Velocity gain of the PD virtual control."),
        "k0": ("number", "", "Slope of the saturation sigma at zero (4.13)."),
        "k": (
            _V3,
            "",
            "(k1, k2, k3): weights of the attitude potential (4.29); output feedback: of the directions "
            "(5.20a), (5.22) [N m].",
        ),
        "K_omega": (_V3, "N m s", "diag(K_omega), the rate gain of (4.29) or (5.20b), (5.22)."),
        "K_R": (_V3, "N m", "diag(K_R), the attitude gain of (4.29)."),
        "k_int": (
            "number",
            "1/s^3",
            "Integral gain: k_int xi joins the position term inside the saturation; only "
            "with [controller] integral. Routh-Hurwitz at hover: k_int < k0 k_nu k_rho.",
        ),
        "L": (_V3, "1/s", "(L1, L2, L3) of the translational observer (5.5), with L3 > 2 L2 / L1."),
        "C_omega": (_V3, "N m s", "diag(C_omega), the rate-observer gain (5.20b)."),
        "c_R": ("number", "1/(N m s)", "Attitude innovation gain (5.20a)."),
        "c_omega": ("number", "", "Rate innovation gain (5.20b)."),
        "k_c": (
            "number",
            "1/s^2",
            "Formation coupling on the neighbours' position errors: k_c sum_j a_ij (e_i - e_j) "
            "joins the position term inside the saturation; only with [formation].",
        ),
        "k_cv": (
            "number",
            "1/s",
            "Formation coupling on the neighbours' velocity errors, joining the velocity term; only with [formation].",
        ),
    },
    "initial": {
        "rho": (_V3, "m", "Position, NED."),
        "nu": (_V3, "m/s", "Velocity in the body frame."),
        "omega": (_V3, "rad/s", "Body rate."),
        "R": ("3 x 3 numbers", "", "Attitude, body to inertial (a rotation matrix); or give euler."),
        "euler": (_V3, "rad", "Attitude as roll, pitch, yaw (2.4), R = R_z R_y R_x; or give R."),
        "rho_e_hat": (_V3, "m", "Estimator start rho_e_hat(0) (5.5); default zero."),
        "nu_e_hat": (_V3, "m/s", "Estimator start nu_e_hat(0) (5.5); default zero."),
        "z": (_V3, "", "Filter state z(0) of (5.3); default zero."),
        "R_hat": ("3 x 3 numbers", "", "Attitude estimate R_hat(0) (5.25c); default R_r(0)^T R(0)."),
        "omega_hat": (_V3, "rad/s", "Rate estimate omega_hat(0); default omega(0) - R(0)^T R_r(0) omega_r(0)."),
        "rho_e": (_V3, "m", 'loop = "altitude": rho_e(0) (Table 5.1); default (4.4) at the drone\'s state.'),
        "nu_e": (_V3, "m/s", 'loop = "altitude": nu_e(0); default (4.4) at the drone\'s state.'),
    },
    "model": {
        "source": (
            "string",
            "",
            '"thesis": m = 0.063 kg, J = diag(5.83e-5, 7.17e-5, 1e-4) as printed (Sec. 3.4); '
            '"simulink": the asbQuadcopter model\'s J; "crazyflie-2.1": 0.027 kg, diag(1.4e-5, 1.4e-5, 2.17e-5). '
            "Default: [vehicle]'s (the Mambo's \"thesis\").",
        ),
        "mass": ("number", "kg", "m, replacing the source's."),
        "inertia": (_V3, "kg m^2", "diag(J), replacing the source's."),
        "gravity": ("number", "m/s^2", "g, replacing the source's."),
    },
    "plant": {
        "source": ("string", "", 'Start from "thesis", "simulink" or "crazyflie-2.1" instead of the nominal model.'),
        "mass": ("number", "kg", "The simulated m."),
        "inertia": (_V3, "kg m^2", "The simulated diag(J)."),
        "gravity": ("number", "m/s^2", "The simulated g."),
        "rotor_drag": (
            _V3,
            "N s/m",
            "diag(D) of the rotor drag -D v_air in body axes (Faessler et al. 2018; "
            "docs/model.md, Air); default 0. The controller does not know it.",
        ),
        "body_drag": (_V3, "N s^2/m^2", "diag(c_D) of the body drag -||v_air|| c_D v_air (RotorPy's form); default 0."),
        "motor_time_constant": (
            "number",
            "s",
            "tau_m of a first-order lag from rotor speed command to rotor speed "
            "(docs/model.md, Rotors); default 0, the instant rotors of the Simulink model.",
        ),
        "blade_flapping": (
            "boolean",
            "",
            "The Simulink rotor block's blade flapping (its thrust tilts with the hub's "
            "air speed and the body rates; the Mambo's blades only); default false.",
        ),
        "rotor_limits": (
            "boolean",
            "",
            "The plant's rotors deliver at most what [vehicle]'s give: each commanded rotor thrust limited smoothly to "
            "[min_rotor_thrust, max_rotor_thrust] (as the sampled loop's rotors do); default false, on anyway with a "
            "motor lag or flapping.",
        ),
        "thrust_coefficient": (
            "number",
            "N/(rad/s)^2",
            "The plant's rotors' own b (an identified plant, `jaxquad identify`); the rotor speed commands keep "
            "[vehicle]'s. Default [vehicle]'s; needs a motor lag, flapping or rotor_limits.",
        ),
        "torque_to_thrust": (
            "number",
            "m",
            "The plant's rotors' own kappa, the drag torque per thrust; the commands keep [vehicle]'s. Default "
            "[vehicle]'s; needs a motor lag, flapping or rotor_limits.",
        ),
    },
    "estimator": {
        "accel_weight": ("number", "", "w of the complementary filter (3.23), in (0, 1): the accelerometer's share."),
        "altitude_process_noise": ("number", "(m/s^2)^2", "Q of the altitude Kalman filter."),
        "altitude_measurement_noise": ("number", "m^2", "R of the altitude Kalman filter (sonar or barometer)."),
        "velocity_process_noise": ("number", "(m/s^2)^2", "Q of the horizontal velocity filter, per axis."),
        "velocity_measurement_noise": ("number", "(m/s)^2", "R of the horizontal velocity filter (optical flow)."),
        "position_process_noise": ("number", "(m/s)^2", "Q of the horizontal position filter (through G = 0.1 I)."),
        "position_measurement_noise": (
            "number",
            "m^2",
            "R of the horizontal position filter (no effect: its vision update is off in the Mambo model).",
        ),
    },
    "excitation": {
        "thrust": ("number", "N", "RMS of the multisine on the thrust f."),
        "torque": (_V3, "N m", "RMS of the multisines on tau_x, tau_y, tau_z (tau_z: a yaw sweep)."),
        "band": ("2 numbers", "Hz", "[f_lo, f_hi]: the components' frequencies, spaced logarithmically."),
        "components": ("integer", "", "Frequencies per channel."),
        "seed": ("integer", "", "Seed of the random phases (one draw per channel)."),
    },
    "vehicle": {
        "name": (
            "string",
            "",
            '"mambo" (asbQuadcopter\'s vehicleVars.m) or "crazyflie-2.1" (docs/model.md section 14).',
        ),
        "arm": ("number", "m", "d, centre to rotor."),
        "layout": ("string", "", '"x" (rotors at d (+-1, +-1) / sqrt 2) or "+" (front, right, rear, left).'),
        "spin": (
            "4 numbers",
            "",
            "s_i = +-1 per rotor in the layout's order (two of each): rotor i's drag torque is s_i kappa T_i about "
            "body z (down).",
        ),
        "thrust_coefficient": ("number", "N/(rad/s)^2", "b: a rotor's thrust b w^2 (for rotor speeds)."),
        "torque_to_thrust": ("number", "m", "kappa = k / b: a rotor's drag torque per newton of its thrust."),
        "min_rotor_thrust": ("number", "N", "A rotor's least thrust (the plant's rotor block)."),
        "max_rotor_thrust": (
            "number",
            "N",
            "A rotor's largest thrust (top speed sqrt(max / b)); four of them bound the path's f_r.",
        ),
        "motor_time_constant": (
            "number",
            "s",
            "tau_m of the motor lag, which the plant flies unless [plant] gives its own (0: instant rotors).",
        ),
    },
    "formation": {
        "drones": ("integer", "", "N, the number of drones (at least 2)."),
        "offsets": (
            "N x 3 numbers",
            "m",
            "Drone i flies rho_r + R_r d_i: its offset d_i in the reference's body frame "
            "R_r (3.11), which tilts with the thrust but never yaws.",
        ),
        "graph": ("string", "", '"none" (no coupling: every drone alone) | "ring" | "complete"; or give edges.'),
        "edges": (
            "list of [i, j]",
            "",
            "Undirected edges of the communication graph, drones numbered from 0 (instead of graph).",
        ),
        "feedforward": (
            "string",
            "",
            '"exact": neighbours send their thrust accelerations and rates, and omega_d, '
            "omega_d' follow the whole formation's nominal motion; \"states\": only their measured states "
            "cross the graph (their errors taken at constant velocity).",
        ),
        "collision_distance": (
            "number",
            "m",
            "A formation whose least distance between two drones falls below it counts as a collision in the reports.",
        ),
    },
    "formation.drone": {
        "source": ("string", "", 'The drone\'s Mambo parameters: "thesis" | "simulink" (default: [model]\'s).'),
        "mass": ("number", "kg", "Its mass (plant and its controller's model)."),
        "inertia": (_V3, "kg m^2", "Its inertia diagonal; default the nominal inertia times mass / nominal mass."),
        "gains": (
            "table",
            "",
            "Its gains over [gains]; K_omega, K_R default to (4.32) on its own inertia unless [gains] gives them.",
        ),
        "rho": (_V3, "m", "Its start; default [initial] rho + its offset."),
        "nu": (_V3, "m/s", "Its start velocity; default [initial] nu."),
    },
    "sweep.gains": {
        **{
            n: ("list | {low, high, log}", "", f"Values of the gain {n} ([gains]).")
            for n in ("k_rho", "k_nu", "k0", "c_R", "c_omega", "k_int", "k_c", "k_cv")
        },
        **{f"k{i}": ("list | {low, high, log}", "", f"Values of the entry k{i} of k.") for i in (1, 2, 3)},
        **{f"L{i}": ("list | {low, high, log}", "", f"Values of the entry L{i} of L.") for i in (1, 2, 3)},
        **{n: ("list | {low, high, log}", "", f"Factors on the diagonal {n}.") for n in ("K_omega", "K_R", "C_omega")},
    },
    "sweep.trajectory": {
        "radius": ("list | {low, high, log}", "m", "Values of [trajectory] radius."),
        "rate": ("list | {low, high, log}", "rad/s", "Values of [trajectory] rate."),
        "altitude": ("list | {low, high, log}", "m", "Values of [trajectory] altitude."),
        "z_amplitude": ("list | {low, high, log}", "m", "Values of [trajectory] z_amplitude."),
        "center_x": ("list | {low, high, log}", "m", "Values of c_x of [trajectory] center."),
        "center_y": ("list | {low, high, log}", "m", "Values of c_y of [trajectory] center."),
        "position_x": ("list | {low, high, log}", "m", "Values of x of the hover position."),
        "position_y": ("list | {low, high, log}", "m", "Values of y of the hover position."),
        "position_z": ("list | {low, high, log}", "m", "Values of z of the hover position."),
    },
    "sweep.initial": {
        "position": ("list | {low, high, log}", "m", "Values of [batch] position."),
        "velocity": ("list | {low, high, log}", "m/s", "Values of [batch] velocity."),
        "attitude": ("list | {low, high, log}", "rad", "Values of [batch] attitude."),
        "rate": ("list | {low, high, log}", "rad/s", "Values of [batch] rate."),
    },
} | {section: {name: (k.type, k.unit, k.doc) for name, k in keys.items()} for section, keys in DECLARED.items()}
"""(type, unit, meaning) of every key, by section: written here, or those of the sections declared key by key
(jaxquad.app.schema.DECLARED)."""


def undocumented() -> list[str]:
    """'[section] key' of every schema key without a description, and of every description without a key."""
    keys = schema()
    missing = [f"[{s}] {k}" for s, ks in keys.items() for k in ks if k not in KEY_DOCS.get(s, {})]
    missing += [
        f"[{s}] {k} (documented, not in the schema)"
        for s, ks in KEY_DOCS.items()
        for k in ks
        if k not in keys.get(s, {})
    ]
    missing += [f"[{s}] (section without a description)" for s in keys if s not in SECTIONS]
    return missing


def _number(x: float) -> str:
    """A float as TOML writes it, to 6 significant digits (1.0, 0.001749, 1e-08)."""
    s = f"{x:.6g}"
    return s if any(c in s for c in ".en") else s + ".0"


def _value(v) -> str:
    if isinstance(v, str) and v == NO_DEFAULT:
        return "–"
    if isinstance(v, float):
        return _number(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return json.dumps(v)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _default(variants: dict) -> str:
    if list(variants) == [""]:
        return f"`{_value(variants[''])}`"
    return "; ".join(f"{kind}: `{_value(v)}`" for kind, v in variants.items())


def markdown() -> str:
    """docs/scenarios.md: every section and key with type, default, unit and meaning.

    Raises:
        ValueError: a key without a description, or a description of no key (undocumented()).
    """
    missing = undocumented()
    if missing:
        raise ValueError("scenario keys and their descriptions disagree: " + "; ".join(missing))
    lines = [
        "# Scenario keys",
        "",
        "Every key a scenario accepts, as a TOML file, a preset or a Python dict (`jaxquad.load({...})`): the same "
        "keys, checks and defaults. Generated from the schema in code (`jaxquad.app.schema.schema`, "
        "`jaxquad.app.keys`) by `python docs/generate.py`; a test fails when it is out of date or a key lacks a "
        "description. Where a default depends on the controller or trajectory kind, each kind's is given. "
        '"–": no default (the key is optional, or computed as its description says).',
        "",
        "Override any key from the command line with `--set section.key=value` (a TOML value).",
        "",
    ]
    for section, keys in schema().items():
        title = "Top level" if section == "" else f"[{section}]"
        lines += [
            f"## {title}",
            "",
            SECTIONS[section],
            "",
            "| key | type | default | unit | meaning |",
            "|---|---|---|---|---|",
        ]
        for key, variants in keys.items():
            typ, unit, meaning = KEY_DOCS[section][key]
            lines.append(f"| `{key}` | {_cell(typ)} | {_cell(_default(variants))} | {unit} | {_cell(meaning)} |")
        lines.append("")
    return "\n".join(lines)
