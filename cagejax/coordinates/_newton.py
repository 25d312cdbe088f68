"""Batched damped Newton for the small (3-unknown) convex dual problems of MEC and MLC.

One solve handles a whole batch of points: every iteration evaluates the objective, gradient
and 3x3 Hessian of all still-active points at once (vectorized over the batch) and each point
leaves the loop when it converges, stalls or is proven infeasible (masked convergence); the
loop ends when no point is active or after `max_steps` iterations.

Derivatives of the solution with respect to the problem data come from the implicit function
theorem on the stationarity condition ``grad F(y*, args) = 0``:
``dy* = -H^{-1} d(grad F)/d(args) . d(args)`` (a `jax.custom_jvp`, so reverse mode works by
transposition); the Newton loop itself is never differentiated.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._errors import OptionError
from .._numerics import adjugate3


class NewtonConfig(eqx.Module):
    """Controls of the batched damped Newton solve used by `mec` and `mlc`.

    **Fields:**

    - `tol`: a point has converged when the norm of its dual gradient falls below this (the
      gradient is the reproduction error, relative to the cage's bounding-box diagonal for MEC
      and in units of the unit-vector problem for MLC). `None`: `max(1e-10, 250 * machine
      epsilon)` (1e-10 in float64, 3e-5 in float32).
    - `max_steps`: maximum iterations (each one evaluation of the objective and its
      derivatives per point, accepted Newton steps and step reductions alike); points not
      converged by then are reported as failed.
    - `armijo`: sufficient-decrease constant of the backtracking (Armijo) line search.
    - `shrink`: step reduction factor of the backtracking.
    - `max_backtracks`: consecutive step reductions after which a point is declared stalled.
    - `boundary_fraction`: MLC only: a step goes at most this fraction of the way to the boundary
      of the domain `{n + eta . w_i > 0}` (explicit step control keeping every log term finite).
    - `ridge`: relative Tikhonov term added to the 3x3 Hessian before solving for the direction
      (`H + ridge * trace(H) * I`); it does not change the solution, only damps the steps.
    """

    tol: float | None = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=100)
    armijo: float = eqx.field(static=True, default=1e-4)
    shrink: float = eqx.field(static=True, default=0.5)
    max_backtracks: int = eqx.field(static=True, default=40)
    boundary_fraction: float = eqx.field(static=True, default=0.95)
    ridge: float = eqx.field(static=True, default=1e-12)

    def __check_init__(self):
        if self.tol is not None and not self.tol > 0:
            raise OptionError(f"NewtonConfig.tol must be positive, got {self.tol}")
        if self.max_steps < 1 or self.max_backtracks < 0:
            raise OptionError("NewtonConfig.max_steps must be >= 1 and max_backtracks >= 0")
        if not 0 < self.armijo < 0.5:
            raise OptionError(f"NewtonConfig.armijo must be in (0, 0.5), got {self.armijo}")
        if not 0 < self.shrink < 1:
            raise OptionError(f"NewtonConfig.shrink must be in (0, 1), got {self.shrink}")
        if not 0 < self.boundary_fraction < 1:
            raise OptionError(
                f"NewtonConfig.boundary_fraction must be in (0, 1), got {self.boundary_fraction}"
            )

    def tolerance(self, dtype) -> float:
        if self.tol is not None:
            return float(self.tol)
        return float(max(1e-10, 250 * np.finfo(np.dtype(dtype)).eps))


# Per point: derivs(y, args) -> (f, grad, hessian, residual), the point converges when
# residual <= tol; step_bound(y, direction, args) -> largest step <= 1;
# infeasible(y, args) -> True when y certifies that the problem has no minimiser.
Derivs = Callable[[Array, Any], tuple[Array, Array, Array, Array]]
StepBound = Callable[[Array, Array, Any], Array]
Certificate = Callable[[Array, Any], Array]

# status codes returned per point
RUNNING, CONVERGED, STALLED, INFEASIBLE = 0, 1, 2, 3


def _newton_direction(h, g, ridge: float):
    """``-h^{-1} g`` for a batch of symmetric positive (semi)definite 3x3 ``h``; ``-g`` where
    ``h`` is singular."""
    trace = h[..., 0, 0] + h[..., 1, 1] + h[..., 2, 2]
    h = h + (ridge * trace)[..., None, None] * jnp.broadcast_to(jnp.eye(3, dtype=h.dtype), h.shape)
    adj, det = adjugate3(h)
    ok = det > 0
    d = jnp.einsum("...ij,...j->...i", adj, g) / jnp.where(ok, det, 1.0)[..., None]
    return -jnp.where(ok[..., None], d, g)


def _guarded_inverse(h):
    """``h^{-1}`` for the implicit derivative; zero where ``h`` is singular or non-finite (only at
    points whose solve failed: their weights are replaced anyway)."""
    adj, det = adjugate3(h)
    scale = jnp.max(jnp.abs(h), axis=(-2, -1)) ** 3
    ok = jnp.isfinite(det) & (jnp.abs(det) > 1e3 * jnp.finfo(h.dtype).eps * scale)
    inv = adj / jnp.where(ok, det, 1.0)[..., None, None]
    ok = ok[..., None, None] & jnp.all(jnp.isfinite(inv), axis=(-2, -1), keepdims=True)
    return jnp.where(ok, inv, 0.0)


def _loop(derivs, args, n: int, dtype, config: NewtonConfig, step_bound, infeasible):
    vd = jax.vmap(derivs)
    tol = config.tolerance(dtype)
    min_t = config.shrink**config.max_backtracks
    y = jnp.zeros((n, 3), dtype)
    f, g, h, r = vd(y, args)
    flat_eps = 1e3 * float(np.finfo(np.dtype(dtype)).eps)
    status = jnp.where(r <= tol, CONVERGED, RUNNING)
    state = (jnp.array(0), y, f, g, h, r, jnp.ones(n, dtype), status, jnp.zeros(n, jnp.int32))

    def cond(s):
        return (s[0] < config.max_steps) & jnp.any(s[7] == RUNNING)

    def body(s):
        k, y, f, g, h, r, t, status, steps = s
        active = status == RUNNING
        d = _newton_direction(h, g, config.ridge)
        slope = jnp.sum(g * d, axis=-1)
        descent = slope < 0
        d = jnp.where(descent[:, None], d, -g)
        slope = jnp.where(descent, slope, -jnp.sum(g * g, axis=-1))
        step = t
        if step_bound is not None:
            step = jnp.minimum(step, jax.vmap(step_bound)(y, d, args))
        y_try = y + step[:, None] * d
        f2, g2, h2, r2 = vd(y_try, args)
        armijo = f2 <= f + config.armijo * step * slope
        # at the rounding level of F, judge the step by the gradient (the residual)
        flat = (jnp.abs(f2 - f) <= flat_eps * (1.0 + jnp.abs(f))) & (r2 < r)
        ok = jnp.isfinite(f2) & jnp.all(jnp.isfinite(g2), axis=-1) & (armijo | flat)
        move = active & ok
        y = jnp.where(move[:, None], y_try, y)
        f = jnp.where(move, f2, f)
        g = jnp.where(move[:, None], g2, g)
        h = jnp.where(move[:, None, None], h2, h)
        r = jnp.where(move, r2, r)
        # after an accepted step the next one starts from the last step size, grown back
        # towards the full Newton step (fewer rejected trials in the damped phase)
        t = jnp.where(move, jnp.minimum(1.0, t / config.shrink**2), jnp.where(active, t * config.shrink, t))
        steps = steps + active.astype(jnp.int32)
        new = jnp.where(r <= tol, CONVERGED, jnp.where(t < min_t, STALLED, RUNNING))
        if infeasible is not None:
            new = jnp.where((new == RUNNING) & jax.vmap(infeasible)(y, args), INFEASIBLE, new)
        status = jnp.where(active, new, status)
        return k + 1, y, f, g, h, r, t, status, steps

    _, y, _, _, _, r, _, status, steps = jax.lax.while_loop(cond, body, state)
    return y, r, status, steps


def newton_batch(
    derivs: Derivs,
    args: Any,
    dtype,
    config: NewtonConfig,
    *,
    step_bound: StepBound | None = None,
    infeasible: Certificate | None = None,
) -> tuple[Float[Array, "n 3"], Float[Array, " n"], Array, Array]:
    """Minimise the convex per-point objectives (``derivs``) of a batch, starting at 0.

    ``args`` is a pytree of arrays with the batch on axis 0. Returns ``(y*, residual, status,
    steps)`` per point (status: `CONVERGED`, `STALLED`, `INFEASIBLE` or `RUNNING` if
    `max_steps` ran out). Differentiable in ``args`` by implicit differentiation; residual,
    status and steps carry no derivative.
    """
    n = jax.tree_util.tree_leaves(args)[0].shape[0]

    @jax.custom_jvp
    def solve(a):
        y, r, status, steps = _loop(derivs, a, n, dtype, config, step_bound, infeasible)
        return y, jnp.stack([r, status.astype(r.dtype), steps.astype(r.dtype)], axis=1)

    @solve.defjvp
    def _solve_jvp(primals, tangents):
        (a,), (da,) = primals, tangents
        y, info = solve(a)
        grad = jax.vmap(lambda yy, aa: derivs(yy, aa)[1])
        _, dg = jax.jvp(lambda aa: grad(y, aa), (a,), (da,))
        inv = _guarded_inverse(jax.vmap(lambda yy, aa: derivs(yy, aa)[2])(y, a))
        return (y, info), (-jnp.einsum("bij,bj->bi", inv, dg), jnp.zeros_like(info))

    y, info = solve(args)
    info = jax.lax.stop_gradient(info)
    return y, info[:, 0], info[:, 1].astype(jnp.int32), info[:, 2].astype(jnp.int32)


def map_batches(fn: Callable[[Array], Any], points: Float[Array, "n 3"], batch_size: int):
    """``fn`` (a function of a ``(batch_size, 3)`` block) over ``points`` in blocks, padding the
    last block with copies of the first point; outputs have the points on axis 0."""
    n = points.shape[0]
    if batch_size < 1:
        raise OptionError(f"batch_size must be a positive integer, got {batch_size}")
    if n <= batch_size:
        return fn(points)
    blocks = -(-n // batch_size)
    pad = blocks * batch_size - n
    padded = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))]) if pad else points
    out = jax.lax.map(fn, padded.reshape(blocks, batch_size, 3))
    return jax.tree_util.tree_map(lambda a: a.reshape(blocks * batch_size, *a.shape[2:])[:n], out)
