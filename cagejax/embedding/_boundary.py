"""Dirichlet data on a tet mesh of the cage interior, and the boundary policy for given meshes."""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Float

from .._cage import Cage
from ._errors import EmbeddingError
from ._fem import boundary_faces, tet_volumes
from ._tetrahedralize import _orient_positive


def _inverse_bilinear(p, q0, q1, q2, q3, iters=20):
    """(u, v) with `p ~ (1-u)(1-v) q0 + u(1-v) q1 + uv q2 + (1-u)v q3` (Gauss-Newton, vectorized)."""
    u = np.full(len(p), 0.5)
    v = np.full(len(p), 0.5)
    for _ in range(iters):
        x = ((1 - u) * (1 - v))[:, None] * q0 + (u * (1 - v))[:, None] * q1
        x = x + (u * v)[:, None] * q2 + ((1 - u) * v)[:, None] * q3
        du = (1 - v)[:, None] * (q1 - q0) + v[:, None] * (q2 - q3)
        dv = (1 - u)[:, None] * (q3 - q0) + u[:, None] * (q2 - q1)
        r = p - x
        a11, a12, a22 = np.einsum("ij,ij->i", du, du), np.einsum("ij,ij->i", du, dv), np.einsum("ij,ij->i", dv, dv)
        b1, b2 = np.einsum("ij,ij->i", du, r), np.einsum("ij,ij->i", dv, r)
        det = a11 * a22 - a12 * a12
        det = np.where(det == 0, 1.0, det)
        u = u + (a22 * b1 - a12 * b2) / det
        v = v + (a11 * b2 - a12 * b1) / det
    x = ((1 - u) * (1 - v))[:, None] * q0 + (u * (1 - v))[:, None] * q1
    x = x + (u * v)[:, None] * q2 + ((1 - u) * v)[:, None] * q3
    return u, v, np.linalg.norm(p - x, axis=1)


def boundary_conditions(
    tet_vertices: Float[ArrayLike, "m 3"],
    tets: ArrayLike,
    cage: Cage,
    *,
    rel_tol: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray]:
    """Dirichlet values of the cage's hat functions at the mesh vertices on the cage.

    Like `igl::boundary_conditions`, but with tolerances relative to the cage's bounding-box
    diagonal (`rel_tol * diag`) instead of libigl's absolute plane distance 0.1 (docs/formulas.md §14.5):
    a mesh vertex at a cage vertex gets its Kronecker delta; one on a cage triangle its
    barycentric coordinates; one on a quad its bilinear coordinates `(1-u)(1-v), u(1-v), uv,
    (1-u)v` (the quad's own parametrization, not its triangulation).

    **Returns:** `(boundary_indices (b,) int64, boundary_values (b, c) float64)`, sorted by index.
    """
    V = np.asarray(tet_vertices, dtype=np.float64)
    cage_v = np.asarray(cage.vertices, dtype=np.float64)
    c = len(cage_v)
    diag = float(np.linalg.norm(cage_v.max(axis=0) - cage_v.min(axis=0)))
    tol = rel_tol * diag
    values = np.zeros((len(V), c))
    found = np.zeros(len(V), dtype=bool)

    from scipy.spatial import cKDTree

    tree = cKDTree(V)
    dist, idx = tree.query(cage_v)
    at_vertex = dist <= tol
    values[idx[at_vertex], np.flatnonzero(at_vertex)] = 1.0
    found[idx[at_vertex]] = True

    def candidates(corners):
        centre = corners.mean(axis=0)
        radius = np.linalg.norm(corners - centre[None, :], axis=1).max() + tol
        cand = np.asarray(tree.query_ball_point(centre, radius), dtype=np.int64)
        return cand[~found[cand]]

    for tri in np.asarray(cage.triangles, dtype=np.int64):
        a, b, d = cage_v[tri]
        cand = candidates(cage_v[tri])
        if len(cand) == 0:
            continue
        n = np.cross(b - a, d - a)
        area2 = np.linalg.norm(n)
        p = V[cand]
        height = (p - a[None, :]) @ n / area2
        lam1 = np.einsum("ij,j->i", np.cross(d[None, :] - p, a[None, :] - p), n) / area2**2
        lam2 = np.einsum("ij,j->i", np.cross(a[None, :] - p, b[None, :] - p), n) / area2**2
        lam0 = 1.0 - lam1 - lam2
        lam = np.stack([lam0, lam1, lam2], axis=1)
        # lam_k is the in-plane distance to edge k over the height h_k = area2 / |edge k|
        edge_len = np.array([np.linalg.norm(d - b), np.linalg.norm(a - d), np.linalg.norm(b - a)])
        ok = (np.abs(height) <= tol) & np.all(lam >= -tol * edge_len[None, :] / area2, axis=1)
        sel = cand[ok]
        lam = np.clip(lam[ok], 0.0, None)
        lam /= lam.sum(axis=1, keepdims=True)
        values[sel[:, None], tri[None, :]] = lam
        found[sel] = True

    for quad in np.asarray(cage.quads, dtype=np.int64):
        q = cage_v[quad]
        cand = candidates(q)
        if len(cand) == 0:
            continue
        u, v, dist_q = _inverse_bilinear(V[cand], *(q[k][None, :] for k in range(4)))
        edge = min(np.linalg.norm(q[(k + 1) % 4] - q[k]) for k in range(4))
        slack = tol / edge
        ok = (dist_q <= tol) & (u >= -slack) & (u <= 1 + slack) & (v >= -slack) & (v <= 1 + slack)
        sel = cand[ok]
        u, v = np.clip(u[ok], 0.0, 1.0), np.clip(v[ok], 0.0, 1.0)
        vals = np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], axis=1)
        values[sel[:, None], quad[None, :]] = vals
        found[sel] = True

    indices = np.flatnonzero(found)
    return indices.astype(np.int64), values[indices]


def check_boundary_covered(tets, boundary_indices) -> None:
    """Raise `EmbeddingError` unless every boundary vertex of the tet mesh has a Dirichlet value."""
    bverts = np.unique(boundary_faces(np.asarray(tets)))
    missing = np.setdiff1d(bverts, boundary_indices)
    if len(missing):
        raise EmbeddingError(
            f"{len(missing)} boundary vertices of the tet mesh are not on the cage (e.g. vertices "
            f"{missing[:10].tolist()}): the tet mesh does not embed this cage"
        )


DEFAULT_BOUNDARY_TOL = 1e-6


def _as_embedding(embedding) -> tuple[np.ndarray, np.ndarray]:
    try:
        V, T = embedding
    except (TypeError, ValueError):
        raise EmbeddingError("embedding must be None or a (tet_vertices, tets) pair") from None
    V = np.array(V, dtype=np.float64)
    T = np.asarray(T)
    if V.ndim != 2 or V.shape[1] != 3 or T.ndim != 2 or T.shape[1] != 4:
        raise EmbeddingError(f"embedding must be (m, 3) vertices and (k, 4) tets, got {V.shape}, {T.shape}")
    if not np.all(np.isfinite(V)):
        raise EmbeddingError("embedding vertices contain NaN or Inf")
    if len(T) == 0 or not np.issubdtype(T.dtype, np.integer) or T.min() < 0 or T.max() >= len(V):
        raise EmbeddingError("embedding tets must be integer indices into its vertices")
    return V, T.astype(np.int64)


def _closest_on_cage(p: np.ndarray, cage: Cage) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each point to the cage surface (triangles, bilinear quads) and the closest point."""
    import igl

    cage_v = np.asarray(cage.vertices, dtype=np.float64)
    dist = np.full(len(p), np.inf)
    closest = p.copy()
    tris = np.asarray(cage.triangles, dtype=np.int64)
    if len(tris):
        d2, _, c = igl.point_mesh_squared_distance(p, cage_v, tris)
        dist, closest = np.sqrt(d2), np.asarray(c)
    for quad in np.asarray(cage.quads, dtype=np.int64):
        q = cage_v[quad]
        u, v, _ = _inverse_bilinear(p, *(q[k][None, :] for k in range(4)))
        u, v = np.clip(u, 0.0, 1.0), np.clip(v, 0.0, 1.0)
        x = ((1 - u) * (1 - v))[:, None] * q[0] + (u * (1 - v))[:, None] * q[1]
        x = x + (u * v)[:, None] * q[2] + ((1 - u) * v)[:, None] * q[3]
        d = np.linalg.norm(p - x, axis=1)
        better = d < dist
        dist[better], closest[better] = d[better], x[better]
    return dist, closest


def conform_embedding(
    cage: Cage, embedding, *, boundary_tol: float | None = None, orient: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The boundary policy of harmonic, bbw and lbc for a given tet mesh `(tet_vertices, tets)`.

    Every boundary vertex of the mesh must lie on the cage and every cage vertex must be a mesh
    vertex, up to `boundary_tol` (relative to the cage's bounding-box diagonal; default
    `DEFAULT_BOUNDARY_TOL`). Vertices within it are snapped onto the cage (cage vertices
    exactly), with a `RuntimeWarning` giving the largest deviation when any moved by more than
    `1e-8` of the diagonal; farther vertices raise `EmbeddingError` naming `boundary_tol`. A
    snap that flattens or inverts a tet is refused too. With `orient`, tets are oriented
    positively (otherwise they keep the given vertex order).

    **Returns:** `(tet_vertices (m, 3) float64, tets (k, 4) int64)`.
    """
    import warnings

    tol_rel = DEFAULT_BOUNDARY_TOL if boundary_tol is None else float(boundary_tol)
    if not (np.isfinite(tol_rel) and tol_rel >= 0):
        raise EmbeddingError(f"boundary_tol must be a non-negative number, got {boundary_tol!r}")
    V, T = _as_embedding(embedding)
    cage_v = np.asarray(cage.vertices, dtype=np.float64)
    diag = float(np.linalg.norm(cage_v.max(axis=0) - cage_v.min(axis=0)))
    tol = tol_rel * diag
    hint = f"boundary_tol={tol_rel:g} of the diagonal; pass a larger boundary_tol to snap them onto the cage"
    bverts = np.unique(boundary_faces(T))
    dist, closest = _closest_on_cage(V[bverts], cage)
    far = dist > tol
    if far.any():
        raise EmbeddingError(
            f"{int(far.sum())} boundary vertices of the tet mesh are off the cage by up to "
            f"{dist.max() / diag:.3g} of the diagonal (e.g. vertices {bverts[far][:10].tolist()}; {hint})"
        )
    signs = np.sign(tet_volumes(V, T))
    moved = np.where(dist > 1e-12 * diag, dist, 0.0)  # leave vertices on the cage bit-exact
    V[bverts[moved > 0]] = closest[moved > 0]
    from scipy.spatial import cKDTree

    gap, near = cKDTree(V).query(cage_v)
    if np.any(gap > tol):
        bad = np.flatnonzero(gap > tol)
        raise EmbeddingError(
            f"cage vertices {bad[:10].tolist()} are not vertices of the embedding (nearest mesh vertex "
            f"{gap.max() / diag:.3g} of the diagonal away; {hint})"
        )
    if len(np.unique(near)) < len(near):
        raise EmbeddingError("two cage vertices snap to the same vertex of the embedding")
    gap = np.where(gap > 0, gap, 0.0)
    V[near] = cage_v
    largest = max(float(moved.max(initial=0.0)), float(gap.max(initial=0.0))) / diag
    if largest > 1e-8:
        n_moved = int(np.sum(moved > 1e-8 * diag) + np.sum(gap > 1e-8 * diag))
        warnings.warn(
            f"snapped {n_moved} vertices of the tet mesh onto the cage (largest deviation {largest:.3g} "
            f"of the diagonal, within boundary_tol={tol_rel:g})",
            RuntimeWarning,
            stacklevel=2,
        )
    flipped = np.sign(tet_volumes(V, T)) != signs
    if np.any(flipped | (signs == 0)):
        raise EmbeddingError(
            f"{int(np.sum(flipped | (signs == 0)))} tets of the embedding are degenerate, or inverted by "
            "snapping the boundary onto the cage"
        )
    return V, (_orient_positive(V, T) if orient else T)
