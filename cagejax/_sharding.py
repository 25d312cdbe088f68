"""Binding and posing sharded over devices (`jax.sharding`): `bind(..., devices=...)`.

The points are split over the ``"points"`` axis of a `jax.sharding.Mesh`; a second axis called
``"poses"`` (optional) splits a batch of deformed cages. Pointwise methods evaluate their chunks
on every device at once (one compiled `jax.shard_map` step, results written in place into
device buffers, nothing copied back to the host); global methods (harmonic, BBW, LBC) solve once
on the host and their weights are then placed on the devices. The same code runs over the
devices of several processes started with `jax.distributed.initialize`: pass the points as a
global `jax.Array` (e.g. `jax.make_array_from_process_local_data`) and a mesh over `jax.devices()`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ._errors import OptionError, SolverError
from ._interrupt import checkpoint
from ._progress import progress_bar

POINTS = "points"
POSES = "poses"


def make_mesh(devices: Any) -> Mesh:
    """The mesh that `bind(..., devices=...)` shards over.

    - `"all"`: every device of every process (`jax.devices()`), one ``"points"`` axis;
    - a sequence of `jax.Device`: those devices, one ``"points"`` axis;
    - a `jax.sharding.Mesh`: used as it is; it must have a ``"points"`` axis and may have a
      ``"poses"`` axis (batches of deformed cages are split over it).
    """
    if isinstance(devices, Mesh):
        if POINTS not in devices.axis_names:
            raise OptionError(f"the mesh needs an axis named {POINTS!r}, got axes {devices.axis_names}")
        unknown = set(devices.axis_names) - {POINTS, POSES}
        if unknown:
            raise OptionError(f"mesh axes must be {POINTS!r} and optionally {POSES!r}, got {sorted(unknown)}")
        return devices
    if isinstance(devices, str):
        if devices != "all":
            raise OptionError(f"devices must be None, 'all', a list of devices or a Mesh, got {devices!r}")
        return Mesh(np.array(jax.devices()), (POINTS,))
    if isinstance(devices, Sequence) and len(devices) > 0 and all(isinstance(d, jax.Device) for d in devices):
        if len(set(devices)) != len(devices):
            raise OptionError("devices lists a device more than once")
        return Mesh(np.array(list(devices)), (POINTS,))
    raise OptionError(
        f"devices must be None, 'all', a non-empty list of jax devices or a jax.sharding.Mesh, "
        f"got {devices!r}"
    )


def point_sharding(mesh: Mesh, ndim: int = 2) -> NamedSharding:
    """Rows split over the ``"points"`` axis (replicated over ``"poses"``)."""
    return NamedSharding(mesh, P(POINTS, *([None] * (ndim - 1))))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def mesh_of(array) -> Mesh | None:
    """The mesh a binding array is split over by rows, or `None` (not sharded, or traced)."""
    if isinstance(array, jax.core.Tracer) or not isinstance(array, jax.Array):
        return None
    sharding = array.sharding
    if not isinstance(sharding, NamedSharding) or not isinstance(sharding.mesh, Mesh):
        return None
    spec = tuple(sharding.spec)
    if not spec or spec[0] != POINTS or sharding.mesh.size == 1:
        return None
    return sharding.mesh


def _n_shards(mesh: Mesh) -> int:
    return int(mesh.shape[POINTS])


def _check_divisible(n: int, mesh: Mesh) -> None:
    d = _n_shards(mesh)
    if n % d:
        raise OptionError(
            f"{n} points do not split evenly over the {d} devices of the {POINTS!r} mesh axis "
            f"(jax.sharding needs equal shards): use a number of points divisible by {d} "
            f"(e.g. repeat the last point {d - n % d} times) or another device count"
        )


def place_points(points, mesh: Mesh) -> jax.Array:
    """`points (n, 3)` as a global array split by rows over the mesh (host data is copied once
    to the devices; a global `jax.Array`, possibly spanning processes, is resharded if needed)."""
    n = points.shape[0]
    _check_divisible(n, mesh)
    sharding = point_sharding(mesh, 2)
    if isinstance(points, jax.Array):
        if points.sharding == sharding or points.sharding.is_equivalent_to(sharding, 2):
            return points
        if not points.is_fully_addressable:
            return jax.jit(lambda x: x, out_shardings=sharding)(points)
    return jax.device_put(points, sharding)


def _chunk_fn(compute, mesh: Mesh):
    """Every device binds one chunk (its rows of the input): the costly compilation, which
    depends only on the chunk size, not on the number of points."""
    spec = P(POINTS)
    return jax.jit(jax.shard_map(compute, mesh=mesh, in_specs=(spec, P()), out_specs=spec, check_vma=False))


@functools.lru_cache(maxsize=32)
def _cached_chunk_fn(name: str, option_items: tuple, mesh: Mesh):
    from ._registry import get_method

    return _chunk_fn(functools.partial(get_method(name).compute, **dict(option_items)), mesh)


@functools.lru_cache(maxsize=32)
def _slice_fn(mesh: Mesh, chunk: int):
    """Rows `step * chunk ...` of every device's shard (on the device; the start is clamped, so
    the last chunk is the shard's last `chunk` rows)."""
    spec = P(POINTS)

    def take(points, step):
        return jax.lax.dynamic_slice_in_dim(points, step * chunk, chunk, axis=0)

    return jax.jit(jax.shard_map(take, mesh=mesh, in_specs=(spec, P()), out_specs=spec, check_vma=False))


@functools.lru_cache(maxsize=32)
def _zeros_fn(mesh: Mesh, shapes: tuple):
    shardings = {k: point_sharding(mesh, len(shape)) for k, shape, _ in shapes}
    return jax.jit(lambda: {k: jnp.zeros(shape, dt) for k, shape, dt in shapes}, out_shardings=shardings)


@functools.lru_cache(maxsize=32)
def _write_fn(mesh: Mesh, chunk: int):
    """Write every device's chunk into its shard of the (donated) output buffers, in place (at
    the rows `_slice_fn` took: both clamp the start alike)."""
    spec = P(POINTS)

    def put(buffers, out, step):
        return {
            k: jax.lax.dynamic_update_slice_in_dim(b, out[k].astype(b.dtype), step * chunk, axis=0)
            for k, b in buffers.items()
        }

    mapped = jax.shard_map(put, mesh=mesh, in_specs=(spec, spec, P()), out_specs=spec, check_vma=False)
    return jax.jit(mapped, donate_argnums=0)


def bind_pointwise(method, points, cage, options: dict, chunk_size: int, progress, mesh: Mesh, dtype=None):
    """Bind a pointwise method with the points split over `mesh`: returns the method's output
    arrays (weights and extras) as global arrays split by rows, and the placed points.

    Each device binds its shard in chunks of `chunk_size` points (one compilation of the method
    for all chunks, devices and point counts); with `n / devices` a multiple of `chunk_size` the
    chunks are those of the single-device `bind`, so the results agree bit for bit. A last chunk
    that does not fill up is the shard's last `chunk_size` points (it overlaps the one before),
    so the output buffers are the size of the result: nothing is padded, trimmed or copied.
    """
    from ._binding import _hashable

    placed = place_points(points, mesh)
    n = placed.shape[0]
    d = _n_shards(mesh)
    n_local = n // d
    chunk = min(chunk_size, n_local)
    steps = -(-n_local // chunk)

    key = _hashable(options)
    if key is not None:
        chunk_fn = _cached_chunk_fn(method.name, key, mesh)
    else:
        chunk_fn = _chunk_fn(functools.partial(method.compute, **options), mesh)
    cage_r = jax.device_put(cage, replicated(mesh))

    def storage(x):
        if dtype is not None and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    if steps == 1:  # one chunk per device: no buffers to fill
        return {k: storage(v) for k, v in chunk_fn(placed, cage_r).items()}, placed

    host = None if isinstance(points, jax.Array) else np.asarray(points)
    if host is None:  # slice the chunks on the devices
        slice_fn = _slice_fn(mesh, chunk)
    step_sharding = point_sharding(mesh, 2)

    def step_points(step):
        if host is None:
            return slice_fn(placed, np.int32(step))
        start = min(step * chunk, n_local - chunk)  # as `_slice_fn` and `_write_fn` clamp it
        index = (np.arange(d)[:, None] * n_local + start + np.arange(chunk)[None, :]).reshape(-1)
        return jax.device_put(host[index], step_sharding)  # host to device only

    write_fn = _write_fn(mesh, chunk)
    buffers = None
    bar = progress_bar(n, progress, f"bind {method.name} on {d} device(s)", unit="pt")
    for step in range(steps):
        checkpoint()
        out = chunk_fn(step_points(step), cage_r)
        if buffers is None:  # the output buffers, split like the points, allocated on the devices
            shapes = tuple(
                sorted((k, (d * n_local, *v.shape[1:]), str(storage(v).dtype)) for k, v in out.items())
            )
            buffers = _zeros_fn(mesh, shapes)()
        buffers = write_fn(buffers, out, np.int32(step))
        if bar is not None:
            jax.block_until_ready(buffers)
            bar.update(min(chunk, n_local - step * chunk) * d)
    if bar is not None:
        bar.close()
    return buffers, placed


def shard_outputs(out: dict, points, mesh: Mesh, pointwise_keys: Sequence[str]):
    """Place the outputs of a host-side (global) solve on `mesh`: the per-point arrays split by
    rows, the others (tet meshes, mesh weights) replicated."""
    placed = place_points(points, mesh)
    sharded = {}
    for k, v in out.items():
        if k in pointwise_keys:
            sharded[k] = jax.device_put(v, point_sharding(mesh, np.ndim(v)))
        else:
            sharded[k] = jax.device_put(v, replicated(mesh))
    return sharded, placed


def deform(binding, deformed, mesh: Mesh):
    """`binding.deform` of a binding split over `mesh`: the posed points are split by rows; a
    batch of cages `(b, ..., c, 3)` is split over the ``"poses"`` axis when the mesh has one
    (`b` must then be a multiple of its size)."""
    batch = deformed.ndim - 2
    poses = POSES in mesh.axis_names and batch > 0
    if poses and deformed.shape[0] % int(mesh.shape[POSES]):
        raise OptionError(
            f"a batch of {deformed.shape[0]} cages does not split evenly over the "
            f"{int(mesh.shape[POSES])} devices of the {POSES!r} mesh axis"
        )
    lead = (POSES,) if poses else ()
    cage_spec = P(*lead, *([None] * (deformed.ndim - len(lead))))
    out_spec = P(*lead, *([None] * (batch - len(lead))), POINTS, None)
    return _jitted_deform(mesh, cage_spec, out_spec)(binding, deformed)


@functools.lru_cache(maxsize=64)
def _jitted_deform(mesh: Mesh, cage_spec, out_spec):
    def run(binding, deformed):  # traced weights: `Binding.deform` takes its one-device path
        deformed = jax.lax.with_sharding_constraint(deformed, NamedSharding(mesh, cage_spec))
        return binding.deform(deformed)

    return jax.jit(run, out_shardings=NamedSharding(mesh, out_spec))


def default_mesh() -> Mesh:
    """A one-device mesh on the default device: the unsharded bind uses the same device loop."""
    (device,) = jnp.zeros(()).devices()
    return Mesh(np.array([device]), (POINTS,))


def _check_global_points(points: jax.Array) -> jax.Array:
    if points.ndim != 2 or points.shape[1] != 3:
        raise OptionError(f"points must have shape (n, 3), got {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        raise OptionError(f"a global points array must be floating point, got dtype {points.dtype}")
    if not bool(jax.jit(lambda x: jnp.all(jnp.isfinite(x)))(points)):
        raise OptionError("points contain NaN or Inf")
    return points


def bind_sharded(method, points, cage, options: dict, *, dtype, chunk_size: int, progress, devices):
    """`bind(..., devices=devices)`: see the module docstring."""
    from ._binding import Binding, _check_points, json_safe

    if isinstance(points, jax.core.Tracer) or any(
        isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(cage)
    ):
        raise OptionError("bind(devices=...) needs concrete points and cage (not traced inside jit/grad)")
    mesh = make_mesh(devices)
    if isinstance(points, jax.Array) and not points.is_fully_addressable:
        checked = _check_global_points(points)
    else:
        checked = _check_points(points)
        if not jnp.issubdtype(checked.dtype, jnp.floating):
            checked = checked.astype(np.asarray(cage.vertices).dtype)
    if method.validate is not None:
        method.validate(checked, cage, **options)
    if method.properties.pointwise:
        out, placed = bind_pointwise(method, checked, cage, options, chunk_size, progress, mesh, dtype=dtype)
    else:
        if isinstance(checked, jax.Array) and not checked.is_fully_addressable:
            raise OptionError(
                f"method {method.name!r} solves on the host: pass its points as one host array, not "
                "a jax.Array spread over processes"
            )
        _check_divisible(checked.shape[0], mesh)
        extra_args = {"progress": progress} if method.progress else {}
        out = dict(method.compute(jnp.asarray(checked), cage, **options, **extra_args))
        if dtype is not None:
            out = {k: v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v for k, v in out.items()}
        out, placed = shard_outputs(out, checked, mesh, ("weights",))
    weights = out.pop("weights")
    if not bool(jax.jit(lambda w: jnp.all(jnp.isfinite(w)))(weights)):
        raise SolverError(f"method {method.name!r} produced non-finite coordinates")
    return Binding(
        method=method.name,
        options=tuple(sorted((k, json_safe(v)) for k, v in options.items())),
        cage=jax.device_put(cage, replicated(mesh)),
        points=placed,
        weights=weights,
        extra=out,
    )
