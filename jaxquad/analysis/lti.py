"""Linear time-invariant models in state space, in NumPy: poles with their damping and natural frequency (a
continuous pole s, or a discrete pole z through its equivalent s = log(z) / Ts), frequency responses c (pI - A)^-1 b,
and the margins of a single loop L and the -3 dB bandwidth of a transfer T, both found on a logarithmic frequency
grid and refined by bisection."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

PER_DECADE = 200
"""Grid points per decade of frequency at which crossings are bracketed (then refined to rounding)."""
SPAN = 1e3
"""The grid reaches SPAN times below the slowest and above the fastest pole of the models it is for."""
ZERO_POLE = 1e-6
"""Poles below this fraction of the fastest one's |s| are taken for zeros (a double integrator's pair is computed
about sqrt(eps) away from 0) and do not set the grid's lower end."""
BISECTIONS = 64
"""Geometric bisections of each bracket: far more than a bracket of 1/PER_DECADE decade needs to reach rounding."""
PARTICIPATION_SHARE = 0.2
"""A mode is said to live in the state groups that take at least this share of its participation."""
CONDITION_LIMIT = 1e10
"""Above this condition number of the eigenvector matrix (a defective or nearly defective A) no participation is
reported."""


def modes(eigs: np.ndarray, Ts: float | None = None, states: list | None = None) -> list[dict]:
    """Each pole as a dict, slowest first: its s (re, im) [1/s], natural frequency |s| [rad/s] and damping ratio
    -Re s / |s| (NaN, written null, at s = 0). A discrete pole z (Ts given) adds z (re, im) and |z|, and its s is
    log(z) / Ts (principal branch; z = 0, a pure delay, has s = -inf and damping 1). `states`, if given, is each
    pole's entry of `participation`, kept as its `states`."""
    eigs = np.asarray(eigs, dtype=complex)
    if Ts is None:
        s = eigs
    else:
        with np.errstate(divide="ignore"):
            s = np.where(eigs == 0, -np.inf + 0j, np.log(np.where(eigs == 0, 1.0, eigs)) / Ts)
    wn = np.abs(s)
    with np.errstate(invalid="ignore", divide="ignore"):
        zeta = np.where(wn > 0, -s.real / np.where(wn > 0, wn, 1.0), np.nan)
    zeta = np.where(np.isinf(s.real), 1.0, zeta)
    out = []
    for k in np.lexsort((-s.imag, wn)):
        row: dict = {"re": float(s[k].real), "im": float(s[k].imag), "natural_frequency": float(wn[k])}
        row["damping"] = float(zeta[k])
        if Ts is not None:
            row |= {"z": [float(eigs[k].real), float(eigs[k].imag)], "modulus": float(abs(eigs[k]))}
        if states is not None:
            row["states"] = states[k]
        out.append(row)
    return out


def participation(A: np.ndarray, groups: list[tuple[str, int]]) -> tuple[np.ndarray, list[list[str] | None]]:
    """(A's eigenvalues, for each the groups of states (name, size, in state order) whose participation factors
    |v_ik w_ki| (right and left eigenvectors: invariant to the states' units) sum to at least PARTICIPATION_SHARE of
    the mode's, largest first); None for every mode where the eigenvectors are too ill-conditioned to tell."""
    eigs, V = np.linalg.eig(A)
    if np.linalg.cond(V) > CONDITION_LIMIT:
        return eigs, [None] * A.shape[0]
    P = np.abs(V * np.linalg.inv(V).T)  # P[i, k] = |v_ik w_ki|
    P = P / P.sum(axis=0, keepdims=True)
    edges = np.cumsum([0] + [n for _, n in groups])
    shares = np.stack([P[a:b].sum(axis=0) for a, b in zip(edges[:-1], edges[1:], strict=True)])
    out: list[list[str] | None] = []
    for k in range(A.shape[0]):
        order = np.argsort(-shares[:, k])
        out.append([groups[g][0] for g in order if shares[g, k] >= PARTICIPATION_SHARE])
    return eigs, out


def transfer(A: np.ndarray, b: np.ndarray, c: np.ndarray, points: np.ndarray) -> np.ndarray:
    """c (pI - A)^-1 b at each complex point p (s = jw for a continuous model, z = e^(jw Ts) for a discrete one)."""
    points = np.atleast_1d(np.asarray(points, dtype=complex))
    n = A.shape[0]
    M = points[:, None, None] * np.eye(n) - A[None]
    x = np.linalg.solve(M, np.broadcast_to(b.astype(complex)[:, None], (points.size, n, 1)))
    return (x[..., 0] @ c.astype(complex)).reshape(points.shape)


def frequency_grid(eigs: np.ndarray, Ts: float | None = None, per_decade: int = PER_DECADE) -> np.ndarray:
    """Frequencies [rad/s] from SPAN below the slowest nonzero (ZERO_POLE) |s| of the poles eigs to SPAN above the
    fastest: for discrete poles (Ts given) their equivalent s, the grid then ending below the Nyquist frequency
    pi / Ts."""
    eigs = np.asarray(eigs, dtype=complex)
    if Ts is not None:
        eigs = np.log(eigs[eigs != 0]) / Ts
    w = np.abs(eigs)
    w = w[np.isfinite(w) & (w > ZERO_POLE * float(np.max(w, where=np.isfinite(w), initial=0.0)))]
    lo, hi = (float(np.min(w)), float(np.max(w))) if w.size else (1.0, 1.0)
    lo, hi = lo / SPAN, hi * SPAN
    if Ts is not None:
        hi = min(hi, np.pi / Ts * (1.0 - 1e-9))
    return np.logspace(np.log10(lo), np.log10(hi), max(2, int(np.ceil(per_decade * np.log10(hi / lo))) + 1))


def _refine(f: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The roots of the real function f in the brackets [lo, hi] (f changes sign in each), by geometric bisection."""
    f_lo = f(lo)
    for _ in range(BISECTIONS):
        mid = np.sqrt(lo * hi)
        f_mid = f(mid)
        left = np.sign(f_mid) == np.sign(f_lo)
        lo, f_lo, hi = np.where(left, mid, lo), np.where(left, f_mid, f_lo), np.where(left, hi, mid)
    return np.sqrt(lo * hi)


def _sign_changes(values: np.ndarray) -> np.ndarray:
    """Indices k with values[k], values[k + 1] finite and of opposite signs (a zero counts as the sign after it)."""
    ok = np.isfinite(values[:-1]) & np.isfinite(values[1:])
    return np.flatnonzero(ok & ((values[:-1] < 0) != (values[1:] < 0)))


def margins(L: Callable[[np.ndarray], np.ndarray], w: np.ndarray) -> dict:
    """The margins of the loop L (frequency [rad/s] -> complex L(jw), the loop closed by 1 + L = 0), from its
    crossings inside the grid w:

    * gain crossovers, |L| = 1: each with its phase margin 180 deg + arg L wrapped into [-180, 180); the smallest
      is phase_margin_deg at gain_crossover; delay_margin_s is the least (margin mod 360 deg, in rad) / w over them,
      the delay that first brings a crossover onto -1 (null where |L| never reaches 1: no delay destabilises it);
    * phase crossovers, L real and negative: each with its gain margin -20 log10 |L| dB; gain_margin_db is the
      least positive one (the factor by which the gain may grow, at phase_crossover), gain_reduction_margin_db the
      negative one nearest 0 (by which it may shrink, at reduction_crossover); null where there is none.
    """
    H = L(w)
    log_mag = np.log(np.abs(H))
    k = _sign_changes(log_mag)
    wc = _refine(lambda v: np.log(np.abs(L(v))), w[k], w[k + 1]) if k.size else np.zeros(0)
    pm = (np.degrees(np.angle(L(wc))) + 360.0) % 360.0 - 180.0 if wc.size else np.zeros(0)
    k = _sign_changes(H.imag)
    wp = _refine(lambda v: L(v).imag, w[k], w[k + 1]) if k.size else np.zeros(0)
    Hp = L(wp) if wp.size else np.zeros(0, complex)
    wp, gm = wp[Hp.real < 0], -20.0 * np.log10(np.abs(Hp[Hp.real < 0]))
    out: dict = {
        "gain_crossovers": [{"frequency": float(a), "phase_margin_deg": float(b)} for a, b in zip(wc, pm, strict=True)],
        "phase_crossovers": [{"frequency": float(a), "gain_margin_db": float(b)} for a, b in zip(wp, gm, strict=True)],
        "phase_margin_deg": None,
        "gain_crossover": None,
        "delay_margin_s": None,
        "gain_margin_db": None,
        "phase_crossover": None,
        "gain_reduction_margin_db": None,
        "reduction_crossover": None,
    }
    if wc.size:
        j = int(np.argmin(pm))
        out |= {"phase_margin_deg": float(pm[j]), "gain_crossover": float(wc[j])}
        out["delay_margin_s"] = float(np.min(np.radians(pm % 360.0) / wc))
    up, down = np.flatnonzero(gm > 0), np.flatnonzero(gm <= 0)
    if up.size:
        j = up[np.argmin(gm[up])]
        out |= {"gain_margin_db": float(gm[j]), "phase_crossover": float(wp[j])}
    if down.size:
        j = down[np.argmax(gm[down])]
        out |= {"gain_reduction_margin_db": float(gm[j]), "reduction_crossover": float(wp[j])}
    return out


def bandwidth(T: Callable[[np.ndarray], np.ndarray], w: np.ndarray) -> float | None:
    """The lowest frequency [rad/s] of the grid w's span at which |T| falls to 1/sqrt(2) of |T| at w[0] (its dc gain,
    -3 dB); None where it never does, or where T is 0 at w[0]."""
    mag = np.abs(T(w))
    level = mag[0] / np.sqrt(2.0)
    if not level > 0:
        return None
    below = np.flatnonzero(mag < level)
    if not below.size:
        return None
    k = below[0]
    return float(_refine(lambda v: np.abs(T(v)) - level, w[k - 1 : k], w[k : k + 1])[0])
