"""Green coordinates for tri-quad cages, QGC (Thiery & Boubekeur 2022).

Each bilinear quad ``q(u, v) = sum_k b_k(u, v) q_k`` has per-corner Dirichlet terms
``phi_{q,k} = int b_k dG1/dn dA`` and Neumann terms ``psi_{q,k} = int b_k (-G1) du dv`` (no area
element: the deformed normal term carries the unnormalized corner normals ``N'_k``):

    x' = sum_i phi_i v'_i + sum_t psi_t s_t n'_t + sum_{q,k} psi_{q,k} sigma_{q,k} N'_k

The quad integrals are Riemann sums (FORMULAS.md §6): a 7 x 7 parameter grid graded toward the
projection of the point on the patch (cubic grading), split into 72 planar triangles, each
integrated exactly by the Urago closed form (§5.1): its vertex terms are distributed to the
quad corners with the ``b_k`` of the sub-triangle's vertices, its single-layer term with the
``b_k`` at its centroid divided by ``|N(u, v)|`` there. The sub-triangles share the quad's
straight edges, so ``sum phi = 1`` holds exactly inside; identity reproduction is then restored
exactly by the least-norm projection of the coordinate vector onto the affine set
``{sum phi_i v_i + sum psi N = x, sum phi = 1}`` (Xiao & Chen 2025, "global projection"),
in a scale-invariant metric. Triangles use plain Green coordinates, so on triangle-only cages
QGC are Green coordinates.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._chunk import map_points
from .._numerics import (
    bbox_diagonal,
    default_rel_eps,
    floating_dtype,
    safe_div,
    safe_sqrt,
    soa,
    static_float,
    static_int,
    vcross,
    vdot,
    vsub,
)
from .._registry import Method, MethodProperties, pointwise_options, register
from ._green import green_face_terms, lipman_stretch, unit_normals
from ._kernels import TriangleSet as FaceSet
from ._kernels import on_cage_mask as _on_cage_mask
from ._kernels import signed_solid_angle_fraction
from ._kernels import triangle_set as face_set

_HALF = 3  # grid of 2 * _HALF + 1 samples per axis
_GRADING = 3.0
_PROJECTION_STEPS = 6
_CLAMP = 0.02  # the projection is kept this far inside the parameter square


_CELL_MASK = np.equal.outer(np.arange(2 * _HALF) < _HALF, np.arange(2 * _HALF) < _HALF)


def _grid_triangles(grid):
    """The 72 sub-triangles of a ``(..., 7, 7)`` node grid (node ``(i, j)`` at ``(u_i, v_j)``): two
    per cell, diagonals radiating from the centre node (the projection), counter-clockwise like
    the quad. Returns two triangle sets (one per half cell), each three corner arrays
    ``(..., 6, 6)`` built by static slices and selects: no gather or concatenation, which XLA:CPU
    compiles to scalar loops."""
    a, b = grid[..., :-1, :-1], grid[..., 1:, :-1]  # (i, j), (i + 1, j)
    c, d = grid[..., 1:, 1:], grid[..., :-1, 1:]  # (i + 1, j + 1), (i, j + 1)
    mask = jnp.asarray(_CELL_MASK)
    # (a, b, c) and (a, c, d) where the mask is set, (a, b, d) and (b, c, d) elsewhere
    return (a, b, jnp.where(mask, c, d)), (jnp.where(mask, a, b), c, d)


def _graded(p):
    """Samples in [0, 1] concentrated at ``p`` (``(..., 7)``), cubic grading."""
    i = np.arange(2 * _HALF + 1)
    left = 1.0 - (np.clip(_HALF - i, 0, None) / _HALF) ** _GRADING
    right = 1.0 - (np.clip(i - _HALF, 0, None) / _HALF) ** _GRADING
    lo = left[None, :] * p[:, None]
    hi = (p[:, None] - 1.0) * right[None, :] + 1.0
    return jnp.where(jnp.asarray(i <= _HALF)[None, :], lo, hi)


def _bilinear(qc, u, v):
    b = ((1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v)
    return tuple(sum(b[k] * qc[k][j] for k in range(4)) for j in range(3)), b


def _tangents(qc, u, v):
    du = tuple((1 - v) * (qc[1][j] - qc[0][j]) + v * (qc[2][j] - qc[3][j]) for j in range(3))
    dv = tuple((1 - u) * (qc[3][j] - qc[0][j]) + u * (qc[2][j] - qc[1][j]) for j in range(3))
    return du, dv


def _project(x, qc):
    """Parameters of the point of the patch nearest ``x`` by clamped Gauss–Newton steps from the
    centre (a fixed number of steps: a smooth map of ``x``, not a converged solve)."""
    shape = qc[0][0].shape
    u = jnp.full(shape, 0.5, dtype=qc[0][0].dtype)
    v = jnp.full(shape, 0.5, dtype=qc[0][0].dtype)
    for _ in range(_PROJECTION_STEPS):
        p, _ = _bilinear(qc, u, v)
        du, dv = _tangents(qc, u, v)
        r = vsub((x[0], x[1], x[2]), p)
        a, b, c = vdot(du, du), vdot(du, dv), vdot(dv, dv)
        g1, g2 = vdot(du, r), vdot(dv, r)
        det = a * c - b * b
        u = jnp.clip(u + safe_div(c * g1 - b * g2, det), _CLAMP, 1 - _CLAMP)
        v = jnp.clip(v + safe_div(a * g2 - b * g1, det), _CLAMP, 1 - _CLAMP)
    return u, v


def _quad_point(x, qc, dtype):
    """The sub-triangles of every quad's graded grid, as two halves ``(sub-faces, e, u, v)``
    with arrays ``(q, 6, 6)``: ``e`` the corner offsets, ``u, v`` the corner parameters."""
    # materialized once: XLA would otherwise fuse (recompute) the projection and the grid into
    # every consumer of the sub-triangles
    gu, gv = jax.lax.optimization_barrier(tuple(_graded(p) for p in _project(x, qc)))  # (q, 7)
    uu = gu[:, :, None] + jnp.zeros_like(gv)[:, None, :]  # (q, 7, 7): u_i at node (i, j)
    vv = jnp.zeros_like(gu)[:, :, None] + gv[:, None, :]
    grid = tuple(tuple(c[:, None, None] for c in corner) for corner in qc)
    nodes, _ = _bilinear(grid, uu, vv)  # SoA of (q, 7, 7)
    nodes, uu, vv = jax.lax.optimization_barrier((nodes, uu, vv))
    per_coord = [_grid_triangles(c) for c in nodes]
    su, sv = _grid_triangles(uu), _grid_triangles(vv)
    halves = []
    for h in range(2):
        sub = FaceSet(*(tuple(per_coord[j][h][m] for j in range(3)) for m in range(3)))
        e = tuple(vsub(p, x) for p in sub.corners)
        halves.append((sub, e, list(su[h]), list(sv[h])))
    return halves


def _column(qc):
    return tuple(tuple(c[:, None, None] for c in corner) for corner in qc)


def _quad_terms(sub, e, su, sv, qc, sigma):
    qc = _column(qc)
    _, phi_sub, psi_sub, _, _, _, _ = green_face_terms(e, sub, sigma_override=sigma)
    phi_q = []
    for m in range(3):
        _, b = _bilinear(qc, su[m], sv[m])
        phi_q.append(jnp.stack([jnp.sum(phi_sub[m] * b[k], axis=(1, 2)) for k in range(4)], axis=1))
    phi_q = phi_q[0] + phi_q[1] + phi_q[2]
    uc = (su[0] + su[1] + su[2]) / 3.0
    vc = (sv[0] + sv[1] + sv[2]) / 3.0
    _, b = _bilinear(qc, uc, vc)
    du, dv = _tangents(qc, uc, vc)
    nn = vcross(du, dv)
    norm = safe_sqrt(vdot(nn, nn))
    scaled = psi_sub / jnp.where(norm > 0, norm, 1.0)
    psi_q = jnp.stack([jnp.sum(scaled * b[k], axis=(1, 2)) for k in range(4)], axis=1)
    return phi_q, psi_q


def corner_normals(vertices: Float[Array, "c 3"], quads: Int[Array, "q 4"]) -> Float[Array, "q 4 3"]:
    """``N_k = (q_{k+1} - q_k) x (q_{k-1} - q_k)``: the bilinear normal ``q_u x q_v`` at corner k."""
    p = vertices[quads]
    corners = [jnp.cross(p[:, (k + 1) % 4] - p[:, k], p[:, (k - 1) % 4] - p[:, k]) for k in range(4)]
    return jnp.stack(corners, axis=1)


def _qgc_point(x, tri_faces, tri_incidence, qc, quad_incidence, constraint, scales, c, diag, rel_eps, dtype):
    parts_sigma, parts_on = [], []
    if tri_faces is not None:
        et = tuple(vsub(p, x) for p in tri_faces.corners)
        d = [safe_sqrt(vdot(ev, ev)) for ev in et]
        s_t, _ = signed_solid_angle_fraction(et, d)
        on_t, _ = _on_cage_mask(et, tri_faces, vdot(tri_faces.normal, et[0]), diag, rel_eps)
        parts_sigma.append(s_t)
        parts_on.append(on_t)
    if qc is not None:
        halves = _quad_point(x, qc, dtype)
        for sub, eq, _, _ in halves:
            d = [safe_sqrt(vdot(ev, ev)) for ev in eq]
            s_q, _ = signed_solid_angle_fraction(eq, d)
            on_q, _ = _on_cage_mask(eq, sub, vdot(sub.normal, eq[0]), diag, rel_eps)
            parts_sigma.append(s_q)
            parts_on.append(on_q)
    # interior limit on the cage (see green.boundary_sigma), over triangles and sub-triangles
    others = sum(jnp.sum(jnp.where(o, 0.0, s)) for s, o in zip(parts_sigma, parts_on, strict=True))
    count = sum(jnp.sum(o.astype(dtype)) for o in parts_on)
    share = safe_div(1.0 - others, count)
    sig = [jnp.where(o, share, s) for s, o in zip(parts_sigma, parts_on, strict=True)]

    phi = jnp.zeros((c,), dtype=dtype)
    psi_t = jnp.zeros((0,), dtype=dtype)
    psi_q = jnp.zeros((0, 4), dtype=dtype)
    i = 0
    if tri_faces is not None:
        _, phi_t, psi_t, _, _, _, _ = green_face_terms(et, tri_faces, sigma_override=sig[i])
        phi = phi + jnp.concatenate(phi_t) @ tri_incidence
        i += 1
    if qc is not None:
        phi_q, psi_q = 0.0, 0.0
        for (sub, eq, su, sv), sigma in zip(halves, sig[i:], strict=True):
            phi_h, psi_h = _quad_terms(sub, eq, su, sv, qc, sigma)
            phi_q, psi_q = phi_q + phi_h, psi_q + psi_h
        phi = phi + phi_q.T.reshape(-1) @ quad_incidence
    # least-norm projection onto {A z = b} in the scaled variables z_hat = z / scales
    z = jnp.concatenate([phi, psi_t, psi_q.reshape(-1)])
    inside = jnp.sum(phi) > 0.5
    target = jnp.where(inside, jnp.concatenate([x / diag, jnp.ones((1,), dtype=dtype)]), 0.0)
    a_hat = constraint * scales[None, :]
    resid = target - constraint @ z
    corr = a_hat.T @ jnp.linalg.solve(a_hat @ a_hat.T, resid)
    z = z + scales * corr
    t = psi_t.shape[0]
    out = [z[:c]]
    if t:
        out.append(z[c : c + t])
    if psi_q.shape[0]:
        out.append(z[c + t :].reshape(-1, 4))
    return tuple(out)  # empty face terms are added by the caller (lax.map cannot batch them)


def qgc(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    quads: Int[ArrayLike, "q 4"],
    *,
    eps: float | None = None,
    batch_size: int | None = None,
) -> tuple[Float[Array, "n c"], Float[Array, "n t"], Float[Array, "n q 4"]]:
    """Green coordinates of ``points`` for a tri-quad cage (Thiery & Boubekeur 2022).

    Quads by the graded Riemann scheme described in the module docstring (FORMULAS.md §6),
    triangles by the Green closed form; identity reproduction and ``sum phi = 1`` are made
    exact inside by a least-norm projection. Deform with `qgc_deform`.

    **Arguments:**

    - `points`: `(n, 3)` query points (inside the cage; outside the coordinates are the raw
      exterior values, which reproduce 0).
    - `cage_vertices`: `(c, 3)`; `triangles`: `(t, 3)`; `quads`: `(q, 4)`, outward-oriented.
    - `eps`: on-cage tolerance relative to the cage's bounding-box diagonal.
    - `batch_size`: points evaluated at once; memory is `O(batch_size * (t + 72 q))`.

    **Returns:** `(phi (n, c), psi (n, t), psi_quad (n, q, 4))`. Compiled on first call (jitted,
    options static).
    """
    return _qgc(points, cage_vertices, triangles, quads, eps=static_float(eps),
                batch_size=static_int(batch_size))  # fmt: skip


@functools.partial(jax.jit, static_argnames=("eps", "batch_size"))
def _qgc(points, cage_vertices, triangles, quads, *, eps: float | None, batch_size: int | None):
    points = jnp.asarray(points)
    cage_vertices = jnp.asarray(cage_vertices)
    dtype = floating_dtype(points, cage_vertices)
    points = points.astype(dtype)
    vertices = cage_vertices.astype(dtype)
    triangles = jnp.asarray(triangles, dtype=jnp.int32).reshape(-1, 3)
    quads = jnp.asarray(quads, dtype=jnp.int32).reshape(-1, 4)
    c, t, q = vertices.shape[0], triangles.shape[0], quads.shape[0]
    diag = bbox_diagonal(vertices)
    rel_eps = default_rel_eps(dtype) if eps is None else float(eps)
    tri_faces = face_set(vertices, triangles) if t else None
    tri_incidence = jax.nn.one_hot(triangles.T.reshape(-1), c, dtype=dtype) if t else None
    qc = tuple(soa(vertices[quads[:, k]]) for k in range(4)) if q else None
    quad_incidence = jax.nn.one_hot(quads.T.reshape(-1), c, dtype=dtype) if q else None
    # constraint rows: (sum phi v + sum psi n + sum psi_q N) / diag, and sum phi
    cols = [vertices.T / diag]
    if t:
        cols.append(unit_normals(vertices, triangles).T / diag)
    if q:
        cols.append(corner_normals(vertices, quads).reshape(-1, 3).T / diag)
    top = jnp.concatenate(cols, axis=1)
    bottom = jnp.concatenate([jnp.ones((1, c), dtype), jnp.zeros((1, t + 4 * q), dtype)], axis=1)
    constraint = jnp.concatenate([top, bottom], axis=0)
    scales = jnp.concatenate([jnp.ones((c,), dtype), jnp.full((t,), diag), jnp.full((4 * q,), 1.0 / diag)])

    def kernel(x):
        return _qgc_point(
            x, tri_faces, tri_incidence, qc, quad_incidence, constraint, scales, c, diag, rel_eps, dtype
        )

    out = list(map_points(kernel, points, batch_size=batch_size, work_per_point=4 * t + 300 * q))
    n = points.shape[0]
    phi = out.pop(0)
    psi = out.pop(0) if t else jnp.zeros((n, 0), dtype)
    psi_quad = out.pop(0) if q else jnp.zeros((n, 0, 4), dtype)
    return phi, psi, psi_quad


def quad_corner_stretch(rest: Float[Array, "c 3"], deformed: Float[Array, "c 3"], quads, samples: int = 10):
    """Corner stretch ``sigma_{q,k} = sum b_k sigma_L / |N| / sum b_k sigma_a / |N|`` over a
    ``samples^2`` midpoint grid (FORMULAS.md §6 item 5): ``sigma_L`` is Lipman's conformal
    stretch of the bilinear map, ``sigma_a = |N'| / |N|``. Returns ``(q, 4)``."""
    g = (np.arange(samples) + 0.5) / samples
    u = jnp.asarray(np.repeat(g, samples))[None, :]
    v = jnp.asarray(np.tile(g, samples))[None, :]
    qr = tuple(soa(rest[quads[:, k]][:, None, :]) for k in range(4))
    qd = tuple(soa(deformed[quads[:, k]][:, None, :]) for k in range(4))
    ru, rv = _tangents(qr, u, v)
    du, dv = _tangents(qd, u, v)
    nr = vcross(ru, rv)
    nd = vcross(du, dv)
    nr2 = vdot(nr, nr)
    num = vdot(du, du) * vdot(rv, rv) + vdot(ru, ru) * vdot(dv, dv) - 2.0 * vdot(du, dv) * vdot(ru, rv)
    sigma_l = safe_sqrt(num / (2.0 * nr2))
    norm_r = safe_sqrt(nr2)
    sigma_a = safe_sqrt(vdot(nd, nd)) / norm_r
    b = ((1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v)
    top = jnp.stack([jnp.sum(bk * sigma_l / norm_r, axis=1) for bk in b], axis=1)
    bottom = jnp.stack([jnp.sum(bk * sigma_a / norm_r, axis=1) for bk in b], axis=1)
    return top / bottom


def qgc_deform(
    phi: Float[ArrayLike, "n c"],
    psi: Float[ArrayLike, "n t"],
    psi_quad: Float[ArrayLike, "n q 4"],
    rest_vertices: Float[ArrayLike, "c 3"],
    deformed_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    quads: Int[ArrayLike, "q 4"],
) -> Float[Array, "n 3"]:
    """``x' = sum phi_i v'_i + sum_t psi_t s_t n'_t + sum_{q,k} psi_{q,k} sigma_{q,k} N'_k``."""
    phi, psi, psi_quad = jnp.asarray(phi), jnp.asarray(psi), jnp.asarray(psi_quad)
    deformed = jnp.asarray(deformed_vertices)
    dtype = jnp.result_type(phi.dtype, deformed.dtype)
    rest = jnp.asarray(rest_vertices).astype(dtype)
    deformed = deformed.astype(dtype)
    triangles = jnp.asarray(triangles, dtype=jnp.int32).reshape(-1, 3)
    quads = jnp.asarray(quads, dtype=jnp.int32).reshape(-1, 4)
    out = phi.astype(dtype) @ deformed
    if triangles.shape[0]:
        scaled = lipman_stretch(rest, deformed, triangles)[:, None] * unit_normals(deformed, triangles)
        out = out + psi.astype(dtype) @ scaled
    if quads.shape[0]:
        corner = quad_corner_stretch(rest, deformed, quads)[:, :, None] * corner_normals(deformed, quads)
        out = out + psi_quad.astype(dtype).reshape(phi.shape[0], -1) @ corner.reshape(-1, 3)
    return out


def _pose(binding, deformed_vertices):
    cage = binding.cage
    return qgc_deform(binding.weights, binding.extra["psi"], binding.extra["psi_quad"], cage.vertices,
                      deformed_vertices, cage.triangles, cage.quads)  # fmt: skip


register(Method.of(
    qgc, "qgc", "Green coordinates for tri-quad cages: per-corner quad terms, exact identity reproduction",
    "Thiery & Boubekeur 2022 (QGC); global projection of Xiao & Chen 2025",
    MethodProperties.of("linear_precision pointwise normal_control", "tri-quad", "C-inf"),
    outputs=("weights", "psi", "psi_quad"), pose=_pose, options=pointwise_options(),
))  # fmt: skip
