"""Point location in a tet mesh and barycentric interpolation of vertex values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._errors import EmbeddingError


class _TetGrid:
    """Uniform grid over the tets' bounding boxes: each cell lists the tets overlapping it."""

    def __init__(self, V, T, pad):
        x = V[T]  # (k, 4, 3)
        lo, hi = x.min(axis=1) - pad, x.max(axis=1) + pad
        self.origin = lo.min(axis=0)
        self.h = max(float(np.mean(hi - lo)), 1e-300)
        self.dims = np.floor((hi.max(axis=0) - self.origin) / self.h).astype(np.int64) + 1
        i0 = np.floor((lo - self.origin) / self.h).astype(np.int64)
        n = np.floor((hi - self.origin) / self.h).astype(np.int64) - i0 + 1
        counts = n.prod(axis=1)
        tet_ids = np.repeat(np.arange(len(T)), counts)
        local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        ny, nz = n[tet_ids, 1], n[tet_ids, 2]
        ijk = i0[tet_ids] + np.stack([local // (ny * nz), (local // nz) % ny, local % nz], axis=1)
        cell = self._linear(ijk)
        order = np.argsort(cell, kind="stable")
        self.cell_sorted = cell[order]
        self.tets_sorted = tet_ids[order]
        D = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
        self.inv = np.linalg.inv(D)
        self.x0 = x[:, 0]

    def _linear(self, ijk):
        return (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2]

    def bary(self, p, t):
        l123 = np.einsum("nij,nj->ni", self.inv[t], p - self.x0[t])
        return np.concatenate([1.0 - l123.sum(axis=1, keepdims=True), l123], axis=1)

    def search(self, p):
        """Best tet per point (largest smallest barycentric) among its cell's tets; -1 if none."""
        ijk = np.floor((p - self.origin) / self.h).astype(np.int64)
        in_grid = np.all((ijk >= 0) & (ijk < self.dims[None, :]), axis=1)
        cell = self._linear(np.clip(ijk, 0, self.dims - 1))
        start = np.searchsorted(self.cell_sorted, cell, side="left")
        count = np.where(in_grid, np.searchsorted(self.cell_sorted, cell, side="right") - start, 0)
        best_t = -np.ones(len(p), dtype=np.int64)
        best_min = np.full(len(p), -np.inf)
        best_bary = np.zeros((len(p), 4))
        for s in range(int(count.max(initial=0))):
            act = np.flatnonzero((count > s) & (best_min < 0))
            if len(act) == 0:
                break
            t = self.tets_sorted[start[act] + s]
            lam = self.bary(p[act], t)
            lmin = lam.min(axis=1)
            better = lmin > best_min[act]
            a = act[better]
            best_t[a], best_min[a], best_bary[a] = t[better], lmin[better], lam[better]
        return best_t, best_bary


def _clamp_bary(lam):
    lam = np.clip(lam, 0.0, None)
    return lam / lam.sum(axis=1, keepdims=True)


def locate(
    points: Float[ArrayLike, "n 3"],
    tet_vertices: Float[ArrayLike, "m 3"],
    tets: ArrayLike,
    *,
    outside: str = "error",
    rel_tol: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """The tet containing each point and the point's barycentric coordinates in it.

    Candidates come from a uniform grid over the tets' bounding boxes (exact: a point inside a
    tet is inside its box), so 100k points locate in about a second. Points within
    `rel_tol` times the mesh's bounding-box diagonal of the mesh (e.g. on its boundary up to
    round-off) get clamped barycentrics in the nearest candidate tet.

    **Arguments:**

    - `outside`: what to do with points farther outside: `"error"` raises `EmbeddingError`
      saying how many there are; `"clamp"` assigns the nearest tet (among the 16 with the
      nearest centroids) with barycentrics clamped to be non-negative and renormalized (a
      constant extrapolation of the boundary values, continuous but not exact).

    **Returns:** `(tet_index (n,) int64, barycentric (n, 4) float64)`, rows summing to 1.
    """
    if outside not in ("error", "clamp"):
        raise ValueError(f"outside must be 'error' or 'clamp', got {outside!r}")
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    V = np.asarray(tet_vertices, dtype=np.float64)
    T = np.asarray(tets, dtype=np.int64)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    tol = rel_tol * diag
    grid = _TetGrid(V, T, tol)
    tet, lam = grid.search(P)
    inside = (tet >= 0) & (lam.min(axis=1) >= 0)
    near = (tet >= 0) & ~inside
    if near.any():
        clamped = _clamp_bary(lam[near])
        q = np.einsum("nk,nkj->nj", clamped, V[T[tet[near]]])
        ok = np.linalg.norm(q - P[near], axis=1) <= tol
        idx = np.flatnonzero(near)
        lam[idx[ok]] = clamped[ok]
        inside[idx[ok]] = True
    out = np.flatnonzero(~inside)
    if len(out):
        if outside == "error":
            raise EmbeddingError(
                f"{len(out)} of {len(P)} points are outside the tet mesh (e.g. points {out[:10].tolist()}); "
                "pass outside='clamp' to extrapolate from the nearest tet"
            )
        from scipy.spatial import cKDTree

        k = min(16, len(T))
        _, cand = cKDTree(V[T].mean(axis=1)).query(P[out], k=k)
        cand = cand.reshape(len(out), k)
        best = np.full(len(out), np.inf)
        for kk in range(k):
            t = cand[:, kk]
            cl = _clamp_bary(grid.bary(P[out], t))
            d = np.linalg.norm(np.einsum("nk,nkj->nj", cl, V[T[t]]) - P[out], axis=1)
            better = d < best
            best[better] = d[better]
            tet[out[better]] = t[better]
            lam[out[better]] = cl[better]
    return tet, lam


def interpolate(
    points: Float[ArrayLike, "n 3"],
    tet_vertices: Float[ArrayLike, "m 3"],
    tets: ArrayLike,
    vertex_values: Float[ArrayLike, "m c"],
    *,
    outside: str = "error",
    rel_tol: float = 1e-6,
) -> Float[Array, "n c"]:
    """Barycentric interpolation of per-vertex values `(m, c)` to `points` (see `locate`).

    The location is host work; the interpolation itself is a JAX gather and weighted sum, so it
    is differentiable (and traceable) in `vertex_values`.
    """
    tet, lam = locate(points, tet_vertices, tets, outside=outside, rel_tol=rel_tol)
    corners = np.asarray(tets, dtype=np.int64)[tet]  # (n, 4)
    if not isinstance(vertex_values, jax.core.Tracer):  # concrete: NumPy, nothing to compile
        values = np.asarray(vertex_values)
        dtype = values.dtype if np.issubdtype(values.dtype, np.floating) else np.float64
        out = np.einsum("nk,nkc->nc", lam.astype(dtype), values[corners].astype(dtype))
        return jnp.asarray(out)
    values = jnp.asarray(vertex_values)
    corners = jnp.asarray(corners)
    lam = jnp.asarray(lam, dtype=values.dtype)
    return jnp.einsum("nk,nkc->nc", lam, values[corners])
