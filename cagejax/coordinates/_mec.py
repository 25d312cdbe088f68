"""Maximum entropy coordinates (Hormann & Sukumar 2008) with a face-distance prior.

``lambda = argmax -sum_i lambda_i log(lambda_i / m_i)`` subject to ``sum lambda = 1`` and
``sum lambda_i v_i = x``. The dual is the convex ``F(xi) = log sum_i m_i exp(-xi . v~_i)``
(``v~_i = (v_i - x) / diag``), minimised by damped Newton; ``lambda_i = m_i exp(-xi* . v~_i) / Z``.

Prior (MEC-1; 3D analogue of Hormann & Sukumar's edge prior): per face
``rho_f(x) = sum_k A(x, p_k, p_{k+1}) - A_f`` and ``m_i ∝ 1 / prod_{f ∋ i} rho_f(x)``. For a
polygon, ``A_f`` is the norm of its vector area ``(1/2) sum_k p_k x p_{k+1}``, so
``rho_f >= |sum_k (x - p_k) x (x - p_{k+1})| / 2 - A_f = 0`` by the triangle inequality, with
equality exactly on the closed face when the face is planar and convex (triangles, planar
quads and planar convex polygons): the prior is positive inside and vanishes on the face, which
gives the Lagrange property.
"""

from __future__ import annotations

from collections.abc import Sequence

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
    vcross,
    vdot,
    vsub,
)
from .._registry import BATCH_SIZE, EPS, Method, MethodProperties, Option, register
from ._newton import NewtonConfig, newton_solve

# Directions of a regular tetrahedron (sum 0): a well-posed dummy problem for the points whose
# coordinates come from a face or vertex, so the discarded Newton branch stays finite.
_TETRA = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]]) / np.sqrt(3.0)


def dummy_directions(c: int, dtype) -> Array:
    return jnp.asarray(np.resize(_TETRA, (c, 3)), dtype=dtype)


class FaceGroup:
    """Faces of one arity ``k`` in structure-of-arrays layout (fields are tuples of ``(f,)``)."""

    def __init__(self, vertices: Float[Array, "c 3"], faces: Int[Array, "f k"]):
        self.faces = faces
        self.k = faces.shape[1]
        corners = vertices[faces]  # (f, k, 3)
        self.corners = [soa(corners[:, j]) for j in range(self.k)]
        area_vec = [0.0, 0.0, 0.0]
        for j in range(self.k):
            cr = vcross(self.corners[j], self.corners[(j + 1) % self.k])
            area_vec = [area_vec[a] + 0.5 * cr[a] for a in range(3)]
        area = safe_sqrt(vdot(area_vec, area_vec))
        self.area = jnp.where(area > 0, area, 1.0)  # degenerate faces are rejected upstream
        self.normal = tuple(a / self.area for a in area_vec)
        self.edge_len = []
        for j in range(self.k):
            d = vsub(self.corners[(j + 1) % self.k], self.corners[j])
            length = safe_sqrt(vdot(d, d))
            self.edge_len.append(jnp.where(length > 0, length, 1.0))
        self.incidence = sum(jax.nn.one_hot(faces[:, j], vertices.shape[0], dtype=vertices.dtype) for j in range(self.k))


def _rho_and_face(x, g: FaceGroup, eps_len):
    """``rho_f(x)`` for every face of the group (cancellation-free), the on-face mask and the
    face coordinates of ``x`` (barycentric / bilinear / fan-barycentric) as ``k`` ``(f,)`` arrays."""
    k = g.k
    n = g.normal
    e = [vsub(p, x) for p in g.corners]
    rho = 0.0
    s = []  # signed areas of (x, p_j, p_{j+1}) projected on the face plane
    for j in range(k):
        nj = vcross(e[j], e[(j + 1) % k])
        nn = vdot(nj, n)
        norm_j = safe_sqrt(vdot(nj, nj))
        tangential = vsub(nj, tuple(nn * a for a in n))
        t_sq = vdot(tangential, tangential)
        # |N| - N.n without cancellation: |N_t|^2 / (|N| + N.n) when N.n > 0
        pos = nn > 0
        diff = jnp.where(pos, t_sq / jnp.where(pos, norm_j + nn, 1.0), norm_j - nn)
        rho = rho + 0.5 * diff
        s.append(0.5 * nn)
    height = jnp.max(jnp.stack([jnp.abs(vdot(ej, n)) for ej in e]), axis=0)
    inside = jnp.all(jnp.stack([s[j] >= -0.5 * eps_len * g.edge_len[j] for j in range(k)]), axis=0)
    on_face = inside & (height <= eps_len)
    if k == 3:
        coords = [jnp.maximum(s[(j + 1) % 3], 0.0) for j in range(3)]
    elif k == 4:
        coords = _inverse_bilinear(x, g, e, n)
    else:
        coords = _fan_barycentric(g, e, n, s, eps_len)
    total = sum(coords)
    coords = [safe_div(c, total) for c in coords]
    return rho, on_face, coords


def _cross_n(a, b, n):
    return vdot(vcross(a, b), n)


def _inverse_bilinear(x, g: FaceGroup, e, n):
    """Bilinear coordinates ``((1-u)(1-v), u(1-v), uv, (1-u)v)`` of ``x`` in a planar quad."""
    q0, q1, q2, q3 = g.corners
    ee = vsub(q1, q0)
    ff = vsub(q3, q0)
    gg = tuple(q0[a] - q1[a] + q2[a] - q3[a] for a in range(3))
    hh = tuple(-c for c in e[0])  # x - q0
    k2 = _cross_n(gg, ff, n)
    k1 = _cross_n(ee, ff, n) + _cross_n(hh, gg, n)
    k0 = _cross_n(hh, ee, n)
    disc = safe_sqrt(jnp.maximum(k1 * k1 - 4.0 * k0 * k2, 0.0))
    q = -0.5 * (k1 + jnp.where(k1 >= 0, disc, -disc))
    v1 = safe_div(k0, q)  # the root that stays finite for parallelograms (k2 = 0)
    v2 = safe_div(q, k2)
    use2 = (k2 != 0) & (jnp.abs(v2 - 0.5) < jnp.abs(v1 - 0.5))
    v = jnp.clip(jnp.where(use2, v2, v1), 0.0, 1.0)
    base = tuple(ee[a] + v * gg[a] for a in range(3))
    rest = tuple(hh[a] - v * ff[a] for a in range(3))
    u = jnp.clip(safe_div(vdot(rest, base), vdot(base, base)), 0.0, 1.0)
    return [(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v]


def _fan_barycentric(g: FaceGroup, e, n, s, eps_len):
    """Barycentric coordinates in the first fan triangle ``(p_0, p_j, p_{j+1})`` containing ``x``."""
    k = g.k
    coords = [jnp.zeros_like(s[0]) for _ in range(k)]
    found = jnp.zeros(s[0].shape, bool)
    for j in range(1, k - 1):
        a0 = s[j]  # (x, p_j, p_{j+1})
        aj = 0.5 * _cross_n(e[j + 1], e[0], n)  # (x, p_{j+1}, p_0)
        aj1 = 0.5 * _cross_n(e[0], e[j], n)  # (x, p_0, p_j)
        tol = -eps_len * jnp.maximum(g.edge_len[0], g.edge_len[j])
        here = (~found) & (a0 >= tol) & (aj >= tol) & (aj1 >= tol)
        coords[0] = jnp.where(here, jnp.maximum(a0, 0.0), coords[0])
        coords[j] = jnp.where(here, jnp.maximum(aj, 0.0), coords[j])
        coords[j + 1] = jnp.where(here, jnp.maximum(aj1, 0.0), coords[j + 1])
        found = found | here
    return coords


def _as_groups(faces) -> list[Array]:
    if isinstance(faces, Sequence) and not isinstance(faces, str) and len(faces) > 0 and np.ndim(faces[0]) == 2:
        groups = [jnp.asarray(f, dtype=jnp.int32) for f in faces]
    else:
        groups = [jnp.asarray(faces, dtype=jnp.int32)]
    out = []
    for f in groups:
        if f.ndim != 2 or f.shape[1] < 3:
            raise ValueError(f"faces must be (f, k) integer arrays with k >= 3, got shape {f.shape}")
        if f.shape[0] > 0:
            out.append(f)
    if not out:
        raise ValueError("mec needs at least one face")
    return out


def _objective(xi, args):
    vt, log_m = args
    return jax.nn.logsumexp(log_m - vt @ xi)


def _derivs(xi, args):
    vt, log_m = args
    z = log_m - vt @ xi
    f = jax.nn.logsumexp(z)
    lam = jnp.exp(z - f)
    g = -(lam @ vt)
    h = (vt * lam[:, None]).T @ vt - jnp.outer(g, g)
    return f, g, h, jnp.linalg.norm(g)  # |g| = reproduction error / diag


def _snap(x, vertices, diag, eps, groups_data):
    """Face or vertex coordinates of a point on the cage, and whether it is on the cage."""
    c = vertices.shape[0]
    dtype = vertices.dtype
    snapped = jnp.zeros((), bool)
    weights = jnp.zeros(c, dtype)
    for g, on_face, coords in reversed(groups_data):  # earlier groups take precedence
        face = jnp.argmax(on_face)
        w = sum(coords[j][face] * jax.nn.one_hot(g.faces[face, j], c, dtype=dtype) for j in range(g.k))
        hit = jnp.any(on_face)
        weights = jnp.where(hit, w, weights)
        snapped = snapped | hit
    dist_sq = jnp.sum((vertices - x[None, :]) ** 2, axis=1)
    nearest = jnp.argmin(dist_sq)
    at_vertex = dist_sq[nearest] <= (eps * diag) ** 2
    weights = jnp.where(at_vertex, jax.nn.one_hot(nearest, c, dtype=dtype), weights)
    return weights, snapped | at_vertex


def _mec_point(x, vertices, groups, diag, eps, config):
    c = vertices.shape[0]
    dtype = vertices.dtype
    eps_len = eps * diag
    data = [(g, *_rho_and_face(x, g, eps_len)) for g in groups]
    face_weights, snapped = _snap(x, vertices, diag, eps, [(g, on, co) for g, _, on, co in data])
    # log prior -sum_{f ∋ i} log rho_f, rho in units of diag^2 / 12 (= 1 for the cube [-1, 1]^3:
    # the product prior is not scale invariant otherwise), clamped on the faces
    rho_floor = (0.1 * eps) ** 2
    log_m = sum(-jnp.log(jnp.maximum(rho / (diag * diag / 12.0), rho_floor)) @ g.incidence for g, rho, _, _ in data)
    log_m = log_m - jax.lax.stop_gradient(jnp.max(log_m))
    vt = (vertices - x[None, :]) / diag
    vt_solve = jnp.where(snapped, dummy_directions(c, dtype), vt)
    log_m_solve = jnp.where(snapped, jnp.zeros_like(log_m), log_m)
    xi, residual, steps = newton_solve(_objective, _derivs, (vt_solve, log_m_solve), dtype, config)
    lam = jax.nn.softmax(log_m_solve - vt_solve @ xi)
    converged = snapped | ((residual <= config.tolerance(dtype)) & jnp.all(jnp.isfinite(lam)))
    weights = jnp.where(snapped, face_weights, jnp.where(converged, lam, jnp.nan))
    steps = jnp.where(snapped, 0, steps)
    unmasked = jax.lax.stop_gradient(jnp.where(snapped, face_weights, lam))  # residual also where failed
    rep = jnp.linalg.norm(unmasked @ vertices - x) / diag
    return weights, converged, rep, steps


def mec(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    faces,
    *,
    config: NewtonConfig | None = None,
    eps: float | None = None,
    batch_size: int | None = None,
    return_info: bool = False,
):
    """Maximum entropy coordinates of ``points`` inside a closed polygon cage.

    Hormann & Sukumar 2008 (Eqs. 4-9: dual Newton solve of ``F(xi) = log sum_i Z_i``), with the
    prior ``m_i ∝ 1 / prod_{f ∋ i} rho_f(x)``, ``rho_f = sum_k A(x, p_k, p_{k+1}) - A_f`` (the 3D
    analogue of their edge prior, "MEC-1"), generalized to planar polygons through the face's
    vector area. Points on a face get the face's coordinates (barycentric for triangles,
    bilinear for quads, barycentric in the fan triangle for larger polygons), points at a
    vertex its Kronecker delta (Lagrange property, also at concave vertices).

    **Arguments:**

    - `points`: `(n, 3)` query points; coordinates exist only in the interior of the convex
      hull of the cage vertices (and on the cage).
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `faces`: `(f, k)` outward-oriented faces, or a sequence of such arrays of different
      arities, e.g. `(triangles, quads)`. Quads and larger polygons should be planar (the prior
      of a non-planar face does not vanish on it, so the Lagrange property is lost there).
    - `config`: a `NewtonConfig` (tolerance, steps, line search).
    - `eps`: on-cage snapping tolerance relative to the bounding-box diagonal (default
      `1e3 * machine epsilon`).
    - `batch_size`: points evaluated at a time (memory bound).
    - `return_info`: also return a dict with per-point `converged` (bool), `residual`
      (reproduction error relative to the diagonal) and `steps` (Newton steps).

    **Returns:** `(n, c)` non-negative weights summing to 1 that reproduce the points (to the
    solver tolerance). Rows of points where the solve fails (e.g. outside the convex hull,
    where no coordinates exist) are NaN and flagged in `info["converged"]`.

    Differentiable in `points` and `cage_vertices`: the derivative goes through the Newton
    solution by implicit differentiation (`optimistix.ImplicitAdjoint`).
    """
    points = jnp.asarray(points)
    cage_vertices = jnp.asarray(cage_vertices)
    dtype = floating_dtype(points, cage_vertices)
    points = points.astype(dtype)
    vertices = cage_vertices.astype(dtype)
    config = NewtonConfig() if config is None else config
    eps = default_rel_eps(dtype) if eps is None else float(eps)
    groups = [FaceGroup(vertices, f) for f in _as_groups(faces)]
    diag = bbox_diagonal(vertices)
    work = sum(g.faces.shape[0] * g.k for g in groups) + 4 * vertices.shape[0]

    def kernel(x):
        return _mec_point(x, vertices, groups, diag, eps, config)

    weights, converged, residual, steps = map_points(kernel, points, batch_size=batch_size, work_per_point=work)
    if return_info:
        return weights, {"converged": converged, "residual": residual, "steps": steps}
    return weights


def check_converged(weights, converged, name: str):
    """Raise (also under jit) when a solve failed for some point."""
    import equinox as eqx

    return eqx.error_if(
        weights,
        ~jnp.all(converged),
        f"{name}: the Newton solve failed for some points: no valid coordinates there (for MEC: a "
        "point outside the convex hull of the cage vertices; for MLC: outside the cage). Call "
        f"cagejax.coordinates.{name}(..., return_info=True) to find them.",
    )


def _compute(points, cage, *, config=None, eps=None, batch_size=None):
    weights, info = mec(points, cage.vertices, (cage.triangles, cage.quads), config=config, eps=eps,
                        batch_size=batch_size, return_info=True)  # fmt: skip
    return {"weights": check_converged(weights, info["converged"], "mec")}


register(
    Method(
        name="mec",
        summary="Maximum entropy coordinates: positive, smooth, per-point convex Newton solve",
        reference="Hormann, Sukumar 2008",
        properties=MethodProperties(
            lagrange=True,
            linear_precision=True,
            positive=True,
            pointwise=True,
            closed_form=False,
            faces="tri-quad",
            exterior=False,
            smoothness="C-inf",
        ),
        compute=_compute,
        options={"config": Option(None, NewtonConfig), "eps": EPS, "batch_size": BATCH_SIZE},
    )
)
