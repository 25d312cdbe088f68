"""The `Cage` pytree and its validation."""

from __future__ import annotations

import hashlib
from collections import defaultdict, deque

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._errors import CagejaxError


class CageError(CagejaxError):
    """A cage that is not a closed, consistently outward-oriented, manifold polygon mesh."""


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class Cage(eqx.Module):
    """A closed polygon cage with triangle and (bilinear) quad faces.

    **Fields:**

    - `vertices`: `(c, 3)` float vertex positions.
    - `triangles`: `(t, 3)` int triangles, counter-clockwise seen from outside.
    - `quads`: `(q, 4)` int quads `(q0, q1, q2, q3)`, counter-clockwise seen from outside.

    A `Cage` is a pytree: it can be passed through `jax.jit`, `jax.vmap` and `jax.grad` (the
    connectivity is integer data, so one compilation serves every cage of the same size).
    Construction with concrete arrays validates the cage (see `validate_cage`); pass
    `validate=False` to skip it.
    """

    vertices: Float[Array, "c 3"]
    triangles: Int[Array, "t 3"]
    quads: Int[Array, "q 4"]

    def __init__(
        self,
        vertices: ArrayLike,
        triangles: ArrayLike | None = None,
        quads: ArrayLike | None = None,
        *,
        validate: bool = True,
    ):
        # shapes and dtypes are checked by `validate_cage`, which names the problem
        if triangles is None:
            triangles = np.zeros((0, 3), dtype=np.int32)
        if quads is None:
            quads = np.zeros((0, 4), dtype=np.int32)
        if validate and all(_is_concrete(a) for a in (vertices, triangles, quads)):
            vertices, triangles, quads = validate_cage(vertices, triangles, quads)
        self.vertices = jnp.asarray(vertices)
        if not jnp.issubdtype(self.vertices.dtype, jnp.floating):
            self.vertices = self.vertices.astype(float)
        self.triangles = jnp.asarray(triangles, dtype=jnp.int32)
        self.quads = jnp.asarray(quads, dtype=jnp.int32)

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def n_faces(self) -> int:
        return self.triangles.shape[0] + self.quads.shape[0]

    @property
    def all_triangles(self) -> Int[Array, "t2 3"]:
        """Triangles, followed by each quad split along its `q0-q2` diagonal."""
        split = jnp.concatenate([self.quads[:, [0, 1, 2]], self.quads[:, [0, 2, 3]]], axis=0)
        return jnp.concatenate([self.triangles, split], axis=0)

    def triangulated(self) -> Cage:
        """The same cage with every quad split into two triangles."""
        return Cage(self.vertices, self.all_triangles, None, validate=False)

    def with_vertices(self, vertices: Float[ArrayLike, "c 3"]) -> Cage:
        """The same connectivity with new vertex positions (e.g. a deformed cage)."""
        vertices = jnp.asarray(vertices)
        if vertices.shape != self.vertices.shape:
            raise CageError(f"expected vertices of shape {self.vertices.shape}, got {vertices.shape}")
        return Cage(vertices, self.triangles, self.quads, validate=False)

    def fingerprint(self) -> str:
        """SHA-256 of the vertices rounded to float32 and the connectivity: identifies a rest
        cage whatever its dtype (a float32 copy of a float64 cage has the same fingerprint)."""
        h = hashlib.sha256(b"cage-f32|")
        h.update(array_fingerprint(self.vertices).encode())
        h.update(np.ascontiguousarray(np.asarray(self.triangles, dtype=np.int64)).tobytes())
        h.update(b"|")
        h.update(np.ascontiguousarray(np.asarray(self.quads, dtype=np.int64)).tobytes())
        return h.hexdigest()

    def float64_fingerprint(self) -> str:
        """SHA-256 of the float64 vertices and the connectivity (format 1 binding files)."""
        return float64_fingerprint(self.vertices, self.triangles, self.quads)

    def volume(self) -> float:
        """Signed volume enclosed (positive for outward orientation)."""
        return float(signed_volume(np.asarray(self.vertices), np.asarray(self.all_triangles)))

    def diagonal(self) -> float:
        """Length of the bounding-box diagonal, the scale of every tolerance."""
        v = np.asarray(self.vertices)
        return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def float64_fingerprint(vertices, triangles, quads) -> str:
    """The fingerprint of format 1 binding files: SHA-256 of float64 vertices and int64 faces."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(vertices, dtype=np.float64)).tobytes())
    h.update(np.ascontiguousarray(np.asarray(triangles, dtype=np.int64)).tobytes())
    h.update(b"|")
    h.update(np.ascontiguousarray(np.asarray(quads, dtype=np.int64)).tobytes())
    return h.hexdigest()


def array_fingerprint(values) -> str:
    """SHA-256 of a float array rounded to float32 (little-endian, C order) and its shape: the
    same for the float32 and float64 versions of the same data."""
    a = np.ascontiguousarray(np.asarray(values, dtype=np.float64).astype("<f4"))
    a = np.where(a == 0, np.float32(0), a)  # -0.0 and 0.0 alike
    h = hashlib.sha256(str(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Signed volume of a closed triangle mesh: `sum_t t0 . (t1 x t2) / 6`."""
    if len(triangles) == 0:
        return 0.0
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


def _faces_as_lists(triangles: np.ndarray, quads: np.ndarray) -> list[np.ndarray]:
    return [*triangles, *quads]


def _directed_edges(faces: list[np.ndarray]):
    for fi, f in enumerate(faces):
        k = len(f)
        for j in range(k):
            yield fi, int(f[j]), int(f[(j + 1) % k])


def _check_arrays(vertices, triangles, quads):
    v = np.asarray(vertices)
    t = np.asarray(triangles)
    q = np.asarray(quads)
    if v.ndim != 2 or v.shape[1] != 3:
        raise CageError(f"cage vertices must have shape (c, 3), got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise CageError(f"cage vertices must be real numbers, got dtype {v.dtype}")
    if not np.all(np.isfinite(v)):
        bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
        raise CageError(f"cage vertices contain NaN or Inf (vertices {bad[:10].tolist()})")
    for name, f, k in (("triangles", t, 3), ("quads", q, 4)):
        if f.size == 0:
            continue
        if f.ndim != 2 or f.shape[1] != k:
            raise CageError(f"cage {name} must have shape (n, {k}), got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            if np.issubdtype(f.dtype, np.floating) and np.all(f == np.round(f)):
                pass
            else:
                raise CageError(f"cage {name} must be integer indices, got dtype {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise CageError(f"cage {name} index out of range [0, {len(v)}): min {f.min()}, max {f.max()}")
    t = t.reshape(-1, 3).astype(np.int64)
    q = q.reshape(-1, 4).astype(np.int64)
    if len(t) + len(q) == 0:
        raise CageError("cage has no faces")
    return v, t, q


def validate_cage(vertices, triangles, quads, *, rel_tol: float = 1e-10):
    """Check that a cage is a closed, manifold, consistently outward-oriented polygon mesh.

    Raises `CageError` naming the first problem found: wrong shapes or dtypes, NaN/Inf,
    out-of-range or repeated indices, unreferenced vertices, degenerate faces (area below
    `rel_tol` times the squared bounding-box diagonal), open boundary edges, non-manifold edges
    or vertices, inconsistent orientation, or an inward (negative volume) orientation.
    Returns the arrays as `(float vertices, int64 triangles, int64 quads)`.
    """
    v, t, q = _check_arrays(vertices, triangles, quads)
    faces = _faces_as_lists(t, q)
    for fi, f in enumerate(faces):
        if len(set(f.tolist())) != len(f):
            raise CageError(f"face {fi} {f.tolist()} repeats a vertex")
    used = np.zeros(len(v), dtype=bool)
    used[t.reshape(-1)] = True
    used[q.reshape(-1)] = True
    if not used.all():
        raise CageError(f"cage vertices {np.flatnonzero(~used)[:10].tolist()} are not used by any face")

    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if diag == 0:
        raise CageError("cage vertices are all at one point")
    area_tol = rel_tol * diag * diag
    tri_area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    if len(t) and tri_area.min() <= area_tol:
        fi = int(np.argmin(tri_area))
        raise CageError(f"triangle {fi} {t[fi].tolist()} is degenerate (area {tri_area[fi]:.3g})")
    if len(q):
        qv = v[q]
        quad_area = 0.5 * np.linalg.norm(np.cross(qv[:, 2] - qv[:, 0], qv[:, 3] - qv[:, 1]), axis=1)
        if quad_area.min() <= area_tol:
            fi = int(np.argmin(quad_area))
            raise CageError(f"quad {fi} {q[fi].tolist()} is degenerate (area {quad_area[fi]:.3g})")

    directed = defaultdict(list)
    for fi, a, b in _directed_edges(faces):
        directed[(a, b)].append(fi)
    for (a, b), fs in directed.items():
        if len(fs) > 1:
            if len(directed.get((b, a), [])) + len(fs) > 2:
                raise CageError(f"edge ({a}, {b}) is shared by more than two faces (non-manifold)")
            raise CageError(
                f"faces {fs[0]} and {fs[1]} traverse edge ({a}, {b}) in the same direction: "
                "inconsistent orientation (use orient_faces / load_cage(..., fix_orientation=True))"
            )
        twin = directed.get((b, a))
        if twin is None:
            raise CageError(f"edge ({a}, {b}) of face {fs[0]} is a boundary edge: the cage is not closed")
        if len(twin) + len(fs) > 2:
            raise CageError(f"edge ({a}, {b}) is shared by more than two faces (non-manifold)")
    _check_vertex_manifold(faces, len(v))

    vol = signed_volume(v, np.concatenate([t, q[:, [0, 1, 2]], q[:, [0, 2, 3]]]).astype(np.int64))
    if vol < 0:
        raise CageError(
            f"cage is oriented inward (signed volume {vol:.6g} < 0); faces must be counter-clockwise "
            "seen from outside (use orient_faces / load_cage(..., fix_orientation=True))"
        )
    if vol <= rel_tol * diag**3:
        raise CageError(f"cage encloses no volume (signed volume {vol:.3g})")
    return v, t, q


def _check_vertex_manifold(faces, n_vertices):
    """Each vertex's incident faces must form one fan (no 'bow-tie' vertices)."""
    # next_around[v][a] = b for the corner (a, v, b): walking the fan around v
    next_around: list[dict[int, int]] = [dict() for _ in range(n_vertices)]
    counts = np.zeros(n_vertices, dtype=np.int64)
    for f in faces:
        k = len(f)
        for j in range(k):
            a, vtx, b = int(f[j - 1]), int(f[j]), int(f[(j + 1) % k])
            next_around[vtx][b] = a
            counts[vtx] += 1
    for vtx in range(n_vertices):
        fan = next_around[vtx]
        start = next(iter(fan))
        cur, steps = start, 0
        while True:
            cur = fan[cur]
            steps += 1
            if cur == start or steps > counts[vtx]:
                break
        if steps != counts[vtx]:
            raise CageError(f"vertex {vtx} is non-manifold: its faces form more than one fan")


def orient_faces(vertices: ArrayLike, triangles: ArrayLike | None, quads: ArrayLike | None = None):
    """Flip faces so the cage is consistently oriented with outward normals.

    Propagates orientation across shared edges (breadth first), then flips everything if the
    signed volume is negative. Returns `(triangles, quads)`. Raises `CageError` for surfaces
    that cannot be oriented (non-manifold, open or non-orientable).
    """
    v, t, q = _check_arrays(
        vertices,
        np.zeros((0, 3), dtype=np.int64) if triangles is None else triangles,
        np.zeros((0, 4), dtype=np.int64) if quads is None else quads,
    )
    faces = [list(map(int, f)) for f in _faces_as_lists(t, q)]
    by_edge = defaultdict(list)
    for fi, a, b in _directed_edges([np.asarray(f) for f in faces]):
        by_edge[(min(a, b), max(a, b))].append((fi, a, b))
    for key, uses in by_edge.items():
        if len(uses) != 2:
            kind = "boundary" if len(uses) == 1 else "non-manifold"
            raise CageError(f"cannot orient: edge {key} is a {kind} edge")
    flipped = [None] * len(faces)
    for seed in range(len(faces)):
        if flipped[seed] is not None:
            continue
        flipped[seed] = False
        queue = deque([seed])
        while queue:
            fi = queue.popleft()
            f = faces[fi][::-1] if flipped[fi] else faces[fi]
            for j in range(len(f)):
                a, b = f[j], f[(j + 1) % len(f)]
                for gj, ga, gb in by_edge[(min(a, b), max(a, b))]:
                    if gj == fi:
                        continue
                    # the neighbour must traverse (b, a)
                    want_flip = (ga, gb) == (a, b)
                    if flipped[gj] is None:
                        flipped[gj] = want_flip
                        queue.append(gj)
                    elif flipped[gj] != want_flip:
                        raise CageError("cannot orient: the surface is non-orientable")
    faces = [f[::-1] if fl else f for f, fl in zip(faces, flipped, strict=True)]
    # a reversed quad (q0,q1,q2,q3) -> (q3,q2,q1,q0); rotate to keep q0 first: (q0,q3,q2,q1)
    faces = [[f[-1], *f[:-1]] if fl and len(f) == 4 else f for f, fl in zip(faces, flipped, strict=True)]
    new_t = np.array([f for f in faces if len(f) == 3], dtype=np.int64).reshape(-1, 3)
    new_q = np.array([f for f in faces if len(f) == 4], dtype=np.int64).reshape(-1, 4)
    vol = signed_volume(v, np.concatenate([new_t, new_q[:, [0, 1, 2]], new_q[:, [0, 2, 3]]]))
    if vol < 0:
        new_t = new_t[:, ::-1].copy()
        new_q = new_q[:, [0, 3, 2, 1]].copy()
    return new_t, new_q
