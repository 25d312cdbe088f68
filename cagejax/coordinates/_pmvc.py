"""Positive mean value coordinates (Lipman, Kopf, Cohen-Or, Levin 2007).

The MVC integral restricted to the part of the cage visible from the point:
``w_i(x) = int_{S^2} Gamma_i(xi_1(s)) / |xi_1(s) - x| ds`` with ``xi_1(s)`` the first hit of
the ray ``x + t s``. Evaluated by directional quadrature: the pixel centres of a cube map with
``r x r`` pixels per side and their exact solid angles. The direction set is antipodally
symmetric with equal weights for ``s`` and ``-s``, so ``sum_k s_k dw_k = 0`` to round-off; since
every ray from inside a closed cage hits it, ``sum_i w_i (v_i - x) = sum_k dw_k s_k = 0``: the
coordinates reproduce the identity exactly, whatever the resolution. Rays are cast against
all triangles (Moller-Trumbore) in blocks of directions (memory bounded).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._errors import OutsideCageError
from .._numerics import floating_dtype, is_traced, safe_div, vcross, vdot, vsub
from .._registry import Method, MethodProperties, pointwise_options, positive_int, register
from ._kernels import (
    TriangleSet,
    face_snapping,
    normalized,
    pointwise,
    snap_to_cage,
    tolerances,
    triangle_frame,
    triangle_set,
)

# 6 * 16^2: in bench_reference_ratios its largest discretization error on Spot (against 4x the
# directions) equals that of 6 * 24^2 = 3456 (3.3e-3, set by visibility events) at 2.25x less work;
# 384 directions doubled it (7.3e-3). Reproduction and positivity are exact at every count.
DEFAULT_DIRECTIONS = 6 * 16 * 16


def points_outside(points, vertices, triangles, rel_eps: float) -> np.ndarray:
    """Indices of the points outside the closed triangle cage: generalized winding number below
    1/2 (libigl) and further than ``rel_eps`` times the bounding-box diagonal from the surface
    (points on the cage, within that tolerance, count as inside). Host-side, NumPy in and out."""
    import igl

    p = np.ascontiguousarray(points, dtype=np.float64)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(triangles, dtype=np.int64)
    if len(p) == 0:
        return np.zeros((0,), dtype=np.int64)
    candidates = np.flatnonzero(igl.winding_number(v, f, p) < 0.5)
    if len(candidates) == 0:
        return candidates
    sq_dist, _, _ = igl.point_mesh_squared_distance(p[candidates], v, f)
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    return candidates[np.sqrt(sq_dist) > rel_eps * diag]


def check_inside(points, vertices, triangles, eps: float | None, method: str = "pmvc") -> None:
    """Raise `OutsideCageError` naming the points outside the cage (see `points_outside`)."""
    p = np.asarray(points)
    bad = points_outside(p, vertices, triangles, tolerances(floating_dtype(p, np.asarray(vertices)), eps).rel)
    if len(bad):
        shown = ", ".join(str(int(i)) for i in bad[:10]) + (", ..." if len(bad) > 10 else "")
        raise OutsideCageError(
            f"{len(bad)} of {len(p)} points are outside the cage (points {shown}; first at "
            f"{np.asarray(p[bad[0]], dtype=np.float64).tolist()}); {method} is defined only inside "
            "it (rays from outside miss the cage): use mvc, sbc or qmvc for exterior points"
        )
_PAIRS_PER_BLOCK = 2**14  # direction-triangle pairs evaluated at once per point


def cube_map_directions(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions ``(6 r^2, 3)`` at the pixel centres of a cube map and the exact solid
    angle of each pixel (they sum to ``4 pi``). Antipodally symmetric: direction ``k`` of side
    ``2j + 1`` is minus direction ``k`` of side ``2j``, with the same weight."""
    r = int(resolution)
    edges = np.linspace(-1.0, 1.0, r + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])

    def corner(a, b):  # solid angle of [0, a] x [0, b] on the plane z = 1, signed
        return np.arctan2(a * b, np.sqrt(a * a + b * b + 1.0))

    a0, b0 = np.meshgrid(edges[:-1], edges[:-1], indexing="ij")
    a1, b1 = np.meshgrid(edges[1:], edges[1:], indexing="ij")
    omega = (corner(a1, b1) - corner(a0, b1) - corner(a1, b0) + corner(a0, b0)).ravel()
    a, b = (g.ravel() for g in np.meshgrid(centres, centres, indexing="ij"))
    one = np.ones_like(a)
    dirs = []
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        for sign in (1.0, -1.0):
            d = np.empty((len(a), 3))
            d[:, axis] = sign * one
            d[:, others[0]] = sign * a
            d[:, others[1]] = sign * b
            dirs.append(d)
    dirs = np.concatenate(dirs)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return dirs, np.tile(omega, 6)


def _resolution(n_directions: int) -> int:
    return max(1, int(round(np.sqrt(int(n_directions) / 6.0))))


def _block_hits(x, dirs, omega, tris: TriangleSet, bary_tol: float):
    """Per-triangle corner weights ``sum_k dw_k b_kc / t_k`` of one block of rays."""
    p0, p1, p2 = (tuple(c[None, :] for c in p) for p in tris.corners)  # (1, t)
    e1 = vsub(p1, p0)
    e2 = vsub(p2, p0)
    s = tuple(-c for c in vsub(p0, x))  # x - p0, (1, t)
    d = tuple(dirs[:, j][:, None] for j in range(3))  # (b, 1)
    pvec = vcross(d, e2)  # (b, t)
    det = vdot(e1, pvec)
    inv = safe_div(jnp.ones_like(det), det)
    b1 = vdot(s, pvec) * inv
    qvec = vcross(s, e1)  # (1, t)
    b2 = vdot(d, qvec) * inv
    t = vdot(e2, qvec) * inv
    hit = (det != 0) & (b1 >= -bary_tol) & (b2 >= -bary_tol) & (b1 + b2 <= 1.0 + bary_tol) & (t > 0)
    t_masked = jnp.where(hit, t, jnp.inf)
    first = jnp.argmin(t_masked, axis=1)  # (b,)
    any_hit = jnp.any(hit, axis=1)
    select = jax.nn.one_hot(first, t.shape[1], dtype=t.dtype) * any_hit[:, None]
    scale = select * safe_div(omega[:, None], jnp.where(hit, t, 1.0))  # (b, t)
    b0 = 1.0 - b1 - b2
    return jnp.concatenate([jnp.sum(scale * b, axis=0) for b in (b0, b1, b2)])  # (3t,)


def _pmvc_point(x, data, tol):
    tris, dirs, omega, bary_tol = data

    def body(acc, block):
        bd, bo = block
        return acc + _block_hits(x, bd, bo, tris, bary_tol), None

    acc0 = jnp.zeros((3 * tris.triangles.shape[0],), dtype=x.dtype)
    acc, _ = jax.lax.scan(body, acc0, (dirs, omega))
    weights = normalized(acc @ tris.incidence)
    _, normals, det = triangle_frame(x, tris)
    on_face, _, bary = face_snapping(normals, det, tris, tol)
    return snap_to_cage(x, weights, on_face, bary, tris, tol.rel)


def _prepare(vertices, triangles, tol, *, n_directions: int):
    tris = triangle_set(vertices, triangles)
    dtype = vertices.dtype
    dirs, omega = cube_map_directions(_resolution(n_directions))
    t = tris.triangles.shape[0]
    block = max(1, min(len(dirs), _PAIRS_PER_BLOCK // max(t, 1)))
    n_blocks = -(-len(dirs) // block)
    pad = n_blocks * block - len(dirs)
    dirs = np.concatenate([dirs, np.repeat(dirs[:1], pad, axis=0)])  # zero-weight padding
    omega = np.concatenate([omega, np.zeros(pad)])
    dirs = jnp.asarray(dirs.reshape(n_blocks, block, 3), dtype=dtype)
    omega = jnp.asarray(omega.reshape(n_blocks, block), dtype=dtype)
    bary_tol = float(1e2 * np.finfo(np.dtype(dtype)).eps)
    return (tris, dirs, omega, bary_tol), block * t


def pmvc(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    *,
    n_directions: int = DEFAULT_DIRECTIONS,
    eps: float | None = None,
    batch_size: int | None = None,
) -> Float[Array, "n c"]:
    """Positive mean value coordinates of ``points`` inside a closed triangle cage.

    Lipman, Kopf, Cohen-Or, Levin 2007, "GPU-assisted positive mean value coordinates for mesh
    deformations" (Eq. 4): the MVC integral over the visible part of the cage, here by ray
    casting on a symmetric cube-map direction set (the paper renders a cube map on the GPU).

    **Arguments:**

    - `points`: `(n, 3)` query points inside the cage or on it. Points outside raise
      `OutsideCageError` naming them, checked on the host when the inputs are concrete (here and
      in `cagejax.bind`). Under an outer `jax.jit` the check cannot run and nothing flags them:
      an exterior point gets non-negative weights summing to 1 from the faces its rays hit,
      which do not reproduce it (all zero when no ray hits the cage, e.g. far away). Check
      concrete points first, or test the residual `|w @ V - x|` (round-off inside).
    - `cage_vertices`: `(c, 3)` cage vertex positions.
    - `triangles`: `(t, 3)` outward triangles.
    - `n_directions`: the accuracy/speed knob: rounded to a cube map with `6 r^2` directions,
      `r = round(sqrt(n_directions / 6))`. Cost and discretization error: `O(r^2 t)` per point,
      error `O(1/r)` near visibility events and faster for fully visible regions.
    - `eps`: snapping tolerance relative to the bounding-box diagonal (vertices, faces), also
      the tolerance of the inside check.
    - `batch_size`: points evaluated at once.

    **Returns:** `(n, c)` non-negative weights; rows sum to 1 and reproduce interior points to
    round-off. Only C0 in the points (visibility events); with a discrete direction set the
    weights jump slightly where a ray crosses a silhouette. Compiled on first call (jitted with
    the options static), vmap-able; gradients are finite (those of the discretized integral,
    constant visibility).
    """
    if int(n_directions) < 6:
        raise ValueError(f"n_directions must be at least 6, got {n_directions}")
    if not is_traced(points, cage_vertices, triangles):
        check_inside(points, cage_vertices, triangles, eps)
    return pointwise(_pmvc_point, _prepare, points, cage_vertices, triangles, eps=eps, batch_size=batch_size,
                     n_directions=int(n_directions))  # fmt: skip


def _validate(points, cage, *, eps=None, **_):
    check_inside(points, cage.vertices, cage.all_triangles, eps)


register(Method.of(
    pmvc, "pmvc", "Positive mean value coordinates: MVC over the visible cage (ray-cast quadrature)",
    "Lipman, Kopf, Cohen-Or, Levin 2007",
    MethodProperties.of("lagrange linear_precision positive pointwise", "triangles", "C0"),
    options=pointwise_options(n_directions=positive_int(DEFAULT_DIRECTIONS, 6)), validate=_validate,
))  # fmt: skip
