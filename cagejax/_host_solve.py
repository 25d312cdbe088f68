"""Host (NumPy/SciPy) solves inside JAX code: one `pure_callback` + `custom_vjp` wrapper.

The global coordinate types (harmonic, BBW) solve sparse systems on the host and differentiate
them implicitly: the forward solve may keep host-side residuals (e.g. the BBW active set) that
the adjoint solve needs. On concrete inputs the solve is a plain call (no callback, no tracing).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np


def host_solve(
    forward: Callable[[np.ndarray], tuple],
    adjoint: Callable[..., np.ndarray],
    x,
    out: jax.ShapeDtypeStruct,
    residuals: tuple[jax.ShapeDtypeStruct, ...] = (),
    plain: Callable[[np.ndarray], np.ndarray] | None = None,
):
    """`y = forward(x)[0]` computed on the host, differentiable through `adjoint`.

    - `forward(x) -> (y, *residuals)`: NumPy in, NumPy out, `y` of shape/dtype `out` and the
      residuals of `residuals` (kept for the backward pass).
    - `adjoint(*residuals, r) -> x_bar`: the cotangent of `x` for a cotangent `r` of `y`.
    - `plain(x) -> y`: what a concrete (untraced) call runs; by default `forward(x)[0]`.
    """
    if not isinstance(x, jax.core.Tracer):
        x_np = np.asarray(x)
        y = plain(x_np) if plain is not None else forward(x_np)[0]
        return jnp.asarray(np.asarray(y, dtype=out.dtype))
    shapes = (out, *residuals)
    x_shape = jax.ShapeDtypeStruct(x.shape, x.dtype)

    def call(v):
        return tuple(jax.pure_callback(lambda a: tuple(forward(a)), shapes, v))

    @jax.custom_vjp
    def apply(v):
        return call(v)[0]

    def fwd(v):
        y, *res = call(v)
        return y, tuple(res)

    def bwd(res, r):
        return (jax.pure_callback(lambda *a: np.asarray(adjoint(*a), dtype=x.dtype), x_shape, *res, r),)

    apply.defvjp(fwd, bwd)
    return apply(x)
