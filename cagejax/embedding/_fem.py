"""Linear (P1) finite elements on tet meshes: hat-function gradients, stiffness, Laplacian, mass.

One sign convention: the stiffness `K_ab = sum_t vol_t grad(phi_a) . grad(phi_b)` is positive
semi-definite, and the cotangent Laplacian is `L = -K` (negative semi-definite, as libigl's).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from jaxtyping import ArrayLike, Float

from ._errors import EmbeddingError


def tet_volumes(tet_vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes `(x1 - x0) . ((x2 - x0) x (x3 - x0)) / 6` (positive: outward-positive)."""
    x = np.asarray(tet_vertices, dtype=np.float64)[np.asarray(tets)]
    d1, d2, d3 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    return np.einsum("ij,ij->i", d1, np.cross(d2, d3)) / 6.0


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles `(f, 3)` that belong to exactly one tet, oriented outward for positive tets."""
    tets = np.asarray(tets, dtype=np.int64)
    # faces opposite corners 0..3, each oriented outward for a positively oriented tet
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.reshape(-1)] == 1]


def p1_gradients(tet_vertices, tets) -> tuple[np.ndarray, np.ndarray]:
    """Signed volumes `(k,)` and gradients `(k, 4, 3)` of the linear hat functions of each tet:
    `grad phi_1 = (x2 - x0) x (x3 - x0) / 6V` (cyclically), `grad phi_0 = -sum` (exact for either
    orientation; a degenerate tet gets meaningless gradients, so callers check the volumes)."""
    x = np.asarray(tet_vertices, dtype=np.float64)[np.asarray(tets)]
    d1, d2, d3 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    n1, n2, n3 = np.cross(d2, d3), np.cross(d3, d1), np.cross(d1, d2)
    vol6 = np.einsum("ij,ij->i", d1, n1)
    G = np.stack([n1, n2, n3], axis=1) / np.where(vol6 != 0, vol6, 1.0)[:, None, None]
    grads = np.concatenate([-G.sum(axis=1, keepdims=True), G], axis=1)
    return vol6 / 6.0, grads


def assemble(tets, local, m: int) -> sp.csr_matrix:
    """The `(m, m)` sum of per-tet `(k, 4, 4)` blocks `local` at the rows and columns `tets`."""
    tets = np.asarray(tets, dtype=np.int64)
    rows = np.repeat(tets, 4, axis=1).reshape(-1)
    cols = np.tile(tets, (1, 4)).reshape(-1)
    return sp.csr_matrix((np.asarray(local).reshape(-1), (rows, cols)), shape=(m, m))


def stiffness_matrix(vol, grads, tets, m: int) -> sp.csr_matrix:
    """P1 stiffness `K_ab = sum_t |vol_t| grad(phi_a) . grad(phi_b)` (positive semi-definite) from
    `p1_gradients`."""
    return assemble(tets, np.abs(vol)[:, None, None] * np.einsum("tai,tbi->tab", grads, grads), m)


def cotangent_laplacian(tet_vertices: Float[ArrayLike, "m 3"], tets: ArrayLike) -> sp.csr_matrix:
    """Linear-FEM (cotangent) Laplacian `L = -K (m, m)`, negative semi-definite like `igl.cotmatrix`:

    `L_ab = -sum_tets vol * grad(phi_a) . grad(phi_b)`; off-diagonal `L_ij = sum l_kl cot(theta_kl) / 6`
    over the tets around edge `ij` (`theta_kl` the dihedral angle at the opposite edge).
    Tets must be positively oriented (`EmbeddingError` otherwise).
    """
    tets = np.asarray(tets, dtype=np.int64)
    vol, grads = p1_gradients(tet_vertices, tets)
    if np.any(vol <= 0):
        raise EmbeddingError(f"{int(np.sum(vol <= 0))} tets are degenerate or negatively oriented")
    return -stiffness_matrix(vol, grads, tets, len(tet_vertices))


def mass_matrix(tet_vertices: Float[ArrayLike, "m 3"], tets: ArrayLike, *, kind: str = "barycentric") -> sp.csr_matrix:
    """Mass matrix `M (m, m)`: `"barycentric"` (lumped, vol/4 per corner, = `igl.massmatrix`'s
    default for tets) or `"full"` (consistent linear FEM, `vol (1 + delta_ab) / 20`)."""
    tets = np.asarray(tets, dtype=np.int64)
    m = len(tet_vertices)
    vol = tet_volumes(tet_vertices, tets)
    if kind == "barycentric":
        diag = np.bincount(tets.reshape(-1), weights=np.repeat(vol / 4.0, 4), minlength=m)
        return sp.diags(diag, format="csr")
    if kind == "full":
        return assemble(tets, vol[:, None, None] * (np.ones((4, 4)) + np.eye(4))[None] / 20.0, m)
    raise ValueError(f"unknown mass matrix kind {kind!r}; use 'barycentric' or 'full'")
