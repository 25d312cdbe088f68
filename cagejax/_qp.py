"""Box-constrained quadratic programs (the BBW solve) with implicit differentiation.

`min_x 1/2 x^T Q x + q^T x` s.t. `lo <= x <= hi`, one column of `q` at a time, `Q` sparse SPD.
Solved exactly by the primal-dual active-set method (Hintermüller, Ito, Kunisch 2002: a
semismooth Newton method on the projection residual `x - clip(x - D^{-1}(Qx + q), lo, hi)`),
warm-started from the unconstrained solution. Each step solves the reduced system on the
inactive set by the cheapest of a dense or sparse factorization of it and the Schur-complement
form through one factorization of the whole free block (`_ReducedSolver`). The columns are
independent and are solved on several threads (one BLAS thread each), like `igl.bbw`'s loop
over the handles.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._errors import OptionError, SolverError
from ._host_solve import host_solve
from ._progress import progress_bar
from .embedding import lu_solve_columns


class QPError(SolverError):
    """The box-constrained QP solver did not converge."""


def _factor(A):
    return spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})


class _ReducedSolver:
    """The reduced solves of the active-set steps, through one factorization of `Q` (n, n).

    A step with inactive set `I` and active set `A` (`x_A` fixed) solves `Q_II x_I = -(q_I + Q_IA x_A)`.
    With `Z = Q^{-1}` that is also the Schur-complement form of the KKT system: `x = -Z (q + E_A mu)`
    with `Z_AA mu = -(x_A + (Z q)_A)`, which costs `O(|A|^3 + n |A|)` given the columns `Z[:, A]`.
    `Z` is the dense inverse for `n <= dense_limit`; each step then takes the route of least
    estimated cost (`_step_costs`): a dense Cholesky factorization of `Q_II`, a sparse one, or the
    Schur form. Above `dense_limit`, the Schur form's columns of `Z` are solved from one sparse LU
    of `Q` on demand and cached (up to `cache_bytes`, split between the threads that solve
    columns, each with its own cache), since the active sets of successive steps and of different
    handles overlap; each step takes the cheaper (`_sparse_step_costs`) of that Schur form and a
    sparse factorization of `Q_II`.
    """

    def __init__(self, Q, *, dense_limit: int = 6000, cache_bytes: float = 1e9):
        self.Qs = sp.csr_matrix(Q)
        n = self.n = self.Qs.shape[0]
        self.dense = n <= dense_limit
        if self.dense:
            self.Q = self.Qs.toarray()
            self.Z = _spd_inverse(self.Q) if n else np.zeros((0, 0))
        else:
            self.lu = _factor(self.Qs)
            self.cache_bytes = float(cache_bytes)
            self.threads = 1  # column threads sharing `cache_bytes` (set by `BoxQP.solve`)
            self._local = threading.local()

    def apply_inverse(self, b):
        """`Z b` for `b (n,)`."""
        return self.Z @ b if self.dense else self.lu.solve(np.ascontiguousarray(b, dtype=np.float64))

    def _cache(self) -> _ColumnCache:
        """This thread's cache of columns of `Z` (sparse mode; the LU factors are shared)."""
        cache = getattr(self._local, "cache", None)
        if cache is None:
            capacity = max(1, min(self.n, int(self.cache_bytes // (8 * max(self.n, 1) * self.threads))))
            cache = self._local.cache = _ColumnCache(self.n, capacity)
        return cache

    def solve(self, q, I, A, x_A, Zq):
        """`x_I` of the step (see the class docstring); `Zq = Z q`."""
        if self.dense:
            dense, sparse, schur = _step_costs(len(I), len(A), self.n)
            route = "schur" if len(A) and schur < min(dense, sparse) else "dense" if dense <= sparse else "sparse"
        else:
            cache = self._cache()
            sparse, schur = _sparse_step_costs(len(I), len(A), self.n, self.lu.nnz, cache.n_missing(A), cache.used)
            route = "schur" if len(A) and schur < sparse and cache.ensure(A, self.lu) else "sparse"
        if route != "schur":
            rhs = -(q[I] + self.Qs[I][:, A] @ x_A)
            if route == "dense":
                return _chol_solve(self.Q[np.ix_(I, I)], rhs)
            return _factor(self.Qs[I][:, I]).solve(rhs)
        if self.dense:
            Z_A = self.Z[A]  # rows A = columns A (Z is symmetric): |A| contiguous rows, not all of Z
            mu = _chol_solve(Z_A[:, A], -(x_A + Zq[A]))
            return -(Zq + mu @ Z_A)[I]
        slots = cache.slot[A]
        mu = _chol_solve(cache.cols[np.ix_(A, slots)], -(x_A + Zq[A]))
        e = np.zeros(cache.used)
        e[slots] = mu
        return -(Zq + cache.cols[:, : cache.used] @ e)[I]

    def solve_inactive(self, I, b):
        """`y = Q_II^{-1} b` (the adjoint's solve), by the same two routes."""
        A = np.setdiff1d(np.arange(self.n), I)
        q = np.zeros(self.n)
        q[I] = -b
        Zq = self.apply_inverse(q) if len(I) > len(A) else None
        return self.solve(q, I, A, np.zeros(len(A)), Zq)


class _ColumnCache:
    """Columns `Z[:, i] = Q^{-1} e_i` solved from a sparse LU on demand, up to `capacity`."""

    def __init__(self, n: int, capacity: int):
        self.n, self.capacity, self.used = n, capacity, 0
        self.cols = np.empty((n, capacity))
        self.slot = np.full(n, -1, dtype=np.int64)

    def n_missing(self, A) -> int:
        return int(np.count_nonzero(self.slot[A] < 0))

    def ensure(self, A, lu) -> bool:
        """Solve and cache the missing columns of `A`; False if they do not fit."""
        missing = A[self.slot[A] < 0]
        if self.used + len(missing) > self.capacity:  # full: start over with this step's columns
            if len(A) > self.capacity:
                return False
            self.slot[:] = -1
            self.used = 0
            missing = A
        e = np.zeros(self.n)
        for i in missing:
            e[i] = 1.0
            self.cols[:, self.used] = lu.solve(e)
            e[i] = 0.0
            self.slot[i] = self.used
            self.used += 1
        return True


def _step_costs(n_inactive, n_active, n):
    """Estimated seconds of one active-set step by each route (one core; fitted on BBW
    bi-Laplacians of tet meshes, where a sparse factorization of `Q_II` costs about `|I|^2`):
    dense Cholesky of `Q_II`, sparse LU of `Q_II`, and the Schur form (a dense Cholesky of
    `Z_AA` plus a pass over its rows `A`, bounded by a pass over `Z`)."""
    return 3e-11 * n_inactive**3, 1e-8 * n_inactive**2 + 1e-4, 3e-11 * n_active**3 + 1e-9 * n**2


def _sparse_step_costs(n_inactive, n_active, n, lu_nnz, n_missing, n_cached):
    """Estimated seconds of one step above `dense_limit` (one core; fitted like `_step_costs`, on
    Spot meshes of 2-11k free vertices): a sparse LU of `Q_II`, from that of `Q` (whose time grows
    like `nnz(L + U)^1.17`) scaled by `(|I| / n)^2.5`; and the Schur form: a solve of `Q` per
    missing column of `Z` (`2 nnz(L + U)` flops), a dense Cholesky factorization of `Z_AA` and a
    pass over the cached columns."""
    full = 1.4e-7 * lu_nnz * (lu_nnz / 1e6) ** 0.17
    sparse = full * (n_inactive / n) ** 2.5 + 1e-4
    schur = 2e-9 * lu_nnz * n_missing + 3e-11 * n_active**3 + 1e-9 * n * (n_cached + n_missing)
    return sparse, schur


def _spd_inverse(A):
    """Inverse of a symmetric positive definite matrix (Cholesky factor, then LAPACK `potri`:
    a third of the work of solving against the identity)."""
    from scipy.linalg import lapack

    c, info = lapack.dpotrf(A, lower=False, clean=True)
    if info == 0:
        c, info = lapack.dpotri(c, lower=False)
    if info != 0:
        raise np.linalg.LinAlgError(f"the matrix is not positive definite (LAPACK info {info})")
    upper = np.triu(c)
    return upper + np.triu(upper, 1).T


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


def box_qp_column(Q, q, lo, hi, x0, *, max_iter=100, tol=1e-10, reduced=None, Zq=None):
    """One column: returns `(x, inactive_mask, iterations, kkt_violation)`; `Q` csr (n, n),
    `q`, `x0` (n,); `reduced` an optional `_ReducedSolver` of `Q` for the reduced solves (with
    `Zq = Q^{-1} q` when already known, e.g. minus the unconstrained solution).

    Stops when the KKT violation is below `tol` or the active set repeats."""
    d = Q.diagonal()
    if reduced is not None and Zq is None:
        Zq = reduced.apply_inverse(q)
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
        if len(I) and reduced is not None:
            A = np.flatnonzero(~inactive)
            x[I] = reduced.solve(q, I, A, x[A], Zq)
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

    def __init__(self, Q, fixed, lo=0.0, hi=1.0, *, max_iter=100, tol=1e-10, dense_limit=6000,
                 cache_bytes=1e9, reduced=True, workers=None):
        Q = sp.csr_matrix(Q)
        m = Q.shape[0]
        fixed = np.asarray(fixed, dtype=np.int64)
        free = np.ones(m, dtype=bool)
        free[fixed] = False
        self.m, self.b, self.f = m, fixed, np.flatnonzero(free)
        self.Q_ff = Q[self.f][:, self.f].tocsr()
        self.Q_fb = Q[self.f][:, fixed].tocsr()
        self.lo, self.hi, self.max_iter, self.tol = float(lo), float(hi), int(max_iter), float(tol)
        self.iterations: list[int] = []
        # reduced solves (see `_ReducedSolver`): a dense inverse of Q_FF while |F| <= dense_limit
        # (memory 16 |F|^2 bytes), cached columns of it from one sparse LU above; `reduced=False`
        # factors every step's inactive block instead (the plain primal-dual active-set method)
        self.dense_limit, self.cache_bytes, self.use_reduced = int(dense_limit), float(cache_bytes), bool(reduced)
        self._reduced = None
        self._lu_ff = None
        if workers is not None and (int(workers) != workers or workers < 1):
            raise OptionError(f"workers must be a positive integer or None, got {workers!r}")
        self.workers = None if workers is None else int(workers)

    def _n_workers(self, k: int) -> int:
        """Threads for `k` columns: `workers`, or the CPUs this process may use."""
        n = self.workers
        if n is None:
            n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        return max(1, min(n, k))

    @property
    def reduced(self) -> _ReducedSolver:
        if self._reduced is None:
            with _one_blas_thread():
                self._reduced = _ReducedSolver(self.Q_ff, dense_limit=self.dense_limit, cache_bytes=self.cache_bytes)
        return self._reduced

    def unconstrained(self, g):
        """`w_F = -Q_FF^{-1} Q_FB g`: the warm start (biharmonic weights without bounds)."""
        rhs = -np.asarray(self.Q_fb @ g)
        if self.use_reduced and self.reduced.dense:
            with _one_blas_thread():
                return self.reduced.Z @ rhs
        if self.use_reduced:
            return lu_solve_columns(self.reduced.lu, rhs)
        if self._lu_ff is None:
            self._lu_ff = _factor(self.Q_ff)
        return lu_solve_columns(self._lu_ff, rhs)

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
        reduced = self.reduced if self.use_reduced else None
        q_all = np.asarray(self.Q_fb @ g)
        x0 = self.unconstrained(g)

        def column(j):
            return box_qp_column(self.Q_ff, q_all[:, j], self.lo, self.hi, x0[:, j], max_iter=self.max_iter,
                                 reduced=reduced, Zq=-x0[:, j])  # fmt: skip

        self.iterations = []
        bar = progress_bar(k, progress, "box QP", unit="column")
        n_workers = self._n_workers(k)
        if reduced is not None and not reduced.dense:
            reduced.threads = n_workers  # each thread caches its own columns, within cache_bytes
        with _column_threads(n_workers) as pool:
            for j, (x, act, it, viol) in enumerate(pool.map(column, range(k))):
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

        def column(j):
            I = np.flatnonzero(inactive[self.f, j])
            if len(I) == 0:
                return np.zeros(len(self.b))
            if self.use_reduced:
                y = self.reduced.solve_inactive(I, r[self.f[I], j])
            else:
                y = _factor(self.Q_ff[I][:, I]).solve(r[self.f[I], j])
            return self.Q_fb[I].T @ y

        k = r.shape[1]
        with _column_threads(self._n_workers(k)) as pool:
            for j, dg in enumerate(pool.map(column, range(k))):
                out[:, j] -= dg
        return out


@contextmanager
def _column_threads(n_workers: int):
    """A pool of `n_workers` threads for the columns, with one BLAS thread (`_one_blas_thread`);
    on leaving, columns not started are cancelled (after an error or a Ctrl-C)."""
    with _one_blas_thread():
        pool = ThreadPoolExecutor(n_workers)
        try:
            yield pool
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _one_blas_thread():
    """BLAS limited to one thread for the whole solve, the inverse of `Q_FF` included: the
    parallelism is over the columns (`workers` threads). The reduced systems (hundreds to a few
    thousand unknowns) gain little from BLAS threads, which compete with the column threads and,
    on a busy machine, spin; OpenBLAS left at two threads for the inverse also slowed the
    single-threaded steps after it by half (measured). Each column's result is then the same
    whatever the number of workers."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def box_qp_solve(problem: BoxQP, boundary_values, progress: bool | None = False):
    """JAX-facing solve of `problem` for `boundary_values (b, k)` -> `w (m, k)`, with a custom VJP
    (see `BoxQP.adjoint`); works under `jit` (host callbacks; `progress` only in plain calls)."""
    g = jnp.asarray(boundary_values)
    dtype, k = g.dtype, g.shape[1]

    def forward(x):
        w, inactive = problem.solve(x)
        return np.asarray(w, dtype=dtype), inactive

    out = jax.ShapeDtypeStruct((problem.m, k), dtype)
    inactive = jax.ShapeDtypeStruct((problem.m, k), jnp.bool_)
    return host_solve(forward, lambda inact, r: problem.adjoint(r, inact), g, out, (inactive,),
                      plain=lambda x: problem.solve(x, progress)[0])  # fmt: skip
