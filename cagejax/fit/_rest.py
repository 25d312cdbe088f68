"""`fit_rest_cage`: optimize the rest cage of a pointwise coordinate type, re-binding in the loss."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._binding import bind
from .._cage import Cage, signed_volume
from .._errors import CagejaxError, OptionError
from .._registry import get_method
from ._fit_cage import _cage_from_params, _regularizers
from ._losses import _nearest_sq, signed_distance
from ._optimize import FitResult, make_optimizer, make_result, optimize
from ._regularizers import CageTopology, _Symmetry, _symmetry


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
        raise OptionError(f"fit_rest_cage needs a pointwise coordinate type; {method!r} solves globally")
    if (deformed_cage is None) != (target is None):
        raise CagejaxError("give both deformed_cage and target (the data term), or neither")
    if steps < 1:
        raise CagejaxError(f"steps must be a positive integer, got {steps}")
    if margin <= 0:
        raise CagejaxError(f"margin must be positive, got {margin}")
    rest = jnp.asarray(cage.vertices)
    dtype = rest.dtype
    pts = jnp.asarray(points, dtype=dtype)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CagejaxError(f"points must have shape (n, 3), got {pts.shape}")
    dc = tgt = None
    if target is not None:
        dc = jnp.asarray(deformed_cage, dtype=dtype)
        tgt = jnp.asarray(target, dtype=dtype)
        if dc.shape != rest.shape:
            raise CagejaxError(f"deformed_cage must have shape {rest.shape}, got {dc.shape}")
        if tgt.shape != pts.shape:
            raise CagejaxError(f"target must have the shape of points {pts.shape}, got {tgt.shape}")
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
    opt = make_optimizer(optimizer, learning_rate)
    u, history, terms, final, final_terms = optimize(_rest_loss, jnp.zeros_like(rest), data, opt, int(steps))
    x = _cage_from_params(u, data)
    fitted = cage.with_vertices(x)
    posed = bind(pts, fitted, method, **opts).deform(dc) if dc is not None else pts
    return make_result(x, history, terms, final, final_terms, posed, cage)


