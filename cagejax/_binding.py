"""Binding a model to a cage (`bind`), posing it (`Binding.deform`), and binding files."""

from __future__ import annotations

import functools
import hashlib
import json
import numbers
import os
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import _sharding
from ._cage import Cage, CageError, array_fingerprint, float64_fingerprint
from ._errors import CagejaxError, OptionError, SolverError
from ._io import atomic_output
from ._registry import get_method

BINDING_FORMAT = "cagejax-binding"
BINDING_FORMAT_VERSION = 2  # 2: dtype-independent fingerprints of the cage and points (1 still loads)
DEFAULT_CHUNK_SIZE = 8192


class BindingError(CagejaxError):
    """A binding that does not fit the cage or points it is used with, or a bad binding file."""


def linear_pose(binding: Binding, deformed_vertices: Float[Array, "*batch c 3"]) -> Float[Array, "*batch n 3"]:
    """`V' = W^T C'` (Eq. 2 of Ströter et al. 2024); a batch of cages is one stacked product,
    which reads the weights once (faster than a vmap)."""
    weights = binding.weights
    dtype = jnp.result_type(weights.dtype, deformed_vertices.dtype)
    return jnp.einsum("nc,...cd->...nd", weights.astype(dtype), deformed_vertices.astype(dtype))


class Binding(eqx.Module):
    """Coordinates of a set of points with respect to a rest cage, ready to pose.

    Made by `cagejax.bind`. A pytree: `binding.deform` can be jitted, vmapped over deformed
    cages, and differentiated with respect to the deformed cage vertices (and, when the binding
    itself was computed inside a traced function, everything upstream).

    **Fields:** `method` and `options` (static), the rest `cage`, the rest `points (n, 3)`,
    `weights (n, c)`, and `extra`: method-specific arrays (face terms, matrices).
    """

    method: str = eqx.field(static=True)
    options: tuple[tuple[str, Any], ...] = eqx.field(static=True)
    cage: Cage
    points: Float[Array | np.ndarray, "n 3"]  # NumPy memory maps for `load_binding(mmap=True)`
    weights: Float[Array | np.ndarray, "n c"]
    extra: dict[str, Array | np.ndarray]

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    @property
    def options_dict(self) -> dict[str, Any]:
        return dict(self.options)

    def deform(
        self,
        deformed_vertices: Float[ArrayLike, "*batch c 3"],
        *,
        chunk_size: int | None = None,
        progress: bool | None = None,
    ) -> Float[Array | np.ndarray, "*batch n 3"]:
        """Deformed points for deformed cage vertices `(c, 3)`, or a batch `(..., c, 3)`.

        A binding split over devices (`bind(..., devices=...)`) returns points split the same
        way. `chunk_size`: pose that many points at a time into a NumPy array (for a binding
        mapped from a folder, `load_binding(..., mmap=True)`), with a progress bar (`progress`).
        """
        deformed = jnp.asarray(deformed_vertices)
        c = self.cage.n_vertices
        if deformed.ndim < 2 or deformed.shape[-2:] != (c, 3):
            raise BindingError(f"deformed cage vertices must have shape (..., {c}, 3), got {deformed.shape}")
        if not jnp.issubdtype(deformed.dtype, jnp.floating):
            deformed = deformed.astype(self.weights.dtype)
        if chunk_size is not None:
            from ._binding_folder import deform_in_chunks

            return deform_in_chunks(self, deformed, chunk_size=chunk_size, progress=progress)
        mesh = _sharding.mesh_of(self.weights)
        if mesh is not None:
            return _sharding.deform(self, deformed, mesh)
        pose = get_method(self.method).pose
        if pose is None:
            return linear_pose(self, deformed)  # handles batch dimensions itself
        fn = functools.partial(pose, self)
        for _ in range(deformed.ndim - 2):
            fn = jax.vmap(fn)
        return fn(deformed)

    def check_cage(self, cage: Cage) -> None:
        """Raise `BindingError` unless `cage` is the rest cage this binding was computed for
        (compared by `Cage.fingerprint`, which does not depend on the dtype)."""
        if cage.n_vertices != self.cage.n_vertices or cage.fingerprint() != self.cage.fingerprint():
            raise BindingError(
                "the cage does not match this binding's rest cage "
                f"({cage.n_vertices} vs {self.cage.n_vertices} vertices, fingerprint differs)"
            )

    def points_fingerprint(self) -> str:
        """SHA-256 of the bound points rounded to float32 (the same for float32 and float64)."""
        return array_fingerprint(self.points)

    def check_points(self, points: Float[ArrayLike, "n 3"]) -> None:
        """Raise `BindingError` unless `points` are the points this binding was computed for
        (compared by fingerprint, independent of the dtype; the message gives how far they are)."""
        p = np.asarray(points, dtype=np.float64)
        if p.shape != tuple(self.points.shape):
            raise BindingError(f"the binding has {self.n_points} points, got points of shape {p.shape}")
        if array_fingerprint(p) != self.points_fingerprint():
            dev = np.linalg.norm(p - np.asarray(self.points, dtype=np.float64), axis=1)
            diag = max(self.cage.diagonal(), np.finfo(np.float64).tiny)
            raise BindingError(
                f"the points are not the ones this binding was made for: {int(np.sum(dev > 0))} of {len(p)} "
                f"differ, by up to {dev.max() / diag:.3g} of the cage diagonal (points fingerprint differs)"
            )

    def save(self, path: str | os.PathLike, *, folder: bool = False) -> None:
        """Write the binding to an `.npz` file with its method, options, rest cage and the
        fingerprints of the cage and points. The file is written atomically: to a temporary
        file in the same folder, renamed over `path` only when complete. With `folder=True`, to a
        binding folder instead (one `.npy` per array, see `load_binding`)."""
        if folder:
            from ._binding_folder import save_folder

            save_folder(self, path)
            return
        weights = np.asarray(self.weights)
        meta = {
            "format": BINDING_FORMAT,
            "version": BINDING_FORMAT_VERSION,
            "method": self.method,
            "options": dict(self.options),
            "cage_fingerprint": self.cage.fingerprint(),
            "points_fingerprint": self.points_fingerprint(),
            "n_points": self.n_points,
            "n_cage_vertices": self.cage.n_vertices,
            "weights_dtype": str(weights.dtype),
        }
        arrays = {
            "meta": np.array(json.dumps(meta)),
            "cage_vertices": np.asarray(self.cage.vertices),
            "cage_triangles": np.asarray(self.cage.triangles),
            "cage_quads": np.asarray(self.cage.quads),
            "points": np.asarray(self.points),
            "weights": weights,
        }
        for name, value in self.extra.items():
            arrays[f"extra__{name}"] = np.asarray(value)
        with atomic_output(path) as tmp, open(tmp, "wb") as f:  # exact name (np.savez would add .npz)
            np.savez_compressed(f, **arrays)


_REQUIRED_MEMBERS = ("meta", "cage_vertices", "cage_triangles", "cage_quads", "points", "weights")


def _read_members(path: Path) -> dict[str, np.ndarray]:
    """Every member of an `.npz` file, decompressed now (so corruption shows here)."""
    with open(path, "rb") as fh:
        try:
            data = np.load(fh, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise BindingError(f"{path}: not a cagejax binding file (not an .npz archive)")
            with data:
                return {k: np.asarray(data[k]) for k in data.files}
        except BindingError:
            raise
        except Exception as err:  # zipfile, zlib and format errors come in many types
            kind = type(err).__name__
            raise BindingError(f"{path}: not a cagejax binding file or corrupted ({kind}: {err})") from None


def _check_meta(path: Path, members: dict[str, np.ndarray]) -> dict[str, Any]:
    try:
        meta = json.loads(str(members["meta"][()]))
    except (KeyError, TypeError, ValueError) as err:
        raise BindingError(f"{path}: not a cagejax binding file (no readable metadata: {err})") from None
    if not isinstance(meta, dict) or meta.get("format") != BINDING_FORMAT:
        raise BindingError(f"{path}: not a cagejax binding file")
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise BindingError(f"{path}: bad binding format version {version!r}")
    if version > BINDING_FORMAT_VERSION:
        raise BindingError(f"{path}: binding format version {version} is newer than this cagejax")
    expected = {"method": str, "options": dict, "cage_fingerprint": str, "n_points": int,
                "n_cage_vertices": int, "weights_dtype": str}  # fmt: skip
    if version >= 2:
        expected["points_fingerprint"] = str
    for key, kind in expected.items():
        value = meta.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise BindingError(
                f"{path}: metadata field {key!r} is missing or not a {kind.__name__} ({value!r})"
            )
    missing = [k for k in _REQUIRED_MEMBERS if k not in members]
    if missing:
        raise BindingError(f"{path}: binding file lacks the arrays {missing}")
    try:
        method = get_method(meta["method"])
    except OptionError as err:
        raise BindingError(f"{path}: {err}") from None
    for name, value in meta["options"].items():
        if name not in method.options:
            raise BindingError(f"{path}: option {name!r} is not an option of method {method.name!r}")
        option = method.options[name]
        if option.type in (bool, int, float, str):
            try:
                option.convert(name, value, method.name)
            except OptionError as err:
                raise BindingError(f"{path}: stored {err}") from None
    return meta


def _check_array(path: Path, name: str, a: np.ndarray, ndim: int, width: int | None, kind: str) -> None:
    if a.ndim != ndim or (width is not None and a.shape[-1] != width):
        shape = "(" + ", ".join(["n"] * (ndim - 1) + [str(width) if width is not None else "m"]) + ")"
        raise BindingError(f"{path}: array {name!r} has shape {a.shape}, expected {shape}")
    if kind == "float":
        if not np.issubdtype(a.dtype, np.floating):
            raise BindingError(f"{path}: array {name!r} has dtype {a.dtype}, expected floating point")
        if not np.all(np.isfinite(a)):
            bad = np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1)) if a.ndim else []
            raise BindingError(f"{path}: array {name!r} contains NaN or Inf (rows {list(bad[:10])})")
    elif not np.issubdtype(a.dtype, np.integer):
        raise BindingError(f"{path}: array {name!r} has dtype {a.dtype}, expected integers")


def load_binding(
    path: str | os.PathLike,
    cage: Cage | None = None,
    points: Float[ArrayLike, "n 3"] | None = None,
    *,
    mmap: bool = False,
) -> Binding:
    """Read a binding written by `Binding.save`, validating everything in it (metadata, array
    shapes and dtypes, finite values, fingerprints of the stored cage and points, that it can
    pose); `BindingError` names the problem. With `cage` (resp. `points`), also check that it
    is the rest cage (resp. the points) the binding was made for.

    A binding folder (`bind(..., out=...)`, `Binding.save(..., folder=True)`) with `mmap=True`
    keeps its per-point arrays as read-only NumPy memory maps; pose it with
    `binding.deform(..., chunk_size=...)`."""
    path = Path(path)
    if path.is_dir():
        from ._binding_folder import load_folder

        return load_folder(path, cage=cage, mmap=mmap)
    if mmap:
        raise OptionError(f"{path}: mmap=True needs a binding folder, not an .npz file")
    if not path.exists():
        raise BindingError(f"no such binding file: {path}")
    members = _read_members(path)
    meta = _check_meta(path, members)
    cv, ct, cq = members["cage_vertices"], members["cage_triangles"], members["cage_quads"]
    pts, weights = members["points"], members["weights"]
    _check_array(path, "cage_vertices", cv, 2, 3, "float")
    _check_array(path, "cage_triangles", ct, 2, 3, "int")
    _check_array(path, "cage_quads", cq, 2, 4, "int")
    _check_array(path, "points", pts, 2, 3, "float")
    _check_array(path, "weights", weights, 2, None, "float")
    extra_np = {k[len("extra__") :]: v for k, v in members.items() if k.startswith("extra__")}
    for name, value in extra_np.items():
        if np.issubdtype(value.dtype, np.floating) and not np.all(np.isfinite(value)):
            raise BindingError(f"{path}: array 'extra__{name}' contains NaN or Inf")
        if not (np.issubdtype(value.dtype, np.number) or value.dtype == bool):
            raise BindingError(f"{path}: array 'extra__{name}' has dtype {value.dtype}, expected numbers")
    if str(weights.dtype) != meta["weights_dtype"]:
        raise BindingError(
            f"{path}: weights have dtype {weights.dtype}, the metadata says {meta['weights_dtype']}"
        )
    n, c = len(pts), len(cv)
    if meta["n_points"] != n or len(weights) != n:
        raise BindingError(
            f"{path}: inconsistent point counts: metadata {meta['n_points']}, points {n}, "
            f"weights {len(weights)}"
        )
    n_handles = len(extra_np["handles"]) if "handles" in extra_np else 0
    if meta["n_cage_vertices"] != c or weights.shape[1] != c + n_handles:
        raise BindingError(
            f"{path}: inconsistent cage sizes: metadata {meta['n_cage_vertices']} vertices, cage {c}, "
            f"weights {weights.shape[1]} columns"
        )
    method = get_method(meta["method"])
    if method.properties.pointwise:
        for name, value in extra_np.items():
            if value.ndim == 0 or len(value) != n:
                raise BindingError(f"{path}: array 'extra__{name}' has {value.shape[:1]} rows, expected {n}")
    try:
        rest = Cage(cv, ct, cq, validate=True)
    except CageError as err:
        raise BindingError(f"{path}: the stored rest cage is not valid ({err})") from None
    stored = float64_fingerprint(cv, ct, cq) if meta["version"] == 1 else rest.fingerprint()
    if stored != meta["cage_fingerprint"]:
        raise BindingError(f"{path}: stored rest cage does not match its fingerprint (corrupt file)")
    if meta["version"] >= 2 and array_fingerprint(pts) != meta["points_fingerprint"]:
        raise BindingError(f"{path}: stored points do not match their fingerprint (corrupt file)")
    binding = Binding(
        method=meta["method"],
        options=tuple(sorted(meta["options"].items())),
        cage=rest,
        points=jnp.asarray(pts),
        weights=jnp.asarray(weights),
        extra={k: jnp.asarray(v) for k, v in extra_np.items()},
    )
    try:  # shapes only: missing or malformed method arrays show here, not at the first pose
        posed = jax.eval_shape(binding.deform, rest.vertices)
    except Exception as err:  # noqa: BLE001 - any failure to trace the pose means a malformed file
        raise BindingError(f"{path}: cannot pose with this binding ({type(err).__name__}: {err})") from None
    if posed.shape != (n, 3):
        raise BindingError(f"{path}: posing gives shape {posed.shape}, expected {(n, 3)}")
    if cage is not None:
        binding.check_cage(cage)
    if points is not None:
        binding.check_points(points)
    return binding


def _check_points(points) -> np.ndarray | Array:
    if isinstance(points, jax.core.Tracer):
        return points
    try:
        p = np.asarray(points)
    except (TypeError, ValueError) as err:
        raise BindingError(f"points must be an (n, 3) array of numbers ({err})") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise BindingError(f"points must have shape (n, 3), got {p.shape}")
    if p.dtype == bool or not np.issubdtype(p.dtype, np.number) or np.issubdtype(p.dtype, np.complexfloating):
        raise BindingError(f"points must be real numbers, got dtype {p.dtype}")
    if not np.all(np.isfinite(p)):
        bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
        raise BindingError(f"points contain NaN or Inf (points {bad[:10].tolist()})")
    return p


def _check_dtype(dtype):
    """`None` or a floating dtype for the stored coordinates (`OptionError` otherwise)."""
    if dtype is None:
        return None
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise OptionError(f"dtype must be 'float32' or 'float64', got {dtype!r}") from None
    if not np.issubdtype(dt, np.floating) or dt.itemsize < 4:
        raise OptionError(f"dtype must be 'float32' or 'float64' (coordinates are real), got {dtype!r}")
    return dt


def _as_cage(cage) -> Cage:
    if isinstance(cage, Cage):
        return cage
    if isinstance(cage, tuple) and len(cage) in (2, 3):
        return Cage(*cage)
    raise CageError(f"expected a Cage or a (vertices, triangles[, quads]) tuple, got {type(cage).__name__}")


def json_safe(value):
    """An option value as JSON: scalars and flat lists as they are, arrays by a short content hash,
    anything else by its repr."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list | tuple) and all(isinstance(v, bool | int | float | str) for v in value):
        return list(value)
    if hasattr(value, "__array__") or isinstance(value, list | tuple):
        digest = hashlib.sha256()
        for part in value if isinstance(value, list | tuple) else (value,):
            digest.update(np.ascontiguousarray(np.asarray(part)).tobytes())
        return f"<array sha256:{digest.hexdigest()[:16]}>"
    return repr(value)


def _hashable(options: dict[str, Any]) -> tuple | None:
    items = tuple(sorted(options.items()))
    try:
        hash(items)
    except TypeError:
        return None
    return items


@functools.lru_cache(maxsize=64)
def _jitted_compute(name: str, option_items: tuple):
    method = get_method(name)
    return jax.jit(functools.partial(method.compute, **dict(option_items)))


def bind(
    points: ArrayLike,
    cage: Cage | tuple,
    method="mvc",
    *,
    dtype=None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    progress: bool | None = None,
    devices=None,
    out: str | os.PathLike | None = None,
    **options,
) -> Binding:
    """Compute the coordinates of `points` with respect to the rest `cage` (the *bind* step).

    **Arguments:**

    - `points`: `(n, 3)` model vertices (or any points).
    - `cage`: a `Cage`, or a `(vertices, triangles[, quads])` tuple (validated).
    - `method`: a registered coordinate type by name (see `cagejax.methods()`), or a value of
      one, e.g. `cagejax.coordinates.Green(exterior=True)` (its fields are the options; keyword
      `options` given here override them).
    - `dtype`: storage dtype of the coordinates (e.g. `"float32"` to halve memory); by default
      that of the computation.
    - `chunk_size`: pointwise methods bind this many points per compiled call (host loop with a
      progress bar, memory bounded by the chunk).
    - `progress`: show a progress bar (`None`: on a terminal, when the work is long): over the
      chunks of a pointwise method, or the solver's own (e.g. LBC iterations, BBW handles).
    - `devices`: `None` (the default device), `"all"`, a list of devices or a
      `jax.sharding.Mesh` (axes `"points"`, optionally `"poses"`): split the points, the weights
      and later the posed points over them (see `cagejax._sharding`).
    - `out`: a folder: write the binding there chunk by chunk (weights memory-mapped, for models
      whose weights do not fit in memory) and return it mapped (see `load_binding(mmap=True)`).
    - `**options`: method options (see `cagejax.methods()[method].options`).

    **Returns:** a `Binding`; `binding.deform(deformed_cage_vertices)` poses the points.

    Under `jax.jit`/`jax.grad` (traced points or cage) binding runs as one traced computation,
    so it is differentiable with respect to the points and the rest cage for pointwise methods.
    """
    if not isinstance(method, str) and hasattr(method, "method_name"):  # a value, e.g. `MVC()`
        options = {**method.options, **options}
        method = method.method_name
    m = get_method(method)
    options = m.check_options(options)
    dtype = _check_dtype(dtype)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, numbers.Integral) or chunk_size < 1:
        raise OptionError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if progress is not None and not isinstance(progress, bool):
        raise OptionError(f"progress must be True, False or None, got {progress!r}")
    cage = _as_cage(cage)
    if out is not None:
        from ._binding_folder import bind_to_folder

        if devices is not None:
            raise OptionError("bind: give either devices= or out=, not both")
        return bind_to_folder(m, points, cage, options, out, dtype=dtype,
                              chunk_size=chunk_size, progress=progress)  # fmt: skip
    if devices is not None:
        from ._sharding import bind_sharded

        return bind_sharded(m, points, cage, options, dtype=dtype, chunk_size=chunk_size,
                            progress=progress, devices=devices)  # fmt: skip
    checked = _check_points(points)
    traced = isinstance(checked, jax.core.Tracer) or any(
        isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(cage)
    )
    if m.validate is not None and not traced:
        m.validate(checked, cage, **options)
    if traced or not m.properties.pointwise:
        extra_args = {"progress": progress} if m.progress and not traced else {}
        out = dict(m.compute(jnp.asarray(checked), cage, **options, **extra_args))
    else:
        if not jnp.issubdtype(checked.dtype, jnp.floating):
            checked = checked.astype(np.asarray(cage.vertices).dtype)
        from ._sharding import bind_pointwise, default_mesh  # on the device, no host copies

        out, _ = bind_pointwise(m, checked, cage, options, chunk_size, progress, default_mesh(), dtype=dtype)
    if "weights" not in out:
        raise RuntimeError(f"method {method!r} returned no 'weights'")
    if dtype is not None:
        out = {k: v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v for k, v in out.items()}
    weights = out.pop("weights")
    if not traced and not bool(jnp.all(jnp.isfinite(weights))):
        bad = np.flatnonzero(~np.all(np.isfinite(np.asarray(weights)), axis=1))
        raise SolverError(f"method {method!r} produced non-finite coordinates (points {bad[:10].tolist()})")
    return Binding(
        method=method,
        options=tuple(sorted((k, json_safe(v)) for k, v in options.items())),
        cage=cage,
        points=jnp.asarray(checked),
        weights=weights,
        extra=out,
    )


__all__ = ["Binding", "BindingError", "CageError", "bind", "linear_pose", "load_binding"]
