"""Bounded biharmonic weights (Jacobson, Baran, Popović, Sorkine, SIGGRAPH 2011).

Per handle `j`: `min_w 1/2 w^T Q w`, `Q = L M^{-1} L` (cotangent Laplacian `L`, lumped mass `M`
of a tet mesh of the cage interior), with `w = bc_j` on the cage (hat functions) and at point
handles (Kronecker), and `0 <= w <= 1` (docs/formulas.md §9). Solved exactly by a primal-dual
active-set method (`cagejax._qp`), rows normalized afterwards. BBW is not linearly precise, so
it poses through the LBS form (Eq. 3 of Ströter et al. 2024) with translation-only handles:
`x' = sum_j w_j (x + c'_j - c_j)`, which reproduces the rest pose exactly.

Host-side: meshing, point location and the active-set QP run in NumPy/SciPy; only the weights
move to the device (`bind(..., devices=...)` places them split over the devices).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, ArrayLike, Float

from .. import embedding as emb
from .._cage import Cage
from .._lbs import lbs_pose_translations
from .._qp import BoxQP, box_qp_solve
from .._registry import Option, positive_int

WORKERS = Option(None, int, lambda v: v >= 1, ">= 1 (threads over the handles' QPs; none: one per CPU)")


def bilaplacian(tet_vertices, tets) -> sp.csr_matrix:
    """`Q = L M^{-1} L` with the cotangent Laplacian and the lumped (barycentric) mass matrix
    (as `igl.harmonic(..., k=2)` and `igl.bbw`)."""
    L = emb.cotangent_laplacian(tet_vertices, tets)
    M = emb.mass_matrix(tet_vertices, tets)
    return (L @ sp.diags(1.0 / M.diagonal()) @ L).tocsr()


def bbw_problem(tet_vertices, tets, boundary_indices, *, max_iter: int = 100, workers: int | None = None) -> BoxQP:
    """The BBW quadratic program on a tet mesh, ready to solve for any boundary values."""
    return BoxQP(bilaplacian(tet_vertices, tets), boundary_indices, 0.0, 1.0, max_iter=max_iter, workers=workers)


def bbw_mesh_weights(tet_vertices, tets, boundary_indices, boundary_values, *, max_iter: int = 100,
                     workers: int | None = None, progress: bool | None = False):
    """Bounded biharmonic weights `(m, k)` at the mesh vertices (not normalized), like
    `igl.bbw(V, T, b, bc)`. Differentiable in `boundary_values` by implicit differentiation of
    the KKT conditions with the active set frozen."""
    problem = bbw_problem(tet_vertices, tets, boundary_indices, max_iter=max_iter, workers=workers)
    return box_qp_solve(problem, boundary_values, progress)


def bbw(
    points: Float[ArrayLike, "n 3"],
    cage: Cage,
    *,
    embedding=None,
    handles: Float[ArrayLike, "h 3"] | None = None,
    edge_length_fac: float = 0.05,
    max_volume: float | None = None,
    outside: str = "error",
    normalize: bool = True,
    max_iter: int = 100,
    workers: int | None = None,
    progress: bool | None = False,
    return_embedding: bool = False,
):
    """Bounded biharmonic weights of `points` (Jacobson et al. 2011; docs/formulas.md §9).

    **Arguments:**

    - `points`: `(n, 3)` points inside the cage.
    - `cage`: the cage; its vertices are the handles `0 .. c-1` with hat-function boundary
      values (bilinear on quads).
    - `embedding`: `None` (mesh with `cagejax.embedding.tetrahedralize` at `edge_length_fac`
      or `max_volume`) or a given `(tet_vertices, tets)`.
    - `handles`: extra point handles `(h, 3)` strictly inside, weight columns `c .. c + h - 1`
      (inserted into the tet mesh as vertices with Kronecker constraints).
    - `outside`: points outside the tet mesh: `"error"` or `"clamp"`.
    - `normalize`: divide each row by its sum (CageModeler does; libigl's `bbw` does not), so
      that LBS posing reproduces the rest pose exactly.
    - `max_iter`: active-set steps per handle (libigl's default is 100).
    - `workers`: threads that solve the handles' QPs (`None`: one per CPU this process may use),
      each with one BLAS thread; the weights do not depend on it.
    - `progress`: a progress bar over the handles' QPs (`None`: on a terminal).

    **Returns:** `(n, c + h)` weights in `[0, 1]`, Lagrange at the cage vertices.
    """
    V, T, bi, bv = emb.prepare_embedding(cage, embedding, handles=handles, edge_length_fac=edge_length_fac,
                                         max_volume=max_volume)  # fmt: skip
    Wm = bbw_mesh_weights(V, T, bi, bv, max_iter=max_iter, workers=workers, progress=progress)
    if normalize:
        Wm = Wm / jnp.sum(Wm, axis=1, keepdims=True)
    W = emb.interpolate(np.asarray(points), V, T, Wm, outside=outside)
    if return_embedding:
        return W, (V, T, Wm)
    return W


def _cage_mvc(cage: Cage, points):
    from ._mvc import mvc

    return mvc(points, cage.vertices, cage.all_triangles)


def bbw_pose(binding, deformed_vertices, deformed_handles=None) -> Float[Array, "n 3"]:
    """LBS posing of a BBW binding with translation-only handles, `x' = sum_j w_j (x + c'_j - c_j)`.

    Extra point handles move to `deformed_handles (h, 3)` when given; by default they follow the
    cage through their mean value coordinates (`h'_k = MVC(h_k) . C'`, so at rest they stay put).
    """
    rest = binding.cage.vertices
    deformed = jnp.asarray(deformed_vertices)
    if "handles" in binding.extra:
        handles = binding.extra["handles"]
        if deformed_handles is None:
            deformed_handles = binding.extra["handle_mvc"].astype(deformed.dtype) @ deformed
        rest = jnp.concatenate([rest, handles.astype(rest.dtype)], axis=0)
        deformed = jnp.concatenate([deformed, jnp.asarray(deformed_handles, dtype=deformed.dtype)], axis=0)
    dtype = jnp.result_type(binding.weights.dtype, deformed.dtype)
    return lbs_pose_translations(binding.points.astype(dtype), binding.weights.astype(dtype),
                                 rest.astype(dtype), deformed.astype(dtype))  # fmt: skip


_mesh_compute = emb.mesh_compute(bbw)


def _compute(points, cage, **options):
    out = _mesh_compute(points, cage, **options)
    if options.get("handles") is not None:
        H = jnp.asarray(np.asarray(options["handles"], dtype=np.float64).reshape(-1, 3))
        out["handles"] = H
        out["handle_mvc"] = _cage_mvc(cage, H)
    return out


emb.register_embedding_method(
    "bbw",
    summary="Bounded biharmonic weights: box-constrained biharmonic QP on a tet mesh, LBS posing",
    reference="Jacobson, Baran, Popović, Sorkine 2011",
    compute=_compute,
    options={**emb.EMBEDDING_OPTIONS, "handles": emb.HANDLES, "normalize": Option(True, bool),
             "max_iter": positive_int(100), "workers": WORKERS},  # fmt: skip
    linear_precision=False,
    progress=True,
    pose=bbw_pose,
)
