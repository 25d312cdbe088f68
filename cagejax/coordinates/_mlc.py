"""Maximum likelihood coordinates (Chang, Deng, Hormann 2023) for arbitrary triangle cages.

1. Spherical projection: ``u_i = (v_i - x) / d_i``.
2. Per triangle ``f`` the mean vector of its spherical triangle, ``m_f = sum_k a_{f,k} e_k``
   (``e_k = p_k - x``; ``a_{f,k} = (m . N_k) / det`` are the per-face mean value weights, see
   `_mvc`), made positive by orientation: ``m_f <- sign(det) m_f``, ``a_f <- |a_f|``.
3. Averaging (Ströter et al. 2024, Section 7.2): ``t_i = sum_{f ∋ i} m_f / |m_f|``,
   ``w_i = t_i / |t_i|``; the non-negative matrix ``M`` of the paper, ``w_i = sum_j M_ji u_j``,
   applied without forming it. Where the origin is not inside ``conv{w_i}`` (no solution),
   per-point fallbacks: unnormalized ``t_i = sum_{f ∋ i} m_f`` (``sum_i t_i = 3 sum_f m_f =
   3 ∫ sigma dsigma = 0`` in star-shaped configurations), then the vertices' own directions.
4. Convex MLC on ``{w_i}``: ``mu_i = 1 / (n + eta . w_i)`` with ``eta`` minimising
   ``F(eta) = -sum_i log(n + eta . w_i)`` (damped Newton with explicit step control).
5. Back-transform ``lambda ∝ T1 M mu``: ``lambda_j ∝ sum_{f ∋ j} s_f a_{f,j} sum_{i ∈ f} mu_i / |t_i|``
   (``s_f = 1 / |m_f|``, or 1 for the unnormalized fallback).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, Int

from .._numerics import safe_div, safe_sqrt, vdot
from .._registry import Method, MethodProperties, Option, pointwise_options, register
from ._mec import (
    OUTSIDE_TOL,
    check_converged,
    default_block_size,
    default_outside_tol,
    dummy_directions,
    refuse_far_points,
    second_moments,
    winding_numbers,
)
from ._kernels import (
    TriangleSet,
    face_snapping,
    promote,
    snap_to_cage,
    spherical_mean_vector,
    tolerances,
    triangle_frame,
    triangle_set,
)
from ._newton import CONVERGED, NewtonConfig, map_batches, newton_batch

# relative volume (in machine epsilons) below which a face's normalized mean vector is not evaluated
ILL_CONDITIONED = 1e6


def _derivs(eta, args):
    w = args[0]
    cols = [w[:, k] for k in range(3)]
    s = w.shape[0] + (cols[0] * eta[0] + cols[1] * eta[1] + cols[2] * eta[2])
    positive = jnp.all(s > 0)
    s = jnp.where(positive, s, jnp.nan)  # outside the domain: rejected by the line search
    mu = 1.0 / s
    f = -jnp.sum(jnp.log(s))
    weighted = [mu * col for col in cols]
    g = -jnp.stack([jnp.sum(wc) for wc in weighted])
    h = second_moments([mu * wc for wc in weighted], cols)
    # |g| alone also vanishes when eta diverges (no solution: all mu -> 0); the mu-weighted
    # mean of the w_i does not, and is the residual of the constraint sum_i mu_i w_i = 0
    return f, g, h, safe_sqrt(jnp.dot(g, g)) / jnp.sum(mu)


def _step_bound(eta, d, args, fraction):
    """Largest step ``t <= 1`` that goes at most ``fraction`` of the way to ``n + eta . w_i = 0``."""
    w = args[0]
    s = w.shape[0] + w @ eta
    rate = w @ d
    shrinking = rate < 0
    limits = jnp.where(shrinking, s / jnp.where(shrinking, -rate, 1.0), jnp.inf)
    return jnp.minimum(1.0, fraction * jnp.min(limits))


def _infeasible(eta, args):
    """``eta . w_i >= 0`` for all ``i`` (and > 0 for one) proves that the origin is not in the
    interior of conv{w_i}: then no ``mu > 0`` has ``sum_i mu_i w_i = 0``."""
    proj = args[0] @ eta
    return (jnp.min(proj) >= 0) & (jnp.max(proj) > 0)


def _near_outside(det, bary, tris: TriangleSet, out_len):
    """Triangles that ``x`` lies beyond (outside the cage, seen from the triangle) by at most
    ``out_len``, within ``out_len`` of the closed triangle."""
    height = det / tris.area2  # > 0 on the inner side of an outward triangle
    dist = [bary[k] * tris.area2 / tris.edge_len[k] for k in range(3)]  # signed, to edge k's line
    near = (dist[0] >= -out_len) & (dist[1] >= -out_len) & (dist[2] >= -out_len)
    return near & (height < 0) & (height >= -out_len)


def _mlc_setup(x, tris: TriangleSet, tol, outside_tol, published: bool = True):
    """Per point: the averaged directions of the published construction (normalized face mean
    vectors) or of the fallback (unnormalized), the back-transform coefficients, and the
    on-cage coordinates."""
    c = tris.vertices.shape[0]
    dtype = tris.vertices.dtype
    e, normals, det = triangle_frame(x, tris)
    e_len = [safe_sqrt(vdot(ek, ek)) for ek in e]
    mean_vec, _, _ = spherical_mean_vector(normals, [vdot(e[(k + 1) % 3], e[(k + 2) % 3]) for k in range(3)])
    on_face, skip, bary = face_snapping(normals, det, tris, tol)
    on_face = on_face | _near_outside(det, bary, tris, outside_tol * tris.diag)
    special = on_face | skip
    sign = jnp.where(special, 0.0, jnp.sign(det))
    abs_det = jnp.where(special, 1.0, jnp.abs(det))
    coeff = jnp.stack([jnp.where(special, 0.0, vdot(n, mean_vec) / abs_det) for n in normals])  # (3, t) >= 0
    m_f = jnp.stack([sign * mean_vec[j] for j in range(3)], axis=1)  # (t, 3)
    norm_mf = safe_sqrt(jnp.sum(m_f * m_f, axis=1))
    inv_mf = safe_div(jnp.ones_like(sign), norm_mf)
    # A face seen almost edge-on (from anywhere, for a needle-shaped face) has a sliver spherical
    # triangle: its normalized mean vector and coefficients are 0/0 limits that rounding
    # destroys (negative weights, lost reproduction). The published averaging is not evaluated
    # at points seeing such a face (relative volume |det| / (|e0||e1||e2|) below ILL * eps).
    lengths = e_len[0] * e_len[1] * e_len[2]
    ill = jnp.any((~special) & (jnp.abs(det) < ILL_CONDITIONED * float(jnp.finfo(dtype).eps) * lengths))

    def average(face_scale):
        m = m_f * face_scale[:, None]
        w_tilde = jnp.concatenate([m, m, m], axis=0).T @ tris.incidence  # (3, c)
        inv_norm = safe_div(jnp.ones(c, dtype), safe_sqrt(jnp.sum(w_tilde * w_tilde, axis=0)))
        return (w_tilde * inv_norm[None, :]).T, inv_norm

    # t_i = sum_{f ∋ i} m_f / |m_f| (Section 7.2), or sum_{f ∋ i} m_f
    face_scale = inv_mf if published else jnp.ones_like(inv_mf)
    w, inv_norm = average(face_scale)

    weights_face = snap_to_cage(x, jnp.zeros(c, dtype), on_face, bary, tris, tol.rel)
    dist_sq = jnp.sum((tris.vertices - x[None, :]) ** 2, axis=1)
    snapped = jnp.any(on_face) | (jnp.min(dist_sq) <= (tol.rel * tris.diag) ** 2)
    dummy = dummy_directions(c, dtype)
    return {
        "w": jnp.where(snapped, dummy, w),
        "inv_norm": inv_norm,
        "coeff": coeff,
        "face_scale": face_scale,
        "snapped": snapped,
        "ill": ill & ~snapped,
        "face_weights": weights_face,
    }


def _solve(w, dtype, config):
    """Batched convex MLC on the directions ``w (b, c, 3)``: ``mu (b, c)``, converged, steps."""

    def bound(eta, d, args):
        return _step_bound(eta, d, args, config.boundary_fraction)

    eta, _, status, steps = newton_batch(
        _derivs, (w,), dtype, config, step_bound=bound, infeasible=_infeasible
    )
    s = w.shape[1] + jnp.einsum("bcd,bd->bc", w, eta)
    positive = jnp.all(s > 0, axis=1)
    mu = 1.0 / jnp.where(positive[:, None], s, 1.0)
    return mu, positive & (status == CONVERGED), steps


def _back_transform(mu, inv_norm, coeff, face_scale, tris: TriangleSet):
    """``lambda ∝ T1 M mu``: ``lambda_j ∝ sum_{f ∋ j} s_f a_{f,j} sum_{i ∈ f} mu_i / |w~_i|``."""
    nu = mu * inv_norm
    corner_sum = sum(nu[:, tris.triangles[:, k]] for k in range(3)) * face_scale  # (b, t)
    lam = jnp.concatenate([coeff[:, k] * corner_sum for k in range(3)], axis=1) @ tris.incidence
    total = jnp.sum(lam, axis=1, keepdims=True)
    return safe_div(lam, total), total[:, 0] > 0


def _stage_averaged(d, tris, dtype, config):
    mu, ok, steps = _solve(d["w"], dtype, config)
    lam, positive = _back_transform(mu, d["inv_norm"], d["coeff"], d["face_scale"], tris)
    return lam, ok & positive & jnp.all(jnp.isfinite(lam), axis=1), steps


def _fallback(xs, tris, tol, outside_tol, dtype, config):
    """Fallbacks for points whose published coordinates do not exist: the unnormalized
    averaging, else the vertex directions (both solved in one batched Newton solve)."""
    d = jax.vmap(lambda x: _mlc_setup(x, tris, tol, outside_tol, published=False))(xs)
    e = tris.vertices[None, :, :] - xs[:, None, :]
    inv_d = safe_div(jnp.ones(e.shape[:2], dtype), safe_sqrt(jnp.sum(e * e, axis=2)))
    n = xs.shape[0]
    mu, ok, steps = _solve(jnp.concatenate([d["w"], e * inv_d[..., None]]), dtype, config)
    lam, positive = _back_transform(mu[:n], d["inv_norm"], d["coeff"], d["face_scale"], tris)
    ok_avg = ok[:n] & positive & jnp.all(jnp.isfinite(lam), axis=1)
    lam_v = mu[n:] * inv_d  # the convex MLC of the vertices: lambda ∝ mu_i / d_i
    lam_v = safe_div(lam_v, jnp.sum(lam_v, axis=1, keepdims=True))
    ok_v = ok[n:] & jnp.all(jnp.isfinite(lam_v), axis=1)
    level = jnp.where(ok_avg, 1, 2).astype(jnp.int8)
    return (jnp.where(ok_avg[:, None], lam, lam_v), ok_avg | ok_v, jnp.where(ok_avg, steps[:n], steps[n:]),
            level)  # fmt: skip


def _on_failed(mask, fn, data, current, rows: int, rounds: int):
    """``fn`` evaluated only on the rows where ``mask``, gathered ``rows`` at a time (at most
    ``rounds`` rounds, each skipped when no such row is left); ``current`` elsewhere."""
    b = mask.shape[0]

    def one_round(carry, _):
        state, todo = carry

        def work(operand):
            state, todo = operand
            idx = jnp.nonzero(todo, size=rows, fill_value=0)[0]
            valid = jnp.arange(rows) < jnp.sum(todo)
            out = fn(jax.tree_util.tree_map(lambda a: a[idx], data))
            target = jnp.where(valid, idx, b)  # out of range: dropped
            state = jax.tree_util.tree_map(lambda cur, new: cur.at[target].set(new, mode="drop"), state, out)
            return state, todo.at[target].set(False, mode="drop")

        return jax.lax.cond(jnp.any(todo), work, lambda operand: operand, (state, todo)), None

    (state, _), _ = jax.lax.scan(one_round, (current, mask), None, length=rounds)
    return state


def _mlc_block(xs, tris: TriangleSet, tol, outside_tol, config):
    dtype = tris.vertices.dtype
    d = jax.vmap(lambda x: _mlc_setup(x, tris, tol, outside_tol))(xs)
    snapped = d["snapped"]
    lam, ok, steps = _stage_averaged(d, tris, dtype, config)
    ok = ok & ~d["ill"]
    b = xs.shape[0]
    rows = max(1, min(b, 32))
    state = (lam, ok, steps, jnp.zeros(b, jnp.int8))
    def fallback(sub):
        return _fallback(sub, tris, tol, outside_tol, dtype, config)

    state = _on_failed(~ok & ~snapped, fallback, xs, state, rows, -(-b // rows))
    lam, ok, steps, fallback = state
    converged = snapped | ok
    solved = jnp.where(snapped[:, None], d["face_weights"], lam)
    weights = jnp.where(converged[:, None], solved, jnp.nan)
    rep = jnp.linalg.norm(jax.lax.stop_gradient(solved) @ tris.vertices - xs, axis=1) / tris.diag
    return weights, converged, rep, jnp.where(snapped, 0, steps), jnp.where(snapped, 0, fallback)


def mlc(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    *,
    config: NewtonConfig | None = None,
    eps: float | None = None,
    outside_tol: float | None = None,
    batch_size: int | None = None,
    return_info: bool = False,
):
    """Maximum likelihood coordinates of ``points`` inside a closed triangle cage.

    Chang, Deng, Hormann 2023, with the averaging of Ströter et al. 2024, Section 7.2:
    spherical projection of the cage, per-vertex directions ``ĉ_i = t_i / |t_i|`` with
    ``t_i = sum_{f ∋ i} m_f / |m_f|`` (normalized face mean vectors; the non-negative matrix
    ``M``), the convex dual Newton solve of ``F(eta) = -sum_i log(n + eta . ĉ_i)`` (every iterate
    kept inside ``{n + eta . ĉ_i > 0}`` by explicit step control) and the back-transform
    ``lambda ∝ T1 M mu``.

    Near some faces the origin is not inside ``conv{ĉ_i}`` (Section 7.2 says so) and the
    published coordinates do not exist. Those points are detected per point (a Newton iterate
    that separates the origin from the ``ĉ_i``, or no convergence) and get, in order, the first
    of these that exists: (1) the same construction with the *unnormalized* face mean vectors
    ``t_i = sum_{f ∋ i} m_f`` (the origin is then inside for star-like visibility, since
    ``sum_f m_f = 0``); (2) the convex MLC of the cage vertices seen from the point. Both are
    positive and reproduce the point; `info["fallback"]` (and `bind`'s `extra["fallback"]`)
    records `0` (published), `1` or `2` per point. The fallback is also used where the published
    averaging cannot be evaluated in floating point: a face seen almost edge-on (relative volume
    `|det| / (|e0||e1||e2|)` below `1e6` machine epsilons; needle-shaped cage faces are seen so
    from everywhere) has a normalized mean vector that is a 0/0 limit, whose rounding gives
    negative weights (CageModeler's output has them). In float32 that threshold (0.12) sends
    most points to the fallback.

    **Arguments:**

    - `points`: `(n, 3)` query points inside the cage (or on it). `bind` refuses points
      outside it before computing.
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `triangles`: `(t, 3)` outward-oriented triangles.
    - `config`: a `NewtonConfig` (tolerance, steps, line search, boundary fraction).
    - `eps`: on-cage snapping tolerance relative to the bounding-box diagonal; points on a face
      get its barycentric coordinates, points at a vertex its Kronecker delta.
    - `outside_tol`: points outside a face by at most this times the diagonal get the
      coordinates of their projection on the face (default `max(1e-9, eps)`).
    - `batch_size`: points solved together (one batched Newton solve; memory bound).
    - `return_info`: also return a dict with per-point `converged`, `residual` (reproduction
      error relative to the diagonal), `steps` (Newton iterations of the solve that gave the
      result) and `fallback`.

    **Returns:** `(n, c)` non-negative weights summing to 1 that reproduce the points (to the
    solver tolerance). Rows where every solve fails (no valid coordinates, e.g. outside the
    cage) are NaN and flagged in `info["converged"]`.

    Differentiable in `points` and `cage_vertices` through the solution by implicit
    differentiation.
    """
    points, vertices = promote(points, cage_vertices)
    tris = triangle_set(vertices, triangles)
    config = NewtonConfig() if config is None else config
    tol = tolerances(vertices.dtype, eps)
    outside_tol = default_outside_tol(vertices.dtype) if outside_tol is None else float(outside_tol)
    work = 3 * tris.triangles.shape[0] + 4 * tris.vertices.shape[0]
    block = default_block_size(work) if batch_size is None else int(batch_size)

    def kernel(xs):
        return _mlc_block(xs, tris, tol, outside_tol, config)

    weights, converged, residual, steps, fallback = map_batches(kernel, points, block)
    if return_info:
        return weights, {"converged": converged, "residual": residual, "steps": steps, "fallback": fallback}
    return weights


def _validate(points, cage, *, outside_tol=None, **_):
    tol = default_outside_tol(np.asarray(cage.vertices).dtype) if outside_tol is None else float(outside_tol)
    outside = winding_numbers(points, cage.vertices, cage.all_triangles) < 0.5
    refuse_far_points(points, cage, outside, tol, "mlc", "the cage")


def _compute(points, cage, *, config=None, eps=None, outside_tol=None, batch_size=None):
    weights, info = mlc(points, cage.vertices, cage.all_triangles, config=config, eps=eps,
                        outside_tol=outside_tol, batch_size=batch_size, return_info=True)  # fmt: skip
    return {"weights": check_converged(weights, info["converged"], "mlc"), "fallback": info["fallback"]}


register(Method(
    name="mlc", summary="Maximum likelihood coordinates: positive, smooth, cage-aware, per-point Newton solve",
    reference="Chang, Deng, Hormann 2023; Ströter et al. 2024, Sec. 7.2", compute=_compute, validate=_validate,
    properties=MethodProperties.of("lagrange linear_precision positive pointwise", "triangles", "C-inf"),
    options=pointwise_options(config=Option(None, NewtonConfig), outside_tol=OUTSIDE_TOL),
))  # fmt: skip
