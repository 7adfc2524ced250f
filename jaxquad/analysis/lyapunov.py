"""Lyapunov functions of the output-feedback controller: V of (5.9) with the coefficients of B.1 and its derivative
(B.1), V of (5.27) and its derivative (B.2), a monotonicity summary of a sampled V(t), and `diagnostics`, the rollout
observer that samples them along a run from the controller's own law (jaxquad.sim.rollout).

(5.11) as printed is off by a factor k0^2 (docs/model.md section 9.1): V_sigma here is the integral that makes
grad V_sigma = sigma, and the printed form is kept as `v_sigma_printed` for comparison only.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.output_feedback import EstimatorState
from jaxquad.control.saturation import k_inf, sigma
from jaxquad.core.so3 import rotation_angle, skew

Array = jax.Array


def b1_coefficients(k_rho, k_nu, L) -> tuple[Array, Array, Array, Array]:
    """(alpha, beta, gamma, delta) of Appendix B.1:

    beta = 2 L1 / (3 L2), gamma = 2 L1^2 / (9 L2^2) + 1 / L2, delta = 1/3,
    alpha = max((k_rho L1 + k_nu L2)^2, k_rho^2) / (k_nu min(L1/3, lambda)), with lambda the smallest eigenvalue of the
    observer-error quadratic form, (2 L1 + L2 L3 - sqrt(4 L1^2 + 16 L2^2 - 4 L1 L2 L3 + L2^2 L3^2)) / (6 L2).
    """
    L1, L2, L3 = L[0], L[1], L[2]
    beta = 2.0 * L1 / (3.0 * L2)
    gamma = 2.0 * L1**2 / (9.0 * L2**2) + 1.0 / L2
    delta = jnp.asarray(1.0 / 3.0, dtype=jnp.result_type(L1))
    lam = (2.0 * L1 + L2 * L3 - jnp.sqrt(4.0 * L1**2 + 16.0 * L2**2 - 4.0 * L1 * L2 * L3 + L2**2 * L3**2)) / (6.0 * L2)
    alpha = jnp.maximum((k_rho * L1 + k_nu * L2) ** 2, k_rho**2) / (k_nu * jnp.minimum(L1 / 3.0, lam))
    return alpha, beta, gamma, delta


def v_sigma(e: Array, k0, kinf) -> Array:
    """(5.11), corrected: (1/2) int_0^{e^T e} k0 k_inf / sqrt(k_inf^2 + k0^2 x) dx
    = (k_inf/k0)(sqrt(k_inf^2 + k0^2 e^T e) - k_inf)."""
    return (kinf / k0) * (jnp.sqrt(kinf**2 + k0**2 * jnp.dot(e, e)) - kinf)


def v_sigma_printed(e: Array, k0, kinf) -> Array:
    """(5.11) as printed, k0 k_inf sqrt(k_inf^2 + k0^2 e^T e) - k0 k_inf^2: k0^2 times the integral (not a valid
    V_sigma)."""
    return k0 * kinf * jnp.sqrt(kinf**2 + k0**2 * jnp.dot(e, e)) - k0 * kinf**2


def v_5_9(gains, kinf, rho_e, nu_e, rho_e_hat, nu_e_hat, z) -> Array:
    """(5.9): V_sigma(e) + k_rho/2 |nu_e|^2 + alpha/2 |rho~ - beta nu~|^2 + alpha gamma/2 |nu~|^2
    + alpha delta/2 |z~|^2, e = k_rho rho_e_hat + k_nu nu_e_hat, rho~ = rho_e - rho_e_hat, nu~ = nu_e - nu_e_hat,
    z~ = z - rho~ (5.6)-(5.8)."""
    alpha, beta, gamma, delta = b1_coefficients(gains.k_rho, gains.k_nu, gains.L)
    rt, nt = rho_e - rho_e_hat, nu_e - nu_e_hat
    zt = z - rt
    p = rt - beta * nt
    e = gains.k_rho * rho_e_hat + gains.k_nu * nu_e_hat
    return (
        v_sigma(e, gains.k0, kinf)
        + 0.5 * gains.k_rho * jnp.dot(nu_e, nu_e)
        + 0.5 * alpha * (jnp.dot(p, p) + gamma * jnp.dot(nt, nt) + delta * jnp.dot(zt, zt))
    )


def vdot_b1(gains, kinf, rho_e, nu_e, rho_e_hat, nu_e_hat, z) -> Array:
    """(B.1): -k_nu s^T s + (k_rho L1 + k_nu L2) s^T rho~ - k_rho s^T nu~ + (k_rho L1 + k_nu L2) s^T z~
    + alpha (-L1/3 |rho~|^2 - 2 L1/(3 L2) |nu~|^2 - (4/3) nu~^T z~ - L3/3 |z~|^2), s = sigma(e).

    It equals d/dt (5.9) when nu_e' = -S(omega_r) nu_e + u (the reduced system of Sec. 5.2)."""
    alpha, _, _, _ = b1_coefficients(gains.k_rho, gains.k_nu, gains.L)
    L1, L2, L3 = gains.L[0], gains.L[1], gains.L[2]
    rt, nt = rho_e - rho_e_hat, nu_e - nu_e_hat
    zt = z - rt
    s = sigma(gains.k_rho * rho_e_hat + gains.k_nu * nu_e_hat, gains.k0, kinf)
    c = gains.k_rho * L1 + gains.k_nu * L2
    return (
        -gains.k_nu * jnp.dot(s, s)
        + c * jnp.dot(s, rt)
        - gains.k_rho * jnp.dot(s, nt)
        + c * jnp.dot(s, zt)
        + alpha
        * (
            -L1 / 3.0 * jnp.dot(rt, rt)
            - 2.0 * L1 / (3.0 * L2) * jnp.dot(nt, nt)
            - 4.0 / 3.0 * jnp.dot(nt, zt)
            - L3 / 3.0 * jnp.dot(zt, zt)
        )
    )


def v_5_27(gains, J, V, R_d, R_hat, Q, omega_e, omega_tilde) -> Array:
    """(5.27): sum k_i/2 |R_d R_hat^T v_i - v_i|^2 + 1/2 omega_e^T J omega_e + sum k_i/2 |R~ v_i - v_i|^2
    + 1/(2 c_omega) omega~^T J omega~, with R_e R~^T = R_d R_hat^T and R~ = R_hat Q^T; V holds the v_i as rows."""
    a = V @ (R_d @ R_hat.T).T - V  # rows (R_d R_hat^T v_i - v_i)^T
    b = V @ (R_hat @ Q.T).T - V
    return (
        0.5 * gains.k @ jnp.sum(a * a, axis=1)
        + 0.5 * omega_e @ (J @ omega_e)
        + 0.5 * gains.k @ jnp.sum(b * b, axis=1)
        + 0.5 / gains.c_omega * omega_tilde @ (J @ omega_tilde)
    )


def vdot_b2(gains, V, R_d, R_hat, Q, omega_e, omega_tilde) -> Array:
    """(B.2): -c_R |sum k_i S(R_hat^T v_i)(R_d^T v_i + Q^T v_i)|^2 - omega_e^T K_omega omega_e
    - omega~^T (C_omega/c_omega) omega~."""
    m = sum(gains.k[i] * skew(R_hat.T @ V[i]) @ (R_d.T @ V[i] + Q.T @ V[i]) for i in range(3))
    return (
        -gains.c_R * jnp.dot(m, m)
        - omega_e @ (gains.K_omega * omega_e)
        - omega_tilde @ (gains.C_omega / gains.c_omega * omega_tilde)
    )


def monotonicity(ts, V, rel_tol: float = 1e-7, abs_tol: float = 1e-14, floor_fraction: float = 1e-8) -> dict:
    """Is the sampled V(t) non-increasing? An increase counts if V[i+1] - V[i] > rel_tol V[i] + abs_tol.

    Reported twice: over all samples ('raw') and over those where V is above floor_fraction V(0) ('above_floor'),
    where round-off no longer dominates. Returns plain values (JSON-ready).
    """
    ts, V = np.asarray(ts, dtype=np.float64), np.asarray(V, dtype=np.float64)
    dV = np.diff(V)
    inc = dV > rel_tol * V[:-1] + abs_tol
    floor = floor_fraction * V[0]
    i_min = int(np.argmin(V))
    out: dict[str, Any] = {
        "V0": float(V[0]),
        "V_end": float(V[-1]),
        "V_min": float(V[i_min]),
        "t_V_min": float(ts[i_min]),
        "floor": float(floor),
    }
    for name, mask in (("raw", inc), ("above_floor", inc & (V[:-1] > floor))):
        idx = np.flatnonzero(mask)
        rel = np.where(mask, dV / np.maximum(np.abs(V[:-1]), 1e-300), 0.0)
        out[name] = {
            "monotone_nonincreasing": bool(idx.size == 0),
            "first_increase_t": float(ts[idx[0]]) if idx.size else None,
            "V_at_first_increase": float(V[idx[0]]) if idx.size else None,
            "n_increases": int(idx.size),
            "max_rel_increase": float(rel.max()) if idx.size else 0.0,
        }
    return out


def diagnostics(controller, params, y, c, law) -> dict[str, Array]:
    """A rollout observer (jaxquad.sim.rollout): for a controller whose estimator is the output-feedback one
    (EstimatorState, the observers (5.5) and (5.19)), (5.9), (5.27), their claimed derivatives (B.1), (B.2) and the
    estimation errors at one output sample, from the controller's own law there; nothing for any other controller.
    Uses the true nu_e (the simulator knows it; the controller never does)."""
    if controller.estimator is not EstimatorState:
        return {}
    gains, model = params.gains, params.model
    nu_e = law.ref.velocity_error(y.R, y.nu)
    kinf = k_inf(gains.kinf_factor, params.reference.f_min, model.m)
    V = controller.directions.astype(law.Q.dtype)
    trans = (gains, kinf, law.rho_e, nu_e, c.rho_e_hat, c.nu_e_hat, c.z)
    att = (law.R_d, c.R_hat, law.Q, law.omega_e, law.omega_tilde)
    return {
        "V_5_9": v_5_9(*trans),
        "B_1": vdot_b1(*trans),
        "V_5_27": v_5_27(gains, model.J, V, *att),
        "B_2": vdot_b2(gains, V, *att),
        "rho_e_tilde_norm": jnp.linalg.norm(law.rho_e - c.rho_e_hat),
        "nu_e_tilde_norm": jnp.linalg.norm(nu_e - c.nu_e_hat),
        "angle_R_tilde": rotation_angle(law.R_tilde),
        "omega_tilde_norm": jnp.linalg.norm(law.omega_tilde),
        "angle_R_hat": rotation_angle(c.R_hat),
        "omega_hat_norm": jnp.linalg.norm(c.omega_hat),
    }


def observer_for(controller):
    """The rollout observer worth running for this controller: diagnostics where its estimator is the
    output-feedback one (EstimatorState), else None."""
    return diagnostics if controller.estimator is EstimatorState else None
