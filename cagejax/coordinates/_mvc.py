"""3D mean value coordinates (Floater, Kós, Reimers 2005; Ju, Schaefer, Warren 2005).

Evaluated in the mean-vector form (Ju et al. 2005, Sec. 3; Thiery et al. 2018): per triangle
``t`` with ``e_k = p_k - x`` and ``N_k = e_{k+1} x e_{k+2}``, the mean vector of the spherical
triangle is ``m = sum_k theta_k N_k / (2 |N_k|)`` and its vertex weights are
``w_k = (m . N_k) / det`` with ``det = e_0 . N_0``, so that ``m = sum_k w_k e_k``.

Triangles that subtend small angles at the point (far from it relative to their size) are
evaluated in an equivalent cancellation-free form (`small_angle_weights`), so that far
points keep full relative accuracy.
"""

from __future__ import annotations

import math
from fractions import Fraction

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._numerics import safe_div, safe_sqrt, vcross, vdot, vsub
from .._registry import Method, MethodProperties, pointwise_options, register
from ._kernels import (
    TriangleSet,
    face_snapping,
    normalized,
    pointwise,
    snap_to_cage,
    spherical_mean_vector,
    triangle_set,
)


# theta / sin(theta) - 1 = sum_j a_j theta^(2j), a_j = (-1)^(j+1) (2^(2j) - 2) B_(2j) / (2j)!
_BERNOULLI = [Fraction(1, 6), Fraction(-1, 30), Fraction(1, 42), Fraction(-1, 30), Fraction(5, 66),
              Fraction(-691, 2730), Fraction(7, 6)]  # fmt: skip
_THETA_OVER_SIN = [
    float((-1) ** (j + 1) * (2 ** (2 * j) - 2) * b / Fraction(math.factorial(2 * j)))
    for j, b in enumerate(_BERNOULLI, start=1)
]
SMALL_ANGLE = 0.1  # below this (radians) for all three edges: `small_angle_weights`


def _theta_over_sin_minus_one(theta):
    """``theta / sin(theta) - 1`` for ``|theta| <= SMALL_ANGLE`` (series, error < 1e-19 relative)."""
    z = theta * theta
    poly = jnp.zeros_like(theta)
    for a in reversed(_THETA_OVER_SIN):
        poly = (poly + a) * z
    return poly


def small_angle_weights(d, sin, cos, theta, det):
    """Per-corner MVC weights ``(m . N_k) / det`` of a triangle whose edges subtend small
    angles ``theta_k`` at the point, without the cancellations of the mean-vector form.

    With ``u_k = e_k / d_k``, ``m . N_k = d_{k+1} d_{k+2} / 2 sum_j (theta_j / sin theta_j) Q_jk``,
    ``Q_jk = (u_{j+1} x u_{j+2}) . (u_{k+1} x u_{k+2})``. Splitting ``theta / sin theta = 1 + g``,
    ``sum_j Q_jk = C_k (C_{k+1} + C_{k+2} - C_k) / 4`` exactly, with the squared chords
    ``C_k = |u_{k+1} - u_{k+2}|^2 = 2 sin^2 theta_k / (1 + cos theta_k)``, and
    ``Q_jk = (C_l - C_j - C_k) / 2 + C_j C_k / 4`` (``j != k``, ``l`` the third index),
    ``Q_kk = sin^2 theta_k``: every term is of the size of the result (Ju et al. 2005 recast).
    """
    chord = [2.0 * safe_div(s * s, 1.0 + c) for s, c in zip(sin, cos, strict=True)]
    g = [_theta_over_sin_minus_one(t) for t in theta]
    out = []
    for k in range(3):
        k1, k2 = (k + 1) % 3, (k + 2) % 3
        total = 0.25 * chord[k] * (chord[k1] + chord[k2] - chord[k])
        q_k1 = 0.5 * (chord[k2] - chord[k1] - chord[k]) + 0.25 * chord[k1] * chord[k]
        q_k2 = 0.5 * (chord[k1] - chord[k2] - chord[k]) + 0.25 * chord[k2] * chord[k]
        m_k = total + g[k] * sin[k] * sin[k] + g[k1] * q_k1 + g[k2] * q_k2
        out.append(safe_div(0.5 * d[k1] * d[k2] * m_k, det))
    return out


def triangle_weights(x, tris: TriangleSet, tol):
    """Unnormalized per-corner MVC weights of every triangle (3 arrays ``(t,)``, corner-major)
    and the on-face classification ``(on_face, bary)`` of `face_snapping`.

    Offsets are taken relative to ``x``; ``N_k = e_{k+1} x (p_{k+2} - p_{k+1})`` and
    ``det = e_0 . ((p_1 - p_0) x (p_2 - p_0))`` use the exact cage edges, and triangles seen
    under small angles use `small_angle_weights`.
    """
    e = tuple(vsub(p, x) for p in tris.corners)
    normals = tuple(vcross(tris.edge[k], e[(k + 1) % 3]) for k in range(3))
    det = vdot(e[0], tris.normal2)
    dots = [vdot(e[(k + 1) % 3], e[(k + 2) % 3]) for k in range(3)]
    # theta_k: angle subtended at x by the edge opposite corner k
    mean_vec, norm_n, theta = spherical_mean_vector(normals, dots)

    on_face, skip, bary = face_snapping(normals, det, tris, tol)
    special = on_face | skip
    det_safe = jnp.where(special, 1.0, det)
    weights = [vdot(n, mean_vec) / det_safe for n in normals]

    d = [safe_sqrt(vdot(ek, ek)) for ek in e]
    dd = [d[(k + 1) % 3] * d[(k + 2) % 3] for k in range(3)]
    small = (theta[0] < SMALL_ANGLE) & (theta[1] < SMALL_ANGLE) & (theta[2] < SMALL_ANGLE)
    sin = [safe_div(norm_n[k], dd[k]) for k in range(3)]
    cos = [safe_div(dots[k], dd[k]) for k in range(3)]
    theta_small = [jnp.where(small, t, 0.0) for t in theta]
    far = small_angle_weights(d, sin, cos, theta_small, det_safe)
    weights = [jnp.where(special, 0.0, jnp.where(small, f, w)) for f, w in zip(far, weights, strict=True)]
    return weights, on_face, bary


def _mvc_point(x, tris: TriangleSet, tol):
    contrib, on_face, bary = triangle_weights(x, tris, tol)
    weights = normalized(jnp.concatenate(contrib) @ tris.incidence)
    return snap_to_cage(x, weights, on_face, bary, tris, tol.rel)


def _prepare(vertices, triangles, tol):
    tris = triangle_set(vertices, triangles)
    return tris, tris.triangles.shape[0]


def mvc(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    *,
    eps: float | None = None,
    batch_size: int | None = None,
) -> Float[Array, "n c"]:
    """Mean value coordinates of ``points`` with respect to a closed triangle cage.

    Floater, Kós, Reimers 2005; Ju, Schaefer, Warren 2005 (mean-vector form), with the on-face
    branch given by the barycentric coordinates of the face (the point-to-vertex-distance form
    of Ju et al., Fig. 4, not the chord-length misprint).

    **Arguments:**

    - `points`: `(n, 3)` query points, inside or outside the cage, near or far.
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `triangles`: `(t, 3)` outward-oriented triangles (indices into `cage_vertices`).
    - `eps`: snapping tolerance relative to the cage's bounding-box diagonal; points this close
      to a vertex get its Kronecker delta, points this close to a face get the face's
      barycentric coordinates. Default `1e3 * machine epsilon` of the dtype.
    - `batch_size`: evaluate this many points at a time (`jax.lax.map`), so memory is
      `O(batch_size * t)` however many points there are. Default: about 65k point-triangle
      pairs per batch.

    **Returns:** `(n, c)` weights. Rows sum to 1 and reproduce the points
    (`weights @ cage_vertices == points`), inside and outside the cage; far points keep full
    relative accuracy (small-angle form, see the module docstring).

    Compiled on first call (jitted, options static), vmap-able, and differentiable in `points`
    and `cage_vertices`, with finite gradients on faces, edges and vertices.
    """
    return pointwise(_mvc_point, _prepare, points, cage_vertices, triangles, eps=eps, batch_size=batch_size)


register(Method.of(
    mvc, "mvc", "Mean value coordinates: closed form, smooth inside, defined everywhere",
    "Floater, Kós, Reimers 2005; Ju, Schaefer, Warren 2005",
    MethodProperties.of("lagrange linear_precision pointwise closed_form exterior", "triangles", "C-inf"),
    options=pointwise_options(),
))  # fmt: skip
