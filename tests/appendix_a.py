"""The thesis' hand-derived chains, Appendix A (with the hats and dots its PDF
text loses restored, as in docs/model.md), in plain NumPy.

This is the independent side of tests/test_appendix_a.py: no JAX, no autodiff, one formula per equation.
"""

from __future__ import annotations

import numpy as np

E3 = np.array([0.0, 0.0, 1.0])


def S(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def circle_jet(t, cx, cy, a, w, h, b, zs):
    """p0..p4 of rho_r = [cx + a cos wt, cy + a sin wt, zs (h + b sin wt)], differentiated by hand."""
    c, s = np.cos(w * t), np.sin(w * t)
    p = [np.array([cx + a * c, cy + a * s, zs * (h + b * s)])]
    for k in range(1, 5):
        # d^k/dt^k cos(wt) = w^k cos(wt + k pi/2), likewise sin.
        ck, sk = w**k * np.cos(w * t + k * np.pi / 2), w**k * np.sin(w * t + k * np.pi / 2)
        p.append(np.array([a * ck, a * sk, zs * b * sk]))
    return p


def unit_vector_derivatives(B, C, E):
    """(A.1)/(A.2), (A.18)/(A.19): b = B/||B|| and b', b'' from B' = C and B'' = E."""
    A = np.sqrt(B @ B)
    D = 0.5 * (B @ B) ** -0.5 * (C @ B + B @ C)
    F = 0.5 * (B @ B) ** -0.5
    G = F * (E @ B + B @ E)
    H = -0.25 * (B @ B) ** -1.5 * (C @ B + B @ C) ** 2 + 2 * F * (C @ C)
    d1 = (C * A - B * D) / A**2
    d2 = (E * A - B * G) / A**2 + ((-B * H) * A**2 - (C * A - B * D) * (C @ B + B @ C)) / A**4
    return B / A, d1, d2


def minimal_rotation_rate(b, b1, b2):
    """(3.14)/(4.22) and (3.15)/(4.30): omega and omega' of R(b) with R e3 = b."""
    q = 1.0 + b[2]
    w = np.array([-b1[1] + b[1] * b1[2] / q, b1[0] - b[0] * b1[2] / q, (b[1] * b1[0] - b[0] * b1[1]) / q])
    wd = np.array(
        [
            -b2[1] + (b1[1] * b1[2] + b[1] * b2[2]) / q - b[1] * b1[2] ** 2 / q**2,
            b2[0] - (b1[0] * b1[2] + b[0] * b2[2]) / q + b[0] * b1[2] ** 2 / q**2,
            (b[1] * b2[0] - b[0] * b2[1]) / q - (b[1] * b1[0] - b[0] * b1[1]) * b1[2] / q**2,
        ]
    )
    return w, wd


def minimal_rotation(b):
    """(3.11)."""
    q = 1.0 + b[2]
    return np.array(
        [[1 - b[0] ** 2 / q, -b[0] * b[1] / q, b[0]], [-b[0] * b[1] / q, 1 - b[1] ** 2 / q, b[1]], [-b[0], -b[1], b[2]]]
    )


def sigma_derivatives(Au, Du, Fu, k0, kinf):
    """(A.13)/(A.14) for -sigma(Au): (u, u', u'') given Au' = Du and Au'' = Fu."""
    Eu = kinf**2 + k0**2 * (Au @ Au)
    Bu = np.sqrt(Eu)
    Cu = 0.5 * Eu**-0.5 * k0**2 * (Du @ Au + Au @ Du)
    Gu = 0.5 * Eu**-0.5 * k0**2 * (Fu @ Au + Au @ Fu)
    Hu = -0.25 * Eu**-1.5 * (k0**2 * (Du @ Au + Au @ Du)) ** 2 + 0.5 * Eu**-0.5 * k0**2 * (Du @ Du + Du @ Du)
    k = kinf * k0
    u = -k * Au / Bu
    u1 = (-k * Du * Bu + k * Au * Cu) / Bu**2
    u2 = (-k * Fu * Bu + k * Au * Gu) / Bu**2 + (
        k * Au * Hu * Bu**2 + k0**2 * (k * Du * Bu - k * Au * Cu) * (Du @ Au + Au @ Du)
    ) / Bu**4
    return u, u1, u2


def chain(p, m, g, rho, nu, R, omega, k_rho, k_nu, k0, kinf, saturation):
    """Every derivative of Appendix A at one state, from the path's jet p = (p0..p4); returns a dict."""
    p0, p1, p2, p3, p4 = p
    # (A.1)/(A.2): r = R_r e3 and (A.15)/(A.16): f_r.
    r, r1, r2 = unit_vector_derivatives(g * E3 - p2, -p3, -p4)
    A = g * E3 - p2
    Bf = 0.5 * m * (A @ A) ** -0.5
    C = (-p3) @ A + A @ (-p3)
    f_r = m * np.sqrt(A @ A)
    f_r1 = Bf * C
    f_r2 = -0.25 * m * (A @ A) ** -1.5 * C**2 + 2 * Bf * (p3 @ p3) + Bf * ((-p4) @ A + A @ (-p4))
    R_r = minimal_rotation(r)
    w_r, w_r1 = minimal_rotation_rate(r, r1, r2)
    # (4.4), then (A.3)/(A.4).
    Q = R_r.T @ R
    rho_e = R_r.T @ (p0 - rho)
    nu_e = R_r.T @ p1 - Q @ nu
    if saturation == "joint":
        u0 = sigma_derivatives(k_rho * rho_e + k_nu * nu_e, 0 * rho_e, 0 * rho_e, k0, kinf)[0]
    else:
        u0 = (
            sigma_derivatives(k_rho * rho_e, 0 * rho_e, 0 * rho_e, k0, kinf)[0]
            + sigma_derivatives(k_nu * nu_e, 0 * rho_e, 0 * rho_e, k0, kinf)[0]
        )
    Fvec = f_r * E3 + m * u0
    f = np.sqrt(Fvec @ Fvec)
    rho_e1 = -S(w_r) @ rho_e + nu_e
    nu_e1 = -S(w_r) @ nu_e + (f / m) * Q @ E3 - (f_r / m) * E3

    def u_derivatives(d_rho, dd_rho, d_nu, dd_nu):
        if saturation == "joint":
            return sigma_derivatives(
                k_rho * rho_e + k_nu * nu_e, k_rho * d_rho + k_nu * d_nu, k_rho * dd_rho + k_nu * dd_nu, k0, kinf
            )
        a = sigma_derivatives(k_rho * rho_e, k_rho * d_rho, k_rho * dd_rho, k0, kinf)
        b = sigma_derivatives(k_nu * nu_e, k_nu * d_nu, k_nu * dd_nu, k0, kinf)
        return tuple(x + y for x, y in zip(a, b, strict=True))

    u, u1, _ = u_derivatives(rho_e1, 0 * rho_e, nu_e1, 0 * nu_e)
    # (A.17)
    Bf_ = f_r * E3 + m * u
    Cf_ = f_r1 * E3 + m * u1
    f1 = 0.5 * (Bf_ @ Bf_) ** -0.5 * (Cf_ @ Bf_ + Bf_ @ Cf_)
    # (A.5)/(A.6)
    rho_e2 = -S(w_r1) @ rho_e - S(w_r) @ rho_e1 + nu_e1
    nu_e2 = (
        -S(w_r1) @ nu_e
        - S(w_r) @ nu_e1
        + (f1 / m) * Q @ E3
        - (f / m) * S(w_r) @ Q @ E3
        + (f / m) * Q @ S(omega) @ E3
        - (f_r1 / m) * E3
    )
    u, u1, u2 = u_derivatives(rho_e1, rho_e2, nu_e1, nu_e2)
    # (A.18)/(A.19), then (4.22)/(4.30).
    f_d, f_d1, f_d2 = unit_vector_derivatives(f_r * E3 + m * u, f_r1 * E3 + m * u1, f_r2 * E3 + m * u2)
    w_d, w_d1 = minimal_rotation_rate(f_d, f_d1, f_d2)
    return dict(
        r=r,
        r1=r1,
        r2=r2,
        f_r=f_r,
        f_r1=f_r1,
        f_r2=f_r2,
        R_r=R_r,
        omega_r=w_r,
        omega_r1=w_r1,
        rho_e=rho_e,
        nu_e=nu_e,
        rho_e1=rho_e1,
        nu_e1=nu_e1,
        rho_e2=rho_e2,
        nu_e2=nu_e2,
        u=u,
        u1=u1,
        u2=u2,
        f=f,
        f1=f1,
        f_d=f_d,
        f_d1=f_d1,
        f_d2=f_d2,
        R_d=minimal_rotation(f_d),
        omega_d=w_d,
        omega_d1=w_d1,
    )
