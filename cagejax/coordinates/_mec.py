"""Maximum entropy coordinates (Hormann & Sukumar 2008) with a face-distance prior.

``lambda = argmax -sum_i lambda_i log(lambda_i / m_i)`` subject to ``sum lambda = 1`` and
``sum lambda_i v_i = x``. The dual is the convex ``F(xi) = log sum_i m_i exp(-xi . v~_i)``
(``v~_i = (v_i - x) / diag``), minimised by damped Newton; ``lambda_i = m_i exp(-xi* . v~_i) / Z``.

Prior (MEC-1, Eq. (19) of Ströter et al. 2024; 3D analogue of Hormann & Sukumar's edge prior):
per face ``rho_f(x) = sum_k A(x, p_k, p_{k+1}) - A_f`` (areas in the model's units) and
``m_i ∝ 1 / prod_{f ∋ i} rho_f(x)``; option ``prior="scale_invariant"`` measures the areas in
units of ``diag^2 / 12`` instead. For a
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
from jaxtyping import Array, ArrayLike, Float

from .._errors import CagejaxError, OptionError, OutsideCageError
from .._numerics import bbox_diagonal, safe_div, safe_sqrt, vcross, vdot, vsub
from .._registry import Method, MethodProperties, Option, choice, pointwise_options, real, register
from ._kernels import FaceGroup, inverse_bilinear, promote, snap_to_vertex, tolerances
from ._newton import CONVERGED, NewtonConfig, map_batches, newton_batch

# Directions of a regular tetrahedron (sum 0): a well-posed dummy problem for the points whose
# coordinates come from a face or vertex, so the discarded Newton branch stays finite.
_TETRA = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]]) / np.sqrt(3.0)


def dummy_directions(c: int, dtype) -> Array:
    return jnp.asarray(np.resize(_TETRA, (c, 3)), dtype=dtype)


def _rho_and_face(x, g: FaceGroup, eps_len, out_len):
    """``rho_f(x)`` for every face of the group (cancellation-free), the on-face mask and the
    face coordinates of ``x`` (barycentric / bilinear / fan-barycentric) as ``k`` ``(f,)`` arrays.

    A point is on a face when it is within ``eps_len`` of it, or outside the face (beyond its
    plane, seen from the cage) by at most ``out_len``; it then gets the coordinates of its
    projection (clamped to the face)."""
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
    heights = [vdot(ej, n) for ej in e]  # > 0 on the inner side of the outward face
    height = jnp.max(jnp.stack([jnp.abs(h) for h in heights]), axis=0)
    signed = sum(heights) / k
    inside = jnp.all(jnp.stack([s[j] >= -0.5 * eps_len * g.edge_len[j] for j in range(k)]), axis=0)
    near = jnp.all(jnp.stack([s[j] >= -0.5 * out_len * g.edge_len[j] for j in range(k)]), axis=0)
    on_face = (inside & (height <= eps_len)) | (near & (signed < 0) & (signed >= -out_len))
    if k == 3:
        coords = [jnp.maximum(s[(j + 1) % 3], 0.0) for j in range(3)]
    elif k == 4:
        coords = inverse_bilinear(g.corners, tuple(-c for c in e[0]), n)  # x - q0
    else:
        coords = _fan_barycentric(g, e, n, s, out_len)
    total = sum(coords)
    coords = [safe_div(c, total) for c in coords]
    return rho, on_face, coords


def _cross_n(a, b, n):
    return vdot(vcross(a, b), n)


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
            raise CagejaxError(f"faces must be (f, k) integer arrays with k >= 3, got shape {f.shape}")
        if f.shape[0] > 0:
            out.append(f)
    if not out:
        raise CagejaxError("mec needs at least one face")
    return out


def _derivs(xi, args):
    vt, log_m = args
    cols = [vt[:, k] for k in range(3)]  # elementwise products: faster than tiny matmuls on CPU
    z = log_m - (cols[0] * xi[0] + cols[1] * xi[1] + cols[2] * xi[2])
    f = jax.nn.logsumexp(z)
    lam = jnp.exp(z - f)
    weighted = [lam * col for col in cols]
    g = -jnp.stack([jnp.sum(wc) for wc in weighted])
    h = second_moments(weighted, cols) - jnp.outer(g, g)
    return f, g, h, safe_sqrt(jnp.dot(g, g))  # |g| = reproduction error / diag


def second_moments(weighted, cols):
    """``sum_i a_i v_i v_i^T`` from the columns of ``a_i v_i`` and of ``v_i``."""
    h01 = jnp.sum(weighted[0] * cols[1])
    h02 = jnp.sum(weighted[0] * cols[2])
    h12 = jnp.sum(weighted[1] * cols[2])
    h00, h11, h22 = (jnp.sum(weighted[k] * cols[k]) for k in range(3))
    return jnp.stack([jnp.stack([h00, h01, h02]), jnp.stack([h01, h11, h12]), jnp.stack([h02, h12, h22])])


# MEC steps change each log-weight by at most this (a trust region on the dual: the first
# Newton step from xi = 0 is otherwise orders of magnitude too long for the given prior)
MAX_LOG_CHANGE = 16.0


def _step_bound(xi, d, args):
    vt = args[0]
    change = jnp.max(jnp.abs(vt[:, 0] * d[0] + vt[:, 1] * d[1] + vt[:, 2] * d[2]))
    return jnp.minimum(1.0, MAX_LOG_CHANGE / jnp.maximum(change, 1e-300))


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
    weights, at_vertex = snap_to_vertex(x, weights, vertices, eps * diag)
    return weights, snapped | at_vertex


#: Points outside a face by at most this times the diagonal count as on it (none: the dtype's default).
OUTSIDE_TOL = real(None, 0.0, open_low=False)

PRIORS = ("eq19", "scale_invariant")


def _mec_setup(x, vertices, groups, diag, eps, outside_tol, prior):
    """Per point: the dual problem's data ``(v~, log m)`` (a trivial problem on the cage), and
    the on-cage coordinates with their mask."""
    c = vertices.shape[0]
    dtype = vertices.dtype
    data = [(g, *_rho_and_face(x, g, eps * diag, outside_tol * diag)) for g in groups]
    face_weights, snapped = _snap(x, vertices, diag, eps, [(g, on, co) for g, _, on, co in data])
    # Eq. (19): log m_i = -sum_{f ∋ i} log rho_f, areas in the model's units ("eq19") or in
    # units of diag^2 / 12 ("scale_invariant"); clamped on the faces (those points are snapped)
    unit = 1.0 if prior == "eq19" else diag * diag / 12.0
    floor = (0.1 * eps * diag) ** 2 / unit
    log_m = sum(-jnp.log(jnp.maximum(rho / unit, floor)) @ g.face_incidence for g, rho, _, _ in data)
    log_m = log_m - jax.lax.stop_gradient(jnp.max(log_m))
    vt = (vertices - x[None, :]) / diag
    vt = jnp.where(snapped, dummy_directions(c, dtype), vt)
    log_m = jnp.where(snapped, jnp.zeros_like(log_m), log_m)
    return vt, log_m, snapped, face_weights


def _mec_block(xs, vertices, groups, diag, eps, outside_tol, prior, config):
    dtype = vertices.dtype
    setup = jax.vmap(lambda x: _mec_setup(x, vertices, groups, diag, eps, outside_tol, prior))
    vt, log_m, snapped, face_weights = setup(xs)
    xi, residual, status, steps = newton_batch(_derivs, (vt, log_m), dtype, config, step_bound=_step_bound)
    lam = jax.nn.softmax(log_m - jnp.einsum("bcd,bd->bc", vt, xi), axis=1)
    converged = snapped | (status == CONVERGED) & jnp.all(jnp.isfinite(lam), axis=1)
    solved = jnp.where(snapped[:, None], face_weights, lam)
    weights = jnp.where(converged[:, None], solved, jnp.nan)
    rep = jnp.linalg.norm(jax.lax.stop_gradient(solved) @ vertices - xs, axis=1) / diag
    return weights, converged, rep, jnp.where(snapped, 0, steps)


def default_block_size(work_per_point: int) -> int:
    """Points per batched Newton solve: about 2^20 point-face pairs, between 128 and 1024. Each
    Newton iteration is a handful of small vectorized ops over the batch, so small batches are
    dominated by per-iteration overhead (on Spot's 120-vertex cage, 26k points: 128 points per
    batch bind in 3.4x MVC's time, 1024 in 2.2x, 4096 in 3.9x; `bench_probabilistic.py`)."""
    return int(min(1024, max(128, 2**20 // max(int(work_per_point), 1))))


def mec(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    faces,
    *,
    prior: str = "eq19",
    config: NewtonConfig | None = None,
    eps: float | None = None,
    outside_tol: float | None = None,
    batch_size: int | None = None,
    return_info: bool = False,
):
    """Maximum entropy coordinates of ``points`` inside a closed polygon cage.

    Hormann & Sukumar 2008 (Eqs. 4-9: dual Newton solve of ``F(xi) = log sum_i Z_i``), with the
    prior of Eq. (19) of Ströter et al. 2024 ("MEC-1", the 3D analogue of Hormann & Sukumar's
    edge prior) ``m_i ∝ 1 / prod_{f ∋ i} rho_f(x)``, ``rho_f = sum_k A(x, p_k, p_{k+1}) - A_f``,
    generalized to planar polygons through the face's vector area. Points on a face get the
    face's coordinates (barycentric for triangles, bilinear for quads, barycentric in the fan
    triangle for larger polygons), points at a vertex its Kronecker delta (Lagrange property,
    also at concave vertices).

    **Arguments:**

    - `points`: `(n, 3)` query points; coordinates exist only in the interior of the convex
      hull of the cage vertices (and on the cage). `bind` refuses other points before
      computing.
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `faces`: `(f, k)` outward-oriented faces, or a sequence of such arrays of different
      arities, e.g. `(triangles, quads)`. Quads and larger polygons should be planar (the prior
      of a non-planar face does not vanish on it, so the Lagrange property is lost there).
    - `prior`: `"eq19"` (default): face areas in the model's units, as Eq. (19) and
      CageModeler. The coordinates then depend on the model's scale: scaling the model by `s`
      scales the prior of vertex `i` by `s^(-2 deg(i))`, which changes the coordinates unless all
      vertices have the same valence. `"scale_invariant"`: areas in units of `diag^2 / 12`
      (the same as `"eq19"` for a cage with diagonal `sqrt(12)`, e.g. the cube `[-1, 1]^3`),
      so that the coordinates are invariant under similarity transforms of cage and points;
      not the published coordinates.
    - `config`: a `NewtonConfig` (tolerance, steps, line search).
    - `eps`: on-cage snapping tolerance relative to the bounding-box diagonal (default
      `1e3 * machine epsilon`).
    - `outside_tol`: points outside a face by at most this times the diagonal get the
      coordinates of their projection on the face (default `max(1e-9, eps)`).
    - `batch_size`: points solved together (one batched Newton solve; memory bound).
    - `return_info`: also return a dict with per-point `converged` (bool), `residual`
      (reproduction error relative to the diagonal) and `steps` (Newton iterations).

    **Returns:** `(n, c)` non-negative weights summing to 1 that reproduce the points (to the
    solver tolerance). Rows of points where the solve fails (e.g. outside the convex hull,
    where no coordinates exist) are NaN and flagged in `info["converged"]`.

    Differentiable in `points` and `cage_vertices`: the derivative goes through the Newton
    solution by implicit differentiation.
    """
    if prior not in PRIORS:
        raise OptionError(f"mec: prior must be one of {PRIORS}, got {prior!r}")
    points, vertices = promote(points, cage_vertices)
    dtype = vertices.dtype
    config = NewtonConfig() if config is None else config
    eps = tolerances(dtype, eps).rel
    outside_tol = default_outside_tol(dtype) if outside_tol is None else float(outside_tol)
    groups = [FaceGroup(vertices, f) for f in _as_groups(faces)]
    diag = bbox_diagonal(vertices)
    work = sum(g.faces.shape[0] * g.k for g in groups) + 4 * vertices.shape[0]
    block = default_block_size(work) if batch_size is None else int(batch_size)

    def kernel(xs):
        return _mec_block(xs, vertices, groups, diag, eps, outside_tol, prior, config)

    weights, converged, residual, steps = map_batches(kernel, points, block)
    if return_info:
        return weights, {"converged": converged, "residual": residual, "steps": steps}
    return weights


# ---- host-side checks: which points lie outside the cage (or its convex hull) --------------


def default_outside_tol(dtype) -> float:
    """Default tolerance (relative to the diagonal) for points just outside the cage."""
    return max(1e-9, tolerances(dtype, None).rel)


def distance_to_cage(points, vertices, triangles) -> np.ndarray:
    """Euclidean distance of each point to the closed triangle surface (float64 NumPy)."""
    p = np.asarray(points, np.float64)
    tri = np.asarray(vertices, np.float64)[np.asarray(triangles)]  # (t, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.einsum("td,td->t", n, n)
    out = np.empty(len(p))
    for start in range(0, len(p), 256):
        x = p[start : start + 256, None, :]  # (m, 1, 3)
        # projection on the plane, inside test by the signs of the sub-triangle normals
        h = np.einsum("mtd,td->mt", x - a, n) / np.sqrt(nn)
        inside = np.ones(h.shape, bool)
        for q0, q1 in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("mtd,td->mt", np.cross(q1 - q0, x - q0), n) >= 0
        best = np.where(inside, np.abs(h), np.inf)
        for q0, q1 in ((a, b), (b, c), (c, a)):
            d = q1 - q0
            s = np.clip(np.einsum("mtd,td->mt", x - q0, d) / np.einsum("td,td->t", d, d), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(x - q0 - s[..., None] * d, axis=-1))
        out[start : start + 256] = best.min(axis=1)
    return out


def winding_numbers(points, vertices, triangles) -> np.ndarray:
    """Generalized winding number of the cage at each point (1 inside, 0 outside; libigl's exact
    sum of solid angles, float64)."""
    import igl

    p = np.ascontiguousarray(np.asarray(points, np.float64))
    if len(p) == 0:
        return np.zeros(0)
    v = np.ascontiguousarray(np.asarray(vertices, np.float64))
    t = np.ascontiguousarray(np.asarray(triangles, np.int64))
    return np.asarray(igl.winding_number(v, t, p), np.float64).reshape(-1)


def refuse_far_points(points, cage, candidates, outside_tol: float, method: str, region: str) -> None:
    """Raise `OutsideCageError` naming the candidate points farther than ``outside_tol`` times
    the diagonal from the cage."""
    idx = np.flatnonzero(candidates)
    if idx.size == 0:
        return
    dist = distance_to_cage(np.asarray(points)[idx], cage.vertices, cage.all_triangles) / cage.diagonal()
    far = idx[dist > outside_tol]
    if far.size == 0:
        return
    worst = float(dist.max())
    shown = ", ".join(str(i) for i in far[:8]) + (", ..." if far.size > 8 else "")
    raise OutsideCageError(
        f"{method}: {far.size} of {len(points)} points lie outside {region} (points {shown}; up to "
        f"{worst:.3g} x the cage diagonal away, tolerance outside_tol={outside_tol:g}); {method} "
        "coordinates are not defined there. Use a cage that encloses the model, or a method "
        "defined outside the cage (mvc, sbc, qmvc, green with exterior=True)."
    )


def _validate(points, cage, *, outside_tol=None, **_):
    from scipy.spatial import ConvexHull

    v = np.asarray(cage.vertices, np.float64)
    p = np.asarray(points, np.float64)
    tol = default_outside_tol(np.asarray(cage.vertices).dtype) if outside_tol is None else float(outside_tol)
    eq = ConvexHull(v).equations  # (h, 4): n . x + d <= 0 inside
    beyond = (p @ eq[:, :3].T + eq[:, 3]).max(axis=1) if len(p) else np.zeros(0)
    refuse_far_points(p, cage, beyond > 0, tol, "mec", "the convex hull of the cage vertices")


def check_converged(weights, converged, name: str):
    """Raise (also under jit) when a solve failed for some point."""
    import equinox as eqx

    return eqx.error_if(
        weights,
        ~jnp.all(converged),
        f"{name}: the Newton solve failed for some points. Call "
        f"cagejax.coordinates.{name}(..., return_info=True) to find them.",
    )


def _compute(points, cage, *, prior="eq19", config=None, eps=None, outside_tol=None, batch_size=None):
    weights, info = mec(points, cage.vertices, (cage.triangles, cage.quads), prior=prior, config=config,
                        eps=eps, outside_tol=outside_tol, batch_size=batch_size, return_info=True)  # fmt: skip
    return {"weights": check_converged(weights, info["converged"], "mec")}


register(Method(
    name="mec", summary="Maximum entropy coordinates: positive, smooth, per-point convex Newton solve",
    reference="Hormann, Sukumar 2008", compute=_compute, validate=_validate,
    properties=MethodProperties.of("lagrange linear_precision positive pointwise", "tri-quad", "C-inf"),
    options=pointwise_options(prior=choice("eq19", PRIORS), config=Option(None, NewtonConfig), outside_tol=OUTSIDE_TOL),
))  # fmt: skip
