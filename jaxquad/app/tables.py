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
