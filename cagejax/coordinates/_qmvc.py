"""Mean value coordinates for tri-quad cages with bilinear quads (Thiery, Memari, Boubekeur 2018).

Triangles contribute their closed-form mean value coordinates (`mvc`). A bilinear quad
``q(u, v) = (1-u)(1-v) q0 + u(1-v) q1 + uv q2 + (1-u)v q3`` contributes weights ``w`` (4,) with
``sum_k w_k e_k = m_q`` (``e_k = q_k - x``, ``m_q`` the mean vector of the spherical quad bounded
by the four great arcs). The solutions form the line ``w0 + lambda nu``: ``w0`` is the
minimum-norm solution and ``nu`` spans the null space of ``[e0 e1 e2 e3]`` (its entries are
3x3 determinants of the ``e_k``). The coefficient ``lambda`` is estimated from a Riemann sum
``I`` of the exact MVC integral over the patch, on a tensor grid graded toward the point's
projection on the patch, as ``lambda = (I . nu) |w0|^2 / (|nu|^2 (I . w0))`` (Thiery et al.
2018, Sec. 4; the "norm-corrected" estimate of the reference implementation). Identity
reproduction is exact by construction, whatever the quality of ``lambda``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._errors import CagejaxError
from .._numerics import bbox_diagonal, safe_div, safe_sqrt, vcross, vdot, vsub
from .._registry import Method, MethodProperties, pointwise_options, positive_int, register
from ._kernels import (
    FaceGroup,
    arc_scale,
    bilinear_basis,
    closest_on_segment,
    face_barycentric,
    frame_offsets,
    in_frame,
    keep_or_axis,
    normalized,
    pointwise,
    snap_to_vertex,
    triangle_set,
    view_frame,
)
from ._mvc import SMALL_ANGLE, triangle_weights
from ._sbc import gnomonic, short_arc_mean_terms

DEFAULT_SAMPLES = 4  # the reference's "SAMPLING FOR SUBMISSION": 2n+1 = 9 nodes per axis


def _vscale(s, a):
    return s * a[0], s * a[1], s * a[2]


def _vadd(*vs):
    return tuple(sum(v[j] for v in vs) for j in range(3))


class QuadSet(FaceGroup):
    """`FaceGroup` of the quads with the bilinear corner normals ``d_u q x d_v q``."""

    def __init__(self, vertices: Float[Array, "c 3"], quads: Int[Array, "q 4"]):
        super().__init__(vertices, quads)
        q = self.corners
        # corner normals (q_{k+1} - q_k) x (q_{k-1} - q_k) = d_u q x d_v q at the corners
        self.corner_normals = tuple(
            vcross(vsub(q[(k + 1) % 4], q[k]), vsub(q[(k - 1) % 4], q[k])) for k in range(4)
        )
        self.mean_normal = _vadd(*self.corner_normals)
        nl = safe_sqrt(vdot(self.mean_normal, self.mean_normal))
        self.mean_normal_len = jnp.where(nl > 0, nl, 1.0)


def _patch_point(e, u, v):
    """``q(u, v) - x`` from the corner offsets ``e_k = q_k - x``."""
    b = bilinear_basis(u, v)
    return _vadd(*(_vscale(b[k], e[k]) for k in range(4)))


def line_patch_params(e, direction):
    """Parameters ``(u, v)`` of the two intersections of the line ``x + t * direction`` with the
    bilinear patch (corner offsets ``e_k = q_k - x``), and whether each root is real and finite.

    Projected on two axes orthogonal to the line, ``q(u, v) - x`` must vanish: two bilinear
    equations; eliminating ``u`` gives a quadratic in ``v``, solved in the cancellation-free
    form (one root ``c / q``, the other ``q / a``).
    """
    dl = safe_sqrt(vdot(direction, direction))
    d = tuple(safe_div(c, dl) for c in direction)
    # a helper axis not parallel to d (the solution does not depend on the choice)
    use_x = jnp.abs(d[0]) < 0.6
    ref = (jnp.where(use_x, 1.0, 0.0), jnp.where(use_x, 0.0, 1.0), jnp.zeros_like(d[0]))
    a1 = vcross(d, ref)
    a1 = tuple(safe_div(c, safe_sqrt(vdot(a1, a1))) for c in a1)
    a2 = vcross(d, a1)
    twist = _vadd(e[0], _vscale(-1.0, e[1]), e[2], _vscale(-1.0, e[3]))
    coef = []
    for axis in (a1, a2):
        coef.append((vdot(axis, e[0]), vdot(axis, vsub(e[1], e[0])), vdot(axis, vsub(e[3], e[0])),
                     vdot(axis, twist)))  # fmt: skip
    (A1, B1, C1, D1), (A2, B2, C2, D2) = coef
    qa = C2 * D1 - D2 * C1
    qb = A2 * D1 + C2 * B1 - B2 * C1 - D2 * A1
    qc = A2 * B1 - B2 * A1
    disc = qb * qb - 4.0 * qa * qc
    real = disc >= 0
    sq = safe_sqrt(jnp.maximum(disc, 0.0))
    half = -0.5 * (qb + jnp.where(qb >= 0, sq, -sq))
    roots, ok = [], []
    for num, den in ((half, qa), (qc, half)):
        roots.append(safe_div(num, den))
        ok.append(real & (den != 0))
    out = []
    for v in roots:
        den1 = B1 + D1 * v
        den2 = B2 + D2 * v
        first = jnp.abs(den1) >= jnp.abs(den2)
        u = jnp.where(first, safe_div(-(A1 + C1 * v), den1), safe_div(-(A2 + C2 * v), den2))
        out.append((u, v))
    return out, ok


def smooth_projection(e, mean_vec):
    """Parameters ``(u_c, v_c)`` in ``[0, 1]^2`` of the point of the patch seen along the quad's
    mean vector (Thiery et al. 2018, Sec. 4.3): the intersection of the line through ``x`` along
    ``m_q`` with the patch closest to the patch centre, clamped to the unit square."""
    (p1, p2), (ok1, ok2) = line_patch_params(e, mean_vec)

    def score(p, ok):
        return jnp.where(ok, (p[0] - 0.5) ** 2 + (p[1] - 0.5) ** 2, jnp.inf)

    s1, s2 = score(p1, ok1), score(p2, ok2)
    first = s1 <= s2
    u = jnp.where(first, p1[0], p2[0])
    v = jnp.where(first, p1[1], p2[1])
    none = ~(ok1 | ok2)
    return jnp.clip(jnp.where(none, 0.5, u), 0.0, 1.0), jnp.clip(jnp.where(none, 0.5, v), 0.0, 1.0)


def _graded_nodes(c, n: int):
    """``2n + 1`` nodes per entry of ``c`` (q,), uniform on ``[0, c]`` and on ``[c, 1]``, with
    trapezoid weights."""
    s = jnp.linspace(0.0, 1.0, n + 1, dtype=c.dtype)
    left = c[:, None] * s[None, :]  # (q, n+1)
    right = c[:, None] + (1.0 - c[:, None]) * s[None, 1:]
    nodes = jnp.concatenate([left, right], axis=-1)  # (..., 2n+1)
    gaps = nodes[..., 1:] - nodes[..., :-1]
    zero = jnp.zeros_like(nodes[..., :1])
    weights = 0.5 * (jnp.concatenate([zero, gaps], axis=-1) + jnp.concatenate([gaps, zero], axis=-1))
    return nodes, weights


def _quad_weights(x, quads: QuadSet, n_samples: int, tol, diag):
    """Per-quad, per-corner weights (unnormalized MVC contributions), on-patch flags and the
    bilinear weights of the on-patch points."""
    # offsets e_k = q_k - x in a view frame along e_0 (`view_frame`): their components across
    # it come from the quad's edges, so far points keep full relative accuracy
    frame, d0 = view_frame(vsub(quads.corners[0], x))
    e = tuple(frame_offsets(frame, d0, vsub(c, quads.corners[0])) for c in quads.corners)
    corner_normals = tuple(in_frame(frame, n) for n in quads.corner_normals)
    pair = {(a, b): vcross(e[a], e[b]) for a in range(4) for b in range(a + 1, 4)}

    def cr(a, b):
        return pair[(a, b)] if a < b else _vscale(-1.0, pair[(b, a)])

    # quad mean vector: sum of the arcs' theta_k / 2 * unit(e_k x e_{k+1})
    mean = (0.0, 0.0, 0.0)
    theta = []
    for k in range(4):
        n_k = cr(k, (k + 1) % 4)
        scale, _, theta_k = arc_scale(n_k, vdot(e[k], e[(k + 1) % 4]))
        mean = _vadd(mean, _vscale(scale, n_k))
        theta.append(theta_k)
    # quads seen under small angles (far from x): the cancellation-free form
    short = (e[1][0] > 0) & (e[2][0] > 0) & (e[3][0] > 0) & (d0 > 0)
    for theta_k in theta:
        short = short & (theta_k < SMALL_ANGLE)
    gno = [gnomonic(keep_or_axis(short, ek)) for ek in e]
    far = (0.0, 0.0, 0.0)
    for k in range(4):
        far = _vadd(far, short_arc_mean_terms(*gno[k], *gno[(k + 1) % 4], theta[k]))
    mean = tuple(jnp.where(short, f, m) for f, m in zip(far, mean, strict=True))

    # D_j = det of the columns other than j (in order); nu = (-D0, D1, -D2, D3) spans the null space
    w0_num = [0.0] * 4
    dets = []
    for j in range(4):
        a, b, c = (k for k in range(4) if k != j)
        det_j = vdot(e[a], cr(b, c))
        dets.append(det_j)
        # Cramer's solution with w_j = 0, times D_j^2: sum_j D_j^2 s^(j) / sum D_j^2 is the
        # minimum-norm solution (it is orthogonal to nu)
        w0_num[a] = w0_num[a] + det_j * vdot(mean, cr(b, c))
        w0_num[b] = w0_num[b] - det_j * vdot(mean, cr(a, c))
        w0_num[c] = w0_num[c] + det_j * vdot(mean, cr(a, b))
    nu = (-dets[0], dets[1], -dets[2], dets[3])
    nu_sq = sum(d * d for d in dets)
    w0 = [safe_div(num, nu_sq) for num in w0_num]

    # Riemann sum of the MVC integral over the patch, graded toward the projection
    uc, vc = smooth_projection(e, mean)
    un, uw = _graded_nodes(uc, n_samples)  # (q, m)
    vn, vw = _graded_nodes(vc, n_samples)
    uu, vv = un[:, :, None], vn[:, None, :]  # (q, m, 1), (q, 1, m)
    b = bilinear_basis(uu, vv)
    ek = tuple(tuple(c[:, None, None] for c in ei) for ei in e)
    nk = tuple(tuple(c[:, None, None] for c in ni) for ni in corner_normals)
    r = _vadd(*(_vscale(b[k], ek[k]) for k in range(4)))
    normal = _vadd(*(_vscale(b[k], nk[k]) for k in range(4)))
    r_sq = vdot(r, r)
    density = safe_div(vdot(r, normal), r_sq * r_sq) * uw[:, :, None] * vw[:, None, :]
    integral = [jnp.sum(b[k] * density, axis=(1, 2)) for k in range(4)]
    i_nu = sum(i * n for i, n in zip(integral, nu, strict=True))
    i_w0 = sum(i * w for i, w in zip(integral, w0, strict=True))
    w0_sq = sum(w * w for w in w0)
    lam = safe_div(i_nu * w0_sq, nu_sq * i_w0)
    weights = [w0[k] + lam * nu[k] for k in range(4)]

    # on the patch: project along the mean normal and check the distance
    params, oks = line_patch_params(e, in_frame(frame, quads.mean_normal))
    on_patch = jnp.zeros(uc.shape, dtype=bool)
    best_u, best_v = uc, vc
    best_dist = jnp.full(uc.shape, jnp.inf, dtype=uc.dtype)
    slack = 1e2 * tol.rel  # on the patch up to rounding of the parameters
    for (pu, pv), ok in zip(params, oks, strict=True):
        inside = ok & (pu >= -slack) & (pu <= 1 + slack) & (pv >= -slack) & (pv <= 1 + slack)
        off = _patch_point(e, pu, pv)
        dist = safe_sqrt(vdot(off, off))
        better = inside & (dist < best_dist)
        best_dist = jnp.where(better, dist, best_dist)
        best_u = jnp.where(better, pu, best_u)
        best_v = jnp.where(better, pv, best_v)
    on_patch = best_dist <= tol.rel * diag
    patch_b = bilinear_basis(jnp.clip(best_u, 0.0, 1.0), jnp.clip(best_v, 0.0, 1.0))

    # near the plane of a (nearly) planar quad but outside it: the contribution is
    # O(height / distance) and the closed form evaluates it as 0 / 0
    height = 2.0 * safe_sqrt(nu_sq) / quads.mean_normal_len
    seg = []
    for k in range(4):
        closest, _ = closest_on_segment(e[k], vsub(e[(k + 1) % 4], e[k]), quads.edge_len_sq[k])
        seg.append(safe_sqrt(vdot(closest, closest)))
    beyond = jnp.minimum(jnp.minimum(seg[0], seg[1]), jnp.minimum(seg[2], seg[3]))
    skip = (~on_patch) & (height <= tol.plane * beyond)
    weights = [jnp.where(skip | on_patch, 0.0, w) for w in weights]
    return weights, on_patch, patch_b


def _qmvc_point(x, data, tol):
    tris, quads, n_samples, vertices, diag = data
    c = vertices.shape[0]
    w = jnp.zeros((c,), dtype=vertices.dtype)
    snapped = jnp.zeros((c,), dtype=vertices.dtype)
    is_snapped = jnp.array(False)
    if quads is not None:
        qw, on_patch, patch_b = _quad_weights(x, quads, n_samples, tol, diag)
        w = w + jnp.concatenate(qw) @ quads.incidence
        qi = jnp.argmax(on_patch)
        one_hot = jax.nn.one_hot(quads.faces[qi], c, dtype=w.dtype)
        snapped = jnp.stack([pb[qi] for pb in patch_b]) @ one_hot
        is_snapped = jnp.any(on_patch)
    if tris is not None:
        contrib, on_face, bary = triangle_weights(x, tris, tol)
        w = w + jnp.concatenate(contrib) @ tris.incidence
        snapped = jnp.where(jnp.any(on_face), face_barycentric(on_face, bary, tris, w.dtype), snapped)
        is_snapped = is_snapped | jnp.any(on_face)
    weights = jnp.where(is_snapped, snapped, normalized(w))
    return snap_to_vertex(x, weights, vertices, tol.rel * diag)[0]


def _prepare(vertices, faces, tol, *, n_samples: int):
    triangles, quads = faces
    tri = None if triangles is None else jnp.asarray(triangles, dtype=jnp.int32).reshape(-1, 3)
    qd = None if quads is None else jnp.asarray(quads, dtype=jnp.int32).reshape(-1, 4)
    tris = triangle_set(vertices, tri) if tri is not None and tri.shape[0] else None
    quadset = QuadSet(vertices, qd) if qd is not None and qd.shape[0] else None
    if tris is None and quadset is None:
        raise CagejaxError("qmvc needs at least one triangle or quad")
    m = 2 * n_samples + 1
    work = (0 if tri is None else tri.shape[0]) + (0 if qd is None else qd.shape[0] * (m * m + 8))
    diag = tris.diag if tris is not None else bbox_diagonal(vertices)
    return (tris, quadset, n_samples, vertices, diag), work


def qmvc(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"] | None,
    quads: Int[ArrayLike, "q 4"] | None,
    *,
    n_samples: int = DEFAULT_SAMPLES,
    eps: float | None = None,
    batch_size: int | None = None,
) -> Float[Array, "n c"]:
    """Mean value coordinates for tri-quad cages with bilinear (possibly non-planar) quads.

    Thiery, Memari, Boubekeur 2018, "Mean value coordinates for quad cages in 3D" (Sec. 4):
    closed-form null-space decomposition of each quad's mean vector, with the null-space
    coefficient from a graded Riemann sum of the MVC integral over the bilinear patch.
    On triangle-only cages this is `mvc`.

    **Arguments:**

    - `points`: `(n, 3)` query points, inside or outside the cage.
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `triangles`: `(t, 3)` outward triangles, or `None`.
    - `quads`: `(q, 4)` outward quads `(q0, q1, q2, q3)`, or `None`.
    - `n_samples`: the Riemann sum uses `2 n_samples + 1` nodes per patch axis (default 4, as in
      the paper); more samples approach the exact MVC integral over the bilinear patch.
    - `eps`: snapping tolerance relative to the bounding-box diagonal: points this close to a
      vertex, a triangle or a quad patch get its Kronecker delta, barycentric or bilinear
      coordinates. Default `1e3 * machine epsilon` of the dtype.
    - `batch_size`: points evaluated at once.

    **Returns:** `(n, c)` weights; rows sum to 1 and reproduce the points exactly, inside and
    outside the cage.

    Compiled on first call (jitted, options static), vmap-able, differentiable in `points` and
    `cage_vertices`.
    """
    if int(n_samples) != n_samples or int(n_samples) < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples}")
    return pointwise(_qmvc_point, _prepare, points, cage_vertices, (triangles, quads), eps=eps,
                     batch_size=batch_size, n_samples=int(n_samples))  # fmt: skip


register(Method.of(
    qmvc, "qmvc", "Mean value coordinates for tri-quad cages with bilinear (non-planar) quads",
    "Thiery, Memari, Boubekeur 2018",  # not closed form: Riemann-sum estimate of the null-space coefficient
    MethodProperties.of("lagrange linear_precision pointwise exterior", "tri-quad", "C0"),
    options=pointwise_options(n_samples=positive_int(DEFAULT_SAMPLES)),
))  # fmt: skip
