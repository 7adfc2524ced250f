"""What the Fisher information of a fit says: standard errors, correlations, and the directions the logs do not fix,
reported as the combinations they do fix (docs/identification.md, Identifiability).

In the fit's coordinates u (log of a positive parameter, bias / typical), F = sum of J^T J over the weighted
residuals with each window's start marginalised (jaxquad.identification.fit). An eigenvector v of F with
1 / sqrt(lambda) > UNIDENTIFIED is a direction the logs leave open: moving along it changes no prediction by more
than its noise. The covariance is the pseudo-inverse over the directions that are fixed, so a parameter that loads on
an open direction has no standard error of its own. What is fixed there is each combination orthogonal to the open
direction: with r the first-named of v's largest positive entries, positive parameter i's combination
log theta_i - (v_i / v_r) log theta_r, a ratio theta_i / theta_r where v_i = v_r (mass and thrust coefficient
under rotor-speed commands: only b / m moves the accelerometer).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxquad.identification.fit import UNIDENTIFIED

LOADED = 0.2
"""An open direction's entry above which its parameter is named as moving along it."""


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """Standard errors and identifiability of the fitted coordinates."""

    names: list[str]
    """The scalars of u (jaxquad.identification.parameters.component_names)."""
    covariance: np.ndarray
    """(p, p) of u over the fixed directions."""
    standard_error: np.ndarray
    """(p,) of u; NaN for a scalar that moves along an open direction."""
    correlation: np.ndarray
    """(p, p); NaN rows for those scalars."""
    open_directions: list[dict]
    """Each open direction: its standard error in u, its entries by name, the combinations it leaves fixed."""


def uncertainty(fisher: np.ndarray, names: list[str], u: np.ndarray, positive: np.ndarray) -> Uncertainty:
    """The standard errors, correlations and open directions of a fit at u with Fisher information `fisher`;
    `positive` marks the scalars fitted as logarithms, the only ones a ratio can be formed of (a bias' coordinate is
    linear)."""
    F = 0.5 * (fisher + fisher.T)
    lam, V = np.linalg.eigh(F)
    top = max(float(lam[-1]) if lam.size else 1.0, 1e-300)
    fixed = lam > max(1.0 / UNIDENTIFIED**2, top * 1e-14)
    cov = (V[:, fixed] / lam[fixed]) @ V[:, fixed].T
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    loose = np.sum(V[:, ~fixed] ** 2, axis=1) > LOADED**2
    se = np.where(loose, np.nan, se)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    directions = []
    for k in np.flatnonzero(~fixed):
        v = V[:, k]
        entries = {names[i]: float(v[i]) for i in np.flatnonzero(np.abs(v) > LOADED)}
        ratios = np.flatnonzero((np.abs(v) > LOADED) & positive)
        combos = []
        if ratios.size:  # among the largest positive entries, the first named
            w = np.abs(v[ratios])
            r = int(ratios[np.flatnonzero(w >= 0.8 * w.max())[0]])
        for i in ratios:
            if i == r:
                continue
            a = v[i] / v[r]
            c = np.zeros(len(names))
            c[i], c[r] = 1.0, -a
            value = float(u[i] - a * u[r])
            combos.append(
                {
                    "name": _combination(names[i], names[r], a),
                    "terms": {names[i]: 1.0, names[r]: float(-a)},
                    "log_value": value,
                    "value": float(np.exp(value)),
                    "relative_se": float(np.sqrt(max(c @ cov @ c, 0.0))),
                }
            )
        directions.append(
            {
                "standard_error": float(1.0 / np.sqrt(lam[k])) if lam[k] > 0 else float("inf"),
                "entries": entries,
                "fixed_combinations": combos,
            }
        )
    return Uncertainty(names=names, covariance=cov, standard_error=se, correlation=corr, open_directions=directions)


def _combination(i: str, r: str, a: float) -> str:
    """The name of theta_i / theta_r^a."""
    if abs(a - 1.0) < 0.05:
        return f"{i} / {r}"
    if abs(a + 1.0) < 0.05:
        return f"{i} * {r}"
    return f"{i} / {r}^{a:.3g}"


def describe(direction: dict) -> str:
    """One line for an open direction: what moves together, and what the logs fix instead."""
    parts = " + ".join(f"{v:+.2f} {n}" for n, v in direction["entries"].items())
    fixed = "; ".join(
        f"{c['name']} = {c['value']:.6g} (+- {100 * c['relative_se']:.2g} %)" for c in direction["fixed_combinations"]
    )
    return f"not identified: the logs do not fix {parts} (in log units)" + (f"; they fix {fixed}" if fixed else "")
