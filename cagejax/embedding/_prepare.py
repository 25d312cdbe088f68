"""What the energy-based coordinate types (harmonic, bbw, lbc) share: the tet mesh and Dirichlet
data they are solved with, their options, their registry `compute` and their registration."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from .._cage import Cage
from .._registry import Method, MethodProperties, Option, choice, real, register
from ._boundary import (
    DEFAULT_BOUNDARY_TOL,
    _closest_on_cage,
    boundary_conditions,
    check_boundary_covered,
    conform_embedding,
)
from ._errors import EmbeddingError
from ._fem import boundary_faces
from ._locate import locate
from ._tetrahedralize import _split_at, tetrahedralize


def prepare_embedding(
    cage: Cage,
    embedding=None,
    *,
    handles=None,
    edge_length_fac: float = 0.05,
    max_volume: float | None = None,
    rel_tol: float = 1e-8,
    boundary_tol: float | None = None,
):
    """The tet mesh and Dirichlet data an energy-based coordinate type is solved with.

    `embedding` is `None` (mesh with `tetrahedralize`) or a given `(tet_vertices, tets)`, made
    to conform to the cage by `conform_embedding` (`boundary_tol`); extra
    point `handles (h, 3)` strictly inside the mesh (anywhere but on its boundary or within
    `rel_tol` times the diagonal of the cage's surface) become mesh
    vertices (`insert_handle`) and get Kronecker columns `c .. c + h - 1`. Checks that every
    cage vertex is a mesh vertex and every boundary vertex is on the cage.

    **Returns:** `(tet_vertices, tets, boundary_indices, boundary_values (b, c + h))`.
    """
    if embedding is None:
        V, T = tetrahedralize(cage, edge_length_fac=edge_length_fac, max_volume=max_volume)
    else:
        V, T = conform_embedding(cage, embedding, boundary_tol=boundary_tol)
    c = cage.n_vertices
    handle_ids = np.zeros(0, dtype=np.int64)
    if handles is not None:
        H = np.asarray(handles, dtype=np.float64).reshape(-1, 3)
        # on the cage, whether or not the mesh's boundary triangles follow the cage's edges there
        on_cage = np.flatnonzero(_closest_on_cage(H, cage)[0] <= rel_tol * cage.diagonal())
        if len(on_cage):
            h = H[on_cage[0]].tolist()
            raise EmbeddingError(f"handle {h} is on the boundary of the embedding, not inside it")
        ids = []
        boundary = boundary_faces(T)  # splits strictly inside the mesh leave its boundary as it is
        for h in H:
            V, T, q = insert_handle(V, T, h, boundary)
            if q in ids:
                raise EmbeddingError(f"handle {h.tolist()} coincides with another handle")
            ids.append(q)
        handle_ids = np.asarray(ids, dtype=np.int64)
    bi, bv = boundary_conditions(V, T, cage, rel_tol=rel_tol)
    missing = np.flatnonzero(bv.max(axis=0, initial=0.0) < 1.0 - 1e-12) if len(bv) else np.arange(c)
    if len(missing):
        raise EmbeddingError(f"cage vertices {missing[:10].tolist()} are not vertices of the embedding")
    check_boundary_covered(T, bi)
    if len(handle_ids):
        bv = np.concatenate([bv, np.zeros((len(bv), len(handle_ids)))], axis=1)
        hv = np.concatenate([np.zeros((len(handle_ids), c)), np.eye(len(handle_ids))], axis=1)
        bi = np.concatenate([bi, handle_ids])
        bv = np.concatenate([bv, hv])
        order = np.argsort(bi)
        bi, bv = bi[order], bv[order]
    return V, T, bi, bv


def insert_handle(V: np.ndarray, T: np.ndarray, h: np.ndarray, boundary: np.ndarray | None = None,
                  eps: float = 1e-9):
    """Make the point `h` a vertex of the tet mesh: `(V, T, index)`. The tets whose closure
    contains it are split around it (1-to-4 inside a tet, around the face or the edge it lies on);
    an interior vertex it coincides with is used as it is. Raises `EmbeddingError` for a point
    outside the mesh or on its boundary (tolerance `eps`, barycentric and relative to the mesh's
    bounding-box diagonal). `boundary`: the mesh's `boundary_faces(T)`, if already known."""
    try:
        t, lam = locate(h[None, :], V, T, rel_tol=eps)  # a point on a face or an edge up to round-off
    except EmbeddingError:
        raise EmbeddingError(f"handle {h.tolist()} is outside the embedding") from None
    corners = np.sort(T[t[0]][lam[0] > eps])  # the smallest face of the tet that contains h
    boundary = boundary_faces(T) if boundary is None else boundary
    if np.any(np.isin(boundary, corners).sum(axis=1) == len(corners)):  # on a boundary face
        raise EmbeddingError(f"handle {h.tolist()} is on the boundary of the embedding, not inside it")
    if len(corners) == 1:
        return V, T, int(corners[0])
    return _split_at(V, T, h, rel_eps=eps)


def _embedding_pair(v) -> bool:
    return len(v) == 2


def _points_array(v) -> bool:
    a = np.asarray(v, dtype=np.float64)
    return a.size > 0 and a.size % 3 == 0 and bool(np.all(np.isfinite(a)))


#: The options of the tet-mesh coordinate types (harmonic, bbw; lbc takes the first two).
EMBEDDING_OPTIONS = {
    "embedding": Option(None, (tuple, list), _embedding_pair, "(tet_vertices, tets) pair"),
    "boundary_tol": real(DEFAULT_BOUNDARY_TOL, 0.0),
    "edge_length_fac": real(0.05, 0.0, 1.0, open_low=True, open_high=True),
    "max_volume": real(None, 0.0, open_low=True),
    "outside": choice("error", ("error", "clamp")),
}
#: Extra point handles of bbw: an `(h, 3)` array.
HANDLES = Option(None, object, _points_array, "(h, 3) array of finite points")


def mesh_compute(solve: Callable) -> Callable:
    """The registry `compute` of a method `solve(points, cage, *, embedding, return_embedding=True,
    **options) -> (weights, (tet_vertices, tets, mesh_weights))`: a given `embedding` is first
    conformed to the cage within `boundary_tol` (`conform_embedding`); the mesh and its vertex
    weights are returned with the weights (a binding saves them)."""

    def compute(points, cage, *, embedding=None, boundary_tol=None, **options):
        if embedding is not None:
            embedding = conform_embedding(cage, embedding, boundary_tol=boundary_tol)
        W, (V, T, Wm) = solve(points, cage, embedding=embedding, return_embedding=True, **options)
        return {"weights": W, "tet_vertices": jnp.asarray(V), "tets": jnp.asarray(T, dtype=jnp.int32),
                "mesh_weights": Wm}  # fmt: skip

    return compute


def register_embedding_method(
    name: str,
    *,
    summary: str,
    reference: str,
    compute: Callable,
    options,
    linear_precision: bool = True,
    smoothness: str = "C0 (piecewise linear on the tet mesh)",
    **fields,
) -> Method:
    """Register a coordinate type solved on a tet mesh of the cage interior: Lagrange, non-negative,
    global (not pointwise), for tri-quad cages, interior only, not differentiable through `bind`.
    `fields` are further `Method` fields (`progress`, `pose`)."""
    properties = MethodProperties.of("lagrange positive needs_embedding", "tri-quad", smoothness,
                                     linear_precision=linear_precision, differentiable=False)
    return register(Method(name=name, summary=summary, reference=reference, properties=properties,
                           compute=compute, options=options, **fields))  # fmt: skip
