"""`fit_cage`: the deformed cage whose posed model best matches a target, and its objective."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._binding import Binding
from .._errors import CagejaxError, OptionError
from ._losses import LOSSES, ROBUST, Matches, data_term
from ._optimize import FitResult, make_optimizer, make_result, optimize
from ._regularizers import (
    CageTopology,
    _Symmetry,
    _symmetry,
    edge_length_energy,
    rigidity_energy,
    smoothness_energy,
)


class FitObjective(eqx.Module):
    """The objective of `fit_cage` and `fitting_loss`, as one frozen value: `loss`,
    `target_faces`, `constraints` and the term weights `constraint_weight`, `data_weight`,
    `smoothness`, `edge_length`, `rigidity`; `symmetry`; the robust penalty `robust`,
    `robust_scale`, `trim`; `one_sided`; `model_faces` (each as described in `fit_cage`). Both
    functions take these fields as keywords too, which override those of a given objective."""

    loss: str = eqx.field(static=True, default="correspondence")
    target_faces: Any = None
    constraints: Any = None
    constraint_weight: float = 100.0
    data_weight: float = 1.0
    smoothness: float = 0.0
    edge_length: float = 0.0
    rigidity: float = 0.0
    symmetry: Any = None
    robust: bool | str = False
    robust_scale: float = 0.01
    trim: float = 0.1
    one_sided: bool = False
    model_faces: Any = None


def _objective(objective: FitObjective | None, options: dict) -> FitObjective:
    names = {f.name for f in dataclasses.fields(FitObjective)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise OptionError(f"unknown fitting options {', '.join(unknown)}; the objective has {sorted(names)}")
    if objective is not None and not isinstance(objective, FitObjective):
        raise OptionError(f"objective must be a FitObjective, got {type(objective).__name__}")
    return dataclasses.replace(FitObjective() if objective is None else objective, **options)


class _FitData(eqx.Module):
    binding: Binding
    rest: Array  # reference of the regularizers and origin of the parameters
    scale: Array
    topology: CageTopology
    weights: dict[str, Array]
    target: Array
    target_corners: Array | None
    constraint_index: Array | None
    constraint_position: Array | None
    symmetry: _Symmetry | None
    robust_scale: Array
    trim: Array
    matches: Matches | None = None
    model_faces: Array | None = None


def _cage_from_params(u, data):
    x = data.rest + data.scale * u
    return x if data.symmetry is None else data.symmetry.project(x)


def _regularizers(x, data) -> dict[str, Array]:
    return {
        "smoothness": smoothness_energy(data.topology, data.rest, x, data.scale),
        "edge_length": edge_length_energy(data.topology, data.rest, x),
        "rigidity": rigidity_energy(data.topology, data.rest, x),
    }


@functools.lru_cache(maxsize=64)
def _fit_loss_fn(kind: str, robust: str = "none", one_sided: bool = False):
    def loss(u, data: _FitData):
        x = _cage_from_params(u, data)
        posed = data.binding.deform(x)
        terms = {"data": data_term(kind, posed, data.target, data.target_corners, data.scale, robust=robust,
                                   robust_scale=data.robust_scale, trim=data.trim, one_sided=one_sided,
                                   matches=data.matches, model_faces=data.model_faces)}
        if data.constraint_index is not None:
            diff = posed[data.constraint_index] - data.constraint_position
            terms["constraints"] = jnp.mean(jnp.sum(diff**2, axis=1)) / data.scale**2
        terms.update(_regularizers(x, data))
        total = sum(data.weights[k] * v for k, v in terms.items())
        return total, terms

    return loss


def _robust_kind(robust) -> str:
    if robust is True:
        return "geman_mcclure"
    if robust is False or robust is None:
        return "none"
    if robust not in ROBUST:
        raise OptionError(f"unknown robust loss {robust!r}; use True, False or one of {ROBUST}")
    return robust


def _prepare_fit(binding, target, objective: FitObjective):
    o = objective
    loss, target_faces, constraints = o.loss, o.target_faces, o.constraints
    robust_scale, trim = o.robust_scale, o.trim
    if not isinstance(binding, Binding):
        raise CagejaxError(f"expected a cagejax Binding, got {type(binding).__name__}")
    if loss not in LOSSES:
        raise OptionError(f"unknown loss {loss!r}; use one of {LOSSES}")
    rest = jnp.asarray(binding.cage.vertices)
    dtype = jnp.result_type(rest.dtype, binding.weights.dtype)
    rest = rest.astype(dtype)
    if not isinstance(target, jax.core.Tracer):
        t = np.asarray(target)
        if t.ndim != 2 or t.shape[1] != 3:
            raise CagejaxError(f"target must have shape (m, 3), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise CagejaxError("target contains NaN or Inf")
    target = jnp.asarray(target, dtype=dtype)
    if loss == "correspondence" and target.shape[0] != binding.n_points:
        raise CagejaxError(
            f"loss='correspondence' needs one target point per bound point ({binding.n_points}), got "
            f"{target.shape[0]}; use loss='chamfer' for an unordered point cloud"
        )
    corners = None
    if loss == "point_to_surface":
        if target_faces is None:
            raise CagejaxError("loss='point_to_surface' needs target_faces (f, 3)")
        faces = np.asarray(target_faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= target.shape[0]:
            raise CagejaxError(f"target_faces must be (f, 3) indices into the {target.shape[0]} target points")
        corners = target[jnp.asarray(faces, dtype=jnp.int32)]
    idx = pos = None
    if constraints is not None:
        idx_np, pos_np = constraints
        idx_np = np.asarray(idx_np).reshape(-1)
        pos = jnp.asarray(pos_np, dtype=dtype).reshape(-1, 3)
        if idx_np.shape[0] != pos.shape[0]:
            raise CagejaxError(f"constraints: {idx_np.shape[0]} indices but {pos.shape[0]} positions")
        if idx_np.size and (idx_np.min() < 0 or idx_np.max() >= binding.n_points):
            raise CagejaxError(f"constraint indices must be in [0, {binding.n_points})")
        idx = jnp.asarray(idx_np, dtype=jnp.int32)
    weights = {"data": o.data_weight, "constraints": o.constraint_weight, "smoothness": o.smoothness,
               "edge_length": o.edge_length, "rigidity": o.rigidity}
    for k, w in weights.items():
        if not np.isfinite(w) or w < 0:
            raise OptionError(f"{k} weight must be a non-negative number, got {w}")
    if not np.isfinite(robust_scale) or robust_scale <= 0:
        raise OptionError(f"robust_scale must be a positive number (relative to the diagonal), got {robust_scale}")
    if not 0 <= trim < 1:
        raise OptionError(f"trim must be a fraction in [0, 1), got {trim}")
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
        symmetry=_symmetry(np.asarray(binding.cage.vertices), o.symmetry),
        robust_scale=jnp.asarray(robust_scale, dtype=dtype),
        trim=jnp.asarray(trim, dtype=dtype),
        model_faces=None if o.model_faces is None else _model_faces(o.model_faces, loss, binding.n_points),
    )


def _model_faces(model_faces, loss: str, n_points: int) -> Array:
    if loss == "correspondence":
        raise OptionError("model_faces applies to the nearest-neighbour losses 'chamfer' and "
                          "'point_to_surface'")
    faces = np.asarray(model_faces)
    shape_ok = faces.ndim == 2 and faces.shape[1] == 3 and faces.shape[0] > 0
    if not (shape_ok and np.issubdtype(faces.dtype, np.integer) and 0 <= faces.min() and faces.max() < n_points):
        raise CagejaxError(f"model_faces must be (f, 3) integer indices into the {n_points} bound points, "
                           f"got a {faces.dtype} array of shape {faces.shape}")
    return jnp.asarray(faces, dtype=jnp.int32)


def fitting_loss(
    binding: Binding,
    cage_vertices: Float[ArrayLike, "c 3"],
    target: Float[ArrayLike, "m 3"],
    objective: FitObjective | None = None,
    **options,
) -> tuple[Float[Array, ""], dict[str, Array]]:
    """The objective of `fit_cage` at deformed cage vertices `cage_vertices`: `(total, terms)`,
    nearest neighbours found densely. Differentiable in `cage_vertices` (arguments as in `fit_cage`)."""
    objective = _objective(objective, options)
    data = _prepare_fit(binding, target, objective)
    u = (jnp.asarray(cage_vertices, dtype=data.rest.dtype) - data.rest) / data.scale
    return _fit_loss_fn(objective.loss, _robust_kind(objective.robust), bool(objective.one_sided))(u, data)


def fit_cage(
    binding: Binding,
    target: Float[ArrayLike, "m 3"],
    objective: FitObjective | None = None,
    *,
    solver="auto",
    optimizer=None,
    learning_rate: float | None = None,
    steps: int | None = None,
    init: Float[ArrayLike, "c 3"] | None = None,
    **options,
) -> FitResult:
    """Fit the deformed cage of `binding` so that the posed model matches `target`.

    Minimizes `E_data(binding.deform(C')) + w_c E_constraints + w_s E_smooth + w_e E_edge +
    w_r E_arap` over the deformed cage vertices `C'`. Works with every registered coordinate
    type (it only calls `binding.deform`).

    **Arguments:**

    - `binding`: a `Binding` (any method).
    - `target`: `(m, 3)` target points: in correspondence with the bound points
      (`loss="correspondence"`, `m = n`), an unordered point cloud or scan (`"chamfer"`:
      symmetric Chamfer distance), or the vertices of a triangle mesh with `target_faces`
      (`"point_to_surface"`: posed points to the surface plus target vertices to the posed points).
    - `objective`: a `FitObjective` holding the options below up to `one_sided` (default
      `FitObjective()`); they can also be given as keywords (`loss=...`), which override it.
    - `loss`: `"correspondence"` (default), `"chamfer"` or `"point_to_surface"` (see `target`).
    - `constraints`: `(indices (k,), positions (k, 3))`: selected model points pulled to given
      positions (a penalty with weight `constraint_weight`, default 100). With `data_weight=0`
      (default 1) and a `rigidity`/`smoothness` prior this is handle-based editing.
    - `smoothness`, `edge_length`, `rigidity` (default 0): weights of the uniform-Laplacian
      smoothness of the cage displacement, the relative edge-length change, and the ARAP energy of the cage
      (Sorkine & Alexa 2007), relative to the rest cage (to the pre-aligned rest cage for the
      scan solver).
    - `symmetry`: `None`, `"x"`/`"y"`/`"z"` or `(normal, point)`: keep the cage exactly
      symmetric about that plane (the rest cage must be symmetric; see `mirror_map`).
    - `robust`: `True` (Geman-McClure), `"huber"`, `"geman_mcclure"` or `"trimmed"`: a robust
      penalty of the residuals against outliers in the target (see `robust_mean`), with scale
      `robust_scale` (default 0.01, relative to the diagonal; the scan solver adapts it to the residuals and
      uses this as its floor) or trimmed fraction `trim` (default 0.1).
    - `one_sided`: keep only the target-to-model term of `chamfer`/`point_to_surface`, for
      partial scans (unseen parts of the model have nothing to match).
    - `model_faces`: `(f, 3)` triangles over the bound points: the target-to-model term measures
      the distance to the posed surface instead of to the nearest posed point. For scans, whose
      points lie anywhere on the surface rather than on the model's vertices: there the nearest
      vertex is a biased match and plain `chamfer` prefers a wrong (shrunk) model; with
      `one_sided=True` as well the objective is zero at the true pose (see `bench_fitting.py`).
    - `solver`: `"auto"` (the default: `ScanSchedule()` for `chamfer` and `point_to_surface`,
      `"descent"` for `correspondence`), `"descent"` (`steps` steps of `optimizer` on the whole
      objective in one jitted `lax.scan`, nearest neighbours searched densely at every step), or
      a `ScanSchedule` (pre-alignment, then ICP-style stages; see its docstring).
    - `optimizer`, `learning_rate`, `steps`: for `solver="descent"` only: `"adam"` (default),
      `"sgd"`, `"lbfgs"` (with line search) or any optax `GradientTransformation`; the learning
      rate of the named first-order ones in units of the cage diagonal (default 1e-2); the
      number of steps (default 500).
    - `init`: starting cage vertices (default: the rest cage; the scan solver then skips its
      pre-alignment).

    **Returns:** a `FitResult` (fitted vertices, loss history and per-term histories, posed points).
    Distances in the losses are relative to the rest cage's bounding-box diagonal.
    """
    from ._scan import ScanSchedule, scan_fit

    objective = _objective(objective, options)
    loss, target_faces, one_sided = objective.loss, objective.target_faces, objective.one_sided
    robust_kind = _robust_kind(objective.robust)
    data = _prepare_fit(binding, target, objective)
    if solver == "auto":
        solver = "descent" if loss == "correspondence" else ScanSchedule()
    x0 = None if init is None else jnp.asarray(init, dtype=data.rest.dtype)
    if x0 is not None and x0.shape != data.rest.shape:
        raise CagejaxError(f"init must have shape {data.rest.shape}, got {x0.shape}")
    if isinstance(solver, ScanSchedule):
        if loss == "correspondence":
            raise OptionError("the scan solver matches nearest neighbours: use it with loss='chamfer' or "
                              "'point_to_surface', or solver='descent' for correspondences")
        given = [k for k, v in (("optimizer", optimizer), ("learning_rate", learning_rate), ("steps", steps))
                 if v is not None]
        if given:
            raise OptionError(f"{', '.join(given)} apply to solver='descent'; the scan solver is set by its "
                              "ScanSchedule")
        x, history, terms, final, final_terms = scan_fit(
            data, solver, kind=loss, robust=robust_kind, one_sided=bool(one_sided), init=x0,
            target_faces=None if target_faces is None else np.asarray(target_faces))
        return make_result(x, history, terms, final, final_terms, binding.deform(x), binding.cage)
    if solver != "descent":
        raise OptionError(f"solver must be 'auto', 'descent' or a ScanSchedule, got {solver!r}")
    steps = 500 if steps is None else steps
    if steps < 1:
        raise OptionError(f"steps must be a positive integer, got {steps}")
    u0 = jnp.zeros_like(data.rest) if x0 is None else (x0 - data.rest) / data.scale
    opt = make_optimizer("adam" if optimizer is None else optimizer, 1e-2 if learning_rate is None else learning_rate)
    u, history, terms, final, final_terms = optimize(_fit_loss_fn(loss, robust_kind, bool(one_sided)), u0, data, opt,
                                                     int(steps))
    x = _cage_from_params(u, data)
    return make_result(x, history, terms, final, final_terms, binding.deform(x), binding.cage)
