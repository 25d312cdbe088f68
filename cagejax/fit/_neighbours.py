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


def nearest(queries: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(squared distances, indices)` of the nearest of `points` for each query (a fresh KD-tree)."""
    return PointIndex(points).query(queries)


def cloud_neighbours(points: np.ndarray, k: int = 12) -> np.ndarray:
    """`(n, k)` indices of each point's `k` nearest points (itself first)."""
    points = np.asarray(points, dtype=np.float64)
    return cKDTree(points).query(points, k=min(k, len(points)), workers=1)[1]


def cloud_normals(points: np.ndarray, k: int = 12, neighbours: np.ndarray | None = None) -> np.ndarray:
    """Unit normals of a point cloud, up to sign: the least-variance direction of each point's
    `k` nearest neighbours (Hoppe et al. 1992, Sec. 3.2), or of the given `neighbours (n, k)`."""
    points = np.asarray(points, dtype=np.float64)
    idx = cloud_neighbours(points, k) if neighbours is None else neighbours
    nb = points[idx]
    nb -= nb.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0]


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
