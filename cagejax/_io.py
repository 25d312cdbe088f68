"""Reading and writing meshes and cages (OBJ and OFF natively with quads kept; PLY, STL and the
rest through trimesh)."""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._cage import Cage, CageError, orient_faces
from ._errors import CagejaxError
from ._interrupt import checkpoint


class MeshFormatError(CagejaxError):
    """A mesh file that cannot be read as a polygon mesh."""


class OutputPathError(CagejaxError):
    """An output path that cannot be written (a folder, a missing or read-only parent)."""


def check_output_path(path: str | os.PathLike, *, folder: bool = False) -> Path:
    """Check, before any work, that `path` can be written: not an existing folder (or, with
    `folder`, not an existing file), its parent an existing writable folder or creatable (no
    file in the way). Raises `OutputPathError`; creates nothing."""
    path = Path(path)
    if str(path) == "" or path.name in ("", ".", ".."):
        raise OutputPathError(f"{str(path)!r} is not a file name")
    if folder:
        if path.exists() and not path.is_dir():
            raise OutputPathError(f"{path}: exists and is not a folder")
        target = path
    else:
        if path.is_dir():
            raise OutputPathError(f"{path}: is a folder, expected a file name")
        target = path.parent
    probe = target.absolute()
    while not probe.exists():  # the first existing ancestor must be a writable folder
        probe = probe.parent
    if not probe.is_dir():
        raise OutputPathError(f"{path}: cannot create a folder under {probe}, which is a file")
    if probe == target.absolute() and not folder and path.exists() and not os.access(path, os.W_OK):
        raise OutputPathError(f"{path}: file is not writable")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputPathError(f"{path}: folder {probe} is not writable")
    return path


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `path` (same folder, same suffix); when the block ends
    normally the temporary file replaces `path` in one `os.replace`. On any exception or an
    interrupt (Ctrl-C) it is removed and an existing `path` is left untouched."""
    path = Path(path)
    check_output_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        checkpoint()  # a Ctrl-C that something swallowed during the work: keep the old file
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp makes it private; give it the usual permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically (`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)


@dataclass(frozen=True)
class Mesh:
    """A polygon mesh read from disk: `vertices (n, 3)` float64 and `faces (f, 3)` int64
    triangles (quads and larger polygons fan-triangulated), plus `quads (q, 4)` when the file
    had quads (`faces` then holds their two triangles too)."""

    vertices: np.ndarray
    faces: np.ndarray
    quads: np.ndarray

    @property
    def triangles(self) -> np.ndarray:
        return self.faces


_OBJ_KEYWORDS = {
    "v", "vt", "vn", "vp", "f", "l", "p", "o", "g", "s", "usemtl", "mtllib", "cstype", "deg", "curv", "surf",
    "parm", "end", "mg", "lod", "bevel", "c_interp", "d_interp", "shadow_obj", "trace_obj", "ctech", "stech",
    "bmat", "step", "curv2", "trim", "hole", "scrv", "sp", "con",
}  # fmt: skip


def _parse_obj(text: str, path) -> tuple[np.ndarray, list[list[int]]]:
    """Vertices and 0-based faces; errors quote the file's own (1-based) indices and line numbers."""
    vertices, faces, face_lines, recognized = [], [], [], False
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] not in _OBJ_KEYWORDS and not recognized:
            raise MeshFormatError(f"{path}:{lineno}: not an OBJ file (unexpected {line.strip()[:40]!r})")
        recognized = True
        if parts[0] == "v":
            try:
                coords = [float(c) for c in parts[1:4]]
            except ValueError:
                raise MeshFormatError(f"{path}:{lineno}: bad vertex line {line.strip()!r}") from None
            if len(coords) != 3:
                raise MeshFormatError(f"{path}:{lineno}: vertex needs 3 coordinates: {line.strip()!r}")
            vertices.append(coords)
        elif parts[0] == "f":
            face = []
            for token in parts[1:]:
                try:
                    idx = int(token.split("/")[0])
                except ValueError:
                    raise MeshFormatError(f"{path}:{lineno}: bad face line {line.strip()!r}") from None
                if idx == 0 or (idx < 0 and -idx > len(vertices)):  # relative indices count back from here
                    raise MeshFormatError(
                        f"{path}:{lineno}: face {len(faces) + 1} refers to vertex {idx}, but only "
                        f"{len(vertices)} vertices are defined before this line"
                    )
                face.append((idx - 1 if idx > 0 else len(vertices) + idx, idx))
            if len(face) < 3:
                raise MeshFormatError(f"{path}:{lineno}: face {len(faces) + 1} has fewer than 3 vertices")
            faces.append(face)
            face_lines.append(lineno)
    if not recognized:
        raise MeshFormatError(f"{path}: not an OBJ file (no vertex or face lines)")
    for k, (face, lineno) in enumerate(zip(faces, face_lines, strict=True), start=1):
        for resolved, idx in face:
            if resolved >= len(vertices):
                raise MeshFormatError(
                    f"{path}:{lineno}: face {k} refers to vertex {idx}, the file has {len(vertices)} vertices"
                )
    faces = [[resolved for resolved, _ in face] for face in faces]
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), faces


def _parse_off(text: str, path) -> tuple[np.ndarray, list[list[int]]]:
    tokens = []
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if line:
            tokens.append(line.split())
    if not tokens or not tokens[0][0].endswith("OFF"):
        raise MeshFormatError(f"{path}: not an OFF file (missing OFF header)")
    header = tokens[0][1:] if len(tokens[0]) > 1 else tokens[1]
    body = tokens[1:] if len(tokens[0]) > 1 else tokens[2:]
    try:
        nv, nf = int(header[0]), int(header[1])
        vertices = np.asarray([[float(c) for c in row[:3]] for row in body[:nv]], dtype=np.float64)
        faces = []
        for row in body[nv : nv + nf]:
            k = int(row[0])
            faces.append([int(i) for i in row[1 : 1 + k]])
    except (ValueError, IndexError) as err:
        raise MeshFormatError(f"{path}: malformed OFF file ({err})") from err
    if len(vertices) != nv or len(faces) != nf:
        raise MeshFormatError(f"{path}: OFF header says {nv} vertices / {nf} faces, file is shorter")
    return vertices.reshape(-1, 3), faces


def read_polygons(path) -> tuple[np.ndarray, list[list[int]]]:
    """Vertices ``(c, 3)`` and polygon faces (lists of vertex indices) of a mesh file (OBJ and OFF
    parsed here, other formats through trimesh)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such mesh file: {path}")
    if path.is_dir():
        raise MeshFormatError(f"{path}: is a folder, not a mesh file")
    suffix = path.suffix.lower()
    if suffix in (".obj", ".off"):
        kind = suffix[1:].upper()
        data = path.read_bytes()
        if not data.strip():
            raise MeshFormatError(f"{path}: empty file, not an {kind} file")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            text = None
        if text is None or "\x00" in text:
            raise MeshFormatError(f"{path}: binary data, not an {kind} file")
        vertices, faces = (_parse_obj if suffix == ".obj" else _parse_off)(text, path)
    else:
        import trimesh

        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as err:  # trimesh raises many types for unreadable files
            raise MeshFormatError(f"{path}: cannot read mesh ({err})") from err
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64).tolist()
    if len(vertices) == 0:
        raise MeshFormatError(f"{path}: no vertices")
    if not np.all(np.isfinite(vertices)):
        bad = np.flatnonzero(~np.all(np.isfinite(vertices), axis=1)) + 1
        raise MeshFormatError(f"{path}: vertices {bad[:10].tolist()} (1-based) are NaN or Inf")
    for k, face in enumerate(faces, start=1):
        if min(face) < 0 or max(face) >= len(vertices):
            bad = max(face) if max(face) >= len(vertices) else min(face)
            raise MeshFormatError(
                f"{path}: face {k} refers to vertex {bad + 1} (1-based), the file has {len(vertices)} vertices"
            )
    return vertices, faces


def split_faces(faces: list[list[int]], path, *, keep_quads: bool):
    """Polygon faces as triangles `(f, 3)` and quads `(q, 4)`: quads kept when `keep_quads`, larger
    faces fan-triangulated (with a warning naming `path`)."""
    tris, quads, n_large = [], [], 0
    for f in faces:
        if len(f) == 3:
            tris.append(f)
        elif len(f) == 4 and keep_quads:
            quads.append(f)
        else:
            n_large += len(f) > 4
            tris.extend([f[0], f[i], f[i + 1]] for i in range(1, len(f) - 1))
    if n_large:
        warnings.warn(f"{path}: {n_large} faces with more than 4 vertices were fan-triangulated", stacklevel=3)
    return (np.asarray(tris, dtype=np.int64).reshape(-1, 3), np.asarray(quads, dtype=np.int64).reshape(-1, 4))


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a mesh (OBJ, OFF natively; PLY, STL, GLB, ... through trimesh), keeping the vertex
    order of the file. Returns a `Mesh` with `.vertices (n, 3)` and triangle `.faces (f, 3)`."""
    vertices, faces = read_polygons(path)
    tris, quads = split_faces(faces, path, keep_quads=True)
    all_tris = np.concatenate([tris, quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.int64)
    return Mesh(vertices=vertices, faces=all_tris, quads=quads)


def load_cage(path: str | os.PathLike, *, fix_orientation: bool = False, triangulate: bool = False) -> Cage:
    """Read and validate a cage. Quads are kept as quads (OBJ, OFF) unless `triangulate`.

    `fix_orientation=True` makes the faces consistently outward-oriented first; otherwise an
    inconsistent or inward orientation raises `CageError`.
    """
    vertices, faces = read_polygons(path)
    tris, quads = split_faces(faces, path, keep_quads=not triangulate)
    if fix_orientation:
        tris, quads = orient_faces(vertices, tris, quads)
    try:
        return Cage(vertices, tris, quads)
    except CageError as err:
        raise CageError(f"{path}: {err}") from None


def _write_obj(path: Path, vertices: np.ndarray, faces: list[np.ndarray]) -> None:
    lines = ["# written by cagejax"]
    lines += [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
    for block in faces:
        lines += ["f " + " ".join(str(int(i) + 1) for i in f) for f in block]
    path.write_text("\n".join(lines) + "\n")


def _write_off(path: Path, vertices: np.ndarray, faces: list[np.ndarray]) -> None:
    n_faces = sum(len(b) for b in faces)
    lines = ["OFF", f"{len(vertices)} {n_faces} 0"]
    lines += [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
    for block in faces:
        lines += [f"{len(f)} " + " ".join(str(int(i)) for i in f) for f in block]
    path.write_text("\n".join(lines) + "\n")


def check_writable(vertices: np.ndarray, name: str, error: type[Exception]) -> None:
    """Refuse (raise `error`) to write `vertices` that contain NaN or Inf."""
    if not np.all(np.isfinite(vertices)):
        raise error(f"{name} contain NaN or Inf; refusing to write them")


def face_block(faces, width: int, n_vertices: int, error: type[Exception]) -> np.ndarray:
    """`faces` as `(f, width)` int64 vertex indices; raise `error` unless all are in `[0, n_vertices)`."""
    block = np.asarray(faces, dtype=np.int64).reshape(-1, width)
    if block.size and (block.min() < 0 or block.max() >= n_vertices):
        raise error(f"face indices out of range of the {n_vertices} vertices")
    return block


def save_mesh(path: str | os.PathLike, vertices, faces, quads=None) -> None:
    """Write a mesh. OBJ and OFF are written natively (quads kept, full float64 precision);
    other formats (PLY, STL, ...) through trimesh, with quads split into triangles."""
    path = Path(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshFormatError(f"vertices must have shape (n, 3), got {vertices.shape}")
    check_writable(vertices, "vertices", MeshFormatError)
    faces = face_block(faces, 3, len(vertices), MeshFormatError)
    quads = face_block(() if quads is None else quads, 4, len(vertices), MeshFormatError)
    suffix = path.suffix.lower()
    with atomic_output(path) as tmp:
        if suffix == ".obj":
            _write_obj(tmp, vertices, [faces, quads])
        elif suffix == ".off":
            _write_off(tmp, vertices, [faces, quads])
        else:
            import trimesh

            tris = np.concatenate([faces, quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
            trimesh.Trimesh(vertices, tris, process=False).export(tmp, file_type=suffix.lstrip("."))


def save_cage(path: str | os.PathLike, cage: Cage) -> None:
    """Write a cage (triangles and quads) to OBJ/OFF, or triangulated to other formats."""
    save_mesh(path, np.asarray(cage.vertices), np.asarray(cage.triangles), np.asarray(cage.quads))
