"""Harmonic coordinates (Joshi, Meyer, DeRose, Green, Sanocki, SIGGRAPH 2007), FEM variant.

`h_i` solves `Δh_i = 0` inside the cage with `h_i = Γ_i` (the cage's hat functions) on it. As in
libigl's `harmonic` (and CageModeler), the Laplacian is the linear-FEM cotangent stiffness of a
tet mesh of the cage interior (`cagejax.embedding`), with Dirichlet rows from
`boundary_conditions`; model points take the barycentric interpolation of the mesh-vertex values
in the tet containing them (docs/formulas.md §8).

Host-side: meshing, point location and the sparse solve run in NumPy/SciPy; only the weights
move to the device (`bind(..., devices=...)` places them split over the devices).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .. import embedding as emb
from .._cage import Cage


def harmonic_mesh_weights(tet_vertices, tets, boundary_indices, boundary_values) -> Float[Array, "m k"]:
    """Discrete harmonic functions at the mesh vertices (`cagejax.embedding.harmonic_solve`
    with the cotangent Laplacian). Differentiable in `boundary_values`."""
    L = emb.cotangent_laplacian(tet_vertices, tets)
    return emb.harmonic_solve(L, boundary_indices, boundary_values)


def harmonic(
    points: Float[ArrayLike, "n 3"],
    cage: Cage,
    *,
    embedding=None,
    edge_length_fac: float = 0.05,
    max_volume: float | None = None,
    outside: str = "error",
    return_embedding: bool = False,
):
    """Harmonic coordinates of `points` (Joshi et al. 2007, FEM variant; docs/formulas.md §8).

    **Arguments:**

    - `points`: `(n, 3)` points inside the cage.
    - `cage`: the cage (triangles and/or quads; quads get bilinear boundary values).
    - `embedding`: `None` to mesh the cage interior with `cagejax.embedding.tetrahedralize`
      (resolution `edge_length_fac` or `max_volume`), or a given `(tet_vertices, tets)`.
    - `outside`: points outside the tet mesh: `"error"` or `"clamp"` (see `embedding.locate`).
    - `return_embedding`: also return `(tet_vertices, tets, mesh_weights)`.

    **Returns:** `(n, c)` weights. At the mesh vertices they sum to one, reproduce the vertex
    positions (linear functions are discrete harmonic) and are Lagrange at the cage vertices;
    non-negativity holds only up to the mesh's violation of the discrete maximum principle.
    """
    V, T, bi, bv = emb.prepare_embedding(cage, embedding, edge_length_fac=edge_length_fac, max_volume=max_volume)
    H = harmonic_mesh_weights(V, T, bi, bv)
    W = emb.interpolate(np.asarray(points), V, T, H, outside=outside)
    if return_embedding:
        return W, (V, T, H)
    return W


emb.register_embedding_method(
    "harmonic",
    summary="Harmonic coordinates: FEM Dirichlet solve on a tet mesh of the cage interior",
    reference="Joshi, Meyer, DeRose, Green, Sanocki 2007",
    compute=emb.mesh_compute(harmonic),
    options={**emb.EMBEDDING_OPTIONS},
)
