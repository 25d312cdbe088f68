"""Guarded elementwise operations and scale-relative tolerances.

Every guarded operation returns finite values *and* finite derivatives at the configurations
where the plain operation is singular, so that the unselected branch of a ``jnp.where`` never
poisons a gradient with NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


def floating_dtype(*arrays: ArrayLike) -> jnp.dtype:
    """The floating dtype the inputs promote to (float32 unless x64 is on and used)."""
    dtype = jnp.result_type(*arrays)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return jnp.dtype(dtype)


def default_rel_eps(dtype) -> float:
    """Relative snapping tolerance: ``1e3 * machine epsilon`` (2e-13 in float64, 1e-4 in float32)."""
    return float(1e3 * np.finfo(np.dtype(dtype)).eps)


def plane_rel_eps(dtype) -> float:
    """Relative in-plane tolerance: ``sqrt(machine epsilon)`` (1.5e-8 in float64, 3.5e-4 in float32).

    A point closer than this to the plane of a face, but outside the face, has a contribution
    that the closed forms evaluate as a 0/0 cancellation; the exact contribution is O(distance),
    so it is dropped. ``sqrt(eps)`` balances the cancellation error against the dropped term.
    """
    return float(np.sqrt(np.finfo(np.dtype(dtype)).eps))


def bbox_diagonal(vertices: Float[Array, "c 3"]) -> Float[Array, ""]:
    """Length of the bounding-box diagonal: the length scale every tolerance is relative to."""
    return jnp.linalg.norm(jnp.max(vertices, axis=0) - jnp.min(vertices, axis=0))


def safe_norm(x: Float[Array, "... 3"], axis: int = -1) -> Float[Array, "..."]:
    """Euclidean norm with a zero (not NaN) derivative at the origin."""
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def safe_div(num: Array, den: Array) -> Array:
    """``num / den`` with 0 where ``den == 0`` (value and derivative)."""
    nonzero = den != 0
    return jnp.where(nonzero, num / jnp.where(nonzero, den, 1.0), 0.0)


def safe_atan2(y: Array, x: Array) -> Array:
    """``atan2(y, x)`` whose derivative is finite (zero) at ``x = y = 0``."""
    zero = (x == 0) & (y == 0)
    return jnp.where(zero, 0.0, jnp.arctan2(y, jnp.where(zero, 1.0, x)))


def cross(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Cross product over the last axis, written out (faster than ``jnp.cross`` on CPU)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def dot(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Dot product over the last axis."""
    return jnp.sum(a * b, axis=-1)


_ATAN_TAYLOR_TERMS = 13  # |a| <= tan(pi/16) after two halvings: truncation < 1e-19


@jax.custom_jvp
def _atan_unit(a: Array) -> Array:
    """``atan(a)`` for ``a`` in [0, 1] by two half-angle reductions and a Taylor series.

    ``atan(a) = 2 atan(a / (1 + sqrt(1 + a^2)))``; after two halvings ``a <= tan(pi/16)`` and
    13 Taylor terms are exact to round-off. Unlike XLA's CPU ``atan2`` it vectorizes.

    The derivative is given explicitly (``1 / (1 + a^2)``): it is cheaper than differentiating
    the series, and XLA:CPU (jax 0.10.2) miscompiles the differentiated half-angle reductions
    under ``jit`` in larger fusions (O(1) wrong tangents; correct with optimization level 0).
    """
    for _ in range(2):
        a = a / (1.0 + jnp.sqrt(1.0 + a * a))
    z = a * a
    poly = jnp.zeros_like(a)
    for k in range(_ATAN_TAYLOR_TERMS - 1, -1, -1):
        poly = poly * z + (-1.0) ** k / (2 * k + 1)
    return 4.0 * a * poly


@_atan_unit.defjvp
def _atan_unit_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    return _atan_unit(a), da / (1.0 + a * a)


def angle_from_sin_cos(s: Array, c: Array) -> Array:
    """``atan2(s, c)`` for ``s >= 0`` (an angle in [0, pi]), finite derivative at ``s = c = 0``."""
    ac = jnp.abs(c)
    big = jnp.maximum(ac, s)
    small = jnp.minimum(ac, s)
    r = _atan_unit(small / jnp.where(big > 0, big, 1.0))
    r = jnp.where(s > ac, 0.5 * np.pi - r, r)
    return jnp.where(c < 0, np.pi - r, r)


# Structure-of-arrays 3-vectors: a tuple ``(x, y, z)`` of equally shaped arrays. Per-point
# kernels that loop over faces keep the face index as the minor (vectorized) axis this way,
# which XLA compiles to SIMD code several times faster than ``(..., 3)`` layouts.


def soa(a: Float[Array, "... 3"]) -> tuple[Array, Array, Array]:
    """Split the last axis of ``a`` into a structure-of-arrays 3-vector."""
    return a[..., 0], a[..., 1], a[..., 2]


def vsub(a, b):
    """Difference of two SoA 3-vectors (either may hold scalars)."""
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def vcross(a, b):
    """Cross product of two SoA 3-vectors."""
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def vdot(a, b):
    """Dot product of two SoA 3-vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def adjugate3(m: Float[Array, "... 3 3"]) -> tuple[Float[Array, "... 3 3"], Float[Array, "..."]]:
    """Adjugate and determinant of a stack of 3x3 matrices: column ``i`` of ``adj(m)`` is
    ``m_{i+1} x m_{i+2}`` (rows), so ``m adj(m) = det(m) I``. Elementwise, so it vectorizes (a
    batched LAPACK solve of 3x3 systems does not)."""
    cols = [jnp.cross(m[..., (i + 1) % 3, :], m[..., (i + 2) % 3, :]) for i in range(3)]
    return jnp.stack(cols, axis=-1), jnp.sum(m[..., 0, :] * cols[0], axis=-1)


def safe_sqrt(sq: Array) -> Array:
    """``sqrt`` of a non-negative array with zero (not infinite) derivative at 0."""
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def is_traced(*arrays) -> bool:
    """Whether any argument is a JAX tracer (inside `jit`/`grad`/`vmap`): host-side checks,
    which need concrete values, are skipped then."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(arrays))


def static_float(value) -> float | None:
    """An optional float option as a hashable static argument of a jitted function."""
    return None if value is None else float(value)


def static_int(value) -> int | None:
    """An optional integer option (e.g. a batch size) as a static argument; rejects non-integers."""
    if value is None:
        return None
    if isinstance(value, bool) or int(value) != value:
        raise ValueError(f"expected an integer, got {value!r}")
    return int(value)
