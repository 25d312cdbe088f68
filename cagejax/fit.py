"""Gradient-based cage fitting: find the (deformed or rest) cage that best explains a target shape.

`fit_cage` optimizes the *deformed* cage vertices `C'` of a `Binding` so that the posed model
`binding.deform(C')` matches a target (points in correspondence, an unordered point cloud, or a
triangle mesh), with optional point constraints, cage regularizers (Laplacian smoothness,
edge-length preservation, an as-rigid-as-possible energy) and a reflective symmetry. It only uses
`binding.deform`, so it works with every registered coordinate type, and the whole optimization
is one jitted `jax.lax.scan` over optax steps.

`fit_rest_cage` optimizes the *rest* cage of a pointwise coordinate type, re-binding inside the
loss, e.g. to tighten a cage around a model while a signed-distance penalty keeps every model
point inside it.

Losses are made scale free by the rest cage's bounding-box diagonal `L`: distances are divided by
`L`, and the optimizer works on the displacement `(C - C_0) / L`, so learning rates are relative to
the cage size.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ._binding import Binding, bind
from ._cage import Cage, signed_volume
from ._numerics import angle_from_sin_cos, soa, vcross, vdot, vsub
from ._registry import get_method

LOSSES = ("correspondence", "chamfer", "point_to_surface")
_PAIRS_PER_BATCH = 2**18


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


# ----------------------------------------------------------------------------- cage topology


class CageTopology(eqx.Module):
    """Host-built connectivity arrays of a cage used by the regularizers: undirected `edges`
    `(e, 2)` (polygon edges, no quad diagonals), and the uniform-Laplacian vertex `degree`."""

    edges: Array
    degree: Array

    @classmethod
    def of(cls, cage: Cage) -> CageTopology:
        from .viz import cage_edges  # pure NumPy helper (matplotlib is only imported to draw)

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


# ----------------------------------------------------------------------------- distances


def _batch(n_other: int) -> int:
    return max(1, _PAIRS_PER_BATCH // max(n_other, 1))


def _nearest_sq(a: Float[Array, "n 3"], b: Float[Array, "m 3"]) -> Float[Array, " n"]:
    """Squared distance from each point of `a` to its nearest point of `b`.

    The nearest index is found by a chunked search without gradient; the distance to that point
    is then differentiated directly (the gradient of a minimum is that of its active term), which
    keeps reverse mode cheap."""
    bs = jax.lax.stop_gradient(b)
    idx = jax.lax.map(lambda x: jnp.argmin(jnp.sum((bs - x[None, :]) ** 2, axis=1)), jax.lax.stop_gradient(a),
                      batch_size=_batch(b.shape[0]))
    return jnp.sum((a - b[idx]) ** 2, axis=1)


class _Triangles(eqx.Module):
    """Per-triangle data in structure-of-arrays layout (tuples of `(t,)` arrays) for the
    point-to-triangle distance: corners, edge vectors, in-plane edge normals `n x e`, and
    inverse squared lengths."""

    corners: tuple
    edges: tuple
    edge_normals: tuple
    inv_edge_sq: tuple
    normal: tuple
    inv_normal_sq: Array

    def __init__(self, corners: Float[Array, "t 3 3"]):
        p = tuple(soa(corners[:, k]) for k in range(3))
        e = tuple(vsub(p[(k + 1) % 3], p[k]) for k in range(3))
        n = vcross(e[0], vsub(p[2], p[0]))
        nn = vdot(n, n)
        self.corners, self.edges, self.normal = p, e, n
        self.inv_normal_sq = jnp.where(nn > 0, 1.0 / jnp.where(nn > 0, nn, 1.0), 0.0)
        self.edge_normals = tuple(vcross(n, ek) for ek in e)
        self.inv_edge_sq = tuple(1.0 / jnp.maximum(vdot(ek, ek), jnp.finfo(nn.dtype).tiny) for ek in e)


def _point_triangles_sq(x, tris: _Triangles):
    """Squared distance from `x (3,)` to each triangle: the plane distance when the projection
    falls inside, else the distance to the nearest edge segment."""
    d = tuple(vsub((x[0], x[1], x[2]), p) for p in tris.corners)
    inside = (vdot(d[0], tris.edge_normals[0]) >= 0) & (vdot(d[1], tris.edge_normals[1]) >= 0) & (
        vdot(d[2], tris.edge_normals[2]) >= 0
    )
    h = vdot(d[0], tris.normal)
    plane = h * h * tris.inv_normal_sq
    edge = None
    for k in range(3):
        t = jnp.clip(vdot(d[k], tris.edges[k]) * tris.inv_edge_sq[k], 0.0, 1.0)
        r = tuple(d[k][j] - t * tris.edges[k][j] for j in range(3))
        rr = vdot(r, r)
        edge = rr if edge is None else jnp.minimum(edge, rr)
    return jnp.where(inside & (tris.inv_normal_sq > 0), plane, edge)


def point_triangle_sq_distance(x: Float[ArrayLike, " 3"], corners: Float[ArrayLike, "t 3 3"]) -> Float[Array, " t"]:
    """Squared distance from a point `x (3,)` to each triangle `corners (t, 3, 3)`."""
    return _point_triangles_sq(jnp.asarray(x), _Triangles(jnp.asarray(corners)))


def _surface_sq(points: Float[Array, "n 3"], corners: Float[Array, "t 3 3"]) -> Float[Array, " n"]:
    """Squared distance from each point to a triangle mesh given by its `corners`: nearest
    triangle by a chunked search without gradient, then the differentiable distance to it."""
    tris = _Triangles(jax.lax.stop_gradient(corners))
    idx = jax.lax.map(lambda x: jnp.argmin(_point_triangles_sq(x, tris)), jax.lax.stop_gradient(points),
                      batch_size=_batch(corners.shape[0]))
    near = _Triangles(corners[idx])  # one triangle per point
    return jax.vmap(lambda x, t: _point_triangles_sq(x, t)[0])(points, jax.tree_util.tree_map(lambda a: a[:, None], near))


def winding_number(points: Float[ArrayLike, "n 3"], corners: Float[ArrayLike, "t 3 3"]) -> Float[Array, " n"]:
    """Generalized winding number of points w.r.t. a triangle mesh (Jacobson et al. 2013): the
    sum of signed solid angles (Van Oosterom & Strackee 1983) over `4 pi`. 1 inside a closed
    outward mesh, 0 outside."""
    points, corners = jnp.asarray(points), jnp.asarray(corners)
    p = tuple(soa(corners[:, k]) for k in range(3))

    def one(x):
        a, b, c = (vsub(q, (x[0], x[1], x[2])) for q in p)
        la, lb, lc = (jnp.sqrt(vdot(v, v)) for v in (a, b, c))
        num = vdot(a, vcross(b, c))
        den = la * lb * lc + vdot(a, b) * lc + vdot(b, c) * la + vdot(c, a) * lb
        half_angle = angle_from_sin_cos(jnp.abs(num), den)  # atan2 without XLA's slow CPU atan2
        return jnp.sum(jnp.where(num < 0, -half_angle, half_angle)) / (2.0 * np.pi)

    return jax.lax.map(one, points, batch_size=_batch(corners.shape[0]))


def signed_distance(points: Float[ArrayLike, "n 3"], cage: Cage, vertices=None) -> Float[Array, " n"]:
    """Signed distance of points to a cage surface, positive inside (sign from the winding
    number, magnitude from the nearest face; differentiable in the positions, the sign is
    piecewise constant). `vertices` overrides the cage's vertex positions."""
    v = cage.vertices if vertices is None else vertices
    points = jnp.asarray(points, dtype=v.dtype)
    corners = v[cage.all_triangles]
    dist = jnp.sqrt(jnp.maximum(_surface_sq(points, corners), jnp.finfo(v.dtype).tiny))
    inside = jax.lax.stop_gradient(winding_number(points, corners)) > 0.5
    return jnp.where(inside, dist, -dist)


# ----------------------------------------------------------------------------- symmetry


def mirror_map(vertices, plane, *, rel_tol: float = 1e-3):
    """Mirror partner of each vertex for a reflection plane.

    `plane` is `"x"`, `"y"` or `"z"` (the plane through the bounding-box centre normal to that
    axis) or `(normal, point)`. Returns `(partner (c,) int, normal (3,), offset)` with the plane
    `normal . x = offset`. Raises `ValueError` when some vertex has no partner within `rel_tol`
    times the bounding-box diagonal (the vertices are not symmetric).
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    if isinstance(plane, str):
        axis = "xyz".find(plane)
        if len(plane) != 1 or axis < 0:
            raise ValueError(f"symmetry plane must be 'x', 'y', 'z' or (normal, point), got {plane!r}")
        normal = np.eye(3)[axis]
        point = 0.5 * (lo + hi)
    else:
        normal, point = (np.asarray(a, dtype=np.float64).reshape(3) for a in plane)
        if np.linalg.norm(normal) == 0:
            raise ValueError("symmetry plane normal must be non-zero")
        normal = normal / np.linalg.norm(normal)
    offset = float(normal @ point)
    reflected = v - 2.0 * (v @ normal - offset)[:, None] * normal[None, :]
    d = np.linalg.norm(reflected[:, None, :] - v[None, :, :], axis=2)
    partner = np.argmin(d, axis=1)
    err = d[np.arange(len(v)), partner]
    tol = rel_tol * float(np.linalg.norm(hi - lo))
    if np.any(err > tol):
        bad = np.flatnonzero(err > tol)
        raise ValueError(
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


# ----------------------------------------------------------------------------- optimization


def _make_optimizer(optimizer, learning_rate: float):
    if isinstance(optimizer, str):
        return _named_optimizer(optimizer, float(learning_rate))
    if not hasattr(optimizer, "init") or not hasattr(optimizer, "update"):
        raise TypeError(f"optimizer must be 'adam', 'lbfgs', 'sgd' or an optax GradientTransformation, got {optimizer!r}")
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
    raise ValueError(f"unknown optimizer {name!r}; use 'adam', 'sgd', 'lbfgs' or an optax GradientTransformation")


_EXTRA_ARGS_CACHE: dict[int, Any] = {}


def _with_extra_args(opt):
    if isinstance(opt, optax.GradientTransformationExtraArgs):
        return opt
    key = id(opt)
    if key not in _EXTRA_ARGS_CACHE or _EXTRA_ARGS_CACHE[key][0] is not opt:
        _EXTRA_ARGS_CACHE[key] = (opt, optax.with_extra_args_support(opt))
    return _EXTRA_ARGS_CACHE[key][1]


@eqx.filter_jit
def _optimize(loss_fn, params0, data, optimizer, steps: int):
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


class _FitData(eqx.Module):
    binding: Binding
    rest: Array
    scale: Array
    topology: CageTopology
    weights: dict[str, Array]
    target: Array
    target_corners: Array | None
    constraint_index: Array | None
    constraint_position: Array | None
    symmetry: _Symmetry | None


def _cage_from_params(u, data):
    x = data.rest + data.scale * u
    return x if data.symmetry is None else data.symmetry.project(x)


def _regularizers(x, data) -> dict[str, Array]:
    return {
        "smoothness": smoothness_energy(data.topology, data.rest, x, data.scale),
        "edge_length": edge_length_energy(data.topology, data.rest, x),
        "rigidity": rigidity_energy(data.topology, data.rest, x),
    }


def _data_term(kind: str, posed, data) -> Array:
    s2 = data.scale**2
    if kind == "correspondence":
        return jnp.mean(jnp.sum((posed - data.target) ** 2, axis=1)) / s2
    if kind == "chamfer":
        return (jnp.mean(_nearest_sq(posed, data.target)) + jnp.mean(_nearest_sq(data.target, posed))) / s2
    # point_to_surface: posed points onto the target surface, and target vertices onto the posed
    # points (without the second term the model could shrink onto part of the surface)
    return (jnp.mean(_surface_sq(posed, data.target_corners)) + jnp.mean(_nearest_sq(data.target, posed))) / s2


@functools.lru_cache(maxsize=16)
def _fit_loss_fn(kind: str):
    def loss(u, data: _FitData):
        x = _cage_from_params(u, data)
        posed = data.binding.deform(x)
        terms = {"data": _data_term(kind, posed, data)}
        if data.constraint_index is not None:
            diff = posed[data.constraint_index] - data.constraint_position
            terms["constraints"] = jnp.mean(jnp.sum(diff**2, axis=1)) / data.scale**2
        terms.update(_regularizers(x, data))
        total = sum(data.weights[k] * v for k, v in terms.items())
        return total, terms

    return loss


def _prepare_fit(binding, target, *, loss, target_faces, constraints, constraint_weight, smoothness,
                 edge_length, rigidity, symmetry, data_weight=1.0):
    if not isinstance(binding, Binding):
        raise TypeError(f"expected a cagejax Binding, got {type(binding).__name__}")
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; use one of {LOSSES}")
    rest = jnp.asarray(binding.cage.vertices)
    dtype = jnp.result_type(rest.dtype, binding.weights.dtype)
    rest = rest.astype(dtype)
    if not isinstance(target, jax.core.Tracer):
        t = np.asarray(target)
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"target must have shape (m, 3), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("target contains NaN or Inf")
    target = jnp.asarray(target, dtype=dtype)
    if loss == "correspondence" and target.shape[0] != binding.n_points:
        raise ValueError(
            f"loss='correspondence' needs one target point per bound point ({binding.n_points}), got "
            f"{target.shape[0]}; use loss='chamfer' for an unordered point cloud"
        )
    corners = None
    if loss == "point_to_surface":
        if target_faces is None:
            raise ValueError("loss='point_to_surface' needs target_faces (f, 3)")
        faces = np.asarray(target_faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= target.shape[0]:
            raise ValueError(f"target_faces must be (f, 3) indices into the {target.shape[0]} target points")
        corners = target[jnp.asarray(faces, dtype=jnp.int32)]
    idx = pos = None
    if constraints is not None:
        idx_np, pos_np = constraints
        idx_np = np.asarray(idx_np).reshape(-1)
        pos = jnp.asarray(pos_np, dtype=dtype).reshape(-1, 3)
        if idx_np.shape[0] != pos.shape[0]:
            raise ValueError(f"constraints: {idx_np.shape[0]} indices but {pos.shape[0]} positions")
        if idx_np.size and (idx_np.min() < 0 or idx_np.max() >= binding.n_points):
            raise ValueError(f"constraint indices must be in [0, {binding.n_points})")
        idx = jnp.asarray(idx_np, dtype=jnp.int32)
    weights = {
        "data": data_weight,
        "constraints": constraint_weight,
        "smoothness": smoothness,
        "edge_length": edge_length,
        "rigidity": rigidity,
    }
    for k, w in weights.items():
        if not np.isfinite(w) or w < 0:
            raise ValueError(f"{k} weight must be a non-negative number, got {w}")
    return _FitData(
        binding=binding,
        rest=rest,
        scale=jnp.asarray(binding.cage.diagonal(), dtype=dtype),
        topology=CageTopology.of(binding.cage),
        weights={k: jnp.asarray(w, dtype=dtype) for k, w in weights.items()},
        target=target,
        target_corners=corners,
        constraint_index=idx,
        constraint_position=pos,
        symmetry=_symmetry(np.asarray(binding.cage.vertices), symmetry),
    )


def fitting_loss(
    binding: Binding,
    cage_vertices: Float[ArrayLike, "c 3"],
    target: Float[ArrayLike, "m 3"],
    *,
    loss: str = "correspondence",
    target_faces=None,
    constraints=None,
    constraint_weight: float = 100.0,
    data_weight: float = 1.0,
    smoothness: float = 0.0,
    edge_length: float = 0.0,
    rigidity: float = 0.0,
    symmetry=None,
) -> tuple[Float[Array, ""], dict[str, Array]]:
    """The objective `fit_cage` minimizes, at deformed cage vertices `cage_vertices`:
    `(total, terms)`. Differentiable in `cage_vertices` (arguments as in `fit_cage`)."""
    data = _prepare_fit(binding, target, loss=loss, target_faces=target_faces, constraints=constraints,
                        constraint_weight=constraint_weight, smoothness=smoothness, edge_length=edge_length,
                        rigidity=rigidity, symmetry=symmetry, data_weight=data_weight)
    u = (jnp.asarray(cage_vertices, dtype=data.rest.dtype) - data.rest) / data.scale
    return _fit_loss_fn(loss)(u, data)


def fit_cage(
    binding: Binding,
    target: Float[ArrayLike, "m 3"],
    *,
    loss: str = "correspondence",
    target_faces=None,
    constraints=None,
    constraint_weight: float = 100.0,
    data_weight: float = 1.0,
    smoothness: float = 0.0,
    edge_length: float = 0.0,
    rigidity: float = 0.0,
    symmetry=None,
    optimizer="adam",
    learning_rate: float = 1e-2,
    steps: int = 500,
    init: Float[ArrayLike, "c 3"] | None = None,
) -> FitResult:
    """Fit the deformed cage of `binding` so that the posed model matches `target`.

    Minimizes `E_data(binding.deform(C')) + w_c E_constraints + w_s E_smooth + w_e E_edge +
    w_r E_arap` over the deformed cage vertices `C'` with an optax optimizer, all steps in one
    jitted `lax.scan`. Works with every registered coordinate type (it only calls
    `binding.deform`).

    **Arguments:**

    - `binding`: a `Binding` (any method).
    - `target`: `(m, 3)` target points: in correspondence with the bound points
      (`loss="correspondence"`, `m = n`), an unordered point cloud (`"chamfer"`: symmetric
      Chamfer distance), or the vertices of a triangle mesh with `target_faces`
      (`"point_to_surface"`: posed points to the surface plus target vertices to the posed points).
    - `constraints`: `(indices (k,), positions (k, 3))`: selected model points pulled to given
      positions (a penalty with weight `constraint_weight`). With `data_weight=0` and a
      `rigidity`/`smoothness` prior this is handle-based editing: drag a few model points and
      the cage follows as rigidly as possible.
    - `data_weight`: weight of the data term (default 1).
    - `smoothness`, `edge_length`, `rigidity`: weights of the uniform-Laplacian smoothness of the
      cage displacement, the relative edge-length change, and the ARAP energy of the cage
      (Sorkine & Alexa 2007), all relative to the rest cage.
    - `symmetry`: `None`, `"x"`/`"y"`/`"z"` or `(normal, point)`: keep the cage exactly
      symmetric about that plane (the rest cage must be symmetric; see `mirror_map`).
    - `optimizer`: `"adam"`, `"sgd"`, `"lbfgs"` (with line search) or any optax
      `GradientTransformation`; `learning_rate` for the named first-order ones (in units of
      the cage diagonal); `steps`: number of steps.
    - `init`: starting cage vertices (default: the rest cage).

    **Returns:** a `FitResult` (fitted vertices, loss history and per-term histories, posed points).
    Distances in the losses are relative to the rest cage's bounding-box diagonal.
    """
    data = _prepare_fit(binding, target, loss=loss, target_faces=target_faces, constraints=constraints,
                        constraint_weight=constraint_weight, smoothness=smoothness, edge_length=edge_length,
                        rigidity=rigidity, symmetry=symmetry, data_weight=data_weight)
    if steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps}")
    x0 = data.rest if init is None else jnp.asarray(init, dtype=data.rest.dtype)
    if x0.shape != data.rest.shape:
        raise ValueError(f"init must have shape {data.rest.shape}, got {x0.shape}")
    u0 = (x0 - data.rest) / data.scale
    opt = _make_optimizer(optimizer, learning_rate)
    u, history, terms, final, final_terms = _optimize(_fit_loss_fn(loss), u0, data, opt, int(steps))
    x = _cage_from_params(u, data)
    return _result(x, history, terms, final, final_terms, binding.deform(x), binding.cage)


def _result(x, history, terms, final, final_terms, points, cage) -> FitResult:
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


# ----------------------------------------------------------------------------- rest cage


class _RestData(eqx.Module):
    method: str = eqx.field(static=True)
    options: tuple = eqx.field(static=True)
    cage: Cage
    points: Array
    rest: Array
    scale: Array
    volume: Array
    gap: Array
    topology: CageTopology
    weights: dict[str, Array]
    margin: Array
    deformed_cage: Array | None
    target: Array | None
    symmetry: _Symmetry | None


def _volume(x, triangles):
    a, b, c = x[triangles[:, 0]], x[triangles[:, 1]], x[triangles[:, 2]]
    return jnp.sum(a * jnp.cross(b, c)) / 6.0


def _rest_loss(u, data: _RestData):
    x = _cage_from_params(u, data)
    cage = data.cage.with_vertices(x)
    terms = {
        "tightness": jnp.mean(_nearest_sq(x, data.points)) / data.gap,
        "volume": _volume(x, cage.all_triangles) / data.volume,
    }
    sd = signed_distance(data.points, cage) / data.scale
    terms["enclosure"] = jnp.mean(jax.nn.relu(data.margin - sd) ** 2) / data.margin**2
    if data.target is not None:
        b = bind(data.points, cage, data.method, **dict(data.options))
        posed = b.deform(data.deformed_cage)
        terms["data"] = jnp.mean(jnp.sum((posed - data.target) ** 2, axis=1)) / data.scale**2
    terms.update(_regularizers(x, data))
    total = sum(data.weights[k] * v for k, v in terms.items())
    return total, terms


def fit_rest_cage(
    points: Float[ArrayLike, "n 3"],
    cage: Cage,
    *,
    method: str = "mvc",
    options: dict | None = None,
    deformed_cage: Float[ArrayLike, "c 3"] | None = None,
    target: Float[ArrayLike, "n 3"] | None = None,
    data_weight: float = 1.0,
    tightness: float = 1.0,
    volume: float = 0.0,
    enclosure: float = 10.0,
    margin: float = 0.01,
    smoothness: float = 0.0,
    edge_length: float = 0.1,
    rigidity: float = 0.1,
    symmetry=None,
    optimizer="adam",
    learning_rate: float = 2e-3,
    steps: int = 200,
) -> FitResult:
    """Optimize the *rest* cage (binding-time geometry) of a pointwise coordinate type.

    Minimizes `tightness * E_gap + volume * V(C) / V(C_0) + enclosure * E_enc + data_weight *
    E_data +` regularizers over the rest cage vertices `C`, where `E_gap` is the mean squared
    distance of the cage vertices to their nearest model point (relative to its initial value),
    `E_enc = mean(relu(margin - sd(x)/L)^2) /
    margin^2` penalizes model points closer than `margin * L` to the cage or outside it (`sd`:
    signed distance, positive inside, sign from the generalized winding number), and, when
    `deformed_cage` and `target` are given, `E_data` is the mean squared distance between
    `bind(points, C, method).deform(deformed_cage)` and `target` (the coordinates are recomputed
    inside the loss, so the gradient flows through binding). With the defaults it tightens a
    cage around the model while keeping it enclosed.

    **Arguments:** `points (n, 3)` model points; `cage` the initial rest `Cage`; `method` a
    registered *pointwise* coordinate type and its `options`; the term weights; `margin` relative
    to the cage diagonal `L`; `symmetry`, `optimizer`, `learning_rate`, `steps` as in `fit_cage`.

    **Returns:** a `FitResult` whose `cage_vertices` are the fitted rest cage.
    """
    m = get_method(method)
    if not m.properties.pointwise:
        raise ValueError(f"fit_rest_cage needs a pointwise coordinate type; {method!r} solves globally")
    if (deformed_cage is None) != (target is None):
        raise ValueError("give both deformed_cage and target (the data term), or neither")
    if steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps}")
    if margin <= 0:
        raise ValueError(f"margin must be positive, got {margin}")
    rest = jnp.asarray(cage.vertices)
    dtype = rest.dtype
    pts = jnp.asarray(points, dtype=dtype)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {pts.shape}")
    dc = tgt = None
    if target is not None:
        dc = jnp.asarray(deformed_cage, dtype=dtype)
        tgt = jnp.asarray(target, dtype=dtype)
        if dc.shape != rest.shape:
            raise ValueError(f"deformed_cage must have shape {rest.shape}, got {dc.shape}")
        if tgt.shape != pts.shape:
            raise ValueError(f"target must have the shape of points {pts.shape}, got {tgt.shape}")
    opts = m.check_options(options or {})
    weights = {"tightness": tightness, "volume": volume, "enclosure": enclosure, "data": data_weight, "smoothness": smoothness,
               "edge_length": edge_length, "rigidity": rigidity}
    data = _RestData(
        method=method,
        options=tuple(sorted(opts.items())),
        cage=cage,
        points=pts,
        rest=rest,
        scale=jnp.asarray(cage.diagonal(), dtype=dtype),
        volume=jnp.asarray(signed_volume(np.asarray(rest), np.asarray(cage.all_triangles)), dtype=dtype),
        gap=jnp.maximum(jnp.mean(_nearest_sq(rest, pts)), jnp.finfo(dtype).tiny),
        topology=CageTopology.of(cage),
        weights={k: jnp.asarray(w, dtype=dtype) for k, w in weights.items()},
        margin=jnp.asarray(margin, dtype=dtype),
        deformed_cage=dc,
        target=tgt,
        symmetry=_symmetry(np.asarray(rest), symmetry),
    )
    opt = _make_optimizer(optimizer, learning_rate)
    u, history, terms, final, final_terms = _optimize(_rest_loss, jnp.zeros_like(rest), data, opt, int(steps))
    x = _cage_from_params(u, data)
    fitted = cage.with_vertices(x)
    posed = bind(pts, fitted, method, **opts).deform(dc) if dc is not None else pts
    return _result(x, history, terms, final, final_terms, posed, cage)


__all__ = [
    "LOSSES",
    "CageTopology",
    "FitResult",
    "edge_length_energy",
    "fit_cage",
    "fit_rest_cage",
    "fitting_loss",
    "laplacian",
    "mirror_map",
    "point_triangle_sq_distance",
    "rigidity_energy",
    "signed_distance",
    "smoothness_energy",
    "winding_number",
]
