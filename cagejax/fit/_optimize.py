"""The optimization loop shared by the fits: optax optimizers in one jitted `lax.scan`, and the
result type."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import equinox as eqx
import jax
import numpy as np
import optax

from .._cage import Cage
from .._errors import OptionError


@dataclass(frozen=True)
class FitResult:
    """What a fit returns.

    - `cage_vertices`: `(c, 3)` fitted cage vertices (deformed cage for `fit_cage`, rest cage
      for `fit_rest_cage`).
    - `loss_history`: `(steps,)` total loss before each optimizer step.
    - `terms`: per-term histories `{name: (steps,)}` (the data term, each regularizer, ...).
    - `loss`: total loss at the returned vertices; `final_terms`: its terms.
    - `points`: `(n, 3)` model points posed with the fitted cage (for `fit_rest_cage`, posed
      with `deformed_cage` when one was given, else the rest points).
    - `cage`: the fitted `Cage` (rest connectivity, fitted positions).
    """

    cage_vertices: np.ndarray
    loss_history: np.ndarray
    terms: dict[str, np.ndarray]
    loss: float
    final_terms: dict[str, float]
    points: np.ndarray
    cage: Cage = field(repr=False)

    def converged_step(self, rtol: float = 1e-3) -> int:
        """First step whose loss is within `rtol` (relative to the initial loss) of the final loss."""
        h = self.loss_history
        gap = np.abs(h - self.loss)
        ok = np.flatnonzero(gap <= rtol * max(float(h[0]), 1e-300))
        return int(ok[0]) if len(ok) else len(h)


def make_optimizer(optimizer, learning_rate: float):
    if isinstance(optimizer, str):
        return _named_optimizer(optimizer, float(learning_rate))
    if not hasattr(optimizer, "init") or not hasattr(optimizer, "update"):
        raise OptionError(f"optimizer must be 'adam', 'lbfgs', 'sgd' or an optax GradientTransformation, got {optimizer!r}")
    return _with_extra_args(optimizer)


@functools.lru_cache(maxsize=32)
def _named_optimizer(name: str, learning_rate: float):
    # cached so that repeated fits reuse one compilation (optax objects hash by identity)
    if name == "adam":
        return optax.adam(learning_rate)
    if name == "sgd":
        return optax.sgd(learning_rate)
    if name == "lbfgs":
        return optax.lbfgs()
    raise OptionError(f"unknown optimizer {name!r}; use 'adam', 'sgd', 'lbfgs' or an optax GradientTransformation")


_EXTRA_ARGS_CACHE: dict[int, Any] = {}


def _with_extra_args(opt):
    if isinstance(opt, optax.GradientTransformationExtraArgs):
        return opt
    key = id(opt)
    if key not in _EXTRA_ARGS_CACHE or _EXTRA_ARGS_CACHE[key][0] is not opt:
        _EXTRA_ARGS_CACHE[key] = (opt, optax.with_extra_args_support(opt))
    return _EXTRA_ARGS_CACHE[key][1]


@eqx.filter_jit
def optimize(loss_fn, params0, data, optimizer, steps: int):
    """`steps` optimizer steps of `loss_fn(params, data) -> (total, terms)` in one `lax.scan`."""

    def value(p):
        return loss_fn(p, data)[0]

    def step(carry, _):
        p, state = carry
        (total, terms), g = jax.value_and_grad(loss_fn, has_aux=True)(p, data)
        updates, state = optimizer.update(g, state, p, value=total, grad=g, value_fn=value)
        return (optax.apply_updates(p, updates), state), (total, terms)

    (params, _), (history, terms) = jax.lax.scan(step, (params0, optimizer.init(params0)), None, length=steps)
    final, final_terms = loss_fn(params, data)
    return params, history, terms, final, final_terms


def make_result(x, history, terms, final, final_terms, points, cage) -> FitResult:
    x = np.asarray(x)
    return FitResult(
        cage_vertices=x,
        loss_history=np.asarray(history),
        terms={k: np.asarray(v) for k, v in terms.items()},
        loss=float(final),
        final_terms={k: float(v) for k, v in final_terms.items()},
        points=np.asarray(points),
        cage=cage.with_vertices(x),
    )

