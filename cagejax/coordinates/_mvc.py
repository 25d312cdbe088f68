"""3D mean value coordinates (Floater, Kós, Reimers 2005; Ju, Schaefer, Warren 2005).

Evaluated in the mean-vector form (Ju et al. 2005, Sec. 3; Thiery et al. 2018): per triangle
``t`` with ``e_k = p_k - x`` and ``N_k = e_{k+1} x e_{k+2}``, the mean vector of the spherical
triangle is ``m = sum_k theta_k N_k / (2 |N_k|)`` and its vertex weights are
``w_k = (m . N_k) / det`` with ``det = e_0 . N_0``, so that ``m = sum_k w_k e_k``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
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


def _mvc_point(x, tris: TriangleSet, rel_eps: float, plane_eps: float):
    e, normals, det = triangle_frame(x, tris)
    norm_n = [safe_sqrt(vdot(n, n)) for n in normals]
    # theta_k: angle subtended at x by the edge opposite corner k
    theta = [angle_from_sin_cos(norm_n[k], vdot(e[(k + 1) % 3], e[(k + 2) % 3])) for k in range(3)]
    scale = [safe_div(0.5 * theta[k], norm_n[k]) for k in range(3)]
    mean_vec = tuple(sum(scale[k] * normals[k][j] for k in range(3)) for j in range(3))

    on_face, skip, bary = face_snapping(normals, det, tris, rel_eps, plane_eps)
    special = on_face | skip
    det_safe = jnp.where(special, 1.0, det)
    contrib = [jnp.where(special, 0.0, vdot(n, mean_vec) / det_safe) for n in normals]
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

    - `points`: `(n, 3)` query points, inside or outside the cage.
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `triangles`: `(t, 3)` outward-oriented triangles (indices into `cage_vertices`).
    - `eps`: snapping tolerance relative to the cage's bounding-box diagonal; points this close
      to a vertex get its Kronecker delta, points this close to a face get the face's
      barycentric coordinates. Default `1e3 * machine epsilon` of the dtype.
    - `batch_size`: evaluate this many points at a time (`jax.lax.map`), so memory is
      `O(batch_size * t)` however many points there are. Default: about 65k point-triangle
      pairs per batch.

    **Returns:** `(n, c)` weights. Rows sum to 1 and reproduce the points
    (`weights @ cage_vertices == points`), inside and outside the cage.

    Pure JAX: jit-able, vmap-able, and differentiable in `points` and `cage_vertices`, with
    finite gradients on faces, edges and vertices.
    """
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
