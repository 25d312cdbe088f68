"""Keyframed cage animation (the key-framing of CageLab, Ströter et al. 2024 §10): interpolate
cage poses between keyframes, pose every frame through the binding, export OBJ sequences and
animated glTF 2.0 (`.glb`).

FBX, which CageLab imports, has no maintained Python library; animations are written as glTF,
which Blender, three.js and most viewers import.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._cage import Cage
from ._errors import CagejaxError, OptionError
from ._gltf import glb_bytes, write_atomic
from ._io import check_writable, face_block

INTERPOLATIONS = ("linear", "catmull-rom")


class AnimationError(CagejaxError):
    """Keyframes or frame times that cannot be animated (too few keys, mismatched shapes, ...)."""


def interpolate_keyframes(
    key_times: Float[ArrayLike, " k"] | Sequence[float],
    key_vertices: Float[ArrayLike, "k c 3"],
    times: Float[ArrayLike, " f"] | Sequence[float],
    interpolation: str = "linear",
) -> Float[Array, "f c 3"]:
    """Cage vertices at `times`, interpolated between keyframes `key_vertices` at increasing
    `key_times` (held constant outside their range).

    `"linear"`: piecewise linear. `"catmull-rom"`: cubic Hermite segments with the tangents of a
    Catmull-Rom spline for non-uniform times, `m_k = (p_{k+1} - p_{k-1}) / (t_{k+1} - t_{k-1})`
    (one-sided at the ends), C1 in time. Both return the keyframes exactly at their times, and
    are differentiable in the key vertices.
    """
    if interpolation not in INTERPOLATIONS:
        raise OptionError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    return _interpolate(jnp.asarray(key_times), jnp.asarray(key_vertices), jnp.asarray(times), interpolation)


@functools.partial(jax.jit, static_argnames="interpolation")
def _interpolate(key_times, key_vertices, times, interpolation):
    kt = jnp.asarray(key_times)
    kv = jnp.asarray(key_vertices)
    t = jnp.asarray(times, dtype=kt.dtype)
    dtype = jnp.result_type(kv.dtype, kt.dtype)
    kt, kv, t = kt.astype(dtype), kv.astype(dtype), t.astype(dtype)
    k = kt.shape[0]
    if k == 1:
        return jnp.broadcast_to(kv[0], (t.shape[0], *kv.shape[1:]))
    t = jnp.clip(t, kt[0], kt[-1])
    seg = jnp.clip(jnp.searchsorted(kt, t, side="right") - 1, 0, k - 2)
    t0, t1 = kt[seg], kt[seg + 1]
    u = ((t - t0) / (t1 - t0))[:, None, None]
    p0, p1 = kv[seg], kv[seg + 1]
    if interpolation == "linear":
        return (1.0 - u) * p0 + u * p1
    prev = jnp.concatenate([kv[:1], kv[:-1]])
    nxt = jnp.concatenate([kv[1:], kv[-1:]])
    tprev = jnp.concatenate([kt[:1], kt[:-1]])
    tnext = jnp.concatenate([kt[1:], kt[-1:]])
    tangents = (nxt - prev) / (tnext - tprev)[:, None, None]
    h = (t1 - t0)[:, None, None]
    m0, m1 = tangents[seg] * h, tangents[seg + 1] * h
    u2, u3 = u * u, u * u * u
    return (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1


def _key_arrays(keyframes: Mapping, n_vertices: int) -> tuple[np.ndarray, list]:
    if not isinstance(keyframes, Mapping) or len(keyframes) == 0:
        raise AnimationError("keyframes must be a non-empty mapping {time: deformed cage vertices}")
    items = sorted(keyframes.items(), key=lambda kv: float(kv[0]))
    key_times = np.array([float(t) for t, _ in items])
    if not np.all(np.isfinite(key_times)):
        raise AnimationError(f"keyframe times must be finite, got {key_times.tolist()}")
    if np.any(np.diff(key_times) <= 0):
        raise AnimationError(f"keyframe times must be distinct, got {key_times.tolist()}")
    verts = []
    for t, v in items:
        v = v.vertices if isinstance(v, Cage) else v
        arr = jnp.asarray(v)
        if arr.shape != (n_vertices, 3):
            raise AnimationError(
                f"keyframe at t={float(t):g}: expected cage vertices ({n_vertices}, 3), got {arr.shape}"
            )
        verts.append(arr)
    return key_times, verts


def _n_cage_vertices(binding) -> int:
    if hasattr(binding, "cage"):
        return binding.cage.n_vertices
    return binding.n_vertices  # a MultiBinding: the shared vertices


def animate(
    binding,
    keyframes: Mapping[float, Float[ArrayLike, "c 3"] | Cage],
    times: Float[ArrayLike, " f"] | Sequence[float] | int = 30,
    interpolation: str = "linear",
) -> Float[Array, "f n 3"]:
    """Posed points for every frame of a keyframed cage animation.

    **Arguments:**

    - `binding`: a `Binding` (or a `MultiBinding`: keyframes are then shared-vertex arrays).
    - `keyframes`: `{time: deformed cage vertices (c, 3) or Cage}`.
    - `times`: frame times `(f,)`, or a number of frames spread evenly over the keyframes' span.
    - `interpolation`: `"linear"` or `"catmull-rom"` on the cage vertex positions (see
      `interpolate_keyframes`); every frame is then posed through the binding's method (for the
      normal-control methods GC, QGC and Somigliana this includes the rotations and stretches of
      the interpolated cage), all frames in one `jax.vmap`.

    **Returns:** `(f, n, 3)` posed points; differentiable in the keyframe vertices.
    """
    key_times, verts = _key_arrays(keyframes, _n_cage_vertices(binding))
    if isinstance(times, int | np.integer):
        if times < 1:
            raise AnimationError(f"the number of frames must be positive, got {times}")
        times = np.linspace(key_times[0], key_times[-1], int(times))
    times = np.asarray(times, dtype=float).reshape(-1)
    if times.size == 0 or not np.all(np.isfinite(times)):
        raise AnimationError("frame times must be a non-empty array of finite numbers")
    if interpolation not in INTERPOLATIONS:
        raise OptionError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    return _animate(binding, jnp.asarray(key_times), jnp.stack(verts), jnp.asarray(times), interpolation)


@eqx.filter_jit
def _animate(binding, key_times, key_vertices, times, interpolation):
    cages = _interpolate(key_times, key_vertices, times, interpolation)
    return jax.vmap(binding.deform)(cages)


def _obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    lines = ["# written by cagejax"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def check_animation_output(path: str | os.PathLike) -> Path:
    """Check before any work that `path` can receive an animation: a `.glb` file (not an
    existing folder) or a folder for an OBJ sequence (not an existing file)."""
    path = Path(path)
    if path.suffix.lower() == ".glb":
        if path.is_dir():
            raise AnimationError(f"{path} is a folder; expected a .glb file name")
    elif path.suffix == "":
        if path.exists() and not path.is_dir():
            raise AnimationError(f"{path} exists and is not a folder (an OBJ sequence needs a folder)")
    else:
        raise AnimationError(
            f"{path}: animations are written as .glb (glTF 2.0) or as OBJ files into a folder"
        )
    parent = path.parent if path.suffix else path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise AnimationError(f"cannot write under {parent}")
    return path


def save_animation(
    path: str | os.PathLike,
    frames: Float[ArrayLike, "f n 3"],
    faces,
    times: Float[ArrayLike, " f"] | None = None,
    *,
    prefix: str = "frame",
) -> list[Path]:
    """Write an animation: a glTF 2.0 binary when `path` ends in `.glb` (one mesh per frame,
    shown in turn by a STEP scale animation at `times` seconds, default 24 frames per second),
    otherwise one OBJ file per frame, `prefix_0000.obj`, ..., in the folder `path`.
    Files are written atomically (temporary file, then rename). Returns the paths written."""
    path = check_animation_output(path)
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise AnimationError(f"frames must have shape (f, n, 3), got {frames.shape}")
    check_writable(frames, "frames", AnimationError)
    faces = face_block(faces, 3, frames.shape[1], AnimationError)
    times = np.arange(len(frames)) / 24.0 if times is None else np.asarray(times, dtype=float).reshape(-1)
    if times.shape != (len(frames),) or np.any(np.diff(times) <= 0):
        raise AnimationError(f"times must be {len(frames)} increasing numbers")
    if path.suffix.lower() == ".glb":
        return [write_atomic(path, glb_bytes(frames, faces, times - times[0], name=prefix))]
    return [
        write_atomic(path / f"{prefix}_{k:04d}.obj", _obj_text(f, faces).encode())
        for k, f in enumerate(frames)
    ]


__all__ = ["AnimationError", "animate", "check_animation_output", "interpolate_keyframes", "save_animation"]
