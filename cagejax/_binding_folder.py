"""Bindings as folders, for models whose weights do not fit in memory.

A binding folder holds `binding.json` (format, method, options, rest-cage fingerprint, and the
shape and dtype of every array) and one `.npy` file per array: `points`, `weights`, the rest
cage (`cage_vertices`, `cage_triangles`, `cage_quads`) and the method's extra arrays
(`extra__<name>`). `bind(..., out=FOLDER)` fills the weights chunk by chunk through
`np.lib.format.open_memmap`, so the memory it needs is bounded by the chunk; `load_binding(
FOLDER, mmap=True)` maps the arrays back without reading them, and `Binding.deform(...,
chunk_size=...)` poses from the mapped arrays in chunks. Folders are written into a temporary
folder next to the target and renamed into place.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import OptionError, SolverError
from ._interrupt import checkpoint
from ._progress import progress_bar

META_FILE = "binding.json"
CAGE_ARRAYS = ("cage_vertices", "cage_triangles", "cage_quads")
# rows written between two re-mappings of the output file: the pages written so far are flushed
# and unmapped, so the resident memory of the writer stays about one block
WRITE_BLOCK_BYTES = 64 * 2**20


def _per_point_keys(binding_or_method, extra: dict) -> list[str]:
    """Extra arrays with the points on axis 0 (all of them for a pointwise method)."""
    from ._registry import get_method

    name = binding_or_method if isinstance(binding_or_method, str) else binding_or_method.name
    return sorted(extra) if get_method(name).properties.pointwise else []


class _RowWriter:
    """Fill a `.npy` file of shape `(n, ...)` by row blocks through `open_memmap`, re-mapping it
    every `WRITE_BLOCK_BYTES` so that written pages leave the process's resident memory."""

    def __init__(self, path: Path, shape: tuple, dtype):
        self.path, self.shape, self.dtype = path, shape, np.dtype(dtype)
        np.lib.format.open_memmap(path, mode="w+", dtype=self.dtype, shape=shape).flush()
        row_bytes = max(1, int(np.prod(shape[1:], dtype=np.int64)) * self.dtype.itemsize)
        self.block_rows = max(1, WRITE_BLOCK_BYTES // row_bytes)
        self.map, self.map_start = None, 0

    def write(self, start: int, values) -> None:
        values = np.asarray(values)
        if (
            self.map is None
            or start + len(values) > self.map_start + self.block_rows
            or start < self.map_start
        ):
            self.close()
            self.map = np.lib.format.open_memmap(self.path, mode="r+")
            self.map_start = start
        self.map[start : start + len(values)] = values

    def close(self) -> None:
        if self.map is not None:
            self.map.flush()
            del self.map  # unmap: the written pages are in the file, not in this process
            self.map = None


def _meta(binding_like: dict) -> dict:
    from ._binding import BINDING_FORMAT, BINDING_FORMAT_VERSION

    return {"format": BINDING_FORMAT, "version": BINDING_FORMAT_VERSION, "layout": "folder", **binding_like}


class _FolderWriter:
    """A temporary folder next to `target`, renamed to `target` by `commit`."""

    def __init__(self, target: str | os.PathLike):
        self.target = Path(target)
        if self.target.exists() and not (self.target.is_dir() and (self.target / META_FILE).is_file()):
            from ._binding import BindingError

            raise BindingError(f"{self.target} exists and is not a binding folder: not overwriting it")
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(
            tempfile.mkdtemp(prefix=f".{self.target.name}.", suffix=".tmp", dir=self.target.parent)
        )
        self.arrays: dict[str, dict] = {}

    def save(self, name: str, value) -> None:
        value = np.asarray(value)
        np.save(self.tmp / f"{name}.npy", value, allow_pickle=False)
        self.arrays[name] = {"shape": list(value.shape), "dtype": str(value.dtype)}

    def rows(self, name: str, shape: tuple, dtype) -> _RowWriter:
        self.arrays[name] = {"shape": list(shape), "dtype": str(np.dtype(dtype))}
        return _RowWriter(self.tmp / f"{name}.npy", tuple(shape), dtype)

    def commit(self, meta: dict) -> Path:
        checkpoint()  # a swallowed Ctrl-C: the old folder stays (the caller aborts this one)
        meta = _meta({**meta, "arrays": self.arrays})
        with open(self.tmp / META_FILE, "w") as f:
            json.dump(meta, f, indent=1)
        old = None
        if self.target.exists():  # move the old folder aside, then swap (two renames)
            old = Path(
                tempfile.mkdtemp(prefix=f".{self.target.name}.", suffix=".old", dir=self.target.parent)
            )
            os.replace(self.target, old / "binding")
        os.replace(self.tmp, self.target)
        if old is not None:
            shutil.rmtree(old)
        return self.target

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def _common_meta(method: str, options: tuple, cage, points, weights_dtype) -> dict:
    from ._cage import array_fingerprint

    n = points.shape[0]
    return {
        "method": method,
        "options": dict(options),
        "cage_fingerprint": cage.fingerprint(),
        "points_fingerprint": array_fingerprint(points),
        "n_points": int(n),
        "n_cage_vertices": int(cage.n_vertices),
        "weights_dtype": str(np.dtype(weights_dtype)),
    }


def _save_cage(writer: _FolderWriter, cage) -> None:
    for name, value in zip(CAGE_ARRAYS, (cage.vertices, cage.triangles, cage.quads), strict=True):
        writer.save(name, value)


def save_folder(binding, folder: str | os.PathLike, chunk_size: int = 2**16) -> Path:
    """`Binding.save(folder, folder=True)`: the per-point arrays are copied to the files
    `chunk_size` rows at a time (so a binding on an accelerator is never gathered at once)."""
    writer = _FolderWriter(folder)
    try:
        _save_cage(writer, binding.cage)
        per_point = {"points": binding.points, "weights": binding.weights}
        keys = _per_point_keys(binding.method, binding.extra)
        per_point.update({f"extra__{k}": binding.extra[k] for k in keys})
        for k, v in binding.extra.items():
            if k not in keys:
                writer.save(f"extra__{k}", v)
        n = binding.n_points
        for name, value in per_point.items():
            rows = writer.rows(name, tuple(value.shape), value.dtype)
            for start in range(0, n, chunk_size):
                rows.write(start, value[start : start + chunk_size])
            rows.close()
        return writer.commit(
            _common_meta(binding.method, binding.options, binding.cage, binding.points, binding.weights.dtype)
        )
    except BaseException:
        writer.abort()
        raise


def bind_to_folder(method, points, cage, options: dict, folder, *, dtype, chunk_size: int, progress):
    """`bind(..., out=folder)`: bind on the host chunk by chunk into memory-mapped `.npy` files,
    then return the binding mapped from the folder."""
    from ._binding import _check_points, _hashable, _jitted_compute, json_safe

    if isinstance(points, jax.core.Tracer) or any(
        isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(cage)
    ):
        raise OptionError("bind(out=...) needs concrete points and cage (not traced inside jit/grad)")
    checked = _check_points(points)
    if not np.issubdtype(checked.dtype, np.floating):
        checked = checked.astype(np.asarray(cage.vertices).dtype)
    if method.validate is not None:
        method.validate(checked, cage, **options)
    json_options = tuple(sorted((k, json_safe(v)) for k, v in options.items()))
    n = checked.shape[0]

    def storage(dt):
        dt = np.dtype(dt)
        return np.dtype(dtype) if dtype is not None and np.issubdtype(dt, np.floating) else dt

    writer = _FolderWriter(folder)
    try:
        _save_cage(writer, cage)
        writer.save("points", checked)
        if method.properties.pointwise:
            key = _hashable(options)
            compute = (
                _jitted_compute(method.name, key)
                if key is not None
                else jax.jit(functools.partial(method.compute, **options))
            )
            chunk = min(chunk_size, n)
            rows: dict = {}
            bar = progress_bar(n, progress, f"bind {method.name} to {Path(folder).name}", unit="pt")
            for start in range(0, n, chunk):
                part = checked[start : start + chunk]
                m = part.shape[0]
                if m < chunk:  # pad so that every chunk reuses one compilation
                    part = np.concatenate([part, np.repeat(part[:1], chunk - m, axis=0)])
                out = compute(part, cage)
                for k, v in out.items():
                    name = "weights" if k == "weights" else f"extra__{k}"
                    if name not in rows:
                        rows[name] = writer.rows(name, (n, *v.shape[1:]), storage(v.dtype))
                    values = np.asarray(v[:m])
                    if not np.all(np.isfinite(values)):
                        raise SolverError(f"method {method.name!r} produced non-finite coordinates")
                    rows[name].write(start, values.astype(rows[name].dtype, copy=False))
                if bar is not None:
                    bar.update(m)
            if bar is not None:
                bar.close()
            for r in rows.values():
                r.close()
            weights_dtype = rows["weights"].dtype
        else:  # a global solve needs its weights in memory once; they are then written out
            extra_args = {"progress": progress} if method.progress else {}
            out = dict(method.compute(jnp.asarray(checked), cage, **options, **extra_args))
            weights = np.asarray(out.pop("weights"))
            if not np.all(np.isfinite(weights)):
                raise SolverError(f"method {method.name!r} produced non-finite coordinates")
            weights = weights.astype(storage(weights.dtype), copy=False)
            writer.save("weights", weights)
            for k, v in out.items():
                v = np.asarray(v)
                writer.save(f"extra__{k}", v.astype(storage(v.dtype), copy=False))
            weights_dtype = weights.dtype
        path = writer.commit(_common_meta(method.name, json_options, cage, checked, weights_dtype))
    except BaseException:
        writer.abort()
        raise
    return load_folder(path, mmap=True)


def load_folder(folder: str | os.PathLike, cage=None, mmap: bool = False):
    """`load_binding(folder, cage=..., mmap=...)` for a binding folder. With `mmap`, the
    per-point arrays stay NumPy memory maps (read only when used); otherwise they are loaded
    into JAX arrays."""
    from ._binding import BINDING_FORMAT, BINDING_FORMAT_VERSION, Binding, BindingError
    from ._cage import Cage, array_fingerprint
    from ._registry import get_method

    folder = Path(folder)
    try:
        with open(folder / META_FILE) as f:
            meta = json.load(f)
    except FileNotFoundError:
        raise BindingError(f"{folder}: not a binding folder (no {META_FILE})") from None
    except (OSError, ValueError) as err:
        raise BindingError(f"{folder}/{META_FILE}: unreadable ({err})") from err
    if meta.get("format") != BINDING_FORMAT or meta.get("layout") != "folder":
        raise BindingError(f"{folder}: not a cagejax binding folder")
    if meta.get("version", 0) > BINDING_FORMAT_VERSION:
        raise BindingError(f"{folder}: binding format version {meta['version']} is newer than this cagejax")
    for key in ("method", "options", "cage_fingerprint", "points_fingerprint", "n_points", "n_cage_vertices"):
        if key not in meta:
            raise BindingError(f"{folder}/{META_FILE}: metadata field {key!r} is missing")
    try:
        get_method(meta["method"])
    except OptionError as err:
        raise BindingError(f"{folder}: {err}") from None
    arrays = meta.get("arrays", {})
    for name in ("points", "weights", *CAGE_ARRAYS):
        if name not in arrays:
            raise BindingError(f"{folder}: the binding folder lists no {name!r} array")

    def read(name):
        path = folder / f"{name}.npy"
        try:
            value = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise BindingError(f"{path}: missing or unreadable ({err})") from err
        expected = arrays[name]
        if list(value.shape) != expected["shape"] or str(value.dtype) != expected["dtype"]:
            raise BindingError(
                f"{path}: shape {value.shape} / dtype {value.dtype}, but {META_FILE} says "
                f"{tuple(expected['shape'])} / {expected['dtype']} (truncated or replaced file?)"
            )
        return value if mmap else jnp.asarray(value)

    rest = Cage(*(np.load(folder / f"{name}.npy") for name in CAGE_ARRAYS), validate=False)
    if rest.fingerprint() != meta["cage_fingerprint"]:
        raise BindingError(f"{folder}: stored rest cage does not match its fingerprint (corrupt folder)")
    points, weights = read("points"), read("weights")
    if array_fingerprint(points) != meta.get("points_fingerprint"):
        raise BindingError(f"{folder}: stored points do not match their fingerprint (corrupt folder)")
    n, c = meta["n_points"], meta["n_cage_vertices"]
    if points.shape != (n, 3) or weights.shape != (n, c):
        raise BindingError(
            f"{folder}: points {points.shape} and weights {weights.shape} do not fit ({n}, {c})"
        )
    extra = {name[len("extra__") :]: read(name) for name in sorted(arrays) if name.startswith("extra__")}
    keys = _per_point_keys(meta["method"], extra)
    extra = {k: v if k in keys else jnp.asarray(v) for k, v in extra.items()}
    binding = Binding(
        method=meta["method"],
        options=tuple(sorted(meta["options"].items())),
        cage=rest,
        points=points,
        weights=weights,
        extra=extra,
    )
    if cage is not None:
        binding.check_cage(cage)
    return binding


@jax.jit
def _pose_chunk(binding, deformed):
    return binding.deform(deformed)  # traced arrays: the plain one-device path


def deform_in_chunks(binding, deformed, *, chunk_size: int, progress=None) -> np.ndarray:
    """`Binding.deform(deformed, chunk_size=...)`: pose `chunk_size` points at a time (one
    compilation; the last chunk is padded) into a NumPy array `(..., n, 3)`."""
    from ._binding import Binding

    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int | np.integer) or chunk_size < 1:
        raise OptionError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    n = binding.n_points
    keys = _per_point_keys(binding.method, binding.extra)
    fixed = {k: v for k, v in binding.extra.items() if k not in keys}
    chunk = min(int(chunk_size), n)
    result = None
    bar = progress_bar(n, progress, f"pose {binding.method}", unit="pt")

    def rows(a, start, m):
        part = np.asarray(a[start : start + m]) if isinstance(a, np.ndarray) else a[start : start + m]
        if m < chunk:
            part = jnp.concatenate([jnp.asarray(part), jnp.repeat(jnp.asarray(part[:1]), chunk - m, axis=0)])
        return jnp.asarray(part)

    for start in range(0, n, chunk):
        m = min(chunk, n - start)
        part = Binding(
            method=binding.method,
            options=binding.options,
            cage=binding.cage,
            points=rows(binding.points, start, m),
            weights=rows(binding.weights, start, m),
            extra={**fixed, **{k: rows(binding.extra[k], start, m) for k in keys}},
        )
        posed = np.asarray(_pose_chunk(part, deformed))
        if result is None:
            result = np.empty((*posed.shape[:-2], n, 3), dtype=posed.dtype)
        result[..., start : start + m, :] = posed[..., :m, :]
        if bar is not None:
            bar.update(m)
    if bar is not None:
        bar.close()
    return result
