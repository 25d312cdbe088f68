"""Mean value coordinates for polyhedra with planar polygon faces (Langer, Belyaev, Seidel 2006).

Spherical barycentric coordinates (SBC): per face ``f`` with unit vectors ``u_i`` to its
vertices, the face mean vector ``v_f = sum_i (theta_i / 2) n_i`` (``theta_i`` the angle and
``n_i`` the unit normal of the arc ``u_i u_{i+1}``) is written as ``v_f = sum_i lambda_i u_i``
with the spherical mean value coordinates of ``v_f / |v_f|`` in the spherical polygon,

    lambda_i = |v_f| * lt_i / sum_j lt_j cos(phi_j),
    lt_i = (tan(alpha_{i-1} / 2) + tan(alpha_i / 2)) / sin(phi_i),

``phi_i`` the angle between ``v_f`` and ``u_i`` and ``alpha_i`` the angle at ``v_f`` between
the great circles through ``u_i`` and ``u_{i+1}`` (Langer et al. 2006, Sec. 3-4); then
``w_i += lambda_i / d_i`` and the weights are normalized.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._errors import CagejaxError
from .._numerics import safe_div, safe_sqrt, vcross, vdot, vsub
from .._registry import Method, MethodProperties, pointwise_options, real, register
from ._kernels import (
    PolygonSet,
    arc_scale,
    closest_on_segment,
    frame_offsets,
    keep_or_axis,
    normalized,
    pointwise,
    snap_to_vertex,
    view_frame,
)
from ._mvc import SMALL_ANGLE, _theta_over_sin_minus_one

DEFAULT_PLANARITY_TOL = 1e-6


class NonPlanarFaceError(CagejaxError):
    """A polygon face whose vertices do not lie in one plane (SBC needs planar faces)."""


def pad_faces(faces) -> np.ndarray | Array:
    """Faces as a padded ``(f, k)`` int array (``-1`` pads), from a list of index sequences
    (of varying length) or an already padded array."""
    if isinstance(faces, jax.Array | np.ndarray):
        return faces
    if isinstance(faces, Sequence):
        faces = [list(map(int, f)) for f in faces]
        if not faces:
            raise ValueError("no faces given")
        k = max(len(f) for f in faces)
        out = -np.ones((len(faces), k), dtype=np.int64)
        for i, f in enumerate(faces):
            out[i, : len(f)] = f
        return out
    return np.asarray(faces)


def check_faces(vertices: np.ndarray, faces: np.ndarray, planarity_tol: float | None) -> None:
    """Host-side checks: index ranges, at least 3 vertices per face, padding only at the end, and
    planarity (max distance of a face's vertices from its Newell plane, relative to the cage's
    bounding-box diagonal, at most ``planarity_tol``)."""
    if faces.ndim != 2 or faces.shape[1] < 3:
        raise ValueError(f"faces must be a (f, k >= 3) padded index array, got shape {faces.shape}")
    valid = faces >= 0
    counts = valid.sum(axis=1)
    if np.any(counts < 3):
        fi = int(np.argmin(counts))
        raise ValueError(f"face {fi} has {counts[fi]} vertices; polygons need at least 3")
    if np.any(valid[:, 1:] & ~valid[:, :-1]):
        fi = int(np.flatnonzero(np.any(valid[:, 1:] & ~valid[:, :-1], axis=1))[0])
        raise ValueError(f"face {fi} {faces[fi].tolist()}: -1 padding must come after the indices")
    if faces.max() >= len(vertices) or faces[valid].min() < 0:
        raise ValueError(f"face index out of range [0, {len(vertices)})")
    if planarity_tol is None:
        return
    diag = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    for fi, (row, k) in enumerate(zip(faces, counts, strict=True)):
        p = vertices[row[:k]]
        normal = np.sum(np.cross(p, np.roll(p, -1, axis=0)), axis=0)
        length = np.linalg.norm(normal)
        if length == 0:
            raise ValueError(f"face {fi} {row[:k].tolist()} is degenerate (zero area)")
        dist = np.abs((p - p.mean(axis=0)) @ (normal / length))
        err = float(dist.max()) / diag
        if err > planarity_tol:
            raise NonPlanarFaceError(
                f"face {fi} {row[:k].tolist()} is not planar: its vertices are up to {err:.3g} "
                f"(relative to the cage's bounding-box diagonal) from its plane, tolerance "
                f"{planarity_tol:.3g}; SBC needs planar faces (use qmvc for bilinear quads)"
            )


def gnomonic(e):
    """Gnomonic coordinates ``y`` of offsets ``e`` in a view frame (`view_frame`), ``e / e[0] =
    (1, y)``, and ``1 / |(1, y)| - 1`` (for `short_arc_mean_terms`)."""
    y = tuple(safe_div(comp, e[0]) for comp in e[1:])
    sq = y[0] * y[0] + y[1] * y[1]
    root = jnp.sqrt(1.0 + sq)
    return y, -sq / (root * (1.0 + root))


def short_arc_mean_terms(y, tau, y_next, tau_next, theta):
    """Terms of the spherical mean vector ``sum_i theta_i / 2 unit(e_i x e_{i+1})`` of a polygon
    whose arcs ``theta_i`` are all shorter than `SMALL_ANGLE`, from the `gnomonic` coordinates
    of its corners in a view frame whose axis points into the polygon; they sum to the mean
    vector with full relative accuracy however small the polygon is (far points).

    With ``Y_i = (1, y_i)`` and ``n_i = Y_i x Y_{i+1} = (y_i x y_{i+1}, rot(y_{i+1} - y_i))``,
    an arc's term is ``(1 + beta_i) / 2 n_i``, ``1 + beta_i = (theta_i / sin theta_i) / (|Y_i|
    |Y_{i+1}|)``. The cross components of ``n_i`` sum to zero around the polygon, so only
    ``beta_i / 2`` of them is kept: every term is then of the size of the sum.
    """
    one = jnp.ones_like(y[0])
    n = vcross((one, *y), (one, *y_next))
    g = _theta_over_sin_minus_one(jnp.where(theta < SMALL_ANGLE, theta, 0.0))
    a = tau + tau_next + tau * tau_next
    beta = g + a + g * a
    return 0.5 * (1.0 + beta) * n[0], 0.5 * beta * n[1], 0.5 * beta * n[2]


def _next_slot(a):
    """Values of the next slot of each face (padded slots hold the first corner)."""
    return jnp.roll(a, -1, axis=1)


def _tan_half(axis, a):
    """``tan(alpha / 2)`` for the signed angles ``alpha`` from ``a`` to the next slot's ``b``
    about ``axis`` (all orthogonal to ``axis``): ``sin / (1 + cos) = (1 - cos) / sin`` with
    ``|a||b| sin = axis . (a x b)``, ``|a||b| cos = a . b``, the first form for ``|alpha| <= pi / 2``
    (both lose accuracy near their pole); and ``|a|``."""
    b = tuple(_next_slot(comp) for comp in a)
    na = safe_sqrt(vdot(a, a))
    nab = na * _next_slot(na)
    sin, cos = vdot(axis, vcross(a, b)), vdot(a, b)
    acute = cos >= 0
    return jnp.where(acute, safe_div(sin, nab + cos), safe_div(nab - cos, sin)), na


def _sbc_point(x, polys: PolygonSet, tol):
    c = polys.vertices.shape[0]
    e = vsub(polys.cur, x)  # (f, k)
    e_next = vsub(polys.next, x)
    d = safe_sqrt(vdot(e, e))
    # the mean vector and its spherical mean value coordinates, in a view frame per face along
    # its first corner (`view_frame`): offsets across the frame come from the cage's edges
    frame, d0 = view_frame(tuple(comp[:, 0] for comp in e))
    frame = tuple(tuple(a[:, None] for a in b) for b in frame)
    first = tuple(comp[:, :1] for comp in polys.cur)
    ef = frame_offsets(frame, d0[:, None], vsub(polys.cur, first))
    ef_next = tuple(_next_slot(comp) for comp in ef)
    cross = vcross(ef, ef_next)
    scale, _, theta = arc_scale(cross, vdot(ef, ef_next))
    near_mean = tuple(jnp.sum(scale * cr, axis=1) for cr in cross)  # (f,)
    # faces seen under small angles (far from x): the cancellation-free form
    short = jnp.all(((theta < SMALL_ANGLE) | ~polys.valid) & (ef[0] > 0), axis=1)
    y, tau = gnomonic(keep_or_axis(short[:, None], ef))
    terms = short_arc_mean_terms(y, tau, tuple(_next_slot(comp) for comp in y), _next_slot(tau), theta)
    mean = tuple(jnp.where(short, jnp.sum(t, axis=1), m) for t, m in zip(terms, near_mean, strict=True))
    mean_len = safe_sqrt(vdot(mean, mean))
    axis = tuple(safe_div(m, mean_len) for m in mean)
    axis_k = tuple(a[:, None] for a in axis)

    # spherical mean value coordinates of the mean vector's direction
    tan_edge, sin_len = _tan_half(axis_k, vcross(axis_k, ef))  # edge i -> i+1, |axis x e_i|
    tan_prev = jnp.take_along_axis(tan_edge, polys.prev_slot, axis=1)
    ratio = jnp.where(polys.valid, safe_div(tan_prev + tan_edge, sin_len), 0.0)  # lambda~_i / d_i
    denom = jnp.sum(ratio * vdot(axis_k, ef), axis=1)  # sum_j lambda~_j cos(phi_j)
    # x close to the plane of a face: snap (inside) or drop (outside, O(height/distance) term)
    height = -vdot(polys.normal, tuple(comp[:, 0] for comp in e))
    # distance to each edge segment (padded slots: distance to the first vertex)
    closest, s = closest_on_segment(e, vsub(e_next, e), polys.edge_len_sq)
    seg_dist = safe_sqrt(vdot(closest, closest))
    boundary_dist = jnp.min(jnp.where(polys.valid, seg_dist, jnp.inf), axis=1)
    in_plane = jnp.abs(height) <= tol.rel * polys.diag
    inside = mean_len > 0.5 * np.pi  # in the plane, the mean vector is pi n inside, 0 outside
    on_face = in_plane & inside
    skip = (~inside) & (jnp.abs(height) <= tol.plane * boundary_dist)
    special = on_face | skip
    factor = jnp.where(special, 0.0, safe_div(mean_len, jnp.where(special, 1.0, denom)))
    contrib = ratio * factor[:, None]
    weights = normalized(contrib.reshape(-1) @ polys.incidence)

    # on a face: the 2D mean value coordinates of the polygon (the limit of SBC there)
    face = jnp.argmax(on_face)
    e_f = tuple(comp[face] for comp in e)
    en_f = tuple(comp[face] for comp in e_next)
    n_f = tuple(comp[face] for comp in polys.normal)
    d_f = d[face]
    tan2d = safe_div(vdot(n_f, vcross(e_f, en_f)), d_f * safe_sqrt(vdot(en_f, en_f)) + vdot(e_f, en_f))
    tan2d_prev = tan2d[polys.prev_slot[face]]
    w2d = jnp.where(polys.valid[face], safe_div(tan2d_prev + tan2d, d_f), 0.0)
    w2d = w2d @ polys.incidence.reshape(polys.valid.shape + (c,))[face]
    w2d = normalized(w2d)
    weights = jnp.where(jnp.any(on_face), w2d, weights)

    # on an edge: linear interpolation of its end points
    on_edge = polys.valid & (seg_dist <= tol.rel * polys.diag)
    slot = jnp.argmax(on_edge.reshape(-1))
    s_e = s.reshape(-1)[slot]
    w_edge = (1.0 - s_e) * polys.incidence[slot] + s_e * polys.next_incidence[slot]
    weights = jnp.where(jnp.any(on_edge), w_edge, weights)

    return snap_to_vertex(x, weights, polys.vertices, tol.rel * polys.diag)[0]


def _prepare(vertices, faces, tol):
    polys = PolygonSet(vertices, jnp.asarray(faces, dtype=jnp.int32))
    return polys, polys.valid.size


def sbc(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    faces: Int[ArrayLike, "f k"] | Sequence[Sequence[int]],
    *,
    eps: float | None = None,
    planarity_tol: float | None = DEFAULT_PLANARITY_TOL,
    batch_size: int | None = None,
) -> Float[Array, "n c"]:
    """Mean value coordinates of ``points`` for a polyhedral cage with planar polygon faces.

    Langer, Belyaev, Seidel 2006, "Spherical barycentric coordinates" (Sec. 4, Eq. 8-10): each
    face's mean vector is distributed over its vertices by spherical mean value coordinates.
    On triangle cages this equals `mvc`.

    **Arguments:**

    - `points`: `(n, 3)` query points, inside or outside the cage.
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `faces`: the outward (counter-clockwise seen from outside) planar polygons: a list of
      index sequences of any lengths >= 3, or an `(f, k)` int array padded with `-1`.
    - `eps`: snapping tolerance relative to the cage's bounding-box diagonal: points this close
      to a vertex, an edge or a face get its Kronecker delta, linear interpolation, or the
      face's 2D mean value coordinates. Default `1e3 * machine epsilon` of the dtype.
    - `planarity_tol`: faces whose vertices are further than this (relative to the bounding-box
      diagonal) from their plane raise `NonPlanarFaceError` (a `ValueError`) naming the face.
      `None` skips the check; it is also skipped for traced (jitted) cages.
    - `batch_size`: points evaluated at once (memory `O(batch_size * f * k)`).

    **Returns:** `(n, c)` weights; rows sum to 1 and reproduce the points.

    Compiled on first call (jitted, options static), vmap-able, differentiable in `points` and
    `cage_vertices`.
    """
    faces = pad_faces(faces)
    if not isinstance(faces, jax.core.Tracer) and not isinstance(cage_vertices, jax.core.Tracer):
        check_faces(np.asarray(cage_vertices, dtype=np.float64), np.asarray(faces), planarity_tol)
    return pointwise(_sbc_point, _prepare, points, cage_vertices, faces, eps=eps, batch_size=batch_size)


def cage_polygons(cage) -> Array:
    """The faces of a `Cage` as one padded polygon array: triangles (padded) then quads."""
    tris = jnp.concatenate([cage.triangles, -jnp.ones((cage.triangles.shape[0], 1), jnp.int32)], axis=1)
    if cage.quads.shape[0] == 0:
        return cage.triangles
    return jnp.concatenate([tris, cage.quads], axis=0)


def _validate(points, cage, *, planarity_tol=DEFAULT_PLANARITY_TOL, **_):
    check_faces(np.asarray(cage.vertices, dtype=np.float64), np.asarray(cage_polygons(cage)), planarity_tol)


register(Method.of(
    sbc, "sbc", "Mean value coordinates for planar polygon faces (spherical barycentric coordinates)",
    "Langer, Belyaev, Seidel 2006",
    MethodProperties.of("lagrange linear_precision pointwise closed_form exterior", "polygons", "C-inf"),
    faces=lambda cage: (cage_polygons(cage),), validate=_validate,
    options=pointwise_options(planarity_tol=real(DEFAULT_PLANARITY_TOL, 0.0, open_low=True)),
))  # fmt: skip
