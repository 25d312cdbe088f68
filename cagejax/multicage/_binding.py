"""Binding points to a `MultiCage` (`bind`), posing them (`MultiBinding.deform`), and files."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._binding import Binding, BindingError
from .._binding import bind as bind_cage
from .._cage import Cage
from .._errors import OptionError
from .._io import atomic_output
from .._registry import get_method
from ._cage import MultiCage, MultiCageError, finite_rows
from ._geometry import point_queries

MULTIBINDING_FORMAT = "cagejax-multibinding"
MULTIBINDING_FORMAT_VERSION = 1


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
    and `methods`/`blend_method`/`blend_width` (static). Derived: `point_rows` (each point's
    row in the leaves' outputs, leaf after leaf, then the blended points) and `blend_rows` (each
    blended point's row among the leaves' outputs).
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
    point_rows: Int[Array, " n"] = eqx.field(init=False)
    blend_rows: Int[Array, " b"] = eqx.field(init=False)

    def __post_init__(self):
        self.point_rows, self.blend_rows = _rows(self.leaf_point_ids, self.blend_point_ids, self.n_points)

    @property
    def n_vertices(self) -> int:
        return self.rest_vertices.shape[0]

    def _deform_rows(self, vertices: Float[Array, "*batch N 3"]) -> Float[Array, "*batch n 3"]:
        dtype = jnp.result_type(vertices.dtype, self.blend_weights.dtype)
        parts = [
            b.deform(_take(vertices, vid)).astype(dtype)
            for b, vid in zip(self.leaf_bindings, self.leaf_vertex_ids, strict=True)
            if b is not None
        ]
        rows = jnp.concatenate(parts, axis=-2)  # the points leaf after leaf
        if self.blend_binding is not None:
            smooth = self.blend_binding.deform(_take(vertices, self.enclosing_vertex_ids)).astype(dtype)
            beta = self.blend_weights.astype(dtype).reshape((1,) * (rows.ndim - 2) + (-1, 1))
            mixed = beta * _take(rows, self.blend_rows) + (1.0 - beta) * smooth
            rows = jnp.concatenate([rows, mixed], axis=-2)
        return _take(rows, self.point_rows)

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
        with atomic_output(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def _rows(leaf_point_ids, blend_point_ids, n: int) -> tuple[Array, Array]:
    """Row of each point in `concat(leaf outputs) ++ blended`, and of each blended point in the
    leaves' outputs (every point lies in exactly one leaf)."""
    order = np.concatenate([np.asarray(ids, np.int64).reshape(-1) for ids in leaf_point_ids])
    if len(order) != n or not np.array_equal(np.sort(order), np.arange(n)):
        raise BindingError(f"the leaves' point lists do not cover the {n} points exactly once")
    rows = np.empty(n, np.int64)
    rows[order] = np.arange(n)
    blend = np.asarray(blend_point_ids, np.int64).reshape(-1)
    own = rows[blend]
    rows[blend] = n + np.arange(len(blend))
    return jnp.asarray(rows, jnp.int32), jnp.asarray(own, jnp.int32)


def _face_tuple(faces) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(int(i) for i in f) for f in np.asarray(faces).tolist())


@eqx.filter_jit
def _deform(mb: MultiBinding, vertices):
    return mb._deform_rows(vertices)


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


def _assign(p: np.ndarray, mc: MultiCage, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leaf of each point (the largest winding number; a point on a leaf's boundary belongs to
    it; a point in no leaf goes to the nearest), the points in no leaf, and the blend weight
    `beta` from the distance to the shared faces of the point's leaf (`h = 0`: no blend).

    The winding numbers and distances are computed on the device; the leaf labels, the
    distances to the own leaf's shared faces and the outcome for points on no leaf's interior
    come back to the host, since they size each leaf's binding (`n` labels, one transfer, and
    one more only when some point is not strictly inside a leaf)."""
    k_all = range(mc.n_leaves)
    wind = point_queries(p, mc.vertices, [mc.leaf_triangles(k) for k in k_all], "winding")
    leaf_of = jnp.argmax(wind, axis=1)
    inside = jnp.take_along_axis(wind, leaf_of[:, None], axis=1)[:, 0] > 0.5
    blending = h > 0 and mc.n_leaves > 1
    d_shared = point_queries(p, mc.vertices, list(mc.shared_faces), "distance") if blending else None
    d_own = jnp.take_along_axis(d_shared, leaf_of[:, None], axis=1)[:, 0] if blending else jnp.zeros(0)
    leaf_of, inside, d_own = (np.array(a) for a in (leaf_of, inside, d_own))
    lost = np.flatnonzero(~inside)
    if lost.size:  # on a leaf's boundary (e.g. a shared face): that leaf; otherwise the nearest
        dist = np.asarray(
            point_queries(p[lost], mc.vertices, [mc.leaf_triangles(k) for k in k_all], "distance")
        )
        leaf_of[lost] = np.argmin(dist, axis=1)
        lost = lost[dist.min(axis=1) > 1e-9 * mc.diagonal]
        if blending:
            out = np.flatnonzero(~inside)
            d_own[out] = np.asarray(d_shared[out, leaf_of[out]])
    beta = np.asarray(blend_profile(d_own / h)) if blending else np.ones(len(p))
    return leaf_of, lost, beta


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
    p = finite_rows(points, "points", BindingError)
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

    leaf_of, lost, beta = _assign(p, mc, blend_width * mc.diagonal)
    if lost.size and outside == "error":
        raise BindingError(
            f"{lost.size} points lie in no leaf of the multicage (points {lost[:10].tolist()}); "
            "pass outside='nearest' to bind them to the nearest leaf's exterior extension"
        )
    for k in np.unique(leaf_of[lost]):
        if not get_method(specs[k][0]).properties.exterior:
            raise BindingError(
                f"points {lost[leaf_of[lost] == k][:10].tolist()} lie outside every leaf and leaf {k}'s "
                f"method {specs[k][0]!r} has no exterior extension"
            )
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
