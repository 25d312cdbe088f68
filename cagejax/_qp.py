"""Box-constrained quadratic programs (the BBW solve) with implicit differentiation.

`min_x 1/2 x^T Q x + q^T x` s.t. `lo <= x <= hi`, one column of `q` at a time, `Q` sparse SPD.
Solved exactly by the primal-dual active-set method (Hintermüller, Ito, Kunisch 2002: a
semismooth Newton method on the projection residual `x - clip(x - D^{-1}(Qx + q), lo, hi)`),
warm-started from the unconstrained solution; each step solves the reduced system on the
inactive set, which for BBW shrinks to the (local) support of the weight.

This is the only module allowed to import jaxopt (`solver="jaxopt"`, `BoxOSQP`, a reference
and fallback for small problems).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._errors import SolverError
from ._progress import progress_bar
from .embedding import lu_solve_columns


class QPError(SolverError):
    """The box-constrained QP solver did not converge."""


def _factor(A):
    return spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})


class _DenseReduced:
    """Dense `Q` and `Z = Q^{-1}` for the reduced solves of small problems: a step with active set
    `A` and inactive set `I` solves whichever is smaller, `Q_II` (Cholesky) or the Schur system
    `Z_AA mu = -(x_A + (Z q)_A)`, `x = -Z (q + E_A mu)` (the same minimizer with `x_A` fixed)."""

    def __init__(self, Q):
        self.Q = Q.toarray()
        n = self.Q.shape[0]
        self.Z = _chol_solve(self.Q.copy(), np.eye(n)) if n else np.zeros((0, 0))

    def solve(self, q, I, A, x_A, Zq):
        if len(I) <= len(A):
            QI = self.Q[I]
            rhs = -(q[I] + QI[:, A] @ x_A)
            return _chol_solve(QI[:, I], rhs)
        ZA = self.Z[A]  # rows (Z is symmetric): a contiguous gather
        mu = _chol_solve(ZA[:, A], -(x_A + Zq[A]))
        return -(Zq[I] + (mu @ ZA)[I])


def _chol_solve(A, b):
    return sla.cho_solve(sla.cho_factor(A, overwrite_a=True, check_finite=False), b, check_finite=False)


def _kkt_violation(x, g, lo, hi, gscale):
    """Largest violation of the KKT conditions of the box QP: bounds, `g = 0` strictly inside,
    `g >= 0` at `lo`, `g <= 0` at `hi` (gradients relative to `gscale`)."""
    feas = max(float(np.max(lo - x, initial=0.0)), float(np.max(x - hi, initial=0.0)))
    inside = (x > lo) & (x < hi)
    stat = float(np.max(np.abs(g[inside]), initial=0.0))
    sign = max(float(np.max(-g[x <= lo], initial=0.0)), float(np.max(g[x >= hi], initial=0.0)))
    return max(feas, max(stat, sign) / gscale)


def box_qp_column(Q, q, lo, hi, x0, *, max_iter=100, tol=1e-10, dense=None):
    """One column: returns `(x, inactive_mask, iterations, kkt_violation)`; `Q` csr (n, n),
    `q`, `x0` (n,); `dense` an optional `_DenseReduced` of `Q` for the reduced solves.

    Stops when the KKT violation is below `tol` or the active set repeats."""
    d = Q.diagonal()
    Zq = dense.Z @ q if dense is not None else None
    gscale = max(float(np.abs(q).max(initial=0.0)), 1e-300)
    x = np.clip(x0, lo, hi)
    g = Q @ x + q
    prev = None
    inactive = np.ones(len(q), dtype=bool)
    viol = np.inf
    it = 0
    for it in range(1, max_iter + 1):
        z = x - g / d
        at_lo, at_hi = z < lo, z > hi
        key = (at_lo.tobytes(), at_hi.tobytes())
        if key == prev:
            break
        prev = key
        inactive = ~(at_lo | at_hi)
        x = np.where(at_lo, lo, np.where(at_hi, hi, 0.0)).astype(np.float64)
        I = np.flatnonzero(inactive)
        if len(I) and dense is not None:
            A = np.flatnonzero(~inactive)
            x[I] = dense.solve(q, I, A, x[A], Zq)
        elif len(I):
            QI = Q[I]
            rhs = -(q[I] + QI @ x)
            x[I] = _factor(QI[:, I]).solve(rhs)
        g = Q @ x + q
        viol = _kkt_violation(x, g, lo, hi, gscale)
        if viol <= tol:
            break
    if viol > tol:  # e.g. cycling between near-degenerate active sets
        x = np.clip(x, lo, hi)
        g = Q @ x + q
        viol = _kkt_violation(x, g, lo, hi, gscale)
    return x, inactive, it, viol


class BoxQP:
    """`min 1/2 w^T Q w` over `w (m, k)` with `w_B = g` fixed and `lo <= w_F <= hi`.

    `Q` is the full `(m, m)` matrix (e.g. `L M^{-1} L` for BBW) and `fixed` the indices `B`.
    """

    def __init__(self, Q, fixed, lo=0.0, hi=1.0, *, max_iter=100, tol=1e-10, dense_limit=3000):
        Q = sp.csr_matrix(Q)
        m = Q.shape[0]
        fixed = np.asarray(fixed, dtype=np.int64)
        free = np.ones(m, dtype=bool)
        free[fixed] = False
        self.m, self.b, self.f = m, fixed, np.flatnonzero(free)
        self.Q_ff = Q[self.f][:, self.f].tocsr()
        self.Q_fb = Q[self.f][:, fixed].tocsr()
        self.lo, self.hi, self.max_iter, self.tol = float(lo), float(hi), int(max_iter), float(tol)
        self._lu_ff = None
        self.iterations: list[int] = []
        # reduced solves through a dense Q_FF and its inverse while |F| <= dense_limit (about 2x
        # fewer seconds than a sparse LU per step at |F| ~ 1800; memory 16 |F|^2 bytes)
        self.dense_limit = int(dense_limit)
        self._dense = None

    def unconstrained(self, g):
        """`w_F = -Q_FF^{-1} Q_FB g`: the warm start (biharmonic weights without bounds)."""
        if self._lu_ff is None:
            self._lu_ff = _factor(self.Q_ff)
        return lu_solve_columns(self._lu_ff, -np.asarray(self.Q_fb @ g))

    def solve(self, g, progress: bool | None = False):
        """Weights `(m, k)` and the inactive (free, off-bound) mask `(m, k)`; `progress`: a bar
        over the columns (`None`: on a terminal)."""
        g = np.asarray(g, dtype=np.float64)
        k = g.shape[1]
        w = np.zeros((self.m, k))
        inactive = np.zeros((self.m, k), dtype=bool)
        w[self.b] = g
        if len(self.f) == 0:
            return w, inactive
        use_dense = len(self.f) <= self.dense_limit
        if use_dense and self._dense is None:
            self._dense = _DenseReduced(self.Q_ff)
        dense = self._dense if use_dense else None
        q_all = np.asarray(self.Q_fb @ g)
        x0 = -(dense.Z @ q_all) if use_dense else self.unconstrained(g)
        self.iterations = []
        bar = progress_bar(k, progress, "box QP", unit="column")
        for j in range(k):
            x, act, it, viol = box_qp_column(self.Q_ff, q_all[:, j], self.lo, self.hi, x0[:, j],
                                             max_iter=self.max_iter, dense=dense)  # fmt: skip
            if viol > self.tol:
                raise QPError(
                    f"box QP column {j} did not converge in {self.max_iter} active-set steps "
                    f"(KKT violation {viol:.3g})"
                )
            self.iterations.append(it)
            w[self.f, j] = np.clip(x, self.lo, self.hi)  # round-off of the inactive solve
            inactive[self.f, j] = act
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        return w, inactive

    def adjoint(self, r, inactive):
        """Cotangent of `g` from a cotangent `r (m, k)` of `w` (implicit differentiation of the
        KKT system with the active set frozen: `dw_I = -Q_II^{-1} Q_IB dg`, `dw_A = 0`)."""
        r = np.asarray(r, dtype=np.float64)
        out = r[self.b].copy()
        for j in range(r.shape[1]):
            I = np.flatnonzero(inactive[self.f, j])
            if len(I) == 0:
                continue
            if self._dense is not None:
                y = _chol_solve(self._dense.Q[I][:, I], r[self.f[I], j])
            else:
                y = _factor(self.Q_ff[I][:, I]).solve(r[self.f[I], j])
            out[:, j] -= self.Q_fb[I].T @ y
        return out


def box_qp_solve(problem: BoxQP, boundary_values, progress: bool | None = False):
    """JAX-facing solve of `problem` for `boundary_values (b, k)` -> `w (m, k)`, with a custom VJP
    (see `BoxQP.adjoint`); works under `jit` (host callbacks; `progress` only in plain calls)."""
    g = jnp.asarray(boundary_values)
    dtype = g.dtype
    k = g.shape[1]
    if not isinstance(g, jax.core.Tracer):  # plain call: no callback, no tracing
        return jnp.asarray(np.asarray(problem.solve(np.asarray(g), progress)[0], dtype=dtype))

    def host_solve(x):
        w, inactive = problem.solve(x)
        return np.asarray(w, dtype=dtype), inactive

    def host_adjoint(r, inactive):
        return np.asarray(problem.adjoint(r, inactive), dtype=dtype)

    shapes = (jax.ShapeDtypeStruct((problem.m, k), dtype), jax.ShapeDtypeStruct((problem.m, k), jnp.bool_))

    @jax.custom_vjp
    def apply(g):
        return jax.pure_callback(host_solve, shapes, g)[0]

    def fwd(g):
        w, inactive = jax.pure_callback(host_solve, shapes, g)
        return w, inactive

    def bwd(inactive, r):
        out = jax.ShapeDtypeStruct((len(problem.b), k), dtype)
        return (jax.pure_callback(host_adjoint, out, r, inactive),)

    apply.defvjp(fwd, bwd)
    return apply(g)


def box_qp_jaxopt(Q, q, lo, hi, *, tol=1e-10, maxiter=20000):
    """Reference solve of one dense box QP with jaxopt's `BoxOSQP` (small problems only)."""
    import jaxopt

    Q = jnp.asarray(Q)
    n = Q.shape[0]
    solver = jaxopt.BoxOSQP(tol=tol, maxiter=maxiter)
    params = solver.run(
        params_obj=(Q, jnp.asarray(q)),
        params_eq=jnp.eye(n, dtype=Q.dtype),
        params_ineq=(jnp.full(n, lo, Q.dtype), jnp.full(n, hi, Q.dtype)),
    ).params
    return params.primal[0]
