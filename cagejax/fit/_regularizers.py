"""Cage priors for fitting: uniform-Laplacian smoothness, edge-length change, as-rigid-as-possible
energy (Sorkine & Alexa 2007), and an exact reflective symmetry (a projection of the vertices)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._cage import Cage
from .._errors import CagejaxError


class CageTopology(eqx.Module):
    """Host-built connectivity arrays of a cage used by the regularizers: undirected `edges`
    `(e, 2)` (polygon edges, no quad diagonals), and the uniform-Laplacian vertex `degree`."""

    edges: Array
    degree: Array

    @classmethod
    def of(cls, cage: Cage) -> CageTopology:
        from ..viz import cage_edges  # pure NumPy helper (matplotlib is only imported to draw)

        edges = cage_edges(cage)
        degree = np.bincount(edges.reshape(-1), minlength=cage.n_vertices).astype(np.float64)
        return cls(jnp.asarray(edges, dtype=jnp.int32), jnp.asarray(np.maximum(degree, 1.0)))


def laplacian(topology: CageTopology, x: Float[Array, "c 3"]) -> Float[Array, "c 3"]:
    """Uniform graph Laplacian `x_i - mean_{j ~ i} x_j`."""
    i, j = topology.edges[:, 0], topology.edges[:, 1]
    c = x.shape[0]
    s = jax.ops.segment_sum(x[j], i, num_segments=c) + jax.ops.segment_sum(x[i], j, num_segments=c)
    return x - s / topology.degree.astype(x.dtype)[:, None]


def smoothness_energy(topology: CageTopology, rest, current, scale) -> Array:
    """Mean squared uniform Laplacian of the displacement `current - rest`, over `scale^2`."""
    d = (current - rest) / scale
    return jnp.mean(jnp.sum(laplacian(topology, d) ** 2, axis=1))


def edge_length_energy(topology: CageTopology, rest, current) -> Array:
    """`mean_e (l_e^2 - l0_e^2)^2 / mean_e(l0_e^2)^2`: squared-length change of the edges
    relative to the typical rest edge."""
    i, j = topology.edges[:, 0], topology.edges[:, 1]
    l0 = jnp.sum((rest[i] - rest[j]) ** 2, axis=1)
    l1 = jnp.sum((current[i] - current[j]) ** 2, axis=1)
    # normalized by the mean squared edge length, not per edge: cages may have tiny edges
    return jnp.mean((l1 - l0) ** 2) / jnp.mean(l0) ** 2


def _best_rotations(cov: Float[Array, "c 3 3"]) -> Float[Array, "c 3 3"]:
    """Rotations `R` maximizing `tr(R^T S)` (Kabsch), reflections excluded."""
    u, _, vt = jnp.linalg.svd(cov)
    det = jnp.linalg.det(u @ vt)
    fix = jnp.stack([jnp.ones_like(det), jnp.ones_like(det), jnp.sign(det) + (det == 0)], axis=1)
    return (u * fix[:, None, :]) @ vt


def rigidity_energy(topology: CageTopology, rest, current) -> Array:
    """As-rigid-as-possible energy of the cage's one-rings (Sorkine & Alexa 2007, Eq. 3):
    `sum_i sum_{j~i} |e'_ij - R_i e_ij|^2 / sum |e_ij|^2` with the best rotation `R_i` per vertex.

    The rotations are computed with `stop_gradient`: by the envelope theorem the gradient of the
    minimum over `R_i` is the gradient at the optimal `R_i`, so this is exact (and avoids
    differentiating the SVD).
    """
    i, j = topology.edges[:, 0], topology.edges[:, 1]
    src = jnp.concatenate([i, j])
    dst = jnp.concatenate([j, i])
    e0 = rest[dst] - rest[src]
    e1 = current[dst] - current[src]
    cov = jax.ops.segment_sum(e1[:, :, None] * e0[:, None, :], src, num_segments=rest.shape[0])
    rot = jax.lax.stop_gradient(_best_rotations(cov))
    r = e1 - jnp.einsum("eab,eb->ea", rot[src], e0)
    return jnp.sum(r**2) / jnp.sum(e0**2)


def mirror_map(vertices, plane, *, rel_tol: float = 1e-3):
    """Mirror partner of each vertex for a reflection plane.

    `plane` is `"x"`, `"y"` or `"z"` (the plane through the bounding-box centre normal to that
    axis) or `(normal, point)`. Returns `(partner (c,) int, normal (3,), offset)` with the plane
    `normal . x = offset`. Raises `CagejaxError` when some vertex has no partner within `rel_tol`
    times the bounding-box diagonal (the vertices are not symmetric).
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    if isinstance(plane, str):
        axis = "xyz".find(plane)
        if len(plane) != 1 or axis < 0:
            raise CagejaxError(f"symmetry plane must be 'x', 'y', 'z' or (normal, point), got {plane!r}")
        normal = np.eye(3)[axis]
        point = 0.5 * (lo + hi)
    else:
        normal, point = (np.asarray(a, dtype=np.float64).reshape(3) for a in plane)
        if np.linalg.norm(normal) == 0:
            raise CagejaxError("symmetry plane normal must be non-zero")
        normal = normal / np.linalg.norm(normal)
    offset = float(normal @ point)
    reflected = v - 2.0 * (v @ normal - offset)[:, None] * normal[None, :]
    d = np.linalg.norm(reflected[:, None, :] - v[None, :, :], axis=2)
    partner = np.argmin(d, axis=1)
    err = d[np.arange(len(v)), partner]
    tol = rel_tol * float(np.linalg.norm(hi - lo))
    if np.any(err > tol):
        bad = np.flatnonzero(err > tol)
        raise CagejaxError(
            f"the cage is not symmetric about the plane (normal {normal.round(6).tolist()}, offset {offset:.6g}): "
            f"vertices {bad[:10].tolist()} have no mirror partner within {tol:.3g}"
        )
    return partner, normal, offset


class _Symmetry(eqx.Module):
    partner: Array
    normal: Array
    offset: Array

    def project(self, x):
        """`(x + reflect(x[partner])) / 2`: the nearest exactly symmetric configuration."""
        y = x[self.partner]
        n = self.normal.astype(x.dtype)
        reflected = y - 2.0 * (y @ n - self.offset.astype(x.dtype))[:, None] * n[None, :]
        return 0.5 * (x + reflected)


def _symmetry(vertices, plane) -> _Symmetry | None:
    if plane is None:
        return None
    partner, normal, offset = mirror_map(vertices, plane)
    return _Symmetry(jnp.asarray(partner, dtype=jnp.int32), jnp.asarray(normal), jnp.asarray(offset))

