"""Converged quadrature of the QGC quad integrals (NumPy, float64), an independent reference.

For a bilinear quad ``q(u, v)`` and a point ``x`` (Thiery & Boubekeur 2022; docs/formulas.md §6):

    phi_k = int b_k (N . r) / (4 pi |r|^3) du dv,    psi_k = int b_k / (4 pi |r|) du dv,

``r = q(u, v) - x``, ``N = q_u x q_v``. Gauss-Legendre on a tensor mesh graded geometrically
toward the point of the patch nearest ``x`` (an hp mesh: exponential convergence for a point at
any positive distance from the patch).
"""

from __future__ import annotations

import numpy as np


def _basis(u, v):
    return np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], -1)


def nearest_parameters(x, p):
    """``(u, v)`` in the unit square of the patch point nearest ``x`` (dense search, then
    projected Newton steps)."""
    g = np.linspace(0, 1, 65)
    u, v = (m.reshape(-1) for m in np.meshgrid(g, g, indexing="ij"))
    d = np.linalg.norm(_basis(u, v) @ p - x, axis=1)
    i = int(np.argmin(d))
    u, v = u[i], v[i]
    for _ in range(30):
        r = _basis(u, v) @ p - x
        du = (1 - v) * (p[1] - p[0]) + v * (p[2] - p[3])
        dv = (1 - u) * (p[3] - p[0]) + u * (p[2] - p[1])
        duv = p[0] - p[1] + p[2] - p[3]
        hess = np.array([[du @ du, du @ dv + r @ duv], [du @ dv + r @ duv, dv @ dv]])
        step = np.linalg.solve(hess, -np.array([du @ r, dv @ r]))
        u, v = np.clip(u + step[0], 0, 1), np.clip(v + step[1], 0, 1)
    return u, v


def _breaks(c, sigma, depth):
    """``0, 1`` and ``c +- sigma^j``: a 1D mesh graded toward ``c``."""
    steps = sigma ** np.arange(depth + 1)
    b = np.concatenate([[0.0, 1.0, c], c - steps, c + steps])
    return np.unique(np.clip(b, 0.0, 1.0))


def _rule(breaks, n):
    g, w = np.polynomial.legendre.leggauss(n)
    a, b = breaks[:-1, None], breaks[1:, None]
    return (a + 0.5 * (g + 1) * (b - a)).reshape(-1), (0.5 * w * (b - a)).reshape(-1)


def quad_integrals(x, p, n=10, sigma=0.25):
    """``(phi_k, psi_k)`` (4,), (4,) of quad corners ``p`` (4, 3) at ``x``."""
    size = max(np.linalg.norm(p[2] - p[0]), np.linalg.norm(p[3] - p[1]))
    uc, vc = nearest_parameters(x, p)
    h = np.linalg.norm(_basis(uc, vc) @ p - x)
    depth = int(np.ceil(np.log(max(h / size, 1e-12) / 20) / np.log(sigma))) if h < size else 0
    depth = max(depth, 0)
    ug, uw = _rule(_breaks(uc, sigma, depth), n)
    vg, vw = _rule(_breaks(vc, sigma, depth), n)
    u, v = (m.reshape(-1) for m in np.meshgrid(ug, vg, indexing="ij"))
    w = np.outer(uw, vw).reshape(-1)
    b = _basis(u, v)
    du = (1 - v)[:, None] * (p[1] - p[0]) + v[:, None] * (p[2] - p[3])
    dv = (1 - u)[:, None] * (p[3] - p[0]) + u[:, None] * (p[2] - p[1])
    r = b @ p - x
    rn = np.linalg.norm(r, axis=1)
    double = w * np.sum(np.cross(du, dv) * r, 1) / (4 * np.pi * rn**3)
    single = w / (4 * np.pi * rn)
    return double @ b, single @ b


def qgc_quad_terms(points, vertices, quads, **rule):
    """Quad parts of the QGC coordinates: ``phi`` (n, c) summed over the quads' corners and
    ``psi_quad`` (n, q, 4)."""
    points, vertices, quads = (np.asarray(a, np.float64) for a in (points, vertices, quads))
    quads = quads.astype(np.int64)
    phi = np.zeros((len(points), len(vertices)))
    psi_q = np.zeros((len(points), len(quads), 4))
    for i, x in enumerate(points):
        for j, q in enumerate(quads):
            f, s = quad_integrals(x, vertices[q], **rule)
            np.add.at(phi[i], q, f)
            psi_q[i, j] = s
    return phi, psi_q
