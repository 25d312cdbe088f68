"""Green coordinates for tri-quad cages, QGC (Thiery & Boubekeur 2022).

Each bilinear quad ``q(u, v) = sum_k b_k(u, v) q_k`` has per-corner Dirichlet terms
``phi_{q,k} = int b_k dG1/dn dA`` and Neumann terms ``psi_{q,k} = int b_k (-G1) du dv`` (no area
element: the deformed normal term carries the unnormalized corner normals ``N'_k``):

    x' = sum_i phi_i v'_i + sum_t psi_t s_t n'_t + sum_{q,k} psi_{q,k} sigma_{q,k} N'_k

(docs/formulas.md §6). The quad integrals are evaluated by a quadrature chosen per (point, quad) by
distance, with ``N = q_u x q_v`` and ``r = q(u, v) - x``:

- far quads: a tensor Gauss-Legendre rule of point samples of the smooth integrands
  ``b_k (N . r) / (4 pi |r|^3)`` and ``b_k / (4 pi |r|)``;
- the `_MID_QUADS` next nearest: the same rule on 2 x 2 panels;
- the `_NEAR_QUADS` nearest: polar coordinates around the patch point nearest ``x``, split into
  the four sectors of the parameter square seen from it, with a sinh map of the radius that
  resolves the ``1 / |r|^3`` peak at any height (Johnston & Elliott 2005) and an angular map
  (``tan`` for the double layer, ``sinh`` for the single layer) that absorbs the angular
  peak next to an edge. The double layer of the tangent plane (density ``b_k`` frozen at
  the apex) is subtracted and added back exactly as the solid angles of the four flat
  sectors (Van Oosterom–Strackee).

The nearest quads are found per point from the far rule's sample distances (``top_k``: static
shapes, jit-able). Identity reproduction is then made exact by the least-norm projection of the
coordinate vector onto ``{sum phi_i v_i + sum psi N = x, sum phi = 1}`` (Xiao & Chen 2025,
"global projection"), in a scale-invariant metric. On the cage the double layer takes its
interior limit: the principal value plus the deficit ``1 - sum phi`` shared by the faces and
quads holding the point. Triangles use plain Green coordinates, so on triangle-only cages QGC
are Green coordinates.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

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
from ._green import green_deform, green_face_terms, unit_normals
from ._kernels import on_cage_mask as _on_cage_mask
from ._kernels import pose_inputs, signed_solid_angle_fraction
from ._kernels import triangle_set as face_set

_FOUR_PI = 4.0 * np.pi
_FAR_NODES = 8  # Gauss-Legendre nodes per axis of a far quad
_MID_PANELS = 2  # a mid quad: _MID_PANELS^2 panels of _FAR_NODES^2 nodes
_NEAR_QUADS = 4  # quads per point under the polar rule
_MID_QUADS = 8  # next nearest quads under the panel rule
_DOUBLE_NODES = (8, 8)  # (angular, radial) nodes per sector, double layer
_SINGLE_NODES = (6, 8)  # the same, single layer
_RADIAL_STRETCH = 1e4  # the radial map resolves heights down to 1e-4 of a ray's length
_PROJECTION_STEPS = 6
# the parameter square's edges, counter-clockwise: start corner and direction
_EDGE_START = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
_EDGE_DIR = np.roll(_EDGE_START, -1, axis=0) - _EDGE_START


def _gauss(n: int):
    """Gauss-Legendre nodes and weights on [0, 1]."""
    g, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (g + 1.0), 0.5 * w


def _tensor_rule(n: int, panels: int):
    """Tensor Gauss-Legendre rule on the unit square split into ``panels^2`` squares:
    nodes ``u, v`` and weights, each ``(m,)``."""
    g, w = _gauss(n)
    nodes = ((np.arange(panels)[:, None] + g[None, :]) / panels).reshape(-1)
    u, v = np.meshgrid(nodes, nodes, indexing="ij")
    weights = np.tile(w / panels, panels)
    return u.reshape(-1), v.reshape(-1), np.outer(weights, weights).reshape(-1)


def _basis(u, v):
    return (1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v


def _combine(b, corners):
    """``sum_k b_k c_k`` for SoA corner vectors ``c_k``."""
    return tuple(sum(b[k] * corners[k][j] for k in range(4)) for j in range(3))


def _tangents(qc, u, v):
    du = tuple((1 - v) * (qc[1][j] - qc[0][j]) + v * (qc[2][j] - qc[3][j]) for j in range(3))
    dv = tuple((1 - u) * (qc[3][j] - qc[0][j]) + u * (qc[2][j] - qc[1][j]) for j in range(3))
    return du, dv


def _inverse_norm(sq):
    return jnp.where(sq > 0, jax.lax.rsqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def _expand(a, ndim: int):
    return a.reshape(a.shape + (1,) * (ndim - a.ndim))


def _layers(r, normal, weights):
    """Point samples ``w (N . r) / (4 pi |r|^3)`` and ``w / (4 pi |r|)``."""
    inv = _inverse_norm(vdot(r, r))
    single = weights * inv / _FOUR_PI
    return single * vdot(normal, r) * inv * inv, single


def _tensor_terms(e, normals, rule):
    """``(phi, psi)`` ``(m, 4)`` of the quads with corner offsets ``e_k = q_k - x`` (SoA ``(m,)``)
    by a tensor rule ``(u, v, weights)``."""
    u, v, w = (np.asarray(a)[None, :] for a in rule)
    b = _basis(u, v)
    col = [tuple(c[:, None] for c in corner) for corner in e]
    ncol = [tuple(c[:, None] for c in corner) for corner in normals]
    double, single = _layers(_combine(b, col), _combine(b, ncol), w)
    basis = np.stack(b, axis=-1)[0]
    return double @ basis, single @ basis


def _project(e):
    """Parameters in the unit square of the patch point nearest ``x`` (offsets ``e_k``): clamped
    Gauss-Newton steps from the centre (a fixed number: a smooth map of ``x``)."""
    u = jnp.full_like(e[0][0], 0.5)
    v = jnp.full_like(e[0][0], 0.5)
    for _ in range(_PROJECTION_STEPS):
        s = _combine(_basis(u, v), e)
        du, dv = _tangents(e, u, v)
        a, b, c = vdot(du, du), vdot(du, dv), vdot(dv, dv)
        g1, g2 = vdot(du, s), vdot(dv, s)
        det = a * c - b * b
        u = jnp.clip(u - safe_div(c * g1 - b * g2, det), 0.0, 1.0)
        v = jnp.clip(v - safe_div(a * g2 - b * g1, det), 0.0, 1.0)
    return u, v


def _sector_samples(geometry, nodes, angular: str):
    """Polar nodes of the four sectors ``(apex, S_i, S_i+1)`` of the parameter square, each
    array ``(k, 4, angular, radial)``: the parameters ``(u, v)``, ``rho``, the tangent image
    ``J w`` of the ray ``w`` (apex to edge point) and the weights of ``du dv``.

    Along each edge ``t = t* + width tan(theta)`` (or ``width sinh(theta)``), ``t*`` the edge
    point nearest the apex in the tangent metric, ``width^2 = (gap^2 + h^2) / |J e|^2``; along
    each ray ``rho = sinh(S tau) / sinh(S)``, ``S = asinh(|J w| / h)``. Both are exact
    substitutions for any parameter values; these make the flat-patch integrands smooth."""
    uc, vc, qu, qv, w0u, w0v, area2, t_star, width, h = geometry
    (gt, wt), (gs, ws) = _gauss(nodes[0]), _gauss(nodes[1])
    forward, backward, slope = {
        "tan": (jnp.arctan, jnp.tan, lambda a, s: 1.0 + s * s),
        "sinh": (jnp.arcsinh, jnp.sinh, lambda a, s: jnp.cosh(a)),
    }[angular]
    lo = forward(-t_star / width)
    hi = forward((1.0 - t_star) / width)
    span = (hi - lo)[..., None]
    ang = lo[..., None] + span * gt.reshape(1, 1, -1)
    s = backward(ang)
    t = t_star[..., None] + width[..., None] * s
    dt = span * wt.reshape(1, 1, -1) * width[..., None] * slope(ang, s)
    eu, ev = (_EDGE_DIR[None, :, i, None] for i in range(2))
    wu, wv = w0u[..., None] + t * eu, w0v[..., None] + t * ev
    jw = tuple(wu * qu[j][:, None, None] + wv * qv[j][:, None, None] for j in range(3))
    a = safe_sqrt(vdot(jw, jw))
    hk = h[:, None, None]
    stretch = jnp.arcsinh(safe_div(a, jnp.maximum(hk, a / _RADIAL_STRETCH)))
    stretch = jnp.maximum(stretch, 1e-3)[..., None]
    tau = gs.reshape(1, 1, 1, -1)
    rho = jnp.sinh(stretch * tau) / jnp.sinh(stretch)
    drho = stretch * jnp.cosh(stretch * tau) / jnp.sinh(stretch) * ws.reshape(1, 1, 1, -1)
    weight = area2[..., None, None] * dt[..., None] * drho * rho
    pu = uc[:, None, None, None] + rho * wu[..., None]
    pv = vc[:, None, None, None] + rho * wv[..., None]
    return pu, pv, rho, tuple(c[..., None] for c in jw), weight


def _near_terms(e, normals, tol):
    """``(phi, psi)`` ``(k, 4)`` of quads near the point by the polar rule (module docstring),
    with whether the point is on each patch (within ``tol``; then ``phi`` is the principal
    value) and the bilinear weights ``(k, 4)`` of the apex."""
    uc, vc = _project(e)
    bc = _basis(uc, vc)
    d = _combine(bc, e)  # apex - x
    h2 = vdot(d, d)
    h = safe_sqrt(h2)
    qu, qv = _tangents(e, uc, vc)
    on = h <= tol
    lift = jnp.where(on, 0.0, vdot(vcross(qu, qv), d))  # N . (apex - x) of the tangent plane

    def col(a):
        return a[:, None]

    w0u, w0v = _EDGE_START[None, :, 0] - col(uc), _EDGE_START[None, :, 1] - col(vc)  # (k, 4)
    eu, ev = _EDGE_DIR[None, :, 0], _EDGE_DIR[None, :, 1]
    area2 = jnp.abs(w0u * ev - w0v * eu)
    jw0 = tuple(w0u * col(qu[j]) + w0v * col(qv[j]) for j in range(3))
    je = tuple(eu * col(qu[j]) + ev * col(qv[j]) for j in range(3))
    # the tangent plane's double layer with the density frozen at the apex: flat sectors
    p0 = tuple(col(c) for c in d)
    p1 = tuple(p0[j] + jw0[j] for j in range(3))
    p2 = tuple(p1[j] + je[j] for j in range(3))
    flat, _ = signed_solid_angle_fraction((p0, p1, p2), [safe_sqrt(vdot(p, p)) for p in (p0, p1, p2)])
    flat = jnp.where(on, 0.0, jnp.sum(flat, axis=1))
    alpha, beta, gamma = vdot(je, je), vdot(je, jw0), vdot(jw0, jw0)
    t_star = -safe_div(beta, alpha)
    gap = jnp.maximum(gamma + beta * t_star, 0.0)
    width = jnp.maximum(safe_sqrt(safe_div(gap + col(h2), alpha)), 1e-12)
    geometry = (uc, vc, qu, qv, w0u, w0v, area2, t_star, width, h)

    def corners4(corners):
        return [tuple(c[:, None, None, None] for c in corner) for corner in corners]

    e4 = corners4(e)
    pu, pv, rho, jw, weight = _sector_samples(geometry, _DOUBLE_NODES, "tan")
    b = _basis(pu, pv)
    double, _ = _layers(_combine(b, e4), _combine(b, corners4(normals)), weight)
    r0 = tuple(d[j][:, None, None, None] + rho * jw[j] for j in range(3))
    inv0 = _inverse_norm(vdot(r0, r0))
    flat_sampled = jnp.sum(weight * inv0 * inv0 * inv0, axis=(1, 2, 3)) * lift / _FOUR_PI
    axes = (1, 2, 3)
    phi = jnp.stack([jnp.sum(double * b[k], axis=axes) + (flat - flat_sampled) * bc[k] for k in range(4)], 1)

    pu, pv, _, _, weight = _sector_samples(geometry, _SINGLE_NODES, "sinh")
    b = _basis(pu, pv)
    r = _combine(b, e4)
    single = weight * _inverse_norm(vdot(r, r)) / _FOUR_PI
    psi = jnp.stack([jnp.sum(single * b[k], axis=axes) for k in range(4)], 1)
    return phi, psi, on, jnp.stack(bc, 1)


class _Quads(NamedTuple):
    """Point-independent quad data (SoA): corners and corner normals ``4 x (q,)``, the far
    rule's sample points and normals ``(q, m)``, squared sizes ``(q,)``, corner incidence."""

    corners: tuple
    normals: tuple
    far_points: tuple
    far_normals: tuple
    size2: Array
    incidence: Array


_FAR_RULE = _tensor_rule(_FAR_NODES, 1)
_MID_RULE = _tensor_rule(_FAR_NODES, _MID_PANELS)


def _work_per_quad(q: int) -> int:
    """Samples per point for ``q`` quads (the batch size is set from it)."""
    n_near = min(_NEAR_QUADS, q)
    n_mid = min(_MID_QUADS, q - n_near)
    polar = 4 * (_DOUBLE_NODES[0] * _DOUBLE_NODES[1] + _SINGLE_NODES[0] * _SINGLE_NODES[1])
    return q * _FAR_NODES**2 + n_near * polar + n_mid * (_MID_PANELS * _FAR_NODES) ** 2


def _quad_set(vertices, quads) -> _Quads:
    corners = tuple(soa(vertices[quads[:, k]]) for k in range(4))
    normals = tuple(soa(n) for n in corner_normals(vertices, quads).transpose(1, 0, 2))
    u, v, _ = (np.asarray(a)[None, :] for a in _FAR_RULE)
    b = _basis(u, v)
    far_points = _combine(b, [tuple(c[:, None] for c in corner) for corner in corners])
    far_normals = _combine(b, [tuple(c[:, None] for c in corner) for corner in normals])
    diagonals = (vsub(corners[2], corners[0]), vsub(corners[3], corners[1]))
    size2 = jnp.maximum(*(vdot(dv, dv) for dv in diagonals))
    incidence = jax.nn.one_hot(quads.T.reshape(-1), vertices.shape[0], dtype=vertices.dtype)
    return _Quads(corners, normals, far_points, far_normals, size2, incidence)


def _quad_point_terms(x, quads: _Quads, tol):
    """Per-quad ``(phi, psi)`` ``(q, 4)`` at ``x`` (principal value on the cage), and for the
    near quads their one-hot rows ``(k, q)``, on-patch flags and apex bilinear weights."""
    q = quads.size2.shape[0]
    n_near = min(_NEAR_QUADS, q)
    n_mid = min(_MID_QUADS, q - n_near)
    r = vsub(quads.far_points, x)
    weights = np.asarray(_FAR_RULE[2])[None, :]
    double, single = _layers(r, quads.far_normals, weights)
    basis = np.stack(_basis(*(np.asarray(a) for a in _FAR_RULE[:2])), axis=-1)
    phi_q, psi_q = double @ basis, single @ basis
    # nearest quads by the far rule's sample distances, relative to the quad's size
    key = jnp.min(vdot(r, r), axis=1) / quads.size2
    _, order = jax.lax.top_k(-key, n_near + n_mid)
    e = tuple(vsub(corner, x) for corner in quads.corners)

    def pick(corners, idx):
        return tuple(tuple(c[idx] for c in corner) for corner in corners)

    near = order[:n_near]
    phi_n, psi_n, on, bc = _near_terms(pick(e, near), pick(quads.normals, near), tol)
    rows_n = jax.nn.one_hot(near, q, dtype=phi_q.dtype)
    keep = 1.0 - jnp.sum(rows_n, axis=0)
    extra_phi, extra_psi = rows_n.T @ phi_n, rows_n.T @ psi_n
    if n_mid:
        mid = order[n_near:]
        phi_m, psi_m = _tensor_terms(pick(e, mid), pick(quads.normals, mid), _MID_RULE)
        rows_m = jax.nn.one_hot(mid, q, dtype=phi_q.dtype)
        keep = keep - jnp.sum(rows_m, axis=0)
        extra_phi, extra_psi = extra_phi + rows_m.T @ phi_m, extra_psi + rows_m.T @ psi_m
    phi_q = keep[:, None] * phi_q + extra_phi
    psi_q = keep[:, None] * psi_q + extra_psi
    return phi_q, psi_q, rows_n, on, bc


def corner_normals(vertices: Float[Array, "c 3"], quads: Int[Array, "q 4"]) -> Float[Array, "q 4 3"]:
    """``N_k = (q_{k+1} - q_k) x (q_{k-1} - q_k)``: the bilinear normal ``q_u x q_v`` at corner k."""
    p = vertices[quads]
    corners = [jnp.cross(p[:, (k + 1) % 4] - p[:, k], p[:, (k - 1) % 4] - p[:, k]) for k in range(4)]
    return jnp.stack(corners, axis=1)


def _qgc_point(x, tri_faces, tri_incidence, quads, constraint, scales, c, diag, rel_eps, dtype):
    phi = jnp.zeros((c,), dtype=dtype)
    psi_t = jnp.zeros((0,), dtype=dtype)
    psi_q = jnp.zeros((0, 4), dtype=dtype)
    others = jnp.zeros((), dtype)
    count = jnp.zeros((), dtype)
    if tri_faces is not None:
        et = tuple(vsub(p, x) for p in tri_faces.corners)
        s_t, _ = signed_solid_angle_fraction(et, [safe_sqrt(vdot(ev, ev)) for ev in et])
        on_t, _ = _on_cage_mask(et, tri_faces, vdot(tri_faces.normal, et[0]), diag, rel_eps)
        others = others + jnp.sum(jnp.where(on_t, 0.0, s_t))
        count = count + jnp.sum(on_t.astype(dtype))
    if quads is not None:
        phi_q, psi_q, rows, on_q, bc = _quad_point_terms(x, quads, rel_eps * diag)
        others = others + jnp.sum(phi_q)
        count = count + jnp.sum(on_q.astype(dtype))
    # interior limit on the cage (see green.boundary_sigma): the faces and patches holding the
    # point share the deficit of the principal value
    share = safe_div(1.0 - others, count)
    if tri_faces is not None:
        sigma_t = jnp.where(on_t, share, s_t)
        _, phi_t, psi_t, _, _, _, _ = green_face_terms(et, tri_faces, sigma_override=sigma_t)
        phi = phi + jnp.concatenate(phi_t) @ tri_incidence
    if quads is not None:
        phi_q = phi_q + rows.T @ (jnp.where(on_q, share, 0.0)[:, None] * bc)
        phi = phi + phi_q.T.reshape(-1) @ quads.incidence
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

    Quads by the distance-adapted quadrature described in the module docstring (docs/formulas.md §6),
    triangles by the Green closed form; identity reproduction and ``sum phi = 1`` are made
    exact inside by a least-norm projection. Deform with `qgc_deform`.

    **Arguments:**

    - `points`: `(n, 3)` query points (inside the cage; outside the coordinates are the raw
      exterior values, which reproduce 0).
    - `cage_vertices`: `(c, 3)`; `triangles`: `(t, 3)`; `quads`: `(q, 4)`, outward-oriented.
    - `eps`: on-cage tolerance relative to the cage's bounding-box diagonal.
    - `batch_size`: points evaluated at once; memory is `O(batch_size * (t + 64 q))`.

    **Returns:** `(phi (n, c), psi (n, t), psi_quad (n, q, 4))`. Piecewise smooth in the points,
    not C-inf: the rule of a quad changes where the nearest-quad ranking does (small jumps, not seen
    above 1e-5 along a sampled segment of a 54-quad box) and the nearest patch point is clamped to
    the parameter square. Compiled on first call (jitted, options static).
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
    quad_set = _quad_set(vertices, quads) if q else None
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
        return _qgc_point(x, tri_faces, tri_incidence, quad_set, constraint, scales, c, diag, rel_eps, dtype)

    out = list(map_points(kernel, points, batch_size=batch_size, work_per_point=4 * t + _work_per_quad(q)))
    n = points.shape[0]
    phi = out.pop(0)
    psi = out.pop(0) if t else jnp.zeros((n, 0), dtype)
    psi_quad = out.pop(0) if q else jnp.zeros((n, 0, 4), dtype)
    return phi, psi, psi_quad


def quad_corner_stretch(rest: Float[Array, "c 3"], deformed: Float[Array, "c 3"], quads, samples: int = 10):
    """Corner stretch ``sigma_{q,k} = sum b_k sigma_L / |N| / sum b_k sigma_a / |N|`` over a
    ``samples^2`` midpoint grid (docs/formulas.md §6 item 5): ``sigma_L`` is Lipman's conformal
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
    (phi, psi, psi_quad), rest, deformed = pose_inputs((phi, psi, psi_quad), rest_vertices, deformed_vertices)
    out = green_deform(phi, psi, rest, deformed, jnp.asarray(triangles, dtype=jnp.int32).reshape(-1, 3))
    quads = jnp.asarray(quads, dtype=jnp.int32).reshape(-1, 4)
    if quads.shape[0]:
        corner = quad_corner_stretch(rest, deformed, quads)[:, :, None] * corner_normals(deformed, quads)
        out = out + psi_quad.reshape(phi.shape[0], -1) @ corner.reshape(-1, 3)
    return out


def _pose(binding, deformed_vertices):
    cage = binding.cage
    return qgc_deform(binding.weights, binding.extra["psi"], binding.extra["psi_quad"], cage.vertices,
                      deformed_vertices, cage.triangles, cage.quads)  # fmt: skip


register(Method.of(
    qgc, "qgc", "Green coordinates for tri-quad cages: per-corner quad terms, exact identity reproduction",
    "Thiery & Boubekeur 2022 (QGC); global projection of Xiao & Chen 2025",
    MethodProperties.of("linear_precision pointwise normal_control", "tri-quad", "piecewise C-inf"),
    outputs=("weights", "psi", "psi_quad"), pose=_pose, options=pointwise_options(),
))  # fmt: skip
