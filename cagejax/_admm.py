"""ADMM for weighted total-variation problems on a tet mesh (the LBC solver), in JAX.

The problem (Zhang et al. 2014, Eq. 9; docs/formulas.md §10), for coordinates `Z` of the free
(non-boundary) mesh vertices, one column per control point:

    min_Z  sum_{f,c} g_{f,c} ||(G Z + E)_{f,c}||   s.t.  Z = Y M + H  (affine constraints),
                                                       0 <= Z <= 1,

where `G` is the per-cell integrated gradient of the free vertices, `E` the gradient of the fixed
boundary values, `M` an orthonormal basis of the null space of `[control points; 1]` and `H` a
particular solution. Splitting `X = G Z + E` and `W = Z`, the latter constraint weighted by
`s^2` (`TVProblem.box_weight`), gives the scaled, over-relaxed ADMM of Boyd et al. 2011
(§3.4.3), the iteration of the published LBC solver (which has `s = 1`):

    Z   <- (G^T G + s^2 I)^{-1} [G^T (X - U1 - J) + s^2 (W - U2 - H)] M^T M + H,  J = G H + E
    X^  <- a (G Z + E) + (1 - a) X,       W^ <- a Z + (1 - a) W
    X   <- shrink(X^ + U1, g / rho),      W  <- clip(W^ + U2, 0, 1)
    U1  <- U1 + X^ - X,                   U2 <- U2 + W^ - W.

With `s = 1` the box split is negligible next to `G^T G` (whose diagonal grows like the squared
cell size) and the iteration crawls; `s^2 = mean diag(G^T G) / 10` balances the two splits.

Stopping rule: a certified duality gap. `Lambda = rho U1` (scaled into the balls
`||Lambda_fc|| <= g_fc`) and `mu = rho s^2 U2` (made to satisfy the stationarity
`P (G^T Lambda + mu) = 0` by projection) are dual feasible, so

    D = <Lambda, J> + <mu, H> - sum max(mu, 0)  <=  min energy  <=  energy(Z)

(weak duality; `P` removes the affine-constraint directions). The ADMM stops when
`(energy(Z) - D) / energy(Z)` and the box violation of `Z` are below their tolerances.

`(G^T G + s^2 I)` is factored once on the host. Gradients with respect to the boundary values
and the locality weights `g` come from implicit differentiation of the fixed point
`S* = T(S*, theta)` of this map, `S = (X, W, U1, U2)`: the adjoint `u = dout^T + J_S^T u` is
solved by the same kind of fixed-point iteration (the loop is never unrolled).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._progress import report_progress

# rho = RHO_SCALE * mean(g) / mean(||X_0||): dimensionless, calibrated on Spot embeddings of
# 2.7k-3.6k vertices (the best fixed rho was within a factor 1.5 of it on every mesh tried)
RHO_SCALE = 0.055


class ADMMConfig(eqx.Module):
    """Settings of the LBC ADMM.

    **Fields:**

    - `rho`: penalty weight; `None` (default) picks `RHO_SCALE * mean(g) / mean(||X_0||)` from
      the locality weights and the starting gradients, which is invariant to the mesh scale
      (the published solver uses a fixed 10, CageModeler 100, at radius 250).
    - `alpha`: over-relaxation in `(0, 2)` (default 1.7; the published solver 1.0, CageModeler
      1.65).
    - `gap_rtol`: stop when the certified relative duality gap `(energy - D) / energy` is
      below it (the energy of the returned coordinates is then within this fraction of the
      optimum) ...
    - `box_atol`: ... and `0 <= Z <= 1` holds up to it.
    - `max_iter`: iteration budget; `check_every`: iterations between convergence checks.
    - `adjoint_rtol`, `adjoint_max_iter`: stopping rule of the backward fixed-point solve.
    """

    rho: float | None = None
    alpha: float = 1.7
    gap_rtol: float = 1e-3
    box_atol: float = 1e-4
    max_iter: int = 10000
    check_every: int = eqx.field(static=True, default=10)
    adjoint_rtol: float = 1e-7
    adjoint_max_iter: int = 20000

    def __check_init__(self):
        if self.rho is not None and isinstance(self.rho, int | float) and not self.rho > 0:
            raise ValueError(f"ADMMConfig.rho must be positive or None, got {self.rho}")
        for name in ("gap_rtol", "box_atol", "adjoint_rtol"):
            value = getattr(self, name)
            if isinstance(value, int | float) and not value > 0:
                raise ValueError(f"ADMMConfig.{name} must be positive, got {value}")
        if isinstance(self.alpha, int | float) and not 0 < self.alpha < 2:
            raise ValueError(f"ADMMConfig.alpha (over-relaxation) must be in (0, 2), got {self.alpha}")
        for name in ("max_iter", "check_every", "adjoint_max_iter"):
            value = getattr(self, name)
            if isinstance(value, jax.Array) and name != "check_every":
                continue
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ADMMConfig.{name} must be a positive integer, got {value!r}")


class ADMMReport(eqx.Module):
    """How the ADMM ended.

    **Fields:** `iterations`; `energy` of the returned coordinates and the certified
    `lower_bound` on the optimal energy; `gap = (energy - lower_bound) / energy`;
    `box_violation = max(0, -min Z, max Z - 1)`; `converged` (both below their tolerances);
    the relative `primal_residual` `||(GZ + E - X, s (Z - W))|| / max(||(GZ + E, s Z)||,
    ||(X, s W)||)` and `dual_residual` `||P (G^T dX + s^2 dW)|| / max(||G^T U1||,
    s^2 ||U2||)` of the last iteration (Boyd et al. 2011, §3.3); the penalty `rho`.
    """

    iterations: Int[Array, ""]
    energy: Float[Array, ""]
    lower_bound: Float[Array, ""]
    gap: Float[Array, ""]
    box_violation: Float[Array, ""]
    converged: Bool[Array, ""]
    primal_residual: Float[Array, ""]
    dual_residual: Float[Array, ""]
    rho: Float[Array, ""]


class TVProblem(eqx.Module):
    """The fixed data of one LBC problem (built on the host, see `cagejax.coordinates.lbc`).

    Vertices are ordered free first (`f` of them), then the `b` boundary vertices.

    **Fields:** `tets (m, 4)`, `coef (m, 4, 3)` integrated gradients `vol * grad(phi_k)`,
    `rowspace (c, 4)` an orthonormal basis `Q` of the row space of `[control points; 1]` (so
    `I - Q Q^T = M^T M` projects onto its null space), `particular (f, c)` = `H`, the weight
    `box_weight` = `s^2` of the box split, the pre-factored `(G^T G + s^2 I)^{-1}` applied to an
    `(f, c)` array: a dense `(f, f)` inverse (`kinv_dense`) or a host solver (`kinv_host`, a
    static callable), and optionally `grad_t` = `G^T` restricted to the free rows as a sparse
    `(f, 3m)` BCSR matrix (faster than the scatter-add on CPU).
    """

    tets: Int[Array, "m 4"]
    coef: Float[Array, "m 4 3"]
    rowspace: Float[Array, "c 4"]
    particular: Float[Array, "f c"]
    box_weight: Float[Array, ""]
    kinv_dense: Float[Array, "f f"] | None
    kinv_host: Callable | None = eqx.field(static=True)
    grad_t: Any = None

    @property
    def n_free(self) -> int:
        return self.particular.shape[0]

    def kinv(self, r: Array) -> Array:
        if self.kinv_dense is not None:
            return self.kinv_dense.astype(r.dtype) @ r
        return self.kinv_host(r)

    def full(self, z_free: Array, z_bound: Array) -> Array:
        """All vertex values `(n, c)` (free rows first)."""
        return jnp.concatenate([z_free, z_bound.astype(z_free.dtype)], axis=0)

    def grad(self, z: Array) -> Array:
        """Integrated per-cell gradients `(m, 3, c)` of vertex values `z (n, c)`."""
        co = self.coef.astype(z.dtype)
        zt = [z[self.tets[:, k]] for k in range(4)]
        return jnp.stack([sum(co[:, k, d, None] * zt[k] for k in range(4)) for d in range(3)], axis=1)

    def grad_t_free(self, x: Array) -> Array:
        """`G^T x` restricted to the free vertices: `(f, c)` from `(m, 3, c)`."""
        if self.grad_t is not None:
            return self.grad_t @ x.reshape(-1, x.shape[2])
        co = self.coef.astype(x.dtype)
        contrib = jnp.stack([sum(co[:, k, d, None] * x[:, d] for d in range(3)) for k in range(4)], axis=1)
        n = self.n_free + 1  # boundary rows are not needed: send them all to one dump row
        rows = jnp.minimum(self.tets, self.n_free)
        return jnp.zeros((n, x.shape[2]), x.dtype).at[rows].add(contrib)[: self.n_free]

    def project(self, r: Array) -> Array:
        """`r M^T M = r (I - Q Q^T)`: remove the affine-constraint directions from the rows."""
        q = self.rowspace.astype(r.dtype)
        return r - (r @ q) @ q.T


def host_solver(factor_solve: Callable[[np.ndarray], np.ndarray]) -> Callable[[Array], Array]:
    """A JAX-callable, differentiable `r -> K^{-1} r` for a symmetric `K` factored on the host.

    `factor_solve` maps a float64 `(f, k)` NumPy array to `K^{-1}` of it (e.g. `splu(K).solve`).
    """

    def _host(r):
        return np.asarray(factor_solve(np.asarray(r, dtype=np.float64)), dtype=r.dtype)

    @jax.custom_vjp
    def solve(r):
        return jax.pure_callback(_host, jax.ShapeDtypeStruct(r.shape, r.dtype), r, vmap_method="sequential")

    def fwd(r):
        return solve(r), None

    def bwd(_, g):
        return (solve(g),)  # K is symmetric

    solve.defvjp(fwd, bwd)
    solve.host_solve = factor_solve  # the NumPy function itself (benchmarks, debugging)
    return solve


def _shrink(x: Array, threshold: Array) -> Array:
    """Group soft-threshold over the gradient axis: `max(0, 1 - t/||x||) x` (prox of `t||.||`)."""
    sq = jnp.sum(x * x, axis=1)  # (m, c)
    pos = sq > 0
    norm = jnp.sqrt(jnp.where(pos, sq, 1.0))
    scale = jnp.where(pos, jnp.maximum(0.0, 1.0 - threshold / norm), 0.0)
    return x * scale[:, None, :]


def _offset(problem: TVProblem, z_bound: Array) -> Array:
    """`J = G H + E`: gradients of the particular solution with the boundary values."""
    return problem.grad(problem.full(problem.particular.astype(z_bound.dtype), z_bound))


def _y_step(problem: TVProblem, z_bound, j, state):
    """`Z = (G^T G + s^2 I)^{-1} [G^T (X - U1 - J) + s^2 (W - U2 - H)] M^T M + H` and `G Z + E`."""
    x, w, u1, u2 = state
    h = problem.particular.astype(w.dtype)
    s2 = problem.box_weight.astype(w.dtype)
    rhs = problem.grad_t_free(x - u1 - j) + s2 * (w - u2 - h)
    z = problem.kinv(problem.project(rhs)) + h
    grad = problem.grad(problem.full(z, z_bound))
    return z, grad


def _step(problem: TVProblem, theta, j, state, rho, config: ADMMConfig):
    """One ADMM iteration: the fixed-point map `T(S, theta)`; also returns the new `Z`, `GZ+E`."""
    z_bound, weights = theta
    x, w, u1, u2 = state
    z, grad = _y_step(problem, z_bound, j, state)
    a = config.alpha
    xh = a * grad + (1 - a) * x
    wh = a * z + (1 - a) * w
    x_new = _shrink(xh + u1, weights.astype(x.dtype) / rho)
    w_new = jnp.clip(wh + u2, 0.0, 1.0)
    return (x_new, w_new, u1 + xh - x_new, u2 + wh - w_new), z, grad


def _sqnorm(a: Array) -> Array:
    return jnp.sum(a * a)


def _norm(*arrays: Array) -> Array:
    return jnp.sqrt(sum(_sqnorm(a) for a in arrays))


def _energy(weights: Array, grad: Array) -> Array:
    return jnp.sum(weights.astype(grad.dtype) * jnp.sqrt(jnp.sum(grad * grad, axis=1)))


def _lower_bound(problem: TVProblem, weights, j, state, rho) -> Array:
    """The dual bound `D(Lambda, mu) <= min energy` from the scaled duals of `state`."""
    _, _, u1, u2 = state
    s2 = problem.box_weight.astype(u2.dtype)
    g = weights.astype(u1.dtype)
    lam = rho * u1
    norm = jnp.sqrt(jnp.sum(lam * lam, axis=1))
    lam = lam * jnp.where(norm > g, g / jnp.where(norm > g, norm, 1.0), 1.0)[:, None, :]
    mu = rho * s2 * u2
    mu = mu - problem.project(problem.grad_t_free(lam) + mu)
    h = problem.particular.astype(u2.dtype)
    return jnp.sum(lam * j) + jnp.sum(mu * h) - jnp.sum(jnp.maximum(mu, 0.0))


def _check(problem: TVProblem, theta, j, old, new, z, grad, rho):
    """Convergence measures after one step from `old` to `new` (with its `Z`, `G Z + E`)."""
    tiny = jnp.finfo(z.dtype).tiny
    s2 = problem.box_weight.astype(z.dtype)
    s = jnp.sqrt(s2)
    x, w, u1, u2 = new
    energy = _energy(theta[1], grad)
    lower = _lower_bound(problem, theta[1], j, new, rho)
    gap = (energy - lower) / jnp.maximum(energy, tiny)
    box = jnp.maximum(0.0, jnp.maximum(-jnp.min(z), jnp.max(z) - 1.0))
    primal = _norm(grad - x, s * (z - w)) / jnp.maximum(jnp.maximum(_norm(grad, s * z), _norm(x, s * w)), tiny)
    change = problem.project(problem.grad_t_free(x - old[0]) + s2 * (w - old[1]))
    scale = jnp.maximum(_norm(problem.grad_t_free(u1)), s2 * _norm(u2))
    dual = _norm(change) / jnp.maximum(scale, tiny)
    return energy, lower, gap, box, primal, dual


def _run(problem: TVProblem, theta, state0, config: ADMMConfig, progress: bool = False):
    dtype = state0[1].dtype
    j = _offset(problem, theta[0])
    z0, grad0 = _y_step(problem, theta[0], j, state0)
    if config.rho is None:
        norms = jnp.sqrt(jnp.sum(state0[0] ** 2, axis=1))
        rho = RHO_SCALE * jnp.mean(theta[1]) / jnp.maximum(jnp.mean(norms), jnp.finfo(dtype).tiny)
        rho = jnp.where(rho > 0, rho, 1.0).astype(dtype)
    else:
        rho = jnp.asarray(config.rho, dtype)
    gap_tol = jnp.asarray(config.gap_rtol, dtype)
    box_tol = jnp.asarray(config.box_atol, dtype)

    def block(carry):
        state, _, _, it, _ = carry

        def inner(_, c):
            return _step(problem, theta, j, c[0], rho, config)

        # all but the last iteration of the block, then the last one with its measures
        state, z, grad = jax.lax.fori_loop(0, config.check_every - 1, inner, (state, z0, grad0))
        new_state, z_new, grad_new = _step(problem, theta, j, state, rho, config)
        measures = _check(problem, theta, j, state, new_state, z_new, grad_new, rho)
        if progress:
            jax.debug.callback(report_progress, it + config.check_every, measures[2], measures[3])
        return new_state, z_new, grad_new, it + config.check_every, measures

    def done(measures):
        _, _, gap, box, _, _ = measures
        return (gap <= gap_tol) & (box <= box_tol)

    def cond(carry):
        _, _, _, it, measures = carry
        return (~done(measures)) & (it < config.max_iter)

    inf = jnp.asarray(jnp.inf, dtype)
    carry = (state0, z0, grad0, jnp.asarray(0, jnp.int32), (inf, -inf, inf, inf, inf, inf))
    state, z, _, it, measures = jax.lax.while_loop(cond, block, carry)
    energy, lower, gap, box, primal, dual = measures
    report = ADMMReport(
        iterations=it,
        energy=energy,
        lower_bound=lower,
        gap=gap,
        box_violation=box,
        converged=done(measures),
        primal_residual=primal,
        dual_residual=dual,
        rho=rho,
    )
    return state, z, rho, report


def initial_state(problem: TVProblem, theta, z_init: Array):
    """ADMM state for a starting guess `z_init (f, c)` of the free coordinates (duals zero)."""
    z_bound, _ = theta
    grad = problem.grad(problem.full(z_init, z_bound))
    return (grad, z_init, jnp.zeros_like(grad), jnp.zeros_like(z_init))


def _forward(theta, problem, z_init, config, progress):
    state, z, rho, report = _run(problem, theta, initial_state(problem, theta, z_init), config, progress)
    return (z, report), (state, rho)


@eqx.filter_custom_vjp
def _solve(theta, problem: TVProblem, z_init: Array, config: ADMMConfig, progress: bool):
    return _forward(theta, problem, z_init, config, progress)[0]


@_solve.def_fwd
def _solve_fwd(perturbed, theta, problem, z_init, config, progress):
    return _forward(theta, problem, z_init, config, progress)


@_solve.def_bwd
def _solve_bwd(residuals, grad_obj, perturbed, theta, problem, z_init, config, progress):
    state, rho = residuals
    z_bar = grad_obj[0]
    if z_bar is None:
        return jax.tree_util.tree_map(lambda _: None, theta)
    j, vjp_j = jax.vjp(lambda zb: _offset(problem, zb), theta[0])
    _, vjp_out = jax.vjp(lambda s, zb, jj: _y_step(problem, zb, jj, s)[0], state, theta[0], j)
    s_bar, zb_bar, j_bar = vjp_out(z_bar)
    _, vjp_t = jax.vjp(lambda s, th, jj: _step(problem, th, jj, s, rho, config)[0], state, theta, j)
    scale = jnp.sqrt(sum(_sqnorm(a) for a in jax.tree_util.tree_leaves(s_bar)))
    tol = config.adjoint_rtol * jnp.maximum(scale, jnp.finfo(z_bar.dtype).tiny)

    # u = s_bar + J_S^T u by fixed-point iteration (J_S: Jacobian of one ADMM step at S*)
    def body(carry):
        u, k, _ = carry
        u_new = jax.tree_util.tree_map(jnp.add, s_bar, vjp_t(u)[0])
        delta = jnp.sqrt(sum(_sqnorm(a - b) for a, b in zip(u_new, u, strict=True)))
        return u_new, k + 1, delta

    def cond(carry):
        _, k, delta = carry
        return (delta > tol) & (k < config.adjoint_max_iter)

    init = (s_bar, jnp.asarray(0, jnp.int32), jnp.asarray(jnp.inf, tol.dtype))
    u, _, _ = jax.lax.while_loop(cond, body, init)
    _, (zb_t, g_t), j_t = vjp_t(u)
    (zb_j,) = vjp_j(j_bar + j_t)
    out = (zb_bar + zb_t + zb_j, g_t)
    return jax.tree_util.tree_map(lambda g, p: g if p else None, out, perturbed)


def solve_tv(
    problem: TVProblem,
    boundary_values: Float[Array, "b c"],
    weights: Float[Array, "m c"],
    z_init: Float[Array, "f c"],
    config: ADMMConfig,
    progress: bool = False,
) -> tuple[Float[Array, "f c"], ADMMReport]:
    """Run the ADMM from `z_init`; coordinates of the free vertices and an `ADMMReport`.

    With `progress`, every convergence check reports to `cagejax._progress.report_progress`.

    Differentiable (implicit function theorem at the ADMM fixed point) with respect to
    `boundary_values` and the locality `weights`; `z_init` and the problem get no gradient.
    """
    return _solve((boundary_values, weights), problem, jax.lax.stop_gradient(z_init), config, bool(progress))


__all__: list[Any] = ["ADMMConfig", "ADMMReport", "TVProblem", "host_solver", "initial_state", "solve_tv"]
