"""Local barycentric coordinates (Zhang, Deng, Wang, Liu, Hormann, Wang, SIGGRAPH Asia 2014).

On a tet mesh of the cage interior (docs/formulas.md §10), the coordinates minimize a weighted total
variation of each coordinate function (Zhang et al. 2014, Eq. 9),

    min_Z  sum_c sum_f g_{f,c} vol_f ||grad z_c||_f
    s.t.   sum_c z_c = 1,  sum_c z_c v_c = x  (every mesh vertex),  0 <= z <= 1,
           z = Dirichlet values on the cage (Kronecker delta at cage vertices, linear on faces),

which concentrates each coordinate near its control point. The locality weights `g` are
heat-method geodesic distances (Crane et al. 2013) from each control point, averaged over each
cell, divided by their maximum and mapped by a scheme (constant 1, linear g, square g^2,
sqrt sqrt(g)), as in the published code. Solved by ADMM (`cagejax._admm`) after the
normalization of the published code (centroid at the origin, radius 250).

Host-side: meshing, geodesics, point location and (with `linear_solver="sparse"`) the sparse
factorization run in NumPy/SciPy, called back from the ADMM loop; only the weights move to the
device (`bind(..., devices=...)` places them split over the devices).
"""

from __future__ import annotations

import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jax.experimental import sparse as jsparse
from jaxtyping import Array, ArrayLike, Float, Int

from .. import embedding as emb
from .._admm import ADMMConfig, ADMMReport, TVProblem, host_solver, solve_tv
from .._cage import Cage
from .._errors import CagejaxError
from .._progress import solver_progress
from .._registry import Option, choice, positive_int, real

LBCConfig = ADMMConfig
SCHEMES = ("constant", "linear", "square", "sqrt")
LINEAR_SOLVERS = ("auto", "sparse", "dense")
NORMALIZED_RADIUS = 250.0  # DataSetup.cpp normalize_sample_points
BOX_WEIGHT_SCALE = 0.1  # box_weight = BOX_WEIGHT_SCALE * mean diag(G^T G), see prepare_lbc


class LBCError(CagejaxError):
    """Bad input for local barycentric coordinates (mesh, boundary conditions or options)."""


# ---------------------------------------------------------------------------------------------
# Host-side FEM data


def _p1_gradients(vertices: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned volumes `(m,)` and hat-function gradients `(m, 4, 3)` (`embedding.p1_gradients`:
    either orientation); `LBCError` for degenerate tets."""
    signed, grads = emb.p1_gradients(vertices, tets)
    vol = np.abs(signed)
    scale = np.max(np.abs(vertices.max(0) - vertices.min(0))) if len(vertices) else 1.0
    tiny = 1e-14 * scale**3
    if np.any(vol <= tiny):
        bad = np.flatnonzero(vol <= tiny)
        raise LBCError(f"degenerate (zero-volume) tets in the embedding: {bad[:10].tolist()}")
    return vol, grads


def gradient_gram(coef: np.ndarray, tets: np.ndarray, n: int) -> sp.csr_matrix:
    """`G^T G` of the integrated gradient operator `G (3m, n)`."""
    return emb.assemble(tets, np.einsum("mid,mjd->mij", coef, coef), n)


def heat_geodesics(vertices: ArrayLike, tets: ArrayLike, sources: ArrayLike) -> np.ndarray:
    """Heat-method geodesic distances (Crane, Weischedel, Wardetzky 2013) on a tet mesh.

    Time step `t = h^2` with `h` the longest edge (as the published LBC code), lumped mass,
    natural boundary conditions. **Returns:** `(n, s)` distances from each source vertex
    (zero at the source, clamped at zero).
    """
    v = np.asarray(vertices, dtype=np.float64)
    t_ = np.asarray(tets, dtype=np.int64)
    src = np.asarray(sources, dtype=np.int64)
    n = len(v)
    vol, grads = _p1_gradients(v, t_)
    coef = grads * vol[:, None, None]
    stiff = emb.stiffness_matrix(vol, grads, t_, n)
    mass = np.bincount(t_.ravel(), weights=np.repeat(vol / 4.0, 4), minlength=n)
    p = v[t_]
    h = max(np.linalg.norm(p[:, i] - p[:, j], axis=1).max() for i in range(4) for j in range(i + 1, 4))
    heat = spla.splu((sp.diags(mass) + h * h * stiff).tocsc())
    delta = np.zeros((n, len(src)))
    delta[src, np.arange(len(src))] = 1.0
    u = heat.solve(delta)
    grad = np.einsum("mkd,mkc->mdc", grads, u[t_])  # (m, 3, s)
    norm = np.linalg.norm(grad, axis=1, keepdims=True)
    field = -grad / np.where(norm > 0, norm, 1.0)
    div = np.zeros((n, len(src)))
    np.add.at(div, t_, np.einsum("mkd,mdc->mkc", coef, field))
    # K phi = div with the last vertex pinned (div sums to zero, so the system is consistent)
    poisson = spla.splu(stiff[:-1, :-1].tocsc())
    phi = np.zeros((n, len(src)))
    phi[:-1] = poisson.solve(div[:-1])
    phi -= phi[src, np.arange(len(src))][None, :]
    return np.maximum(phi, 0.0)


def locality_weights(
    vertices: ArrayLike, tets: ArrayLike, control_indices: ArrayLike, scheme: str = "square"
) -> np.ndarray:
    """Per-cell TV weights `g (m, c)`: geodesic distance from each control point, averaged over
    the cell's vertices, divided by its maximum over all cells and control points, then
    `constant: 1`, `linear: g`, `square: g^2`, `sqrt: sqrt(g)` (LBC `DataSetup.cpp`)."""
    scheme = _check_scheme(scheme)
    t_ = np.asarray(tets, dtype=np.int64)
    c = len(np.asarray(control_indices))
    if scheme == "constant":
        return np.ones((len(t_), c))
    dist = heat_geodesics(vertices, t_, control_indices)
    g = dist[t_].mean(axis=1)
    g = g / max(g.max(), np.finfo(float).tiny)
    return {"linear": g, "square": g * g, "sqrt": np.sqrt(g)}[scheme]


def _check_scheme(scheme) -> str:
    if scheme not in SCHEMES:
        raise LBCError(f"unknown LBC weighting scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")
    return scheme


# ---------------------------------------------------------------------------------------------
# Problem setup


class LBCSetup(eqx.Module):
    """Everything the LBC solve needs, built once on the host by `prepare_lbc`.

    **Fields:** `problem` (`TVProblem`, vertices renumbered free first), `locality (m, c)`
    weights, `boundary_values (b, c)`, `z_init (f, c)` (harmonic coordinates, the starting
    guess), and the original indices of the `free (f,)` and `bound (b,)` vertices.
    """

    problem: TVProblem
    locality: Float[Array, "m c"]
    boundary_values: Float[Array, "b c"]
    z_init: Float[Array, "f c"]
    free: Int[Array, " f"]
    bound: Int[Array, " b"]

    @property
    def n_vertices(self) -> int:
        return self.free.shape[0] + self.bound.shape[0]

    def assemble(self, z_free: Array, z_bound: Array) -> Array:
        """Vertex values `(n, c)` in the original vertex order."""
        out = jnp.zeros((self.n_vertices, z_free.shape[1]), z_free.dtype)
        return out.at[self.free].set(z_free).at[self.bound].set(z_bound.astype(z_free.dtype))


def _match_control_points(tet_vertices: np.ndarray, cage_vertices: np.ndarray, diag: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(tet_vertices).query(cage_vertices)
    bad = np.flatnonzero(dist > 1e-7 * diag)
    if len(bad):
        raise LBCError(
            f"cage vertices {bad[:10].tolist()} are not vertices of the tet mesh "
            f"(closest mesh vertex at relative distance {dist[bad[0]] / diag:.3g})"
        )
    if len(np.unique(idx)) != len(idx):
        raise LBCError("several cage vertices map to the same tet mesh vertex")
    return idx


def _sparse_solver(system: sp.csc_matrix):
    """`r -> system^{-1} r` by a fill-reducing sparse LU (symmetric ordering, no pivoting: the
    matrix is SPD) and two multi-column sparse triangular solves (faster than `SuperLU.solve`
    for many right-hand sides)."""
    lu = spla.splu(system, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    lower, upper = lu.L.tocsr(), lu.U.tocsr()
    perm_r, perm_c = lu.perm_r, lu.perm_c

    def solve(r: np.ndarray) -> np.ndarray:
        b = np.empty_like(r)
        b[perm_r] = r  # Pr @ r
        y = spla.spsolve_triangular(lower, b, lower=True, unit_diagonal=True)
        y = spla.spsolve_triangular(upper, y, lower=False)
        return y[perm_c]  # Pc @ y

    return solve


def _free_gradient_transpose(coef: np.ndarray, tets: np.ndarray, n_free: int, dtype):
    """`G^T` restricted to the free rows (vertices numbered free first) as an `(f, 3m)` BCSR."""
    m = len(tets)
    cols = (3 * np.arange(m)[:, None, None] + np.arange(3)[None, None, :]).repeat(4, axis=1)
    rows = np.broadcast_to(tets[:, :, None], (m, 4, 3))
    keep = rows.ravel() < n_free
    mat = sp.csr_matrix(
        (coef.ravel()[keep], (rows.ravel()[keep], cols.ravel()[keep])), shape=(n_free, 3 * m)
    )
    mat.sum_duplicates()
    mat.sort_indices()
    return jsparse.BCSR(
        (jnp.asarray(mat.data, dtype), jnp.asarray(mat.indices, jnp.int32), jnp.asarray(mat.indptr, jnp.int32)),
        shape=mat.shape,
        indices_sorted=True,
        unique_indices=True,
    )


def prepare_lbc(
    tet_vertices: Float[ArrayLike, "n 3"],
    tets: Int[ArrayLike, "m 4"],
    cage_vertices: Float[ArrayLike, "c 3"],
    boundary_indices: Int[ArrayLike, " b"],
    boundary_values: Float[ArrayLike, "b _"],
    *,
    scheme: str = "square",
    linear_solver: str = "auto",
    box_weight: float | None = None,
    dtype=None,
) -> LBCSetup:
    """Host preprocessing of LBC on a tet mesh of the cage interior (docs/formulas.md §10).

    **Arguments:**

    - `tet_vertices (n, 3)`, `tets (m, 4)`: the embedding; every cage vertex must be a mesh vertex.
    - `cage_vertices (c, 3)`: the control points.
    - `boundary_indices (b,)`, `boundary_values (b, c)`: Dirichlet rows (e.g. from
      `cagejax.embedding.boundary_conditions`); they must include the cage vertices.
    - `scheme`: locality weighting `"constant" | "linear" | "square" | "sqrt"`.
    - `linear_solver`: how `(G^T G + I)^{-1}` is applied: `"sparse"` (host sparse LU through a
      callback), `"dense"` (explicit inverse on the device, for small meshes or GPUs) or `"auto"`.
    - `box_weight`: the weight `s^2` of the box split `W = Z` in the ADMM (`cagejax._admm`);
      default `mean diag(G^T G) / 10`, which balances it against the gradient split (the
      published solver uses 1, which makes the box constraint converge very slowly).
    - `dtype`: floating dtype of the solve (default float64 when x64 is on).

    **Returns:** an `LBCSetup` for `solve_lbc`.
    """
    scheme = _check_scheme(scheme)
    if linear_solver not in LINEAR_SOLVERS:
        raise LBCError(f"unknown linear_solver {linear_solver!r}; choose one of {', '.join(LINEAR_SOLVERS)}")
    v = np.asarray(tet_vertices, dtype=np.float64)
    t_ = np.asarray(tets)
    cv = np.asarray(cage_vertices, dtype=np.float64)
    bidx = np.asarray(boundary_indices)
    bval = np.asarray(boundary_values, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise LBCError(f"tet_vertices must have shape (n, 3), got {v.shape}")
    if t_.ndim != 2 or t_.shape[1] != 4 or len(t_) == 0 or not np.issubdtype(t_.dtype, np.integer):
        raise LBCError(f"tets must be an integer array of shape (m, 4), got {t_.shape} {t_.dtype}")
    if t_.min() < 0 or t_.max() >= len(v):
        raise LBCError("tets index outside the tet vertices")
    if not np.all(np.isfinite(v)):
        raise LBCError("tet_vertices contain NaN or Inf")
    c = len(cv)
    if cv.ndim != 2 or cv.shape[1] != 3 or c < 4:
        raise LBCError(f"cage_vertices must have shape (c, 3) with c >= 4, got {cv.shape}")
    if bidx.ndim != 1 or bval.shape != (len(bidx), c):
        raise LBCError(f"boundary values must have shape ({len(bidx)}, {c}), got {bval.shape}")
    if len(np.unique(bidx)) != len(bidx) or (len(bidx) and (bidx.min() < 0 or bidx.max() >= len(v))):
        raise LBCError("boundary_indices must be distinct indices of tet vertices")
    t_ = t_.astype(np.int64)
    n = len(v)

    # normalization of the published code: centroid at the origin, radius 250
    centre = v.mean(axis=0)
    radius = np.linalg.norm(v - centre, axis=1).max()
    s = NORMALIZED_RADIUS / max(radius, 1e-300)
    vn, cvn = (v - centre) * s, (cv - centre) * s
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) * s

    control = _match_control_points(vn, cvn, diag)
    missing = np.setdiff1d(control, bidx)
    if len(missing):
        raise LBCError(f"the boundary conditions do not fix the cage vertices (mesh vertices {missing[:10]})")
    is_bound = np.zeros(n, bool)
    is_bound[bidx] = True
    free = np.flatnonzero(~is_bound)
    if len(free) == 0:
        raise LBCError("the tet mesh has no interior (free) vertices")

    vol, grads = _p1_gradients(vn, t_)
    coef = grads * vol[:, None, None]
    # affine constraints [C; 1] z = [x; 1]: z = y M + H, M an orthonormal null-space basis
    a = np.vstack([cvn.T, np.ones((1, c))])  # (4, c)
    _, sv, vt = np.linalg.svd(a)
    rank = int(np.sum(sv > sv[0] * c * np.finfo(float).eps))
    if rank < 4:
        raise LBCError("the cage vertices are coplanar: linear reproduction is impossible")
    rowspace = vt[:rank].T  # (c, 4); vt[rank:] is the null-space basis M
    b_rhs = np.vstack([vn[free].T, np.ones((1, len(free)))])  # (4, f)
    particular = np.linalg.lstsq(a, b_rhs, rcond=None)[0].T  # (f, c), min-norm

    gram = gradient_gram(coef, t_, n)[free][:, free]
    if box_weight is None:
        box_weight = BOX_WEIGHT_SCALE * float(gram.diagonal().mean())
    elif not (isinstance(box_weight, int | float) and box_weight > 0):
        raise LBCError(f"box_weight must be a positive number or None, got {box_weight!r}")
    system = (gram + float(box_weight) * sp.identity(len(free))).tocsc()
    if linear_solver == "auto":
        on_cpu = jax.default_backend() == "cpu"
        linear_solver = "dense" if len(free) <= (4000 if on_cpu else 12000) else "sparse"
    if linear_solver == "dense":
        kinv_dense = jnp.linalg.inv(jnp.asarray(system.toarray()))
        kinv_host = None
    else:
        kinv_dense = None
        kinv_host = host_solver(_sparse_solver(system))

    # starting guess: harmonic coordinates (the published code starts from them too)
    stiff = emb.stiffness_matrix(vol, grads, t_, n)
    rhs = -(stiff[free][:, bidx] @ bval)
    z_init = spla.splu(stiff[free][:, free].tocsc()).solve(rhs)

    locality = locality_weights(vn, t_, control, scheme)
    if dtype is None:
        dtype = jnp.result_type(float)
    renumber = np.empty(n, dtype=np.int64)
    renumber[free] = np.arange(len(free))
    renumber[bidx] = len(free) + np.arange(len(bidx))
    problem = TVProblem(
        tets=jnp.asarray(renumber[t_], dtype=jnp.int32),
        coef=jnp.asarray(coef, dtype),
        rowspace=jnp.asarray(rowspace, dtype),
        particular=jnp.asarray(particular, dtype),
        box_weight=jnp.asarray(box_weight, dtype),
        kinv_dense=None if kinv_dense is None else kinv_dense.astype(dtype),
        kinv_host=kinv_host,
        grad_t=_free_gradient_transpose(coef, renumber[t_], len(free), dtype),
    )
    return LBCSetup(
        problem=problem,
        locality=jnp.asarray(locality, dtype),
        boundary_values=jnp.asarray(bval, dtype),
        z_init=jnp.asarray(z_init, dtype),
        free=jnp.asarray(free, dtype=jnp.int32),
        bound=jnp.asarray(bidx, dtype=jnp.int32),
    )


def affine_projection(
    weights: Float[ArrayLike, "n c"],
    tet_vertices: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    boundary_indices: Int[ArrayLike, " b"],
    boundary_values: Float[ArrayLike, "b c"],
) -> np.ndarray:
    """Nearest float64 weights (per row, least squares) with `sum w = 1` and `w C = x` exactly,
    and the exact Dirichlet rows; used after a float32 solve."""
    w = np.array(weights, dtype=np.float64)
    v = np.asarray(tet_vertices, dtype=np.float64)
    cv = np.asarray(cage_vertices, dtype=np.float64)
    centre = cv.mean(axis=0)  # centred for conditioning
    a_t = np.hstack([cv - centre, np.ones((len(cv), 1))])  # (c, 4): w @ a_t = [x - centre, 1]
    residual = w @ a_t - np.hstack([v - centre, np.ones((len(v), 1))])
    w -= residual @ np.linalg.pinv(a_t)  # the min-norm correction r (A A^T)^{-1} A
    w[np.asarray(boundary_indices)] = np.asarray(boundary_values, dtype=np.float64)
    return w


def solve_lbc(
    setup: LBCSetup,
    boundary_values: Float[ArrayLike, "b c"] | None = None,
    locality: Float[ArrayLike, "m c"] | None = None,
    config: ADMMConfig = ADMMConfig(),
    progress: bool | None = False,
) -> tuple[Float[Array, "n c"], ADMMReport]:
    """LBC weights at every tet vertex by ADMM (Zhang et al. 2014, Sec. 4).

    **Arguments:** an `LBCSetup` from `prepare_lbc`; optionally other `boundary_values (b, c)`
    and `locality (m, c)` weights than the setup's; an `LBCConfig` (= `ADMMConfig`);
    `progress`: a progress bar of the iterations and the certified gap (`None`: on a terminal).

    **Returns:** `(weights (n, c), report)`. Rows sum to 1 and reproduce the mesh vertices to
    rounding (the affine constraints are eliminated); `0 <= w <= 1` holds to the solver
    tolerance (`report.box_violation`). Differentiable in `boundary_values` and `locality` by
    implicit differentiation at the ADMM fixed point; the gradients are as accurate as the
    fixed point, so differentiate tight solves (e.g. `gap_rtol=1e-12`: a gap of 1e-9 gave
    gradients good to 1e-3 relative, 1e-12 to 3e-6, on a small mesh).
    """
    if not isinstance(config, ADMMConfig):
        raise LBCError(f"config must be an LBCConfig, got {type(config).__name__}")
    dtype = setup.z_init.dtype
    zb = setup.boundary_values if boundary_values is None else jnp.asarray(boundary_values, dtype)
    g = setup.locality if locality is None else jnp.asarray(locality, dtype)
    # tolerances and penalties as arrays, so that changing them does not recompile
    max_iter = config.max_iter
    config = jax.tree_util.tree_map(_as_array(dtype), config)
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((setup, zb, g, config)))
    bar_total = int(max_iter) if isinstance(max_iter, int) else 0
    with solver_progress(bar_total, False if traced else progress, "LBC ADMM") as bar:
        out = _solve_lbc(setup, zb, g, config, bar.bar is not None)
        if bar.bar is not None:
            jax.block_until_ready(out)  # the callbacks run before the bar closes
        return out


def _as_array(dtype):
    def convert(x):
        if isinstance(x, float):
            return jnp.asarray(x, dtype)
        if isinstance(x, int) and not isinstance(x, bool):
            return jnp.asarray(x, jnp.int32)
        return x

    return convert


@eqx.filter_jit
def _solve_lbc(setup: LBCSetup, zb, g, config: ADMMConfig, progress: bool):
    z, report = solve_tv(setup.problem, zb, g, setup.z_init, config, progress)
    return setup.assemble(z, zb), report


def lbc_energy(setup: LBCSetup, weights: Float[ArrayLike, "n c"], locality=None) -> Float[Array, ""]:
    """The LBC objective `sum_{f,c} g_{f,c} vol_f ||grad w_c||_f` (normalized coordinates)."""
    w = jnp.asarray(weights)
    g = setup.locality if locality is None else jnp.asarray(locality)
    z = setup.problem.full(w[setup.free], w[setup.bound])
    grad = setup.problem.grad(z)
    return jnp.sum(g.astype(w.dtype) * jnp.sqrt(jnp.sum(grad * grad, axis=1)))


# ---------------------------------------------------------------------------------------------
# Public function and registration


def _config_from_options(rho, alpha, gap_rtol, box_atol, max_iter, check_every) -> ADMMConfig:
    try:
        return ADMMConfig(
            rho=None if rho is None else float(rho),
            alpha=float(alpha),
            gap_rtol=float(gap_rtol),
            box_atol=float(box_atol),
            max_iter=int(max_iter),
            check_every=int(check_every),
        )
    except ValueError as err:
        raise LBCError(str(err)) from None


def lbc(
    points: Float[ArrayLike, "n 3"],
    cage: Cage,
    *,
    embedding: tuple[ArrayLike, ArrayLike] | None = None,
    scheme: str = "square",
    config: ADMMConfig | None = None,
    linear_solver: str = "auto",
    solve_dtype: str | None = "float32",
    boundary_tol: float | None = None,
    progress: bool | None = False,
    return_report: bool = False,
) -> Float[Array, "n c"] | tuple[Float[Array, "n c"], ADMMReport]:
    """Local barycentric coordinates of `points` (Zhang et al., SIGGRAPH Asia 2014).

    Tetrahedralizes the cage interior (unless `embedding` is given), sets the cage boundary
    conditions (`cagejax.embedding.boundary_conditions`), solves the LBC total-variation problem
    by ADMM (`solve_lbc`) and interpolates the vertex weights to `points` in their tets.

    **Arguments:**

    - `points`: `(n, 3)` points inside the cage.
    - `cage`: the (triangle or tri-quad) `Cage`.
    - `embedding`: `(tet_vertices, tets)` of the cage interior; default
      `cagejax.embedding.tetrahedralize(cage)`.
    - `scheme`: locality weights `"constant" | "linear" | "square" | "sqrt"` (default `"square"`,
      as CageModeler).
    - `config`: `LBCConfig` (ADMM settings and stopping rule; see `ADMMConfig`).
    - `linear_solver`: `"auto" | "sparse" | "dense"` (see `prepare_lbc`).
    - `solve_dtype`: precision of the ADMM iterations: `"float32"` (default: about 3x faster
      on CPU, and the same iterations to the same certified gap as float64 down to gaps of
      1e-4), `"float64"`, or `None` for the points' dtype. A float32 solve is returned in the
      points' dtype with its rows projected back onto the affine constraints, so partition of
      unity and reproduction hold to the output precision.
    - `boundary_tol`: how far (relative to the diagonal) the boundary vertices of a given
      `embedding` may be from the cage; they are snapped onto it (see
      `cagejax.embedding.conform_embedding`, the policy shared with harmonic and bbw).
    - `progress`: show the ADMM's progress (`None`: on a terminal).
    - `return_report`: also return the `ADMMReport` (of the solve, before that projection).

    **Returns:** `(n, c)` weights (and the report). Non-negative (to `box_atol`), local,
    partition of unity and linear reproduction at the mesh vertices, Lagrange at the cage.
    """
    _check_scheme(scheme)
    config = ADMMConfig() if config is None else config
    if not isinstance(config, ADMMConfig):
        raise LBCError(f"config must be an LBCConfig, got {type(config).__name__}")
    if embedding is None:
        tet_vertices, tets = emb.tetrahedralize(cage)
    else:  # the boundary policy of every embedding-based method (snapping within boundary_tol)
        tet_vertices, tets = emb.conform_embedding(cage, embedding, boundary_tol=boundary_tol, orient=False)
    tet_vertices = np.asarray(tet_vertices, dtype=np.float64)
    tets = np.asarray(tets)
    bidx, bval = emb.boundary_conditions(tet_vertices, tets, cage)
    dtype = jnp.result_type(float) if not hasattr(points, "dtype") else jnp.result_type(points.dtype, float)
    if solve_dtype not in (None, "float32", "float64"):
        raise LBCError(f"solve_dtype must be 'float32', 'float64' or None, got {solve_dtype!r}")
    work = dtype if solve_dtype is None else jnp.result_type(solve_dtype)
    if jnp.finfo(work).bits > jnp.finfo(dtype).bits:
        work = dtype  # float64 needs x64
    setup = prepare_lbc(
        tet_vertices, tets, np.asarray(cage.vertices), bidx, bval, scheme=scheme,
        linear_solver=linear_solver, dtype=work,
    )  # fmt: skip
    weights, report = solve_lbc(setup, config=config, progress=progress)
    if jnp.finfo(work).bits < jnp.finfo(dtype).bits:
        weights = jnp.asarray(
            affine_projection(np.asarray(weights), tet_vertices, np.asarray(cage.vertices), bidx, bval), dtype
        )
    if not bool(report.converged):
        warnings.warn(
            f"LBC ADMM stopped after {int(report.iterations)} iterations without converging "
            f"(duality gap {float(report.gap):.3g} / {float(config.gap_rtol):.3g}, "
            f"box violation {float(report.box_violation):.3g} / {float(config.box_atol):.3g})",
            RuntimeWarning,
            stacklevel=2,
        )
    out = emb.interpolate(jnp.asarray(points), jnp.asarray(tet_vertices), jnp.asarray(tets), weights)
    out = jnp.asarray(out, dtype=weights.dtype)
    return (out, report) if return_report else out


def _compute(points, cage, *, embedding=None, scheme="square", rho=None, alpha=1.7, gap_rtol=1e-3,
             box_atol=1e-4, max_iter=10000, check_every=10, linear_solver="auto", solve_dtype="float32",
             boundary_tol=None, progress=False):  # fmt: skip
    config = _config_from_options(rho, alpha, gap_rtol, box_atol, max_iter, check_every)
    weights, report = lbc(points, cage, embedding=embedding, scheme=scheme, config=config,
                          linear_solver=linear_solver, solve_dtype=solve_dtype, boundary_tol=boundary_tol,
                          progress=progress, return_report=True)  # fmt: skip
    extra: dict[str, Any] = {
        "lbc_iterations": report.iterations,
        "lbc_gap": report.gap,
        "lbc_box_violation": report.box_violation,
        "lbc_primal_residual": report.primal_residual,
        "lbc_dual_residual": report.dual_residual,
        "lbc_converged": report.converged,
    }
    return {"weights": weights, **extra}


emb.register_embedding_method(
    "lbc",
    summary="Local barycentric coordinates: total-variation minimization on a tet mesh (ADMM)",
    reference="Zhang, Deng, Wang, Liu, Hormann, Wang, SIGGRAPH Asia 2014; Tao, Deng, Zhang, CAGD 2019",
    compute=_compute,
    options={
        "embedding": emb.EMBEDDING_OPTIONS["embedding"],
        "boundary_tol": emb.EMBEDDING_OPTIONS["boundary_tol"],
        "scheme": choice("square", SCHEMES),
        "rho": real(None, 0.0, open_low=True),
        "alpha": real(1.7, 0.0, 2.0, open_low=True, open_high=True),
        "gap_rtol": real(1e-3, 0.0, open_low=True),
        "box_atol": real(1e-4, 0.0, open_low=True),
        "max_iter": positive_int(10000),
        "check_every": positive_int(10),
        "linear_solver": choice("auto", LINEAR_SOLVERS),
        "solve_dtype": Option("float32", str, choices=("float32", "float64"), nullable=True),
    },
    smoothness="C0",
    progress=True,
)
