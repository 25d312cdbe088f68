"""Nearest neighbours on the host for the scan fit: a KD-tree (`scipy.spatial.cKDTree`) over
points, and libigl's AABB tree over triangles. Queried between optimizer steps, never traced;
the matches they return are constants of the loss (ICP style)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


class PointIndex:
    """A KD-tree over fixed points (the target cloud), built once and queried many times."""

    def __init__(self, points: np.ndarray):
        self.points = np.asarray(points, dtype=np.float64)
        self.tree = cKDTree(self.points)

    def query(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`(squared distances, indices)` of the nearest indexed point of each query."""
        d, i = self.tree.query(np.asarray(queries, dtype=np.float64), k=1, workers=1)
        return d * d, i.astype(np.int32)


class SurfaceIndex:
    """Nearest triangle of a fixed triangle mesh (libigl's AABB tree, `point_mesh_squared_distance`)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)

    def query(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`(squared distances, triangle indices)` of the nearest triangle of each query."""
        import igl

        d, i, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(queries, dtype=np.float64), self.vertices,
                                                  self.faces)
        return np.asarray(d), np.asarray(i, dtype=np.int32)


def nearest_on_triangles(queries: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """`(squared distances, corner indices (n, 3), barycentric coordinates (n, 3), unit normals
    (n, 3))` of the nearest point of the triangle mesh for each query (libigl's AABB tree)."""
    import igl

    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    d, i, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(queries, dtype=np.float64), vertices,
                                                    np.ascontiguousarray(faces, dtype=np.int64))
    corners = np.asarray(faces)[np.asarray(i)]
    a, b, c = (vertices[corners[:, k]] for k in range(3))
    e1, e2, q = b - a, c - a, np.asarray(closest) - a
    g11, g12, g22 = np.sum(e1 * e1, 1), np.sum(e1 * e2, 1), np.sum(e2 * e2, 1)
    r1, r2 = np.sum(q * e1, 1), np.sum(q * e2, 1)
    det = g11 * g22 - g12 * g12
    ok = det > 1e-300
    det = np.where(ok, det, 1.0)
    w1 = np.where(ok, (g22 * r1 - g12 * r2) / det, 1 / 3)
    w2 = np.where(ok, (g11 * r2 - g12 * r1) / det, 1 / 3)
    weights = np.clip(np.stack([1 - w1 - w2, w1, w2], axis=1), 0.0, 1.0)
    weights /= weights.sum(axis=1, keepdims=True)
    normal = np.cross(e1, e2)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    return np.asarray(d), corners.astype(np.int32), weights, normal / np.where(length > 0, length, 1.0)


def nearest(queries: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(squared distances, indices)` of the nearest of `points` for each query (a fresh KD-tree)."""
    return PointIndex(points).query(queries)


def cloud_neighbours(points: np.ndarray, k: int = 12) -> np.ndarray:
    """`(n, k)` indices of each point's `k` nearest points (itself first)."""
    points = np.asarray(points, dtype=np.float64)
    return cKDTree(points).query(points, k=min(k, len(points)), workers=1)[1]


def cloud_normals(points: np.ndarray, k: int = 12, neighbours: np.ndarray | None = None) -> np.ndarray:
    """Unit normals of a point cloud, up to sign: the least-variance direction of each point's
    `k` nearest neighbours (Hoppe et al. 1992, Sec. 3.2), or of the given `neighbours (n, k)`.
    The eigenvectors are in closed form (`_least_eigenvectors`), LAPACK's `eigh` only where the
    least eigenvalue repeats."""
    points = np.asarray(points, dtype=np.float64)
    idx = cloud_neighbours(points, k) if neighbours is None else neighbours
    nb = points[idx]
    nb -= nb.mean(axis=1, keepdims=True)
    x, y, z = nb[..., 0], nb[..., 1], nb[..., 2]
    cov = np.stack([(x * x).sum(1), (y * y).sum(1), (z * z).sum(1),
                    (x * y).sum(1), (x * z).sum(1), (y * z).sum(1)])
    normals, ok = _least_eigenvectors(cov)
    if not ok.all():  # a repeated least eigenvalue (e.g. collinear neighbours): LAPACK for those
        bad = np.flatnonzero(~ok)
        _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb[bad], nb[bad]))
        normals[bad] = vecs[:, :, 0]
    return normals


def _least_eigenvectors(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit eigenvectors `(n, 3)` of the least eigenvalues of symmetric 3x3 matrices given by
    their entries `(6, n)` (xx, yy, zz, xy, xz, yz), and where they are well defined. The
    eigenvalue solves the characteristic cubic in trigonometric form (Smith 1961); the vector is
    the largest cross product of two rows of `C - lambda I`. Not well defined where the two least
    eigenvalues (nearly) coincide, e.g. collinear points."""
    a, b, c, d, e, f = cov
    q = (a + b + c) / 3
    p = np.sqrt(((a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2 * (d * d + e * e + f * f)) / 6)
    safe = np.where(p > 0, p, 1.0)
    det = (a - q) * ((b - q) * (c - q) - f * f) - d * (d * (c - q) - f * e) + e * (d * f - (b - q) * e)
    phi = np.arccos(np.clip(det / (2 * safe**3), -1.0, 1.0)) / 3
    lam = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    r0 = np.stack([a - lam, d, e], axis=1)
    r1 = np.stack([d, b - lam, f], axis=1)
    r2 = np.stack([e, f, c - lam], axis=1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)
    norms = np.linalg.norm(cands, axis=2)
    best = norms.argmax(axis=1)
    rows = np.arange(len(best))
    norm = norms[rows, best]
    # the two least eigenvalues are 2 sqrt(3) p sin(phi) apart, and arccos loses accuracy near
    # phi = 0: the vector is accurate to about eps / phi^2, so LAPACK takes those with phi < 1e-3
    ok = (norm > 1e-10 * np.maximum(3 * q, 1e-300) ** 2) & (phi > 1e-3)
    return cands[rows, best] / np.where(ok, norm, 1.0)[:, None], ok


class MovingCloudNormals:
    """`cloud_normals` of a point set that moves a little between calls (the posed model during
    one stage of the scan fit): the neighbours are found at the first call and kept."""

    def __init__(self, k: int = 12):
        self.k = k
        self.neighbours = None

    def __call__(self, points: np.ndarray) -> np.ndarray:
        if self.neighbours is None or len(self.neighbours) != len(points):
            self.neighbours = cloud_neighbours(points, self.k)
        return cloud_normals(points, neighbours=self.neighbours)
