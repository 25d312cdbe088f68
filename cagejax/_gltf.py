"""A minimal glTF 2.0 binary (`.glb`) writer for animated triangle meshes.

Each frame is its own mesh and node; a scale animation with STEP interpolation shows exactly one
frame at a time (scale 1 during its time, 0 otherwise), which every glTF 2.0 viewer plays. The
first frame is the static pose. Layout after the glTF 2.0 specification (Khronos, 2017):
a 12-byte header, a JSON chunk and a BIN chunk, each padded to 4 bytes.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT = 5126
_UNSIGNED_INT = 5125
_TRIANGLES = 4


def _pad(data: bytes, fill: bytes) -> bytes:
    return data + fill * (-len(data) % 4)


def glb_bytes(frames: np.ndarray, faces: np.ndarray, times: np.ndarray, *, name: str = "frame") -> bytes:
    """The `.glb` file contents for `frames (F, n, 3)` over triangles `faces (f, 3)` at `times (F,)`
    seconds (increasing)."""
    frames = np.asarray(frames, dtype=np.float32)
    faces = np.asarray(faces, dtype=np.uint32).reshape(-1, 3)
    times = np.asarray(times, dtype=np.float32).reshape(-1)
    n_frames, n_vertices = frames.shape[:2]
    blobs: list[bytes] = []
    views, accessors = [], []

    def add_view(data: bytes, target: int | None) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(_pad(data, b"\x00"))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        return len(views) - 1

    def add_accessor(view: int, count: int, kind: str, comp: int, lo=None, hi=None) -> int:
        acc = {"bufferView": view, "componentType": comp, "count": count, "type": kind}
        if lo is not None:
            acc["min"], acc["max"] = [float(x) for x in np.ravel(lo)], [float(x) for x in np.ravel(hi)]
        accessors.append(acc)
        return len(accessors) - 1

    index_acc = add_accessor(
        add_view(faces.tobytes(), _ELEMENT_ARRAY_BUFFER),
        faces.size,
        "SCALAR",
        _UNSIGNED_INT,
        [int(faces.min())],
        [int(faces.max())],
    )
    meshes, nodes = [], []
    for f in range(n_frames):
        pos = frames[f]
        acc = add_accessor(
            add_view(pos.tobytes(), _ARRAY_BUFFER),
            n_vertices,
            "VEC3",
            _FLOAT,
            pos.min(axis=0),
            pos.max(axis=0),
        )
        label = f"{name}_{f:04d}"
        meshes.append(
            {
                "name": label,
                "primitives": [{"attributes": {"POSITION": acc}, "indices": index_acc, "mode": _TRIANGLES}],
            }
        )
        nodes.append({"name": label, "mesh": f, "scale": [1.0, 1.0, 1.0] if f == 0 else [0.0, 0.0, 0.0]})
    animations = []
    if n_frames > 1:
        time_acc = add_accessor(
            add_view(times.tobytes(), None), n_frames, "SCALAR", _FLOAT, [times.min()], [times.max()]
        )
        samplers, channels = [], []
        for f in range(n_frames):
            scale = np.zeros((n_frames, 3), np.float32)
            scale[f] = 1.0
            out = add_accessor(add_view(scale.tobytes(), None), n_frames, "VEC3", _FLOAT)
            samplers.append({"input": time_acc, "output": out, "interpolation": "STEP"})
            channels.append({"sampler": f, "target": {"node": f, "path": "scale"}})
        animations.append({"name": "cagejax", "samplers": samplers, "channels": channels})
    binary = b"".join(blobs)
    doc = {
        "asset": {"version": "2.0", "generator": "cagejax"},
        "scene": 0,
        "scenes": [{"nodes": list(range(n_frames))}],
        "nodes": nodes,
        "meshes": meshes,
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": views,
        "accessors": accessors,
    }
    if animations:
        doc["animations"] = animations
    json_chunk = _pad(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    bin_chunk = _pad(binary, b"\x00")
    total = 12 + 8 + len(json_chunk) + 8 + len(bin_chunk)
    return b"".join([
        struct.pack("<4sII", b"glTF", 2, total),
        struct.pack("<I4s", len(json_chunk), b"JSON"), json_chunk,
        struct.pack("<I4s", len(bin_chunk), b"BIN\x00"), bin_chunk,
    ])  # fmt: skip


def write_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically (`cagejax._io.atomic_output`)."""
    from ._io import atomic_output

    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return path
