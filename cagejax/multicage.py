"""Multilevel cages after *Cages (González García, Paradinas, Coll, Patow, CGF 2013).

A model is enclosed by a union of **leaf cages** with disjoint interiors that share vertices (and
faces) where they touch; together they span an **enclosing cage** (the union without the shared
faces). Each leaf binds the points it contains with its own coordinate type. Near the faces that
two leaves share, the leaves' deformations are blended into that of the enclosing cage, whose
coordinates are smooth across the shared faces:

    x' = beta(t) f_leaf(x) + (1 - beta(t)) f_enclosing(x),   beta(t) = 6t^5 - 15t^4 + 10t^3,

with `d` the distance from `x` to the shared faces of its leaf and `t = min(d / h, 1)`; `h` is
`blend_width` times the bounding-box diagonal. `beta` is C2 with `beta(0) = beta'(0) = 0` and
`beta(1) = 1`, `beta'(1) = 0`, so the result is the leaf's own deformation beyond `h` (exactly)
and C1 across the shared faces, where each leaf alone is only C0 (MVC) or discontinuous (Green).
(The distance is C1 wherever its nearest point on the shared faces is unique, e.g. throughout
the blend zone of a flat interface wider than `h`; at the medial axis of a curved or folded
interface the blend is C0.)
(Blending the two leaves' deformations with each other instead would keep each leaf's own
kink at the shared face, where MVC is only C0 and Green coordinates jump; the enclosing cage has
no face there, which is why it is the blend partner.)

`MultiCage.parent(cage)` adds a coarser control cage above the leaves: the leaf vertices are bound
to it, so that moving the coarse cage moves the leaves and the model, and offsets of leaf vertices
refine the result locally.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._binding import Binding, BindingError
from ._binding import bind as bind_cage
from ._cage import Cage, CageError
from ._errors import CagejaxError, OptionError
from ._registry import get_method

MULTIBINDING_FORMAT = "cagejax-multibinding"
MULTIBINDING_FORMAT_VERSION = 1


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


def _winding_numbers(vertices, triangles, points) -> np.ndarray:
    import igl

    if len(points) == 0:
        return np.zeros(0)
    return np.asarray(
        igl.winding_number(
            np.asarray(vertices, float), np.asarray(triangles, np.int64), np.asarray(points, float)
        )
    )


def _distances(vertices, triangles, points) -> np.ndarray:
    import igl

    if len(points) == 0:
        return np.zeros(0)
    sq, _, _ = igl.point_mesh_squared_distance(
        np.asarray(points, float), np.asarray(vertices, float), np.asarray(triangles, np.int64)
    )
    return np.sqrt(np.maximum(np.asarray(sq), 0.0))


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
        v = np.asarray(vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MultiCageError(f"shared vertices must have shape (N, 3), got {v.shape}")
        if not np.all(np.isfinite(v)):
            bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
            raise MultiCageError(f"shared vertices contain NaN or Inf (vertices {bad[:10].tolist()})")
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
                    w = _winding_numbers(v, tris[a], probe)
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
        w = _winding_numbers(coarse.vertices, np.asarray(coarse.all_triangles), self.vertices)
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
# binding


def blend_profile(t: Float[ArrayLike, ...]) -> Float[Array, ...]:
    """`beta(t) = 6t^5 - 15t^4 + 10t^3` on `[0, 1]`, clamped: C2, flat at both ends."""
    t = jnp.clip(jnp.asarray(t), 0.0, 1.0)
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


def _take(vertices: Array, ids: Array) -> Array:
    return jnp.take(vertices, ids, axis=-2)


class MultiBinding(eqx.Module):
    """Points bound to a `MultiCage`: each leaf's own `Binding`, and the blend near shared faces.

    Made by `cagejax.multicage.bind`. A pytree: `deform` can be jitted, vmapped and
    differentiated with respect to the shared vertices.

    **Fields:** `leaf_bindings` (a `Binding` per leaf, `None` for a leaf with no points),
    `leaf_point_ids` / `leaf_vertex_ids` (which model points and shared vertices each uses),
    `blend_binding` (the enclosing cage's binding of the points in a blend zone, or `None`),
    `blend_point_ids`, `blend_weights` (`beta` per blended point), `enclosing_vertex_ids`,
    `parent_binding` (shared vertices bound to a coarse cage, or `None`), `rest_vertices`,
    and `methods`/`blend_method`/`blend_width` (static).
    """

    leaf_bindings: tuple[Binding | None, ...]
    leaf_point_ids: tuple[Array, ...]
    leaf_vertex_ids: tuple[Array, ...]
    blend_binding: Binding | None
    blend_point_ids: Int[Array, " b"]
    blend_weights: Float[Array, " b"]
    enclosing_vertex_ids: Int[Array, " e"]
    parent_binding: Binding | None
    rest_vertices: Float[Array, "N 3"]
    leaf_faces: tuple[tuple[tuple[tuple[int, ...], ...], tuple[tuple[int, ...], ...]], ...] = eqx.field(
        static=True
    )
    methods: tuple[str, ...] = eqx.field(static=True)
    blend_method: str = eqx.field(static=True)
    blend_width: float = eqx.field(static=True)
    n_points: int = eqx.field(static=True)

    @property
    def n_vertices(self) -> int:
        return self.rest_vertices.shape[0]

    def _deform_one(self, vertices: Float[Array, "N 3"]) -> Float[Array, "n 3"]:
        dtype = jnp.result_type(vertices.dtype, self.blend_weights.dtype)
        out = jnp.zeros((self.n_points, 3), dtype)
        for b, pid, vid in zip(self.leaf_bindings, self.leaf_point_ids, self.leaf_vertex_ids, strict=True):
            if b is not None:
                out = out.at[pid].set(b.deform(_take(vertices, vid)).astype(dtype))
        if self.blend_binding is not None:
            smooth = self.blend_binding.deform(_take(vertices, self.enclosing_vertex_ids)).astype(dtype)
            beta = self.blend_weights.astype(dtype)[:, None]
            own = out[self.blend_point_ids]
            out = out.at[self.blend_point_ids].set(beta * own + (1.0 - beta) * smooth)
        return out

    def deform(self, vertices: Float[ArrayLike, "*batch N 3"]) -> Float[Array, "*batch n 3"]:
        """Posed points for deformed shared vertices `(N, 3)`, or a batch `(..., N, 3)`."""
        vertices = jnp.asarray(vertices)
        if vertices.ndim < 2 or vertices.shape[-2:] != (self.n_vertices, 3):
            raise BindingError(
                f"deformed shared vertices must have shape (..., {self.n_vertices}, 3), got {vertices.shape}"
            )
        if not jnp.issubdtype(vertices.dtype, jnp.floating):
            vertices = vertices.astype(self.rest_vertices.dtype)
        return _deform(self, vertices)

    def leaf_vertices(
        self,
        coarse_vertices: Float[ArrayLike, "*batch c 3"],
        offsets: Float[ArrayLike, "*batch N 3"] | None = None,
    ) -> Float[Array, "*batch N 3"]:
        """Shared vertices posed by the parent cage, plus optional local `offsets` (refinement)."""
        if self.parent_binding is None:
            raise BindingError("this multicage has no parent cage (use MultiCage.parent(cage) before bind)")
        moved = self.parent_binding.deform(coarse_vertices)
        return moved if offsets is None else moved + jnp.asarray(offsets)

    def deform_parent(
        self,
        coarse_vertices: Float[ArrayLike, "*batch c 3"],
        offsets: Float[ArrayLike, "*batch N 3"] | None = None,
    ) -> Float[Array, "*batch n 3"]:
        """Posed points for a deformed parent cage (the hierarchy), refined by leaf `offsets`."""
        return self.deform(self.leaf_vertices(coarse_vertices, offsets))

    def save(self, path: str | os.PathLike) -> None:
        """Write the multibinding to an `.npz` file (atomically: temp file, then rename)."""
        arrays: dict[str, np.ndarray] = {
            "rest_vertices": np.asarray(self.rest_vertices),
            "blend_point_ids": np.asarray(self.blend_point_ids),
            "blend_weights": np.asarray(self.blend_weights),
            "enclosing_vertex_ids": np.asarray(self.enclosing_vertex_ids),
        }
        for k, (tris, quads) in enumerate(self.leaf_faces):
            arrays[f"leaf{k}__triangles"] = np.asarray(tris, np.int64).reshape(-1, 3)
            arrays[f"leaf{k}__quads"] = np.asarray(quads, np.int64).reshape(-1, 4)
            arrays[f"leaf{k}__point_ids"] = np.asarray(self.leaf_point_ids[k])
            arrays[f"leaf{k}__vertex_ids"] = np.asarray(self.leaf_vertex_ids[k])
        subs = {f"leaf{k}": b for k, b in enumerate(self.leaf_bindings)}
        subs["blend"] = self.blend_binding
        subs["parent"] = self.parent_binding
        present = {}
        for name, b in subs.items():
            present[name] = b is not None
            if b is not None:
                arrays.update(_binding_arrays(name, b))
        meta = {
            "format": MULTIBINDING_FORMAT,
            "version": MULTIBINDING_FORMAT_VERSION,
            "methods": list(self.methods),
            "blend_method": self.blend_method,
            "blend_width": self.blend_width,
            "n_points": self.n_points,
            "n_leaves": len(self.leaf_faces),
            "bindings": {name: _binding_meta(b) if b is not None else None for name, b in subs.items()},
        }
        arrays["meta"] = np.array(json.dumps(meta))
        _atomic_savez(Path(path), arrays)


def _face_tuple(faces) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(int(i) for i in f) for f in np.asarray(faces).tolist())


@eqx.filter_jit
def _deform(mb: MultiBinding, vertices):
    fn = mb._deform_one
    for _ in range(vertices.ndim - 2):
        fn = jax.vmap(fn)
    return fn(vertices)


def _binding_meta(b: Binding) -> dict[str, Any]:
    return {"method": b.method, "options": dict(b.options), "extra": sorted(b.extra)}


def _binding_arrays(name: str, b: Binding) -> dict[str, np.ndarray]:
    out = {
        f"{name}__cage_vertices": np.asarray(b.cage.vertices),
        f"{name}__cage_triangles": np.asarray(b.cage.triangles),
        f"{name}__cage_quads": np.asarray(b.cage.quads),
        f"{name}__points": np.asarray(b.points),
        f"{name}__weights": np.asarray(b.weights),
    }
    for key, value in b.extra.items():
        out[f"{name}__extra__{key}"] = np.asarray(value)
    return out


def _load_sub(data, name: str, meta: dict[str, Any]) -> Binding:
    get_method(meta["method"])
    cage = Cage(
        data[f"{name}__cage_vertices"],
        data[f"{name}__cage_triangles"],
        data[f"{name}__cage_quads"],
        validate=False,
    )
    return Binding(
        method=meta["method"],
        options=tuple(
            sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in meta["options"].items())
        ),
        cage=cage,
        points=jnp.asarray(data[f"{name}__points"]),
        weights=jnp.asarray(data[f"{name}__weights"]),
        extra={key: jnp.asarray(data[f"{name}__extra__{key}"]) for key in meta["extra"]},
    )


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load(path: str | os.PathLike) -> MultiBinding:
    """Read a multibinding written by `MultiBinding.save`."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such multibinding file: {path}")
    try:
        data = np.load(path, allow_pickle=False)
        meta = json.loads(str(data["meta"]))
    except Exception as err:
        raise BindingError(f"{path}: not a cagejax multibinding file ({err})") from err
    if meta.get("format") != MULTIBINDING_FORMAT:
        raise BindingError(f"{path}: not a cagejax multibinding file")
    if meta.get("version", 0) > MULTIBINDING_FORMAT_VERSION:
        raise BindingError(
            f"{path}: multibinding format version {meta['version']} is newer than this cagejax"
        )
    n = meta["n_leaves"]
    subs = {
        name: (_load_sub(data, name, m) if m is not None else None) for name, m in meta["bindings"].items()
    }
    return MultiBinding(
        leaf_bindings=tuple(subs[f"leaf{k}"] for k in range(n)),
        leaf_point_ids=tuple(jnp.asarray(data[f"leaf{k}__point_ids"]) for k in range(n)),
        leaf_vertex_ids=tuple(jnp.asarray(data[f"leaf{k}__vertex_ids"]) for k in range(n)),
        blend_binding=subs["blend"],
        blend_point_ids=jnp.asarray(data["blend_point_ids"]),
        blend_weights=jnp.asarray(data["blend_weights"]),
        enclosing_vertex_ids=jnp.asarray(data["enclosing_vertex_ids"]),
        parent_binding=subs["parent"],
        rest_vertices=jnp.asarray(data["rest_vertices"]),
        leaf_faces=tuple(
            (_face_tuple(data[f"leaf{k}__triangles"]), _face_tuple(data[f"leaf{k}__quads"])) for k in range(n)
        ),
        methods=tuple(meta["methods"]),
        blend_method=meta["blend_method"],
        blend_width=float(meta["blend_width"]),
        n_points=int(meta["n_points"]),
    )


def _method_list(methods, n_leaves: int) -> list[tuple[str, dict[str, Any]]]:
    if isinstance(methods, str):
        methods = [methods] * n_leaves
    methods = list(methods)
    if len(methods) != n_leaves:
        raise OptionError(f"methods: expected one per leaf ({n_leaves}), got {len(methods)}")
    out = []
    for k, m in enumerate(methods):
        if isinstance(m, str):
            name, opts = m, {}
        elif isinstance(m, tuple | list) and len(m) == 2 and isinstance(m[0], str) and isinstance(m[1], dict):
            name, opts = m[0], dict(m[1])
        else:
            raise OptionError(f"methods[{k}]: expected a method name or a (name, options) pair, got {m!r}")
        try:
            get_method(name)
        except KeyError as err:
            raise OptionError(f"methods[{k}]: {err.args[0]}") from None
        out.append((name, opts))
    return out


def _bind_bucketed(points: np.ndarray, cage: Cage, method: str, dtype, options) -> Binding:
    """`cagejax.bind`, with a pointwise method's points padded to a power of two (at least 256)
    so that leaves and blend zones of different sizes reuse few compilations."""
    m = len(points)
    if not get_method(method).properties.pointwise:
        return bind_cage(points, cage, method, dtype=dtype, **options)
    size = max(256, 1 << int(np.ceil(np.log2(m))))
    padded = np.concatenate([points, np.repeat(points[:1], size - m, axis=0)])
    b = bind_cage(padded, cage, method, dtype=dtype, **options)
    return Binding(
        method=b.method,
        options=b.options,
        cage=b.cage,
        points=b.points[:m],
        weights=b.weights[:m],
        extra={k: v[:m] for k, v in b.extra.items()},
    )


def bind(
    points: Float[ArrayLike, "n 3"],
    multicage: MultiCage,
    methods: str | Sequence = "mvc",
    *,
    blend_width: float = 0.05,
    blend_method: str | None = None,
    outside: str = "error",
    dtype=None,
) -> MultiBinding:
    """Bind `points` to a `MultiCage`: each leaf binds the points it contains with its own method.

    **Arguments:**

    - `points`: `(n, 3)` model points.
    - `multicage`: a `MultiCage` (with a parent cage when made by `MultiCage.parent`).
    - `methods`: one coordinate type for every leaf, or one per leaf, each a name or a
      `(name, options)` pair (e.g. `["mvc", ("green", {"exterior": True})]`).
    - `blend_width`: width `h` of the blend zone around the shared faces, as a fraction of the
      multicage's bounding-box diagonal; `0` turns blending off (each point then follows its own
      leaf only, C0 across shared faces for Lagrange methods, discontinuous otherwise).
    - `blend_method`: the enclosing cage's coordinate type in the blend zones; default the
      leaves' method when they all use one pointwise method, otherwise `"mvc"`.
    - `outside`: points in no leaf raise (`"error"`, listing them) or go to the nearest leaf
      (`"nearest"`), whose method must then have an exterior extension.
    - `dtype`: storage dtype of the coordinates (as in `cagejax.bind`).

    **Returns:** a `MultiBinding`; `deform(shared_vertices)` poses the points.
    """
    if not isinstance(multicage, MultiCage):
        raise MultiCageError(f"expected a MultiCage, got {type(multicage).__name__}")
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise BindingError(f"points must have shape (n, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
        raise BindingError(f"points contain NaN or Inf (points {bad[:10].tolist()})")
    if not (isinstance(blend_width, int | float) and 0.0 <= blend_width < 1.0):
        raise OptionError(f"blend_width must be a number in [0, 1), got {blend_width!r}")
    if outside not in ("error", "nearest"):
        raise OptionError(f"outside must be 'error' or 'nearest', got {outside!r}")
    mc = multicage
    specs = _method_list(methods, mc.n_leaves)
    if blend_method is None:
        names = {name for name, _ in specs}
        only = next(iter(names))
        blend_method = only if len(names) == 1 and get_method(only).properties.pointwise else "mvc"
    get_method(blend_method)

    # which leaf holds each point: the largest winding number
    wind = np.stack(
        [_winding_numbers(mc.vertices, mc.leaf_triangles(k), p) for k in range(mc.n_leaves)], axis=1
    )
    leaf_of = np.argmax(wind, axis=1)
    lost = np.flatnonzero(~(wind[np.arange(len(p)), leaf_of] > 0.5))
    if lost.size:  # points on a leaf's boundary (e.g. on a shared face) belong to that leaf
        dist = np.stack([_distances(mc.vertices, mc.leaf_triangles(k), p[lost]) for k in range(mc.n_leaves)], 1)
        on = dist.min(axis=1) <= 1e-9 * mc.diagonal
        leaf_of[lost[on]] = np.argmin(dist[on], axis=1)
        lost = lost[~on]
    if lost.size:
        if outside == "error":
            raise BindingError(
                f"{lost.size} points lie in no leaf of the multicage (points {lost[:10].tolist()}); "
                "pass outside='nearest' to bind them to the nearest leaf's exterior extension"
            )
        dist = np.stack(
            [_distances(mc.vertices, mc.leaf_triangles(k), p[lost]) for k in range(mc.n_leaves)], 1
        )
        leaf_of[lost] = np.argmin(dist, axis=1)
        for k in np.unique(leaf_of[lost]):
            if not get_method(specs[k][0]).properties.exterior:
                raise BindingError(
                    f"points {lost[leaf_of[lost] == k][:10].tolist()} lie outside every leaf and leaf {k}'s "
                    f"method {specs[k][0]!r} has no exterior extension"
                )

    # blend weights from the distance to the shared faces of the point's leaf
    h = blend_width * mc.diagonal
    beta = np.ones(len(p))
    if h > 0:
        for k in range(mc.n_leaves):
            sel = np.flatnonzero(leaf_of == k)
            if sel.size and len(mc.shared_faces[k]):
                d = _distances(mc.vertices, mc.shared_faces[k], p[sel])
                beta[sel] = np.asarray(blend_profile(d / h))
    blended = np.flatnonzero(beta < 1.0)

    leaf_bindings, point_ids = [], []
    for k, (name, opts) in enumerate(specs):
        sel = np.flatnonzero(leaf_of == k)
        point_ids.append(jnp.asarray(sel, dtype=jnp.int32))
        if sel.size == 0:
            leaf_bindings.append(None)
            continue
        if (
            lost.size
            and outside == "nearest"
            and np.isin(sel, lost).any()
            and "exterior" in get_method(name).options
        ):
            opts = {"exterior": True, **opts}
        leaf_bindings.append(_bind_bucketed(p[sel], mc.leaf_cages[k], name, dtype, opts))
    blend_binding = None
    if blended.size:
        blend_opts = (
            {"exterior": True} if lost.size and "exterior" in get_method(blend_method).options else {}
        )
        blend_binding = _bind_bucketed(p[blended], mc.enclosing, blend_method, dtype, blend_opts)
    return MultiBinding(
        leaf_bindings=tuple(leaf_bindings),
        leaf_point_ids=tuple(point_ids),
        leaf_vertex_ids=tuple(jnp.asarray(g, dtype=jnp.int32) for g in mc.leaf_vertex_ids),
        blend_binding=blend_binding,
        blend_point_ids=jnp.asarray(blended, dtype=jnp.int32),
        blend_weights=jnp.asarray(beta[blended], dtype=dtype),
        enclosing_vertex_ids=jnp.asarray(mc.enclosing_vertex_ids, dtype=jnp.int32),
        parent_binding=mc.parent_binding,
        rest_vertices=jnp.asarray(mc.vertices),
        leaf_faces=tuple((_face_tuple(t), _face_tuple(q)) for t, q in mc.leaves),
        methods=tuple(name for name, _ in specs),
        blend_method=blend_method,
        blend_width=float(blend_width),
        n_points=int(len(p)),
    )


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


__all__ = [
    "MultiBinding",
    "MultiCage",
    "MultiCageError",
    "bind",
    "blend_profile",
    "load",
    "split_by_plane",
]
