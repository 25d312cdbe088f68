"""`MultiCage`: leaf cages over one shared vertex array, validated, and `split_by_plane`."""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike, Float

from .._binding import Binding
from .._binding import bind as bind_cage
from .._cage import Cage, CageError
from .._errors import CagejaxError
from .._registry import get_method


class MultiCageError(CagejaxError):
    """A multicage whose leaves are not valid cages over the shared vertices, or overlap."""


# --------------------------------------------------------------------------------------------
# host-side geometry helpers


def _as_faces(leaf, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A leaf given as `(t, 3)` triangles, `(q, 4)` quads, or a `(triangles, quads)` pair."""
    if isinstance(leaf, tuple | list) and len(leaf) == 2 and not np.isscalar(leaf[0]):
        first = np.asarray(leaf[0])
        if first.ndim == 2 or first.size == 0:
            tris = np.asarray(leaf[0], dtype=np.int64).reshape(-1, 3)
            quads = np.asarray(leaf[1], dtype=np.int64).reshape(-1, 4)
            return tris, quads
    faces = np.asarray(leaf)
    if faces.ndim != 2 or faces.shape[1] not in (3, 4):
        raise MultiCageError(
            f"leaf {k}: faces must be (t, 3) triangles, (q, 4) quads or a (triangles, quads) pair, "
            f"got shape {faces.shape}"
        )
    if not np.issubdtype(faces.dtype, np.integer):
        raise MultiCageError(f"leaf {k}: faces must be integer vertex indices, got dtype {faces.dtype}")
    faces = faces.astype(np.int64)
    if faces.shape[1] == 3:
        return faces, np.zeros((0, 4), np.int64)
    return np.zeros((0, 3), np.int64), faces


def _all_triangles(tris: np.ndarray, quads: np.ndarray) -> np.ndarray:
    return np.concatenate([tris, quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.int64)


def finite_rows(x, what: str, error: type[CagejaxError]) -> np.ndarray:
    """`x` as an `(n, 3)` float array of finite numbers, or `error` naming the bad rows."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise error(f"{what} must have shape (n, 3), got {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = np.flatnonzero(~np.all(np.isfinite(x), axis=1))
        raise error(f"{what} contain NaN or Inf (rows {bad[:10].tolist()})")
    return x


def _winding(vertices, triangles, points) -> np.ndarray:
    """Generalized winding numbers on the host (libigl): the validation is host geometry
    anyway, and a small device call per leaf pair would compile for each pair's sizes."""
    import igl

    if len(points) == 0:
        return np.zeros(0)
    return np.asarray(
        igl.winding_number(
            np.asarray(vertices, float), np.asarray(triangles, np.int64), np.asarray(points, float)
        )
    )


def _segments_cross_triangles(p0, p1, tri, tol):
    """Pairs (segment, triangle) whose interiors intersect (Möller-Trumbore, all pairs)."""
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    d = (p1 - p0)[:, None, :]
    e1, e2 = b - a, c - a
    pv = np.cross(d, e2)
    det = np.einsum("ijk,ijk->ij", np.broadcast_to(e1, pv.shape), pv)
    ok = np.abs(det) > tol
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = p0[:, None, :] - a
    u = np.einsum("ijk,ijk->ij", tv, pv) * inv
    qv = np.cross(tv, np.broadcast_to(e1, tv.shape))
    v = np.einsum("ijk,ijk->ij", np.broadcast_to(d, qv.shape), qv) * inv
    s = np.einsum("ijk,ijk->ij", np.broadcast_to(e2, qv.shape), qv) * inv
    eps = 1e-9
    return ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (s > eps) & (s < 1 - eps)


_INDEX_PATTERNS = (
    (re.compile(r"edge \((\d+), (\d+)\)"), lambda m, g: f"edge ({g[int(m[1])]}, {g[int(m[2])]})"),
    (re.compile(r"vertex (\d+)"), lambda m, g: f"vertex {g[int(m[1])]}"),
    (
        re.compile(r"(face|triangle|quad) (\d+) \[([\d, ]+)\]"),
        lambda m, g: f"{m[1]} {m[2]} {[int(g[int(i)]) for i in m[3].split(',')]}",
    ),
    (
        re.compile(r"vertices \[([\d, ]+)\]"),
        lambda m, g: f"vertices {[int(g[int(i)]) for i in m[1].split(',')]}",
    ),
)


def _global_message(message: str, ids: np.ndarray) -> str:
    """Rewrite the local vertex numbers of a leaf's `CageError` as shared-vertex numbers."""
    for pattern, repl in _INDEX_PATTERNS:
        message = pattern.sub(lambda m, repl=repl: repl(m, ids), message)
    return message


# --------------------------------------------------------------------------------------------
# the multicage


class MultiCage:
    """Leaf cages over one shared vertex array (*Cages, González García et al. 2013).

    **Arguments:**

    - `vertices`: `(N, 3)` shared vertex positions.
    - `leaves`: one face list per leaf over the shared vertices: `(t, 3)` triangles, `(q, 4)`
      quads or a `(triangles, quads)` pair, outward-oriented.

    Validates that each leaf is a closed, outward, manifold cage (errors name the leaf and its
    faces and vertices in the shared numbering), that every vertex belongs to a leaf, that leaves
    overlap nowhere (no vertex or face of one inside another, no edge of one crossing a face of
    another, shared faces oriented oppositely), and that the union of the leaves without their
    shared faces is itself a valid cage (the enclosing cage). Raises `MultiCageError`.

    **Attributes:** `vertices`, `leaves` (`(triangles, quads)` per leaf, shared numbering),
    `leaf_cages` (each leaf as a `Cage` over its own vertices `leaf_vertex_ids[k]`),
    `shared_faces[k]` (triangles of leaf `k` shared with another leaf), `enclosing` (the
    enclosing `Cage` over `enclosing_vertex_ids`), `parent_binding` (see `parent`).
    """

    def __init__(
        self, vertices: Float[ArrayLike, "N 3"], leaves: Sequence, *, _parent: Binding | None = None
    ):
        v = finite_rows(vertices, "shared vertices", MultiCageError)
        if len(leaves) == 0:
            raise MultiCageError("a multicage needs at least one leaf")
        self.vertices = v
        self.leaves = tuple(_as_faces(leaf, k) for k, leaf in enumerate(leaves))
        ids, cages = [], []
        for k, (tris, quads) in enumerate(self.leaves):
            for f in (tris, quads):
                if f.size and (f.min() < 0 or f.max() >= len(v)):
                    raise MultiCageError(
                        f"leaf {k}: face index out of range [0, {len(v)}): {f.min()}..{f.max()}"
                    )
            gid = np.unique(np.concatenate([tris.reshape(-1), quads.reshape(-1)]))
            if gid.size == 0:
                raise MultiCageError(f"leaf {k} has no faces")
            local = np.full(len(v), -1, np.int64)
            local[gid] = np.arange(len(gid))
            try:
                cage = Cage(v[gid], local[tris], local[quads])
            except CageError as err:
                raise MultiCageError(f"leaf {k}: {_global_message(str(err), gid)}") from None
            ids.append(gid)
            cages.append(cage)
        used = np.zeros(len(v), bool)
        for gid in ids:
            used[gid] = True
        if not used.all():
            raise MultiCageError(f"shared vertices {np.flatnonzero(~used)[:10].tolist()} belong to no leaf")
        self.leaf_vertex_ids = tuple(ids)
        self.leaf_cages = tuple(cages)
        self.diagonal = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
        self.shared_faces = self._check_leaves_disjoint()
        self.enclosing_vertex_ids, self.enclosing = self._enclosing_cage()
        self.parent_binding = _parent

    @property
    def n_leaves(self) -> int:
        return len(self.leaves)

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[0]

    def leaf_triangles(self, k: int) -> np.ndarray:
        """Triangles of leaf `k` (quads split), in the shared numbering."""
        return _all_triangles(*self.leaves[k])

    def _check_leaves_disjoint(self) -> tuple[np.ndarray, ...]:
        v = self.vertices
        tris = [self.leaf_triangles(k) for k in range(self.n_leaves)]
        # faces (as vertex sets) of each leaf, to find the shared ones
        polys = []
        for tri, quad in self.leaves:
            polys.append([tuple(f) for f in tri.tolist()] + [tuple(f) for f in quad.tolist()])
        shared = [np.zeros((0, 3), np.int64) for _ in range(self.n_leaves)]
        tol = 1e-12 * self.diagonal**2
        for i in range(self.n_leaves):
            keys_i = {frozenset(f): f for f in polys[i]}
            for j in range(i + 1, self.n_leaves):
                common_faces = []
                for f in polys[j]:
                    g = keys_i.get(frozenset(f))
                    if g is None:
                        continue
                    if _same_cycle(f, g):
                        raise MultiCageError(
                            f"leaves {i} and {j} both have face {list(f)} with the same orientation: "
                            "their interiors overlap (a shared face must be oriented oppositely)"
                        )
                    common_faces.append(f)
                common = set(frozenset(f) for f in common_faces)
                sv = np.intersect1d(self.leaf_vertex_ids[i], self.leaf_vertex_ids[j])
                for a, b in ((i, j), (j, i)):
                    own = [f for f in polys[b] if frozenset(f) not in common]
                    others = np.setdiff1d(self.leaf_vertex_ids[b], sv)
                    probe = np.concatenate(
                        [v[others], np.array([v[list(f)].mean(axis=0) for f in own]).reshape(-1, 3)]
                    )
                    w = _winding(v, tris[a], probe)
                    inside = np.flatnonzero(w > 0.5)
                    if inside.size:
                        p = int(inside[0])
                        what = (
                            f"vertex {int(others[p])}"
                            if p < len(others)
                            else f"face {list(own[p - len(others)])}"
                        )
                        raise MultiCageError(
                            f"leaves {a} and {b} overlap: {what} of leaf {b} lies inside leaf {a}"
                        )
                    # edges of b that share no vertex with a face of a must not cross it
                    edges = {tuple(sorted((f[m], f[(m + 1) % len(f)]))) for f in own for m in range(len(f))}
                    edges = np.array(sorted(edges), np.int64).reshape(-1, 2)
                    if len(edges) == 0:
                        continue
                    hit = _segments_cross_triangles(v[edges[:, 0]], v[edges[:, 1]], v[tris[a]], tol)
                    touching = (edges[:, None, :, None] == tris[a][None, :, None, :]).any(axis=(2, 3))
                    hit &= ~touching
                    if hit.any():
                        e, t = np.argwhere(hit)[0]
                        raise MultiCageError(
                            f"leaves {a} and {b} overlap: edge {edges[e].tolist()} of leaf {b} crosses "
                            f"face {tris[a][t].tolist()} of leaf {a}"
                        )
                for f in common_faces:
                    tri = np.array([f[:3]] if len(f) == 3 else [[f[0], f[1], f[2]], [f[0], f[2], f[3]]])
                    shared[j] = np.concatenate([shared[j], tri])
                    shared[i] = np.concatenate([shared[i], tri[:, ::-1]])
        return tuple(shared)

    def _enclosing_cage(self) -> tuple[np.ndarray, Cage]:
        if self.n_leaves == 1:
            return self.leaf_vertex_ids[0], self.leaf_cages[0]
        counts: dict[frozenset, int] = defaultdict(int)
        for tri, quad in self.leaves:
            for f in [*tri.tolist(), *quad.tolist()]:
                counts[frozenset(f)] += 1
        keep_t, keep_q = [], []
        for tri, quad in self.leaves:
            keep_t += [f for f in tri.tolist() if counts[frozenset(f)] == 1]
            keep_q += [f for f in quad.tolist() if counts[frozenset(f)] == 1]
        keep_t = np.array(keep_t, np.int64).reshape(-1, 3)
        keep_q = np.array(keep_q, np.int64).reshape(-1, 4)
        gid = np.unique(np.concatenate([keep_t.reshape(-1), keep_q.reshape(-1)]))
        local = np.full(self.n_vertices, -1, np.int64)
        local[gid] = np.arange(len(gid))
        try:
            cage = Cage(self.vertices[gid], local[keep_t], local[keep_q])
        except CageError as err:
            raise MultiCageError(
                f"the union of the leaves (without their shared faces) is not a valid cage: "
                f"{_global_message(str(err), gid)}"
            ) from None
        return gid, cage

    def parent(self, cage: Cage | tuple, method: str = "mvc", **options) -> MultiCage:
        """This multicage with a coarser control cage above it: the shared vertices are bound
        to `cage` with `method`, so posing the coarse cage moves every leaf (see
        `MultiBinding.deform_parent`). The shared vertices must lie inside `cage`."""
        coarse = cage if isinstance(cage, Cage) else Cage(*cage)
        w = _winding(np.asarray(coarse.vertices), np.asarray(coarse.all_triangles), self.vertices)
        outside = np.flatnonzero(w < 0.5)
        if outside.size and not get_method(method).properties.exterior:
            raise MultiCageError(
                f"shared vertices {outside[:10].tolist()} lie outside the parent cage "
                f"({outside.size} in all) and {method!r} has no exterior extension"
            )
        parent = bind_cage(self.vertices, coarse, method, **options)
        return MultiCage(self.vertices, self.leaves, _parent=parent)


def _same_cycle(f, g) -> bool:
    f, g = list(f), list(g)
    k = g.index(f[0])
    return g[k:] + g[:k] == f


# --------------------------------------------------------------------------------------------
# splitting a cage by a plane


def _ear_clip(loop: list[int], xy: np.ndarray, tol: float) -> list[list[int]]:
    """Triangulate a simple counter-clockwise polygon (indices into `xy`) by ear clipping,
    never cutting off a zero-area ear while a proper one exists."""

    def area2(a, b, c):
        return (xy[b, 0] - xy[a, 0]) * (xy[c, 1] - xy[a, 1]) - (xy[b, 1] - xy[a, 1]) * (xy[c, 0] - xy[a, 0])

    def inside(p, a, b, c):
        return area2(a, b, p) >= -tol and area2(b, c, p) >= -tol and area2(c, a, p) >= -tol

    poly = list(loop)
    out = []
    while len(poly) > 3:
        best = None
        for m in range(len(poly)):
            a, b, c = poly[m - 1], poly[m], poly[(m + 1) % len(poly)]
            ar = area2(a, b, c)
            if ar <= tol:
                continue
            if any(inside(q, a, b, c) for q in poly if q not in (a, b, c)):
                continue
            # prefer the ear with the best shape (largest smallest angle proxy)
            lengths = sum(float(np.sum((xy[u] - xy[w]) ** 2)) for u, w in ((a, b), (b, c), (c, a)))
            quality = ar / lengths
            if best is None or quality > best[0]:
                best = (quality, m)
        if best is None:
            raise MultiCageError("cannot triangulate the cut polygon (it is not simple)")
        m = best[1]
        a, b, c = poly[m - 1], poly[m], poly[(m + 1) % len(poly)]
        out.append([a, b, c])
        poly.pop(m)
    if area2(*poly) <= tol:
        raise MultiCageError("cannot triangulate the cut polygon (a degenerate last triangle)")
    out.append(poly)
    return out


def split_by_plane(cage: Cage, normal: Sequence[float] | Float[ArrayLike, " 3"], offset: float) -> MultiCage:
    """Split a cage by the plane `normal . x = offset` into a two-leaf `MultiCage`.

    Leaf 0 is the part with `normal . x < offset`, leaf 1 the rest. Faces that cross the plane
    are split at new vertices; the cut polygons are triangulated (ear clipping) into the shared
    faces. Faces lying in the plane stay with the leaf they bound. Vertices within
    `1e-9 * diagonal` of the plane are treated as on it.
    """
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    v = np.asarray(cage.vertices, float)
    tris = np.asarray(cage.all_triangles, np.int64)
    diag = cage.diagonal()
    s = v @ n - offset
    s[np.abs(s) <= 1e-9 * diag] = 0.0
    side = np.sign(s).astype(int)
    verts = [*v]
    cut: dict[tuple[int, int], int] = {}

    def cut_vertex(a, b):
        key = (min(a, b), max(a, b))
        if key not in cut:
            t = s[a] / (s[a] - s[b])
            cut[key] = len(verts)
            verts.append(v[a] + t * (v[b] - v[a]))
        return cut[key]

    parts: list[list[list[int]]] = [[], []]
    for f in tris.tolist():
        sg = side[f]
        if (sg == 0).all():
            normal_f = np.cross(v[f[1]] - v[f[0]], v[f[2]] - v[f[0]])
            parts[0 if normal_f @ n > 0 else 1].append(f)
            continue
        if (sg <= 0).all() or (sg >= 0).all():
            parts[0 if (sg <= 0).all() else 1].append(f)
            continue
        # walk the triangle's boundary, inserting cut points, then split into the two sides
        ring, ring_side = [], []
        for m in range(3):
            a, b = f[m], f[(m + 1) % 3]
            ring.append(a)
            ring_side.append(side[a])
            if side[a] * side[b] < 0:
                ring.append(cut_vertex(a, b))
                ring_side.append(0)
        for k, sign in ((0, -1), (1, 1)):
            poly = [q for q, sd in zip(ring, ring_side, strict=True) if sd == sign or sd == 0]
            # poly is a convex polygon (triangle or quad) in ring order
            for m in range(1, len(poly) - 1):
                parts[k].append([poly[0], poly[m], poly[m + 1]])
    verts = np.asarray(verts)
    if not parts[0] or not parts[1]:
        raise MultiCageError("the plane does not cut the cage into two parts")
    # the cut: boundary edges of leaf 0's faces, chained into loops (counter-clockwise about +n)
    directed = {(f[m], f[(m + 1) % 3]) for f in parts[0] for m in range(3)}
    boundary = [(a, b) for a, b in directed if (b, a) not in directed]
    nxt: dict[int, int] = {}
    for a, b in boundary:
        if b in nxt:
            raise MultiCageError("the cut polygon is not simple (a vertex on it is visited twice)")
        nxt[b] = a  # reversed: the cap of leaf 0 faces +n
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    xy = np.stack([verts @ e1, verts @ e2], axis=1)
    caps = []
    remaining = set(nxt)
    while remaining:
        start = remaining.pop()
        loop = [start]
        while nxt[loop[-1]] != start:
            loop.append(nxt[loop[-1]])
            remaining.discard(loop[-1])
        caps += _ear_clip(loop, xy, 1e-12 * diag * diag)
    caps = np.asarray(caps, np.int64)
    leaf0 = np.concatenate([np.asarray(parts[0], np.int64), caps])
    leaf1 = np.concatenate([np.asarray(parts[1], np.int64), caps[:, ::-1]])
    return MultiCage(verts, [leaf0, leaf1])


def box_grid(shape: Sequence[int], divisions: int = 1) -> MultiCage:
    """A `MultiCage` of unit boxes on a `shape` grid (`[0, shape[0]] x ...`), one leaf per box
    in C order, each side of a box split into `divisions x divisions` quads."""
    from ..shapes import box

    index: dict[tuple[int, ...], int] = {}
    leaves = []
    for cell in np.ndindex(*shape):
        lo = np.asarray(cell, float)
        b = box(lo, lo + 1.0, (divisions,) * 3, quads=True)
        keys = np.rint(np.asarray(b.vertices) * divisions).astype(int)
        ids = np.array([index.setdefault(tuple(key), len(index)) for key in keys.tolist()])
        leaves.append(ids[np.asarray(b.quads)])
    return MultiCage(np.array(list(index), float) / divisions, leaves)
