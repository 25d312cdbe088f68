"""Points on every face, edge and vertex of a triangle cage, and points just off them."""

import numpy as np

# offsets along the (averaged) outward normal, relative to the diagonal: > 0 outside
OFFSETS = (0.0, 1e-10, -1e-10, 1e-7, -1e-7, 1e-4, -1e-4)


def cage_positions(cage, per_kind=None, rng=None):
    """``(points, kind, offset, inside)``: face centroids, edge midpoints and vertices (``per_kind``
    of each at most, chosen at random), each moved by every entry of `OFFSETS`; ``inside`` from
    the winding number (libigl), the on-cage points counted as inside."""
    import igl

    v = np.asarray(cage.vertices, float)
    t = np.asarray(cage.all_triangles, np.int64)
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n /= np.linalg.norm(n, axis=1)[:, None]
    edges = {}
    for f, tri in enumerate(t):
        for k in range(3):
            edges.setdefault(tuple(sorted((tri[k], tri[(k + 1) % 3]))), []).append(f)
    e = np.array(sorted(edges))
    vn = np.zeros_like(v)
    np.add.at(vn, t.ravel(), np.repeat(n, 3, axis=0))
    groups = [
        ("face", v[t].mean(1), n),
        ("edge", 0.5 * (v[e[:, 0]] + v[e[:, 1]]), np.array([n[edges[tuple(x)]].sum(0) for x in e])),
        ("vertex", v, vn),
    ]
    pts, nrm, kind = [], [], []
    for name, p, d in groups:
        if per_kind is not None and len(p) > per_kind:
            pick = (rng or np.random.default_rng(0)).choice(len(p), per_kind, replace=False)
            p, d = p[pick], d[pick]
        pts.append(p)
        nrm.append(d / np.linalg.norm(d, axis=1)[:, None])
        kind += [name] * len(p)
    pts, nrm, kind = np.concatenate(pts), np.concatenate(nrm), np.array(kind)
    diag = np.linalg.norm(v.max(0) - v.min(0))
    points = np.concatenate([pts + o * diag * nrm for o in OFFSETS])
    offset = np.repeat(OFFSETS, len(pts))
    inside = (offset == 0) | (igl.winding_number(v, t, points) > 0.5)
    return points, np.tile(kind, len(OFFSETS)), offset, inside


def rounding_bound(offset, scale):
    """Accuracy expected at a point ``|offset|`` diagonals from a cage edge: the offsets ``t - x``
    are rounded to ``eps |t - x|``, which moves the point ~1e-16 diag relative to the edge, and the
    coordinates vary like ``1 / distance`` there; ``scale`` sets the cage's constant."""
    off = np.abs(np.asarray(offset, float))
    return 1e-12 + np.where(off > 0, scale * 1e-18 / np.maximum(off, 1e-300), 0.0)
