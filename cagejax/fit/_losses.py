"""Distances and data terms of the fitting losses: nearest-point and point-to-triangle squared
distances (dense, chunked searches in JAX), the generalized winding number and signed distance."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._cage import Cage
from .._numerics import angle_from_sin_cos, soa, vcross, vdot, vsub

_PAIRS_PER_BATCH = 2**18


def _batch(n_other: int) -> int:
    return max(1, _PAIRS_PER_BATCH // max(n_other, 1))


def _nearest_sq(a: Float[Array, "n 3"], b: Float[Array, "m 3"]) -> Float[Array, " n"]:
    """Squared distance from each point of `a` to its nearest point of `b`: the nearest index by
    a chunked search without gradient, then the distance to that point, differentiated (the
    gradient of a minimum is that of its active term), which keeps reverse mode cheap."""
    return jnp.sum((a - b[_nearest_index(a, b)]) ** 2, axis=1)


class _Triangles(eqx.Module):
    """Per-triangle data in structure-of-arrays layout (tuples of `(t,)` arrays) for the
    point-to-triangle distance: corners, edge vectors, in-plane edge normals `n x e`, and
    inverse squared lengths."""

    corners: tuple
    edges: tuple
    edge_normals: tuple
    inv_edge_sq: tuple
    normal: tuple
    inv_normal_sq: Array

    def __init__(self, corners: Float[Array, "t 3 3"]):
        p = tuple(soa(corners[:, k]) for k in range(3))
        e = tuple(vsub(p[(k + 1) % 3], p[k]) for k in range(3))
        n = vcross(e[0], vsub(p[2], p[0]))
        nn = vdot(n, n)
        self.corners, self.edges, self.normal = p, e, n
        self.inv_normal_sq = jnp.where(nn > 0, 1.0 / jnp.where(nn > 0, nn, 1.0), 0.0)
        self.edge_normals = tuple(vcross(n, ek) for ek in e)
        self.inv_edge_sq = tuple(1.0 / jnp.maximum(vdot(ek, ek), jnp.finfo(nn.dtype).tiny) for ek in e)


def _point_triangles_sq(x, tris: _Triangles):
    """Squared distance from `x (3,)` to each triangle: the plane distance when the projection
    falls inside, else the distance to the nearest edge segment."""
    d = tuple(vsub((x[0], x[1], x[2]), p) for p in tris.corners)
    inside = (vdot(d[0], tris.edge_normals[0]) >= 0) & (vdot(d[1], tris.edge_normals[1]) >= 0) & (
        vdot(d[2], tris.edge_normals[2]) >= 0
    )
    h = vdot(d[0], tris.normal)
    plane = h * h * tris.inv_normal_sq
    edge = None
    for k in range(3):
        t = jnp.clip(vdot(d[k], tris.edges[k]) * tris.inv_edge_sq[k], 0.0, 1.0)
        r = tuple(d[k][j] - t * tris.edges[k][j] for j in range(3))
        rr = vdot(r, r)
        edge = rr if edge is None else jnp.minimum(edge, rr)
    return jnp.where(inside & (tris.inv_normal_sq > 0), plane, edge)


def point_triangle_sq_distance(x: Float[ArrayLike, " 3"], corners: Float[ArrayLike, "t 3 3"]) -> Float[Array, " t"]:
    """Squared distance from a point `x (3,)` to each triangle `corners (t, 3, 3)`."""
    return _point_triangles_sq(jnp.asarray(x), _Triangles(jnp.asarray(corners)))


def _surface_sq(points: Float[Array, "n 3"], corners: Float[Array, "t 3 3"]) -> Float[Array, " n"]:
    """Squared distance from each point to a triangle mesh given by its `corners`: nearest
    triangle by a chunked search without gradient, then the differentiable distance to it."""
    return matched_triangle_sq(points, corners[_nearest_triangle(points, corners)])


def winding_number(points: Float[ArrayLike, "n 3"], corners: Float[ArrayLike, "t 3 3"]) -> Float[Array, " n"]:
    """Generalized winding number of points w.r.t. a triangle mesh (Jacobson et al. 2013): the
    sum of signed solid angles (Van Oosterom & Strackee 1983) over `4 pi`. 1 inside a closed
    outward mesh, 0 outside."""
    points, corners = jnp.asarray(points), jnp.asarray(corners)
    p = tuple(soa(corners[:, k]) for k in range(3))

    def one(x):
        a, b, c = (vsub(q, (x[0], x[1], x[2])) for q in p)
        la, lb, lc = (jnp.sqrt(vdot(v, v)) for v in (a, b, c))
        num = vdot(a, vcross(b, c))
        den = la * lb * lc + vdot(a, b) * lc + vdot(b, c) * la + vdot(c, a) * lb
        half_angle = angle_from_sin_cos(jnp.abs(num), den)  # atan2 without XLA's slow CPU atan2
        return jnp.sum(jnp.where(num < 0, -half_angle, half_angle)) / (2.0 * np.pi)

    return jax.lax.map(one, points, batch_size=_batch(corners.shape[0]))


def signed_distance(points: Float[ArrayLike, "n 3"], cage: Cage, vertices=None) -> Float[Array, " n"]:
    """Signed distance of points to a cage surface, positive inside (sign from the winding
    number, magnitude from the nearest face; differentiable in the positions, the sign is
    piecewise constant). `vertices` overrides the cage's vertex positions."""
    v = cage.vertices if vertices is None else vertices
    points = jnp.asarray(points, dtype=v.dtype)
    corners = v[cage.all_triangles]
    dist = jnp.sqrt(jnp.maximum(_surface_sq(points, corners), jnp.finfo(v.dtype).tiny))
    inside = jax.lax.stop_gradient(winding_number(points, corners)) > 0.5
    return jnp.where(inside, dist, -dist)



# ----------------------------------------------------------------------------- data terms

LOSSES = ("correspondence", "chamfer", "point_to_surface")
ROBUST = ("none", "huber", "geman_mcclure", "trimmed")


def _nearest_index(a: Float[Array, "n 3"], b: Float[Array, "m 3"]) -> Array:
    """Index of the nearest point of `b` for each point of `a` (a dense, chunked search, no gradient)."""
    bs = jax.lax.stop_gradient(b)
    return jax.lax.map(lambda x: jnp.argmin(jnp.sum((bs - x[None, :]) ** 2, axis=1)), jax.lax.stop_gradient(a),
                       batch_size=_batch(b.shape[0]))


def _nearest_triangle(points: Float[Array, "n 3"], corners: Float[Array, "t 3 3"]) -> Array:
    """Index of the nearest triangle for each point (a dense, chunked search, no gradient)."""
    tris = _Triangles(jax.lax.stop_gradient(corners))
    return jax.lax.map(lambda x: jnp.argmin(_point_triangles_sq(x, tris)), jax.lax.stop_gradient(points),
                       batch_size=_batch(corners.shape[0]))


def matched_triangle_sq(points: Float[Array, "n 3"], corners: Float[Array, "n 3 3"]) -> Float[Array, " n"]:
    """Squared distance from each point to its own triangle `corners[i]`, differentiable in both."""
    near = _Triangles(corners)
    return jax.vmap(lambda x, t: _point_triangles_sq(x, t)[0])(points, jax.tree_util.tree_map(lambda a: a[:, None], near))


def robust_mean(r2: Float[Array, " n"], kind: str, scale, trim) -> Float[Array, ""]:
    """Mean of a robust penalty `rho` of squared residuals `r2` (all in units of the diagonal).

    `"none"`: `mean(r2)`. `"huber"` (Huber 1964): `r2` below `scale^2`, `2 scale r - scale^2`
    above. `"geman_mcclure"` (Geman & McClure 1987): `scale^2 r2 / (scale^2 + r2)`, which
    saturates, so far outliers stop pulling; an infinite scale gives `r2` exactly. `"trimmed"`
    (least trimmed squares, Rousseeuw 1984): the mean of the `1 - trim` smallest `r2` (the
    quantile is a constant of the gradient).
    All equal `r2` for small residuals."""
    if kind == "none":
        return jnp.mean(r2)
    s2 = scale * scale
    if kind == "huber":
        r = jnp.sqrt(jnp.maximum(r2, s2))  # the branch below s2 is not evaluated there: keep sqrt finite
        return jnp.mean(jnp.where(r2 <= s2, r2, 2.0 * scale * r - s2))
    if kind == "geman_mcclure":
        return jnp.mean(r2 / (1.0 + r2 / s2))
    cut = jax.lax.stop_gradient(jnp.quantile(r2, 1.0 - trim))
    keep = (r2 <= cut).astype(r2.dtype)
    return jnp.sum(keep * r2) / jnp.maximum(jnp.sum(keep), 1.0)


class Matches(eqx.Module):
    """Fixed nearest-neighbour matches between posed model points and the target (ICP style):
    `model_to_target (n,)` the nearest target point (or triangle, for `point_to_surface`) of each
    posed point, `target_to_model (m,)` the nearest posed point of each target point."""

    model_to_target: Array
    target_to_model: Array
    normals: Array | None = None  # (n, 3) normal of the target at each model point's match
    plane: Array | None = None  # weight of the point-to-plane terms
    model_normals: Array | None = None  # (m, 3) normal of the posed model at each target point's match
    scales: Array | None = None  # (2,) robust scales of the model-to-target and target-to-model residuals
    target_weights: Array | None = None  # (m, 3) with target_to_model (m, 3): the nearest point of the
    # posed surface to each target point, as barycentric coordinates on the posed triangle's corners


def data_term(kind: str, posed, target, corners, scale, *, robust: str = "none", robust_scale=0.0, trim=0.0,
              one_sided: bool = False, matches: Matches | None = None,
              model_faces: Array | None = None) -> Array:
    """Data term of the fitting losses, relative to the diagonal `scale`.

    `correspondence`: `mean_i |p_i - t_i|^2`. `chamfer`: the symmetric Chamfer distance
    `mean_i rho(min_j |p_i - t_j|^2) + mean_j rho(min_i |t_j - p_i|^2)`. `point_to_surface`: the
    first term with the distance to the target surface `corners (f, 3, 3)` instead. `one_sided`
    keeps only the target-to-model term (a partial scan sees part of the shape: the model's
    unseen points have nothing to match). With the model's triangles `model_faces (f, 3)` the
    target-to-model term takes the distance to the posed surface instead of its nearest vertex:
    zero at the true pose for a target sampled anywhere on the surface (a scan), where the
    nearest vertex is biased. The nearest neighbours are found by a dense search without gradient,
    or taken from `matches`; the distance to them is differentiated."""
    p, t = posed / scale, target / scale
    if kind == "correspondence":
        return robust_mean(jnp.sum((p - t) ** 2, axis=1), robust, robust_scale, trim)
    s_fwd = s_back = robust_scale
    if matches is not None and matches.scales is not None:
        s_fwd, s_back = matches.scales[0], matches.scales[1]
    back = robust_mean(residuals_to_model(t, p, matches, model_faces), robust, s_back, trim)
    if one_sided:
        return back
    return robust_mean(residuals_to_target(kind, p, t, corners, scale, matches), robust, s_fwd, trim) + back


def _with_plane(diff, normals, plane):
    """`|d|^2 + plane (d . n)^2`: point to point plus a point-to-plane term (Chen & Medioni 1992)."""
    r2 = jnp.sum(diff**2, axis=1)
    return r2 if normals is None else r2 + plane * jnp.sum(diff * normals, axis=1) ** 2


def residuals_to_model(t, p, matches: Matches | None, model_faces: Array | None = None) -> Array:
    """Squared residuals of the target points `t` to their nearest posed points `p` (both relative
    to the diagonal), or to the posed surface of `model_faces`, with the point-to-plane term of
    `matches` (posed-model normals) if any. Matches to the surface keep the matched point's
    barycentric coordinates, so that it moves with its triangle (point-to-point ICP on a mesh)."""
    if matches is None and model_faces is not None:
        corners = p[model_faces]
        return matched_triangle_sq(t, corners[_nearest_triangle(t, corners)])
    if matches is None:
        return jnp.sum((t - p[_nearest_index(t, p)]) ** 2, axis=1)
    if matches.target_weights is not None:
        matched = jnp.einsum("mk,mki->mi", matches.target_weights, p[matches.target_to_model])
        return _with_plane(t - matched, matches.model_normals, matches.plane)
    return _with_plane(t - p[matches.target_to_model], matches.model_normals, matches.plane)


def residuals_to_target(kind, p, t, corners, scale, matches: Matches | None) -> Array:
    """Squared residuals of the posed points `p` to the target: nearest target point (`chamfer`,
    with the point-to-plane term of `matches` if any) or nearest target triangle."""
    if kind == "chamfer":
        if matches is None:
            return jnp.sum((p - t[_nearest_index(p, t)]) ** 2, axis=1)
        return _with_plane(p - t[matches.model_to_target], matches.normals, matches.plane)
    c = corners / scale
    mt = _nearest_triangle(p, c) if matches is None else matches.model_to_target
    return matched_triangle_sq(p, c[mt])
