"""Tet-mesh files: gmsh `.msh` and medit `.mesh`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from jaxtyping import ArrayLike, Float

from .._errors import CagejaxError


class TetMeshFormatError(CagejaxError):
    """A tet mesh file that cannot be parsed."""


def save_tet_mesh(path: str | os.PathLike, V: Float[ArrayLike, "m 3"], T: ArrayLike) -> None:
    """Write a tet mesh as gmsh `.msh` (ASCII format 2.2) or medit `.mesh` (by the suffix)."""
    path = Path(path)
    V = np.asarray(V, dtype=np.float64)
    T = np.asarray(T, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or T.ndim != 2 or T.shape[1] != 4:
        raise TetMeshFormatError(f"expected V (m, 3) and T (k, 4), got {V.shape} and {T.shape}")
    suffix = path.suffix.lower()
    lines: list[str] = []
    if suffix == ".msh":
        lines += ["$MeshFormat", "2.2 0 8", "$EndMeshFormat", "$Nodes", str(len(V))]
        lines += [f"{i + 1} {x!r} {y!r} {z!r}" for i, (x, y, z) in enumerate(V.tolist())]
        lines += ["$EndNodes", "$Elements", str(len(T))]
        lines += [f"{i + 1} 4 2 1 1 {a + 1} {b + 1} {c + 1} {d + 1}" for i, (a, b, c, d) in enumerate(T.tolist())]
        lines += ["$EndElements"]
    elif suffix == ".mesh":
        lines += ["MeshVersionFormatted 2", "Dimension 3", "Vertices", str(len(V))]
        lines += [f"{x!r} {y!r} {z!r} 0" for x, y, z in V.tolist()]
        lines += ["Tetrahedra", str(len(T))]
        lines += [f"{a + 1} {b + 1} {c + 1} {d + 1} 0" for a, b, c, d in T.tolist()]
        lines += ["End"]
    else:
        raise TetMeshFormatError(f"unknown tet mesh format {path.suffix!r}: use .msh or .mesh")
    from .._io import write_text_atomic

    write_text_atomic(path, "\n".join(lines) + "\n")


def load_tet_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a tet mesh from gmsh `.msh` (ASCII 2.2 or 4.1) or medit `.mesh` (ASCII).

    Only the vertices and the tetrahedra are read (other elements are skipped).
    **Returns:** `(V (m, 3) float64, T (k, 4) int64)` with 0-based indices.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such tet mesh file: {path}")
    suffix = path.suffix.lower()
    try:
        text = path.read_text()
    except UnicodeDecodeError as err:
        raise TetMeshFormatError(f"{path}: binary tet mesh files are not supported") from err
    try:
        if suffix == ".msh":
            V, T = _parse_msh(text)
        elif suffix == ".mesh":
            V, T = _parse_medit(text)
        else:
            raise TetMeshFormatError(f"unknown tet mesh format {path.suffix!r}: use .msh or .mesh")
    except (IndexError, ValueError, KeyError) as err:
        if isinstance(err, TetMeshFormatError):
            raise TetMeshFormatError(f"{path}: {err}") from None
        raise TetMeshFormatError(f"{path}: malformed tet mesh file ({err})") from err
    if len(T) and (T.min() < 0 or T.max() >= len(V)):
        raise TetMeshFormatError(f"{path}: tet indices out of range")
    return V, T


def _sections(text):
    out, name, body = {}, None, []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("$"):
            if s.startswith("$End"):
                out[name] = body
                name, body = None, []
            else:
                name, body = s[1:], []
        elif name is not None and s:
            body.append(s)
    return out


def _parse_msh(text):
    sec = _sections(text)
    if "MeshFormat" not in sec:
        raise TetMeshFormatError("no $MeshFormat section")
    version, filetype = sec["MeshFormat"][0].split()[:2]
    if filetype != "0":
        raise TetMeshFormatError("binary .msh files are not supported")
    major = int(float(version))
    nodes, elems = sec["Nodes"], sec["Elements"]
    if major == 2:
        n = int(nodes[0])
        rows = np.array([r.split() for r in nodes[1 : n + 1]], dtype=np.float64).reshape(n, 4)
        tags, V = rows[:, 0].astype(np.int64), rows[:, 1:]
        tets = []
        for r in elems[1 : int(elems[0]) + 1]:
            f = r.split()
            if f[1] == "4":
                tets.append([int(x) for x in f[3 + int(f[2]) : 7 + int(f[2])]])
    elif major == 4:
        n_blocks = int(nodes[0].split()[0])
        tags_l, coords, i = [], [], 1
        for _ in range(n_blocks):
            k = int(nodes[i].split()[3])
            tags_l += [int(x) for x in nodes[i + 1 : i + 1 + k]]
            coords += [list(map(float, r.split()[:3])) for r in nodes[i + 1 + k : i + 1 + 2 * k]]
            i += 1 + 2 * k
        tags, V = np.array(tags_l, dtype=np.int64), np.array(coords, dtype=np.float64).reshape(-1, 3)
        n_blocks = int(elems[0].split()[0])
        tets, i = [], 1
        for _ in range(n_blocks):
            _, _, etype, k = (int(x) for x in elems[i].split())
            if etype == 4:
                tets += [[int(x) for x in r.split()[1:5]] for r in elems[i + 1 : i + 1 + k]]
            i += 1 + k
    else:
        raise TetMeshFormatError(f"unsupported .msh version {version}")
    lookup = {int(t): j for j, t in enumerate(tags.tolist())}
    T = np.array([[lookup[t] for t in tet] for tet in tets], dtype=np.int64).reshape(-1, 4)
    return V, T


def _parse_medit(text):
    tokens = []
    for line in text.splitlines():
        line = line.split("#", 1)[0]
        tokens += line.split()
    V = np.zeros((0, 3))
    T = np.zeros((0, 4), dtype=np.int64)
    i = 0
    while i < len(tokens):
        key = tokens[i].lower()
        if key == "vertices":
            n = int(tokens[i + 1])
            V = np.array(tokens[i + 2 : i + 2 + 4 * n], dtype=np.float64).reshape(n, 4)[:, :3]
            i += 2 + 4 * n
        elif key == "tetrahedra":
            n = int(tokens[i + 1])
            T = np.array(tokens[i + 2 : i + 2 + 5 * n], dtype=np.int64).reshape(n, 5)[:, :4] - 1
            i += 2 + 5 * n
        elif key in ("triangles", "edges", "quadrilaterals", "hexahedra", "corners", "ridges",
                     "requiredvertices"):  # fmt: skip
            per = {"triangles": 4, "edges": 3, "quadrilaterals": 5, "hexahedra": 9, "corners": 1,
                   "ridges": 1, "requiredvertices": 1}[key]  # fmt: skip
            i += 2 + per * int(tokens[i + 1])
        elif key == "dimension":
            if tokens[i + 1] != "3":
                raise TetMeshFormatError(f"expected Dimension 3, got {tokens[i + 1]}")
            i += 2
        elif key == "meshversionformatted":
            i += 2
        elif key == "end":
            break
        else:
            i += 1
    if len(V) == 0:
        raise TetMeshFormatError("no Vertices section")
    return V, T
