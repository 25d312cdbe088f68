"""Evaluation views of the viewer (after CageLab's visual evaluation): the influence map of a
cage vertex, the deformation magnitude, and the cage-quality view (clearance of the model to the
cage, cage faces that cross the model or the cage itself)."""

from __future__ import annotations

import numpy as np


def colormap(values: np.ndarray, name: str, vmin: float, vmax: float) -> np.ndarray:
    """`(n, 3)` uint8 colours of `values` through the matplotlib colour map `name`."""
    from matplotlib import colormaps

    span = vmax - vmin
    t = np.clip((np.asarray(values, dtype=np.float64) - vmin) / (span if span > 0 else 1.0), 0.0, 1.0)
    return (colormaps[name](t)[:, :3] * 255.0 + 0.5).astype(np.uint8)


def influence_colors(weights_column: np.ndarray) -> tuple[np.ndarray, float]:
    """Diverging colours of one cage vertex's weights: white at 0, red positive, blue negative,
    on a symmetric square-root scale `sign(w) sqrt(|w| / m)`, `m = max |w|` (so that the small
    far-field weights and small negative lobes stay visible). Returns the colours and `m`."""
    w = np.asarray(weights_column, dtype=np.float64)
    m = float(np.abs(w).max()) if w.size else 0.0
    m = m if m > 0 else 1.0
    return colormap(np.sign(w) * np.sqrt(np.abs(w) / m), "RdBu_r", -1.0, 1.0), m


def magnitude_colors(rest: np.ndarray, deformed: np.ndarray, diagonal: float) -> tuple[np.ndarray, float]:
    """Sequential colours of `|V' - V| / diagonal`; returns the colours and the largest value."""
    mag = np.linalg.norm(np.asarray(deformed) - np.asarray(rest), axis=1) / diagonal
    top = float(mag.max()) if mag.size else 0.0
    return colormap(mag, "viridis", 0.0, top if top > 0 else 1.0), top


def _model_crossing_faces(cv, cf, mv, mf) -> np.ndarray:
    """Indices of cage triangles that intersect a model triangle."""
    from ..cages._geometry import aabb_pairs, diagonal, triangles_intersect, volume_tol

    t1, t2 = cv[cf], mv[mf]
    pairs = aabb_pairs(t1.min(axis=1), t1.max(axis=1), t2.min(axis=1), t2.max(axis=1))
    if len(pairs) == 0:
        return np.zeros(0, dtype=np.int64)
    tol = volume_tol(max(diagonal(cv), diagonal(mv)))
    hit = np.zeros(len(pairs), dtype=bool)
    for s in range(0, len(pairs), 200_000):
        p = pairs[s : s + 200_000]
        hit[s : s + 200_000] = triangles_intersect(t1[p[:, 0]], t2[p[:, 1]], tol)
    return np.unique(pairs[hit, 0])


def quality_view(cage_vertices, cage_triangles, model_vertices, model_faces) -> dict:
    """The cage-quality view of a (deformed) cage around a (deformed) model.

    Returns `clearance` `(n,)`: signed distance of each model vertex to the cage surface over
    the model's bounding-box diagonal (negative outside the cage); `crossing` and `self`:
    indices of cage triangles that intersect the model / another cage triangle."""
    from ..cages._geometry import diagonal, inside_mask, self_intersection_pairs, surface_distance

    cv = np.ascontiguousarray(cage_vertices, dtype=np.float64)
    cf = np.ascontiguousarray(cage_triangles, dtype=np.int64)
    mv = np.ascontiguousarray(model_vertices, dtype=np.float64)
    mf = np.ascontiguousarray(model_faces, dtype=np.int64)
    inside = inside_mask(cv, cf, mv)
    dist = surface_distance(mv, cv, cf)
    clearance = np.where(inside, dist, -dist) / diagonal(mv)
    pairs = self_intersection_pairs(cv, cf)
    return {
        "clearance": clearance,
        "crossing": _model_crossing_faces(cv, cf, mv, mf),
        "self": np.unique(pairs.reshape(-1)) if len(pairs) else np.zeros(0, dtype=np.int64),
        "n_outside": int((~inside).sum()),
    }


def clearance_colors(clearance: np.ndarray) -> tuple[np.ndarray, float]:
    """Diverging colours of the signed clearance: blue inside (darker = farther from the cage),
    red for vertices outside; symmetric range. Returns the colours and the range."""
    c = np.asarray(clearance, dtype=np.float64)
    m = float(np.abs(c).max()) if c.size else 0.0
    m = m if m > 0 else 1.0
    return colormap(-c, "RdBu_r", -m, m), m
