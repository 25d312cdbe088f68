"""Geometry kernels shared by the pointwise coordinate types, and their one pointwise driver.

Face precomputes hold the point-independent data of a cage in structure-of-arrays layout
(`TriangleSet`, `FaceGroup` for faces of one arity, `PolygonSet` for padded polygons); the
per-point kernels (spherical mean vector, solid angle, on-cage snapping, distances, bilinear
patches) act on them. `pointwise` evaluates a per-point formula over all points, jitted, in
memory-bounded batches.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._chunk import default_batch_size, map_points
from .._numerics import angle_from_sin_cos, bbox_diagonal, default_rel_eps, floating_dtype, plane_rel_eps
from .._numerics import safe_div, safe_sqrt, soa, static_float, static_int, vcross, vdot, vsub

# ---- the pointwise driver -------------------------------------------------------------------


class Tolerances(NamedTuple):
    """Tolerances of one evaluation, relative to the cage's bounding-box diagonal."""

    rel: float  # on-cage snapping (`eps`; default `default_rel_eps` of the dtype)
    plane: float  # in-plane but outside a face: contribution dropped (`plane_rel_eps`)


def promote(points: ArrayLike, vertices: ArrayLike) -> tuple[Array, Array]:
    """``points`` and ``vertices`` as arrays of the floating dtype they promote to."""
    points, vertices = jnp.asarray(points), jnp.asarray(vertices)
    dtype = floating_dtype(points, vertices)
    return points.astype(dtype), vertices.astype(dtype)


def tolerances(dtype, eps: float | None) -> Tolerances:
    """The `Tolerances` of ``dtype`` with the snapping tolerance ``eps`` (none: the default)."""
    return Tolerances(default_rel_eps(dtype) if eps is None else float(eps), plane_rel_eps(dtype))


def pointwise(
    point: Callable[..., Any],
    prepare: Callable[..., tuple[Any, int]],
    points: Float[ArrayLike, "n 3"],
    vertices: Float[ArrayLike, "c 3"],
    faces: Any,
    *,
    eps: float | None = None,
    batch_size: int | None = None,
    whole_batches: bool = False,
    **options,
):
    """``point(x, data, tol)`` for every row ``x`` of ``points``, jitted (options static).

    ``prepare(vertices, faces, tol, **options) -> (data, work_per_point)`` builds the
    point-independent data once; points are evaluated ``batch_size`` at a time (default: about
    65k point-face pairs, from ``work_per_point``), so memory is bounded by one batch.
    ``whole_batches`` pads the points to whole batches (`map_points_whole_batches`).
    """
    return _pointwise(point, prepare, points, vertices, faces, eps=static_float(eps),
                      batch_size=static_int(batch_size), whole_batches=bool(whole_batches),
                      options=tuple(sorted(options.items())))  # fmt: skip


@functools.partial(
    jax.jit, static_argnums=(0, 1), static_argnames=("eps", "batch_size", "whole_batches", "options")
)
def _pointwise(point, prepare, points, vertices, faces, *, eps, batch_size, whole_batches, options):
    points, vertices = promote(points, vertices)
    tol = tolerances(points.dtype, eps)
    data, work = prepare(vertices, faces, tol, **dict(options))

    def kernel(x):
        return point(x, data, tol)

    mapper = map_points_whole_batches if whole_batches else map_points
    return mapper(kernel, points, batch_size=batch_size, work_per_point=work)


def map_points_whole_batches(kernel, points, *, batch_size, work_per_point):
    """`map_points` on ``points`` padded (with copies of the first point) to whole batches.

    ``jax.lax.map`` evaluates a remainder that does not fill a batch with a second, separately
    compiled copy of the kernel and concatenates the two results (a copy of the output); a
    padded input has no remainder, so the kernel compiles once and its output is not copied.
    """
    n = points.shape[0]
    size = batch_size
    if batch_size is None:  # a default batch that divides n needs no padding (and no copy)
        size = default_batch_size(work_per_point)
        size = next((b for b in range(size, size // 2, -1) if n % b == 0), size)
    pad = (-n) % size if size >= 1 and n > size else 0
    if pad:
        points = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))])
    out = map_points(kernel, points, batch_size=size, work_per_point=work_per_point)
    return jax.tree_util.tree_map(lambda a: a[:n], out) if pad else out


def pose_inputs(coordinates: tuple, rest: ArrayLike, deformed: ArrayLike) -> tuple[tuple, Array, Array]:
    """Coordinate arrays and rest / deformed cage vertices in the dtype of the first coordinate
    array and the deformed vertices (for posing)."""
    coordinates = tuple(jnp.asarray(a) for a in coordinates)
    deformed = jnp.asarray(deformed)
    dtype = jnp.result_type(coordinates[0].dtype, deformed.dtype)
    return tuple(a.astype(dtype) for a in coordinates), jnp.asarray(rest).astype(dtype), deformed.astype(dtype)


def normalized(w: Array) -> Array:
    """``w / sum(w)`` (unchanged where the sum is 0)."""
    total = jnp.sum(w)
    return w / jnp.where(total == 0, 1.0, total)


# ---- face precomputes -----------------------------------------------------------------------


class TriangleSet:
    """Point-independent data of triangles ``(p0, p1, p2)`` (SoA: each a tuple of arrays).

    Works for any array shape of the triangle axis (e.g. ``(t,)`` or ``(q, 6, 6)``). Edge ``v``
    runs from ``p_{v+1}`` to ``p_{v+2}`` (opposite corner ``v``): ``edge[v] = p_{v+1} - p_{v+2}``.
    Built by `triangle_set` from a cage, it also has ``vertices``, ``triangles``, ``diag`` and
    the corner-major ``incidence`` (row ``k t + f``: corner ``k`` of triangle ``f``; a dense
    matmul with it is much faster than a batched scatter-add).
    """

    def __init__(self, p0, p1, p2):
        self.corners = (p0, p1, p2)
        normal = vcross(vsub(p1, p0), vsub(p2, p0))
        area2 = safe_sqrt(vdot(normal, normal))
        self.area2 = jnp.where(area2 > 0, area2, 1.0)  # degenerate faces are rejected upstream
        self.normal2 = normal  # length 2A
        self.normal = tuple(c / self.area2 for c in normal)
        self.edge = tuple(vsub(self.corners[(v + 1) % 3], self.corners[(v + 2) % 3]) for v in range(3))
        length = [safe_sqrt(vdot(d, d)) for d in self.edge]
        self.edge_len = tuple(jnp.where(ll > 0, ll, 1.0) for ll in length)
        # n x d_v: in-plane outward edge normal times the edge length
        self.n_cross_edge = tuple(vcross(self.normal, d) for d in self.edge)
        self.vertices = self.triangles = self.diag = self.incidence = None


def triangle_set(vertices: Float[Array, "c 3"], triangles: Int[ArrayLike, "t 3"]) -> TriangleSet:
    """`TriangleSet` of a triangle cage."""
    triangles = jnp.asarray(triangles, dtype=jnp.int32)
    corners = vertices[triangles]
    tris = TriangleSet(*(soa(corners[:, k]) for k in range(3)))
    tris.vertices, tris.triangles, tris.diag = vertices, triangles, bbox_diagonal(vertices)
    tris.incidence = jax.nn.one_hot(triangles.T.reshape(-1), vertices.shape[0], dtype=vertices.dtype)
    return tris


class FaceGroup:
    """Faces of one arity ``k`` (``(f, k)`` indices) in SoA layout: ``corners`` (``k`` tuples of
    ``(f,)``), edges ``p_{j+1} - p_j``, the vector area's norm ``area`` and unit ``normal``, the
    corner-major ``incidence`` ``(k f, c)`` and the face-vertex ``face_incidence`` ``(f, c)``."""

    def __init__(self, vertices: Float[Array, "c 3"], faces: Int[Array, "f k"]):
        self.vertices = vertices
        self.faces = faces
        self.k = k = faces.shape[1]
        corners = vertices[faces]  # (f, k, 3)
        self.corners = [soa(corners[:, j]) for j in range(k)]
        self.edge = [vsub(self.corners[(j + 1) % k], self.corners[j]) for j in range(k)]
        self.edge_len_sq = [vdot(d, d) for d in self.edge]
        self.edge_len = [jnp.where(ll > 0, ll, 1.0) for ll in (safe_sqrt(sq) for sq in self.edge_len_sq)]
        area_vec = [0.0, 0.0, 0.0]
        for j in range(k):
            cr = vcross(self.corners[j], self.corners[(j + 1) % k])
            area_vec = [area_vec[a] + 0.5 * cr[a] for a in range(3)]
        area = safe_sqrt(vdot(area_vec, area_vec))
        self.area = jnp.where(area > 0, area, 1.0)  # degenerate faces are rejected upstream
        self.normal = tuple(a / self.area for a in area_vec)

        c, dtype = vertices.shape[0], vertices.dtype
        # corner-major: row j f + i maps corner j of face i to its vertex; and (f, c) face-vertex
        self.incidence = jax.nn.one_hot(faces.T.reshape(-1), c, dtype=dtype)
        self.face_incidence = sum(jax.nn.one_hot(faces[:, j], c, dtype=dtype) for j in range(k))


class PolygonSet:
    """Point-independent data of a polygon cage, structure-of-arrays over ``(f, k)`` slots.

    Slot ``i`` of face ``f`` holds vertex ``faces[f, i]``; padded slots (``-1``) repeat the
    face's first vertex (their edges are degenerate and contribute nothing) and are masked out.
    """

    def __init__(self, vertices: Float[Array, "c 3"], faces: Int[Array, "f k"]):
        f, k = faces.shape
        self.vertices = vertices
        self.valid = faces >= 0
        count = jnp.sum(self.valid, axis=1)
        slot = jnp.arange(k)[None, :]
        first = faces[:, :1]
        cur = jnp.where(self.valid, faces, first)
        nxt_slot = jnp.where(slot + 1 < count[:, None], slot + 1, 0)
        self.prev_slot = jnp.where(slot == 0, count[:, None] - 1, slot - 1).astype(jnp.int32)
        nxt = jnp.take_along_axis(cur, nxt_slot, axis=1)
        nxt = jnp.where(self.valid, nxt, first)
        self.cur = soa(vertices[cur])
        self.next = soa(vertices[nxt])
        # Newell area vector (twice the area times the unit normal of a planar polygon)
        area_vec = vcross(self.cur, self.next)
        area_vec = tuple(jnp.sum(a, axis=1) for a in area_vec)
        length = safe_sqrt(vdot(area_vec, area_vec))
        length = jnp.where(length > 0, length, 1.0)
        self.normal = tuple(a / length for a in area_vec)  # (f,)
        edge = vsub(self.next, self.cur)
        self.edge_len_sq = vdot(edge, edge)
        mask = self.valid.astype(vertices.dtype)
        c = vertices.shape[0]
        # dense slot -> vertex incidence (zero rows for padded slots)
        self.incidence = jax.nn.one_hot(cur.reshape(-1), c, dtype=vertices.dtype) * mask.reshape(-1, 1)
        self.next_incidence = jax.nn.one_hot(nxt.reshape(-1), c, dtype=vertices.dtype) * mask.reshape(-1, 1)
        self.diag = bbox_diagonal(vertices)


# ---- per-point kernels ----------------------------------------------------------------------


def triangle_frame(x: Float[Array, " 3"], tris: TriangleSet):
    """Offsets ``e_k = p_k - x``, ``N_k = e_{k+1} x e_{k+2}`` and ``det = e_0 . N_0``.

    ``det`` is six times the signed volume of the tetrahedron ``(x, p0, p1, p2)``: positive when
    ``x`` is on the inner side of an outward triangle.
    """
    e = tuple(vsub(p, x) for p in tris.corners)
    normals = (vcross(e[1], e[2]), vcross(e[2], e[0]), vcross(e[0], e[1]))
    return e, normals, vdot(e[0], normals[0])


def arc_scale(normal, dot):
    """For the great arc from ``a`` to ``b`` (``normal = a x b``, ``dot = a . b``): the factor
    ``theta / (2 |a x b|)`` of its term ``theta / 2 * unit(a x b)`` in the spherical mean
    vector, ``|a x b|`` and the arc's angle ``theta``."""
    length = safe_sqrt(vdot(normal, normal))
    theta = angle_from_sin_cos(length, dot)
    return safe_div(0.5 * theta, length), length, theta


def spherical_mean_vector(normals, dots):
    """Mean vector ``sum_k theta_k N_k / (2 |N_k|)`` of a spherical polygon whose arcs have the
    normals ``N_k`` and dot products ``dots`` (Ju et al. 2005, Sec. 3); also ``|N_k|``, ``theta_k``."""
    terms = [arc_scale(n, d) for n, d in zip(normals, dots, strict=True)]
    mean = tuple(sum(s * n[j] for (s, _, _), n in zip(terms, normals, strict=True)) for j in range(3))
    return mean, [t[1] for t in terms], [t[2] for t in terms]


def signed_solid_angle_fraction(e, d):
    """``Omega / (4 pi)`` of each triangle seen from ``x`` (``e`` the offsets ``p_k - x``, ``d``
    their lengths) by Van Oosterom–Strackee; on the plane (``det = 0``) the sign of the
    denominator decides (``1/2`` inside the triangle, ``0`` outside). Returns ``(sigma, det)``."""
    e0, e1, e2 = e
    det = vdot(e0, vcross(e1, e2))
    denom = d[0] * d[1] * d[2] + vdot(e0, e1) * d[2] + vdot(e0, e2) * d[1] + vdot(e1, e2) * d[0]
    half = angle_from_sin_cos(jnp.abs(det), denom)
    sign = jnp.where(det >= 0, 1.0, -1.0).astype(half.dtype)
    return sign * half / (2.0 * np.pi), det


def projected_barycentric(normals, tris: TriangleSet):
    """Barycentric coordinates of the point's projection on each triangle's plane from the
    normals ``N_k`` of its sub-triangles (`triangle_frame`): ``N_k . N / |N|^2``."""
    area_sq = tris.area2 * tris.area2
    return [vdot(n, tris.normal2) / area_sq for n in normals]


def _inside(bary, tol):
    return (bary[0] >= -tol) & (bary[1] >= -tol) & (bary[2] >= -tol)


def on_cage_mask(e, tris: TriangleSet, h, diag, rel_eps):
    """Triangles whose closed face contains ``x`` (within ``rel_eps`` of the cage diagonal),
    from the offsets ``e_k = p_k - x`` and the heights ``h``; and the projected barycentrics."""
    bary = projected_barycentric([vcross(e[(k + 1) % 3], e[(k + 2) % 3]) for k in range(3)], tris)
    return _inside(bary, rel_eps) & (jnp.abs(h) <= rel_eps * diag), bary


def face_snapping(normals, det, tris: TriangleSet, tol: Tolerances):
    """Classify a point against each triangle's plane.

    Returns ``(on_face, in_plane_outside, bary)``: ``on_face`` (t,) marks triangles containing
    the point up to ``tol.rel`` times the cage diagonal; ``in_plane_outside`` marks triangles
    whose plane passes within ``tol.plane`` times the point's distance beyond the triangle's
    edges (their contribution is O(that ratio) and the closed forms evaluate it as 0/0);
    ``bary`` are the barycentric coordinates of the point's projection on each plane.
    """
    height = det / tris.area2  # signed distance to the plane
    bary = tuple(projected_barycentric(normals, tris))
    inside = _inside(bary, tol.rel)
    beyond = jnp.maximum(
        jnp.maximum(-bary[0] / tris.edge_len[0], -bary[1] / tris.edge_len[1]),
        -bary[2] / tris.edge_len[2],
    ) * tris.area2
    on_face = inside & (jnp.abs(height) <= tol.rel * tris.diag)
    in_plane_outside = (~inside) & (jnp.abs(height) <= tol.plane * beyond)
    return on_face, in_plane_outside, bary


def snap_to_vertex(x, weights, vertices, tol_len):
    """The Kronecker delta of the nearest vertex where ``x`` is within ``tol_len`` of it, else
    ``weights``; and whether it snapped."""
    dist_sq = jnp.sum((vertices - x[None, :]) ** 2, axis=1)
    nearest = jnp.argmin(dist_sq)
    at_vertex = dist_sq[nearest] <= tol_len**2
    delta = jax.nn.one_hot(nearest, vertices.shape[0], dtype=weights.dtype)
    return jnp.where(at_vertex, delta, weights), at_vertex


def face_barycentric(on_face, bary, tris: TriangleSet, dtype):
    """Cage weights ``(c,)`` of the barycentric coordinates in the first triangle marked ``on_face``."""
    face = jnp.argmax(on_face)
    face_bary = jnp.stack([jnp.maximum(b[face], 0.0) for b in bary])
    face_bary = face_bary / jnp.sum(face_bary)
    return face_bary @ jax.nn.one_hot(tris.triangles[face], tris.vertices.shape[0], dtype=dtype)


def snap_to_cage(x, weights, on_face, bary, tris: TriangleSet, rel_eps: float):
    """Replace ``weights`` by the Kronecker delta at a vertex, or the barycentric coordinates of
    the first triangle containing ``x``, when ``x`` lies on the cage (within ``rel_eps``)."""
    on_face_weights = face_barycentric(on_face, bary, tris, weights.dtype)
    weights = jnp.where(jnp.any(on_face), on_face_weights, weights)
    return snap_to_vertex(x, weights, tris.vertices, rel_eps * tris.diag)[0]


def closest_on_segment(a, d, length_sq):
    """Offset from the point to the nearest point of the segment ``a + s d``, ``s in [0, 1]``
    (``a`` the offset to its start), and that ``s``."""
    s = jnp.clip(safe_div(-vdot(a, d), length_sq), 0.0, 1.0)
    return tuple(a[j] + s * d[j] for j in range(3)), s


def triangle_distance_sq(e, tris: TriangleSet, h, bary):
    """Squared distance from ``x`` to each closed triangle (``e`` the offsets, ``h`` the heights,
    ``bary`` the projected barycentrics)."""
    inside = (bary[0] >= 0) & (bary[1] >= 0) & (bary[2] >= 0)
    seg = []
    for v in range(3):
        dvec = tuple(-c for c in tris.edge[v])  # p_{v+2} - p_{v+1}
        w, _ = closest_on_segment(e[(v + 1) % 3], dvec, tris.edge_len[v] ** 2)
        seg.append(vdot(w, w))
    return jnp.where(inside, h * h, jnp.minimum(jnp.minimum(seg[0], seg[1]), seg[2]))


# ---- bilinear patches -----------------------------------------------------------------------


def bilinear_basis(u, v):
    """``b(u, v) = ((1-u)(1-v), u(1-v), uv, (1-u)v)``: ``q(u, v) = sum_k b_k q_k``."""
    return (1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v


def inverse_bilinear(corners, x_offset, n):
    """Bilinear coordinates (`bilinear_basis`) of a point in a planar quad with normal ``n``:
    ``corners`` ``q_k`` (SoA), ``x_offset = x - q_0``; ``(u, v)`` clamped to the unit square.

    With ``E = q1 - q0``, ``F = q3 - q0``, ``G = q0 - q1 + q2 - q3``, ``H = x - q0``, the in-plane
    cross products with ``n`` give ``k2 v^2 + k1 v + k0 = 0``, solved without cancellation."""
    q0, q1, q2, q3 = corners
    ee = vsub(q1, q0)
    ff = vsub(q3, q0)
    gg = tuple(q0[a] - q1[a] + q2[a] - q3[a] for a in range(3))
    hh = x_offset

    def cross_n(a, b):
        return vdot(vcross(a, b), n)

    k2 = cross_n(gg, ff)
    k1 = cross_n(ee, ff) + cross_n(hh, gg)
    k0 = cross_n(hh, ee)
    disc = safe_sqrt(jnp.maximum(k1 * k1 - 4.0 * k0 * k2, 0.0))
    q = -0.5 * (k1 + jnp.where(k1 >= 0, disc, -disc))
    v1 = safe_div(k0, q)  # the root that stays finite for parallelograms (k2 = 0)
    v2 = safe_div(q, k2)
    use2 = (k2 != 0) & (jnp.abs(v2 - 0.5) < jnp.abs(v1 - 0.5))
    v = jnp.clip(jnp.where(use2, v2, v1), 0.0, 1.0)
    base = tuple(ee[a] + v * gg[a] for a in range(3))
    rest = tuple(hh[a] - v * ff[a] for a in range(3))
    u = jnp.clip(safe_div(vdot(rest, base), vdot(base, base)), 0.0, 1.0)
    return list(bilinear_basis(u, v))


# ---- view frames (far points) ---------------------------------------------------------------


def view_frame(axis):
    """Orthonormal frame ``(c, b1, b2)`` (SoA 3-vectors of ``axis``'s shape) with ``c`` along
    ``axis`` (``(1, 0, 0)`` where ``axis`` is 0), and ``|axis|``.

    Offsets ``e_k = e_0 + r_k`` of a face's corners from a far point are written in the frame
    of ``e_0`` by `frame_offsets`: their components across ``c`` then come from the cage's own
    differences ``r_k`` and keep full relative accuracy however far the point is.
    """
    length = safe_sqrt(vdot(axis, axis))
    cx, cy = safe_div(axis[0], length), safe_div(axis[1], length)
    cz = jnp.where(length == 0, 1.0, safe_div(axis[2], length))
    # branch-free orthonormal basis (Duff et al. 2017, "Building an orthonormal basis, revisited")
    sign = jnp.where(cz >= 0, 1.0, -1.0)
    a = -1.0 / (sign + cz)
    b = cx * cy * a
    b1 = (1.0 + sign * cx * cx * a, sign * b, -sign * cx)
    b2 = (b, sign + cy * cy * a, -cy)
    return ((cx, cy, cz), b1, b2), length


def in_frame(frame, v):
    """Components of the SoA 3-vector ``v`` in ``frame`` (`view_frame`)."""
    return tuple(vdot(b, v) for b in frame)


def frame_offsets(frame, length, r):
    """Offsets ``e_0 + r`` in the frame of ``e_0`` (``length = |e_0|``, ``r`` SoA)."""
    c, b1, b2 = frame
    return length + vdot(c, r), vdot(b1, r), vdot(b2, r)


def keep_or_axis(keep, e):
    """Frame offsets ``e`` where ``keep``, else the frame axis ``(1, 0, 0)``: inputs of a branch
    that `jnp.where` discards, kept finite (and with finite derivatives)."""
    return tuple(jnp.where(keep, comp, z) for comp, z in zip(e, (1.0, 0.0, 0.0), strict=True))
