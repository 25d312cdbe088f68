"""Rotations for corotational posing: the polar rotation of a 3x3 matrix with an implicit
derivative, the similarity registration of Umeyama 1991, and the Cayley map."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._numerics import adjugate3


def _hat(w):
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack(
        [jnp.stack([z, -w[..., 2], w[..., 1]], -1), jnp.stack([w[..., 2], z, -w[..., 0]], -1),
         jnp.stack([-w[..., 1], w[..., 0], z], -1)], -2)  # fmt: skip


@jax.custom_jvp
def polar_rotation(m: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """The rotation ``R`` in SO(3) maximizing ``tr(R^T m)`` (Kabsch / Umeyama), by SVD.

    Its derivative is implicit: with ``m = R S``, ``dR = R [w]_x`` where
    ``((tr S) I - S) w = vee(R^T dm - dm^T R)``, finite for repeated singular values (where
    differentiating the SVD is not).
    """
    u, _, vt = jnp.linalg.svd(m)
    d = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    d = jnp.where(d == 0, 1.0, d)
    return (u * jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])[None, :]) @ vt


@polar_rotation.defjvp
def _polar_rotation_jvp(primals, tangents):
    (m,), (dm,) = primals, tangents
    r = polar_rotation(m)
    s = r.T @ m
    s = 0.5 * (s + s.T)
    a = r.T @ dm - dm.T @ r
    rhs = jnp.stack([a[2, 1], a[0, 2], a[1, 0]])
    lhs = jnp.trace(s) * jnp.eye(3, dtype=m.dtype) - s
    w = jnp.linalg.solve(lhs, rhs)
    return r, r @ _hat(w)


def similarity_registration(rest: Float[Array, "c 3"], deformed: Float[Array, "c 3"]):
    """Umeyama 1991: ``(R, s, t)`` minimizing ``sum |s R v_i + t - v'_i|^2``."""
    c0 = jnp.mean(rest, axis=0)
    c1 = jnp.mean(deformed, axis=0)
    a, b = rest - c0[None, :], deformed - c1[None, :]
    cov = b.T @ a / rest.shape[0]
    r = polar_rotation(cov)
    var = jnp.mean(jnp.sum(a * a, axis=1))
    s = jnp.trace(r.T @ cov) / var
    return r, s, c1 - s * (r @ c0)


def cayley(m):
    """Cayley map ``(I - m)(I + m)^{-1}`` of a stack ``(..., 3, 3)`` (its own inverse)."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=m.dtype), m.shape)
    adj, det = adjugate3(eye + m)
    return jnp.sum((eye - m)[..., :, :, None] * adj[..., None, :, :], axis=-2) / det[..., None, None]
