"""Text tables of the studies, as the command line prints them."""

from __future__ import annotations

import numpy as np

from jaxquad.analysis.sample_time import GRID

SAMPLE_TIME_HEADER = (
    f"{'integrator':<10} {'sensors':<7} {'max stable Ts [s]':>18} {'bound in [s]':>24} "
    f"{'radius at 5 ms':>15}  dominant mode at the bound, log(mu)/Ts [1/s]"
)
"""The header of sample_time_row's lines."""


def sample_time_row(row: dict, *, grid=GRID) -> str:
    """One line of the sample-time study's table (a row of jaxquad.studies.sample_time.study): the largest stable
    Ts, the bracket of the bound, the spectral radius at 5 ms and the dominant mode at the bound."""
    at_5ms = int(np.argmin(np.abs(np.asarray(grid) - 0.005)))
    ts, bound = row["max_stable_Ts"], row.get("stability_bound_Ts")
    mode = row.get("at_bound", {}).get("log_mu_over_Ts")
    return (
        f"{row['controller_integrator']:<10} {row['sensors']:<7} {'none' if ts is None else f'{ts:.3g}':>18} "
        f"{'-' if bound is None else f'{bound[0]:.3g} .. {bound[1]:.3g}':>24} "
        f"{row['spectral_radius'][at_5ms]:>15.6g}  {'-' if mode is None else f'{mode[0]:.4g} {mode[1]:+.4g}i'}"
    )


ZERO_MODULUS = 1e-6
"""Discrete poles of smaller modulus are counted together as z = 0: the carry's values that each sample overwrites
(the measurement and commands it holds, the readings waiting out the sensor delay)."""


def _number(v, digits: int = 4) -> str:
    return "inf" if v is None else f"{v:.{digits}g}"


def _pole_lines(poles: list[dict], discrete: bool) -> list[str]:
    """One line per pole, slowest first: a complex pair as one line (+-), poles equal to the digits shown as one
    (x n, their states merged); discrete poles at z = 0 left out."""
    rows: list[list] = []  # [cells, states, count]
    for p in poles:
        im = p["z"][1] if discrete else p["im"]  # a negative real z is one pole, its s on the Nyquist line
        if im < 0 or (discrete and p["modulus"] < ZERO_MODULUS):
            continue
        s = f"{p['re']:.4g}" + (f" +- {abs(p['im']):.4g}i" if im > 0 else f" + {p['im']:.4g}i" if p["im"] else "")
        damping = "-" if p["damping"] != p["damping"] else _number(p["damping"], 3)  # NaN at s = 0
        cells = f"{s:<26} {damping:>8} {_number(p['natural_frequency']):>12}"
        if discrete:
            z = f"{p['z'][0]:.6g}" + (f" +- {abs(p['z'][1]):.4g}i" if p["z"][1] else "")
            cells = f"{z:<28} {p['modulus']:>10.6g}  {cells}"
        states = p.get("states") or []
        if rows and rows[-1][0] == cells:
            rows[-1][1] += [n for n in states if n not in rows[-1][1]]
            rows[-1][2] += 1
        else:
            rows.append([cells, list(states), 1])
    return [f"  {cells}  {f'(x{n})' if n > 1 else '':<5} {', '.join(states)}" for cells, states, n in rows]


MARGIN_HEADER = (
    f"  {'loop broken at':<14} {'gain margin [dB]':>18} {'gain reduction [dB]':>22} {'phase margin [deg]':>22} "
    f"{'delay margin [s]':>17}"
)


def _margin_line(name: str, m: dict) -> str:
    def at(margin: str, frequency: str, none: str) -> str:
        v = m[margin]
        return none if v is None else f"{v:.4g} at {m[frequency]:.4g}"

    return (
        f"  {name:<14} {at('gain_margin_db', 'phase_crossover', 'inf'):>18} "
        f"{at('gain_reduction_margin_db', 'reduction_crossover', '-'):>22} "
        f"{at('phase_margin_deg', 'gain_crossover', '-'):>22} {_number(m['delay_margin_s']):>17}"
    )


def linear_table(point: dict) -> str:
    """The linear study's text for one operating point (a row of jaxquad.studies.linear.study): the continuous
    loop's poles, margins per input channel and set-point bandwidth; the sampled loop's poles and margins."""
    c = point["continuous"]
    states = ", ".join(f"{s['name']} {s['size']}" for s in c["states"] if s["size"])
    rho = ", ".join(f"{v:g}" for v in point["rho"])
    lines = [
        f"{point['label']} (the reference at rho = ({rho}) m), continuous loop, {sum(s['size'] for s in c['states'])} "
        f"states ({states}): {'stable' if c['stable'] else 'UNSTABLE'}, largest Re s = {c['max_real_part']:.4g} 1/s",
        f"  {'pole s [1/s]':<26} {'damping':>8} {'wn [rad/s]':>12}  {'':<5} states",
        *_pole_lines(c["poles"], discrete=False),
        MARGIN_HEADER + "   (margins at [rad/s])",
        *(_margin_line(name, m) for name, m in c["margins"].items()),
        "  set-point bandwidth, -3 dB of position over set point [rad/s]: "
        + ", ".join(f"{a} {_number(w)}" for a, w in c["bandwidth"].items()),
    ]
    if c["reference_residual"] > 1e-9:
        lines.append(
            f"  note: the reference is not a solution of this loop (the rates differ by up to "
            f"{c['reference_residual']:.3g}): the plant differs from the controller's model, and the loop is "
            "linearised at the reference point, not at its own equilibrium"
        )
    s = point.get("sampled")
    if s is not None:
        zeros = sum(1 for p in s["poles"] if p["modulus"] < ZERO_MODULUS)
        lines += [
            f"sampled loop at t = {s['t']:g} s, Ts = {s['Ts']:g} s ({s['controller_integrator']}, {s['sensors']} "
            f"sensors), {len(s['poles'])} states: spectral radius {s['spectral_radius']:.10g} "
            f"({'stable' if s['stable'] else 'UNSTABLE'}); {zeros} poles at z = 0 (values each sample overwrites)",
            f"  {'pole z':<28} {'|z|':>10}  {'log(z)/Ts [1/s]':<26} {'damping':>8} {'wn [rad/s]':>12}  {'':<5} states",
            *_pole_lines(s["poles"], discrete=True),
            MARGIN_HEADER,
            *(_margin_line(name, m) for name, m in s["margins"].items()),
        ]
    return "\n".join(lines)
