"""Maximum likelihood coordinates (Chang, Deng, Hormann 2023) for arbitrary triangle cages.

1. Spherical projection: ``u_i = (v_i - x) / d_i``.
2. Per triangle ``f`` the mean vector of its spherical triangle, ``m_f = sum_k a_{f,k} e_k``
   (``e_k = p_k - x``; ``a_{f,k} = (m . N_k) / det`` are the per-face mean value weights, see
   `_mvc`), made positive by orientation: ``m_f <- sign(det) m_f``, ``a_f <- |a_f|``.
3. Averaging: ``w~_i = sum_{f ∋ i} m_f`` (unnormalized face mean vectors, so that for a point
   inside the cage ``sum_i w~_i = 3 sum_f m_f = 3 ∫ sigma dsigma = 0`` in star-shaped
   configurations and the origin stays inside the averaged points), ``w_i = w~_i / |w~_i|``.
   This is the non-negative matrix ``M`` of the paper, ``w_i = sum_j M_ji u_j``, applied
   without forming it.
4. Convex MLC on ``{w_i}``: ``mu_i = 1 / (n + eta . w_i)`` with ``eta`` minimising
   ``F(eta) = -sum_i log(n + eta . w_i)`` (damped Newton with explicit step control).
5. Back-transform ``lambda ∝ T1 M mu``: ``lambda_j ∝ sum_{f ∋ j} a_{f,j} sum_{i ∈ f} mu_i / |w~_i|``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._chunk import map_points
from .._numerics import (
    angle_from_sin_cos,
    default_rel_eps,
    floating_dtype,
    plane_rel_eps,
    safe_div,
    safe_sqrt,
    vdot,
)
from .._registry import BATCH_SIZE, EPS, Method, MethodProperties, Option, register
from ._mec import check_converged, dummy_directions
from ._mvc import TriangleSet, face_snapping, snap_to_cage, triangle_frame
from ._newton import NewtonConfig, newton_solve


def _objective(eta, args):
    (w,) = args
    s = w.shape[0] + w @ eta
    positive = jnp.all(s > 0)
    return jnp.where(positive, -jnp.sum(jnp.log(jnp.where(positive, s, 1.0))), jnp.inf)


def _derivs(eta, args):
    (w,) = args
    s = w.shape[0] + w @ eta
    mu = 1.0 / s
    f = -jnp.sum(jnp.log(s))
    g = -(mu @ w)
    h = (w * (mu * mu)[:, None]).T @ w
    # |g| alone also vanishes when eta diverges (no solution: all mu -> 0); the mu-weighted
    # mean of the w_i does not, and is the residual of the constraint sum_i mu_i w_i = 0
    return f, g, h, jnp.linalg.norm(g) / jnp.sum(mu)


def _step_bound(eta, d, args, fraction):
    """Largest step ``t <= 1`` that goes at most ``fraction`` of the way to ``n + eta . w_i = 0``."""
    (w,) = args
    s = w.shape[0] + w @ eta
    rate = w @ d
    shrinking = rate < 0
    limits = jnp.where(shrinking, s / jnp.where(shrinking, -rate, 1.0), jnp.inf)
    return jnp.minimum(1.0, fraction * jnp.min(limits))


def _mlc_point(x, tris: TriangleSet, rel_eps, plane_eps, config):
    c = tris.vertices.shape[0]
    dtype = tris.vertices.dtype
    e, normals, det = triangle_frame(x, tris)
    norm_n = [safe_sqrt(vdot(n, n)) for n in normals]
    theta = [angle_from_sin_cos(norm_n[k], vdot(e[(k + 1) % 3], e[(k + 2) % 3])) for k in range(3)]
    scale = [safe_div(0.5 * theta[k], norm_n[k]) for k in range(3)]
    mean_vec = tuple(sum(scale[k] * normals[k][j] for k in range(3)) for j in range(3))
    on_face, skip, bary = face_snapping(normals, det, tris, rel_eps, plane_eps)
    special = on_face | skip
    sign = jnp.where(special, 0.0, jnp.sign(det))
    abs_det = jnp.where(special, 1.0, jnp.abs(det))
    coeff = [jnp.where(special, 0.0, vdot(n, mean_vec) / abs_det) for n in normals]  # a_{f,k} >= 0
    m_f = jnp.stack([sign * mean_vec[j] for j in range(3)], axis=1)  # (t, 3)
    w_tilde = jnp.concatenate([m_f, m_f, m_f], axis=0).T @ tris.incidence  # (3, c)
    w_norm = safe_sqrt(jnp.sum(w_tilde * w_tilde, axis=0))
    inv_norm = safe_div(jnp.ones_like(w_norm), w_norm)
    w = (w_tilde * inv_norm[None, :]).T  # (c, 3) unit vectors

    weights_face = snap_to_cage(x, jnp.zeros(c, dtype), on_face, bary, tris, rel_eps)
    dist_sq = jnp.sum((tris.vertices - x[None, :]) ** 2, axis=1)
    snapped = jnp.any(on_face) | (jnp.min(dist_sq) <= (rel_eps * tris.diag) ** 2)
    w_solve = jnp.where(snapped, dummy_directions(c, dtype), w)

    def bound(eta, d, args):
        return _step_bound(eta, d, args, config.boundary_fraction)

    eta, residual, steps = newton_solve(_objective, _derivs, (w_solve,), dtype, config, step_bound=bound)
    s = c + w_solve @ eta
    positive = jnp.all(s > 0)
    mu = 1.0 / jnp.where(positive, s, 1.0)
    nu = mu * inv_norm
    corner_sum = sum(nu[tris.triangles[:, k]] for k in range(3))  # (t,)
    lam = jnp.concatenate([coeff[k] * corner_sum for k in range(3)]) @ tris.incidence
    total = jnp.sum(lam)
    lam = safe_div(lam, total)
    converged = snapped | (
        positive & (residual <= config.tolerance(dtype)) & (total > 0) & jnp.all(jnp.isfinite(lam))
    )
    weights = jnp.where(snapped, weights_face, jnp.where(converged, lam, jnp.nan))
    steps = jnp.where(snapped, 0, steps)
    unmasked = jax.lax.stop_gradient(jnp.where(snapped, weights_face, lam))  # residual also where failed
    rep = jnp.linalg.norm(unmasked @ tris.vertices - x) / tris.diag
    return weights, converged, rep, steps


def mlc(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    *,
    config: NewtonConfig | None = None,
    eps: float | None = None,
    batch_size: int | None = None,
    return_info: bool = False,
):
    """Maximum likelihood coordinates of ``points`` inside a closed triangle cage.

    Chang, Deng, Hormann 2023: spherical projection of the cage, averaging of the face mean
    vectors into one direction per vertex (the non-negative matrix ``M``), the convex dual
    Newton solve of ``F(eta) = -sum_i log(n + eta . w_i)`` (Sec. 3; every iterate kept inside
    ``{n + eta . w_i > 0}`` by explicit step control) and the back-transform
    ``lambda ∝ T1 M mu``. The face mean vectors are averaged unnormalized (see module notes):
    with per-face normalization the origin can leave the hull of the averaged points near faces
    of non-convex cages and reproduction fails.

    **Arguments:**

    - `points`: `(n, 3)` query points inside the cage (or on it).
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `triangles`: `(t, 3)` outward-oriented triangles.
    - `config`: a `NewtonConfig` (tolerance, steps, line search, boundary fraction).
    - `eps`: on-cage snapping tolerance relative to the bounding-box diagonal; points on a face
      get its barycentric coordinates, points at a vertex its Kronecker delta.
    - `batch_size`: points evaluated at a time (memory bound).
    - `return_info`: also return a dict with per-point `converged`, `residual` (reproduction
      error relative to the diagonal) and `steps`.

    **Returns:** `(n, c)` non-negative weights summing to 1 that reproduce the points (to the
    solver tolerance). Rows where the solve fails (no valid coordinates, e.g. far outside the
    cage) are NaN and flagged in `info["converged"]`.

    Differentiable in `points` and `cage_vertices` through the solution by implicit
    differentiation (`optimistix.ImplicitAdjoint`).
    """
    points = jnp.asarray(points)
    cage_vertices = jnp.asarray(cage_vertices)
    dtype = floating_dtype(points, cage_vertices)
    points = points.astype(dtype)
    tris = TriangleSet(cage_vertices.astype(dtype), jnp.asarray(triangles, dtype=jnp.int32))
    config = NewtonConfig() if config is None else config
    rel_eps = default_rel_eps(dtype) if eps is None else float(eps)
    plane_eps = plane_rel_eps(dtype)

    def kernel(x):
        return _mlc_point(x, tris, rel_eps, plane_eps, config)

    work = 2 * tris.triangles.shape[0] + 4 * tris.vertices.shape[0]
    weights, converged, residual, steps = map_points(kernel, points, batch_size=batch_size, work_per_point=work)
    if return_info:
        return weights, {"converged": converged, "residual": residual, "steps": steps}
    return weights


def _compute(points, cage, *, config=None, eps=None, batch_size=None):
    weights, info = mlc(points, cage.vertices, cage.all_triangles, config=config, eps=eps,
                        batch_size=batch_size, return_info=True)  # fmt: skip
    return {"weights": check_converged(weights, info["converged"], "mlc")}


register(
    Method(
        name="mlc",
        summary="Maximum likelihood coordinates: positive, smooth, cage-aware, per-point Newton solve",
        reference="Chang, Deng, Hormann 2023",
        properties=MethodProperties(
            lagrange=True,
            linear_precision=True,
            positive=True,
            pointwise=True,
            closed_form=False,
            faces="triangles",
            exterior=False,
            smoothness="C-inf",
        ),
        compute=_compute,
        options={"config": Option(None, NewtonConfig), "eps": EPS, "batch_size": BATCH_SIZE},
    )
)
