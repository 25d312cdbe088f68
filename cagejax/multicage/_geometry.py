"""Device-side point-mesh queries for binding to a multicage: generalized winding numbers and
distances to triangle sets, evaluated in JAX a batch of points at a time."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._chunk import map_points


def _solid_angles(x: Float[Array, " 3"], corners: Float[Array, "t 3 3"]) -> Float[Array, " t"]:
    """Signed solid angle of each triangle seen from `x` (Van Oosterom and Strackee 1983)."""
    a, b, c = (corners[:, i] - x[None, :] for i in range(3))
    la, lb, lc = (jnp.linalg.norm(u, axis=1) for u in (a, b, c))

    def dot(u, v):
        return jnp.sum(u * v, axis=1)

    num = dot(a, jnp.cross(b, c))
    den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
    return 2.0 * jnp.arctan2(num, den)


def _segment_sq(x, p, q):
    d, xp = q - p, x[None, :] - p
    t = jnp.clip(jnp.sum(xp * d, axis=1) / jnp.maximum(jnp.sum(d * d, axis=1), 1e-300), 0.0, 1.0)
    r = xp - t[:, None] * d
    return jnp.sum(r * r, axis=1)


def _triangle_sq_distances(x: Float[Array, " 3"], corners: Float[Array, "t 3 3"]) -> Float[Array, " t"]:
    """Squared distance from `x` to each triangle: to its plane where the foot falls inside it,
    otherwise to its nearest edge (degenerate triangles use their edges only)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    ab, ac, ap = b - a, c - a, x[None, :] - a
    n = jnp.cross(ab, ac)
    nn = jnp.sum(n * n, axis=1)
    ok = nn > 1e-30 * jnp.sum(ab * ab + ac * ac, axis=1) ** 2
    safe = jnp.where(ok, nn, 1.0)
    s = jnp.sum(jnp.cross(ap, ac) * n, axis=1) / safe  # barycentric weight of b
    t = jnp.sum(jnp.cross(ab, ap) * n, axis=1) / safe  # of c
    inside = ok & (s >= 0) & (t >= 0) & (s + t <= 1)
    plane = jnp.sum(ap * n, axis=1) ** 2 / safe
    edges = jnp.minimum(jnp.minimum(_segment_sq(x, a, b), _segment_sq(x, b, c)), _segment_sq(x, c, a))
    return jnp.where(inside, plane, edges)


@functools.partial(jax.jit, static_argnames=("query",))
def _query(points, corners, mask, *, query: str):
    """Per point and triangle group: winding number (`mask` selects the group's triangles) or
    the distance to the nearest masked triangle (`inf` for an empty group)."""
    if query == "winding":

        def kernel(x):
            return (mask * _solid_angles(x, corners).reshape(mask.shape)).sum(axis=1) / (4.0 * jnp.pi)

    else:

        def kernel(x):
            sq = jnp.where(mask, _triangle_sq_distances(x, corners).reshape(mask.shape), jnp.inf)
            return jnp.sqrt(sq.min(axis=1))

    return map_points(kernel, points, batch_size=None, work_per_point=mask.size)


def point_queries(
    points: Float[ArrayLike, "n 3"],
    vertices: Float[ArrayLike, "N 3"],
    groups: list[Int[ArrayLike, "_t 3"]],
    query: str,
) -> Float[Array, "n g"]:
    """Winding numbers (`query="winding"`) or distances (`"distance"`) of `points` with respect
    to each triangle group (indices into `vertices`), `(n, len(groups))`, computed on the device.
    Points and triangle groups are padded to powers of two so that few sizes compile."""
    points = jnp.asarray(points)
    n = points.shape[0]
    dtype = points.dtype if jnp.issubdtype(points.dtype, jnp.floating) else jnp.result_type(float)
    tris = [np.asarray(g, np.int64).reshape(-1, 3) for g in groups]
    width = 1 << int(np.ceil(np.log2(max(16, *(len(t) for t in tris)))))  # few shapes compile
    ids = np.zeros((len(tris), width, 3), np.int64)
    mask = np.zeros((len(tris), width), bool)
    for k, t in enumerate(tris):
        ids[k, : len(t)] = t
        mask[k, : len(t)] = True
    corners = jnp.asarray(np.asarray(vertices)[ids.reshape(-1, 3)], dtype).reshape(-1, 3, 3)
    size = max(256, 1 << int(np.ceil(np.log2(max(n, 1)))))
    padded = jnp.concatenate([points.astype(dtype), jnp.zeros((size - n, 3), dtype)])
    out = _query(padded, corners, jnp.asarray(mask), query=query)
    return out[:n]
