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

import functools
import math
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._chunk import map_points
from .._numerics import (
    angle_from_sin_cos,
    bbox_diagonal,
    default_rel_eps,
    floating_dtype,
    plane_rel_eps,
    safe_div,
    safe_sqrt,
    soa,
    static_float,
    static_int,
    vcross,
    vdot,
    vsub,
)
from .._registry import BATCH_SIZE, EPS, Method, MethodProperties, register


class TriangleSet:
    """Point-independent data of a triangle cage in structure-of-arrays layout.

    Built once per call (under jit it is traced once); each field is a tuple of ``(t,)``
    arrays so that per-point kernels vectorize over the triangles.
    """

    def __init__(self, vertices: Float[Array, "c 3"], triangles: Int[Array, "t 3"]):
        self.vertices = vertices
        self.triangles = triangles
        corners = vertices[triangles]  # (t, 3, 3)
        self.corners = tuple(soa(corners[:, k]) for k in range(3))
        p0, p1, p2 = self.corners
        self.face_normal = vcross(vsub(p1, p0), vsub(p2, p0))  # length = twice the area
        area2 = safe_sqrt(vdot(self.face_normal, self.face_normal))
        self.area2 = jnp.where(area2 > 0, area2, 1.0)  # degenerate faces are rejected upstream
        edge_len = [safe_sqrt(vdot(d, d)) for d in (vsub(p2, p1), vsub(p0, p2), vsub(p1, p0))]
        self.edge_len = tuple(jnp.where(length > 0, length, 1.0) for length in edge_len)
        # corner-major incidence: row k*t + f maps corner k of triangle f to its vertex; a
        # dense matmul with it is much faster than a batched scatter-add
        self.incidence = jax.nn.one_hot(triangles.T.reshape(-1), vertices.shape[0], dtype=vertices.dtype)
        self.diag = bbox_diagonal(vertices)
        # edge opposite corner k, p_{k+2} - p_{k+1}: exact, not a difference of offsets
        self.edges = (vsub(p2, p1), vsub(p0, p2), vsub(p1, p0))


def triangle_frame(x: Float[Array, " 3"], tris: TriangleSet):
    """Offsets ``e_k = p_k - x``, ``N_k = e_{k+1} x e_{k+2}`` and ``det = e_0 . N_0``.

    ``det`` is six times the signed volume of the tetrahedron ``(x, p0, p1, p2)``: positive when
    ``x`` is on the inner side of an outward triangle.
    """
    e = tuple(vsub(p, x) for p in tris.corners)
    normals = (vcross(e[1], e[2]), vcross(e[2], e[0]), vcross(e[0], e[1]))
    return e, normals, vdot(e[0], normals[0])


def face_snapping(normals, det, tris: TriangleSet, rel_eps: float, plane_eps: float):
    """Classify a point against each triangle's plane.

    Returns ``(on_face, in_plane_outside, bary)``: ``on_face`` (t,) marks triangles containing
    the point up to ``rel_eps`` times the cage diagonal; ``in_plane_outside`` marks triangles
    whose plane passes within ``plane_eps`` times the point's distance beyond the triangle's
    edges (their contribution is O(that ratio) and the closed form evaluates it as 0/0);
    ``bary`` are the barycentric coordinates of the point's projection on each plane.
    """
    height = det / tris.area2  # signed distance to the plane
    area_sq = tris.area2 * tris.area2
    bary = tuple(vdot(n, tris.face_normal) / area_sq for n in normals)
    inside = (bary[0] >= -rel_eps) & (bary[1] >= -rel_eps) & (bary[2] >= -rel_eps)
    beyond = jnp.maximum(
        jnp.maximum(-bary[0] / tris.edge_len[0], -bary[1] / tris.edge_len[1]),
        -bary[2] / tris.edge_len[2],
    ) * tris.area2
    on_face = inside & (jnp.abs(height) <= rel_eps * tris.diag)
    in_plane_outside = (~inside) & (jnp.abs(height) <= plane_eps * beyond)
    return on_face, in_plane_outside, bary


def snap_to_cage(x, weights, on_face, bary, tris: TriangleSet, rel_eps: float):
    """Replace ``weights`` by the Kronecker delta at a vertex, or the barycentric coordinates of
    the first triangle containing ``x``, when ``x`` lies on the cage (within ``rel_eps``)."""
    c = tris.vertices.shape[0]
    dist_sq = jnp.sum((tris.vertices - x[None, :]) ** 2, axis=1)
    nearest = jnp.argmin(dist_sq)
    at_vertex = dist_sq[nearest] <= (rel_eps * tris.diag) ** 2
    face = jnp.argmax(on_face)
    face_bary = jnp.stack([jnp.maximum(b[face], 0.0) for b in bary])
    face_bary = face_bary / jnp.sum(face_bary)
    on_face_weights = face_bary @ jax.nn.one_hot(tris.triangles[face], c, dtype=weights.dtype)
    vertex_weights = jax.nn.one_hot(nearest, c, dtype=weights.dtype)
    weights = jnp.where(jnp.any(on_face), on_face_weights, weights)
    return jnp.where(at_vertex, vertex_weights, weights)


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


def triangle_weights(x, tris: TriangleSet, rel_eps: float, plane_eps: float):
    """Unnormalized per-corner MVC weights of every triangle (3 arrays ``(t,)``, corner-major)
    and the on-face classification ``(on_face, bary)`` of `face_snapping`.

    Offsets are taken relative to ``x``; ``N_k = e_{k+1} x (p_{k+2} - p_{k+1})`` and
    ``det = e_0 . ((p_1 - p_0) x (p_2 - p_0))`` use the exact cage edges, and triangles seen
    under small angles use `small_angle_weights`.
    """
    e = tuple(vsub(p, x) for p in tris.corners)
    normals = tuple(vcross(e[(k + 1) % 3], tris.edges[k]) for k in range(3))
    det = vdot(e[0], tris.face_normal)
    norm_n = [safe_sqrt(vdot(n, n)) for n in normals]
    dots = [vdot(e[(k + 1) % 3], e[(k + 2) % 3]) for k in range(3)]
    # theta_k: angle subtended at x by the edge opposite corner k
    theta = [angle_from_sin_cos(norm_n[k], dots[k]) for k in range(3)]
    scale = [safe_div(0.5 * theta[k], norm_n[k]) for k in range(3)]
    mean_vec = tuple(sum(scale[k] * normals[k][j] for k in range(3)) for j in range(3))

    on_face, skip, bary = face_snapping(normals, det, tris, rel_eps, plane_eps)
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


def _mvc_point(x, tris: TriangleSet, rel_eps: float, plane_eps: float):
    contrib, on_face, bary = triangle_weights(x, tris, rel_eps, plane_eps)
    w = jnp.concatenate(contrib) @ tris.incidence
    total = jnp.sum(w)
    weights = w / jnp.where(total == 0, 1.0, total)
    return snap_to_cage(x, weights, on_face, bary, tris, rel_eps)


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
    return _mvc(points, cage_vertices, triangles, eps=static_float(eps), batch_size=static_int(batch_size))


@functools.partial(jax.jit, static_argnames=("eps", "batch_size"))
def _mvc(points, cage_vertices, triangles, *, eps: float | None, batch_size: int | None):
    points = jnp.asarray(points)
    cage_vertices = jnp.asarray(cage_vertices)
    dtype = floating_dtype(points, cage_vertices)
    points = points.astype(dtype)
    tris = TriangleSet(cage_vertices.astype(dtype), jnp.asarray(triangles, dtype=jnp.int32))
    rel_eps = default_rel_eps(dtype) if eps is None else float(eps)
    plane_eps = plane_rel_eps(dtype)

    def kernel(x):
        return _mvc_point(x, tris, rel_eps, plane_eps)

    return map_points(kernel, points, batch_size=batch_size, work_per_point=tris.triangles.shape[0])


def _compute(points, cage, *, eps=None, batch_size=None):
    return {"weights": mvc(points, cage.vertices, cage.all_triangles, eps=eps, batch_size=batch_size)}


register(
    Method(
        name="mvc",
        summary="Mean value coordinates: closed form, smooth inside, defined everywhere",
        reference="Floater, Kós, Reimers 2005; Ju, Schaefer, Warren 2005",
        properties=MethodProperties(
            lagrange=True,
            linear_precision=True,
            positive=False,
            pointwise=True,
            closed_form=True,
            faces="triangles",
            exterior=True,
            smoothness="C-inf",
        ),
        compute=_compute,
        options={"eps": EPS, "batch_size": BATCH_SIZE},
    )
)
