"""The Dirichlet problem `L h = 0` on a tet mesh, with implicit differentiation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jaxtyping import Array, ArrayLike, Float

from .._host_solve import host_solve


def lu_solve_columns(lu, rhs):
    """`lu.solve` one column at a time: SciPy's SuperLU multi-right-hand-side solve is about
    10x slower than a loop over the columns (measured with SciPy 1.17)."""
    rhs = np.asarray(rhs, dtype=np.float64)
    if rhs.ndim == 1:
        return lu.solve(rhs)
    out = np.empty_like(rhs)
    for j in range(rhs.shape[1]):
        out[:, j] = lu.solve(np.ascontiguousarray(rhs[:, j]))
    return out


class DirichletSolver:
    """Factorization of `L_FF` (free rows/columns of a symmetric `L`) for `L h = 0`, `h_B = g`.

    `solve(g)` gives the full `h (m, k)`; `adjoint(r)` maps a cotangent `r (m, k)` of `h` to
    the cotangent of `g`. One sparse LU (SuperLU, symmetric ordering) serves every column.
    """

    def __init__(self, L, boundary_indices):
        L = sp.csr_matrix(L)
        m = L.shape[0]
        b = np.asarray(boundary_indices, dtype=np.int64)
        if len(np.unique(b)) != len(b):
            raise ValueError("boundary_indices contain duplicates")
        is_free = np.ones(m, dtype=bool)
        is_free[b] = False
        self.m, self.b, self.f = m, b, np.flatnonzero(is_free)
        self.L_fb = L[self.f][:, b].tocsc()
        A = (-L[self.f][:, self.f]).tocsc()  # SPD for a connected mesh with a Dirichlet boundary
        self.lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}) if len(self.f) else None

    def solve(self, g):
        g = np.asarray(g, dtype=np.float64)
        h = np.zeros((self.m, g.shape[1]))
        h[self.b] = g
        if self.lu is not None:
            h[self.f] = lu_solve_columns(self.lu, np.asarray(self.L_fb @ g))
        return h

    def adjoint(self, r):
        r = np.asarray(r, dtype=np.float64)
        out = r[self.b].copy()
        if self.lu is not None:
            out += self.L_fb.T @ lu_solve_columns(self.lu, r[self.f])
        return out


def harmonic_solve(L, boundary_indices: ArrayLike, boundary_values: Float[ArrayLike, "b k"]) -> Float[Array, "m k"]:
    """Discrete harmonic functions: `(L h)_F = 0` on the free vertices, `h_B = boundary_values`.

    `L` is a (scipy sparse) Laplacian such as `cotangent_laplacian`; the free block is factorized
    once for all columns. Differentiable in `boundary_values` (also under `jit`) through a custom
    VJP that reuses the factorization (implicit differentiation of the linear solve:
    `dh_F = L_FF^{-1} (-L_FB) dg`).
    """
    solver = L if isinstance(L, DirichletSolver) else DirichletSolver(L, boundary_indices)
    return _dirichlet_apply(solver, jnp.asarray(boundary_values))


def _dirichlet_apply(solver: DirichletSolver, g):
    dtype = g.dtype
    out = jax.ShapeDtypeStruct((solver.m, g.shape[1]), dtype)
    return host_solve(lambda x: (np.asarray(solver.solve(x), dtype=dtype),), solver.adjoint, g, out)
