"""Tet meshes of the cage interior: pytetwild (fTetWild) meshing and the fix-up that makes the
cage vertices the mesh's first `c` vertices and puts every boundary vertex on the cage."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .._cage import Cage
from ._errors import EmbeddingError
from ._fem import boundary_faces, tet_volumes


def _orient_positive(tet_vertices, tets):
    tets = np.array(tets, dtype=np.int64)
    neg = tet_volumes(tet_vertices, tets) < 0
    tets[neg] = tets[neg][:, [0, 1, 3, 2]]
    return tets


def _drop_unreferenced(tet_vertices, tets):
    used = np.zeros(len(tet_vertices), dtype=bool)
    used[tets.reshape(-1)] = True
    remap = -np.ones(len(tet_vertices), dtype=np.int64)
    remap[used] = np.arange(int(used.sum()))
    return tet_vertices[used], remap[tets]


def _vertex_neighbours(tets, m):
    edges = np.concatenate([tets[:, [a, b]] for a in range(4) for b in range(4) if a != b])
    adj = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(m, m))
    adj.data[:] = 1.0
    return adj


def _repair_inverted(tv, tets, movable, min_volume, max_rounds=50):
    """Laplacian-smooth the movable vertices of non-positive tets until all volumes exceed
    `min_volume` (fTetWild's vertices next to a snapped cage vertex can end up inverted)."""
    adj = None
    for _ in range(max_rounds):
        bad = tet_volumes(tv, tets) <= min_volume
        if not bad.any():
            return tv, 0
        if adj is None:
            adj = _vertex_neighbours(tets, len(tv))
            degree = np.asarray(adj.sum(axis=1)).reshape(-1)
        verts = np.unique(tets[bad].reshape(-1))
        verts = verts[movable[verts]]
        if len(verts) == 0:
            break
        tv = tv.copy()
        tv[verts] = (adj[verts] @ tv) / degree[verts, None]
    return tv, int((tet_volumes(tv, tets) <= min_volume).sum())


def _untangle(tv, tets, movable, min_volume):
    """Move each movable vertex of a non-positive tet to the Chebyshev centre of its star's
    kernel: the point farthest from the planes on which its incident tets' volumes vanish (a
    linear programme, since each volume is affine in the vertex). Tets without a vertex of
    their own are left alone. Returns the vertices and the number of tets still non-positive."""
    from scipy.optimize import linprog

    tv = tv.copy()
    star = None
    for _ in range(3):
        bad = tet_volumes(tv, tets) <= min_volume
        verts = np.unique(tets[bad].reshape(-1))
        verts = verts[movable[verts]]
        if not bad.any() or len(verts) == 0:
            break
        if star is None:
            star = _vertex_tets(tets, len(tv))
        for v in verts:
            around = tets[star[v]]
            x0 = tv[v].copy()
            h = float(np.max(np.linalg.norm(tv[around.reshape(-1)] - x0, axis=1)))
            vol0 = tet_volumes(tv, around)
            grad = np.empty((len(around), 3))
            for i in range(3):  # each volume is affine in tv[v]: differences are exact gradients
                tv[v] = x0 + h * np.eye(3)[i]
                grad[:, i] = (tet_volumes(tv, around) - vol0) / h
            tv[v] = x0
            norm = np.maximum(np.linalg.norm(grad, axis=1), np.finfo(float).tiny)
            # maximise the distance s to the planes: vol0 + grad @ d >= s |grad|, |d_i| <= h, in
            # units of h and per unit normal (volumes of near-degenerate tets are far below the
            # solver's tolerances)
            res = linprog(
                c=[0.0, 0.0, 0.0, -1.0],
                A_ub=np.concatenate([-grad / norm[:, None], np.ones((len(around), 1))], axis=1),
                b_ub=vol0 / (norm * h),
                bounds=[(-1.0, 1.0)] * 3 + [(None, 1.0)],
                method="highs",
            )
            if res.status == 0 and res.x[3] > 0:
                tv[v] = x0 + h * res.x[:3]
                if tet_volumes(tv, around).min() <= min_volume:
                    tv[v] = x0
    return tv, int((tet_volumes(tv, tets) <= min_volume).sum())


@contextlib.contextmanager
def _in_temporary_directory():
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        try:
            yield
        finally:
            os.chdir(cwd)


def _ftetwild_module():
    """pytetwild's compiled fTetWild wrapper, loaded without running `pytetwild/__init__.py`
    (which imports pyvista, and with it VTK, for features cagejax does not use)."""
    import importlib.machinery
    import importlib.util
    import sys

    name = "pytetwild.PyfTetWildWrapper"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec("pytetwild")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        raise EmbeddingError("tetrahedralize needs pytetwild (pip install pytetwild)")
    for folder in spec.submodule_search_locations:
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = Path(folder) / f"PyfTetWildWrapper{suffix}"
            if path.exists():
                loader = importlib.machinery.ExtensionFileLoader(name, str(path))
                module_spec = importlib.util.spec_from_file_location(name, path, loader=loader)
                module = importlib.util.module_from_spec(module_spec)
                loader.exec_module(module)
                sys.modules[name] = module
                return module
    raise EmbeddingError(f"pytetwild's compiled module PyfTetWildWrapper was not found in {spec.origin}")


@contextlib.contextmanager
def _sigint_kept():
    """fTetWild resets the process's SIGINT handler to the default (terminate at once): Python's
    handler (a `KeyboardInterrupt`, the command line's latch) is installed again afterwards, so a
    later Ctrl-C is handled (a message, no temporary file left behind)."""
    import signal
    import threading

    handler = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
    try:
        yield
    finally:
        if handler is not None:
            signal.signal(signal.SIGINT, handler)


def _ftetwild(vertices, triangles, *, edge_length_fac, edge_length_abs, epsilon, optimize, simplify, num_threads,
              coarsen):  # fmt: skip
    """fTetWild (Hu et al. 2020) through pytetwild's compiled module, with pytetwild's defaults."""
    with _sigint_kept():
        return _ftetwild_module().tetrahedralize_mesh(
            np.ascontiguousarray(vertices, dtype=np.float64),
            np.ascontiguousarray(triangles, dtype=np.uint32),
            optimize,
            not simplify,  # skip_simplify
            edge_length_fac,
            edge_length_abs,
            epsilon,
            10.0,  # stop_energy
            coarsen,
            num_threads,
            80,  # num_opt_iter
            3,  # loglevel (quiet overrides it)
            True,  # quiet
            False,  # vtk_ordering
            False,  # disable_filtering
            np.empty((0, 3), dtype=np.float64),  # no background sizing field
            np.empty((0, 4), dtype=np.int32),
            np.empty(0, dtype=np.float64),
        )


def tetrahedralize(
    cage: Cage,
    *,
    edge_length_fac: float = 0.05,
    max_volume: float | None = None,
    epsilon: float = 1e-3,
    optimize: bool = True,
    simplify: bool = False,
    num_threads: int = 1,
    coarsen: bool = False,
    retries: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedral mesh of the cage interior whose first `c` vertices are the cage vertices.

    Meshes with pytetwild (fTetWild, Hu et al. 2020), whose output surface lies within an
    envelope of `epsilon` (relative to the bounding-box diagonal) of the cage but does not
    necessarily contain its vertices. It is then fixed up:

    1. every boundary vertex is projected onto the cage surface (closest point), so that it gets
       exact face values in `boundary_conditions`; boundary faces may still cut across a cage
       crease (a chord, at most the local edge length);
    2. each cage vertex is snapped onto its nearest boundary vertex when that is within 0.3 local
       edge lengths, not yet used, and the move keeps its tets positive (fTetWild keeps most cage
       vertices exactly); otherwise (cage vertices merged by fTetWild's envelope, e.g. the tiny
       edges of the Spot cage) it is inserted: by splitting the tets containing it, or, when it
       lies outside the mesh, by splitting in the closest boundary point and moving that new
       vertex out onto it (only the boundary changes; no interior vertex is exposed);
    3. tets still inverted are repaired: their interior vertices are smoothed, then moved to the
       centre of the region where all their tets are positive (a small linear programme); flat
       slivers with all four vertices on the cage (volume below 1e-6 diag^3) are dropped
       (`EmbeddingError` if anything else is left inverted: use a smaller `edge_length_fac`);
    4. vertices are reordered so that vertex `j < c` is cage vertex `j`, and tets are oriented
       positively (`tet_volumes > 0`).

    **Arguments:**

    - `cage`: the cage (quads are meshed through their `q0-q2` triangulation).
    - `edge_length_fac`: target tet edge length relative to the bounding-box diagonal (the
      resolution knob: halving it gives about 8x more tets).
    - `max_volume`: alternatively, a target tet volume in absolute units (converted to the edge
      length of a regular tet of that volume; overrides `edge_length_fac`).
    - `epsilon`, `optimize`, `simplify`, `num_threads`, `coarsen`: passed to fTetWild
      (`epsilon` is its relative envelope size; smaller is more faithful but much slower).
      fTetWild's meshes differ from run to run, even with `num_threads=1`: the fix-up and the
      tests do not rely on any particular mesh.
    - `retries`: if the fix-up fails, mesh again up to this many times with a 7% smaller edge
      length each time.

    **Returns:** `(tet_vertices (m, 3) float64, tets (k, 4) int64)`.
    """
    cage_v = np.array(cage.vertices, dtype=np.float64)
    tris = np.array(cage.all_triangles, dtype=np.int32)
    diag = float(np.linalg.norm(cage_v.max(axis=0) - cage_v.min(axis=0)))
    kwargs = {}
    if max_volume is not None:
        if max_volume <= 0:
            raise ValueError(f"max_volume must be positive, got {max_volume}")
        kwargs["edge_length_abs"] = float((6.0 * np.sqrt(2.0) * max_volume) ** (1.0 / 3.0))
    elif not 0 < edge_length_fac < 1:
        raise ValueError(f"edge_length_fac must be in (0, 1), got {edge_length_fac}")
    error = None
    base_abs = kwargs.get("edge_length_abs")
    for attempt in range(retries + 1):  # the fix-up can fail on an unlucky mesh: perturb the size
        scale = 0.93**attempt
        if base_abs is not None:
            kwargs["edge_length_abs"] = base_abs * scale
        with _in_temporary_directory():  # fTetWild writes __tracked_surface.stl into the cwd
            tv, tt = _ftetwild(
                cage_v,
                tris,
                edge_length_fac=float(edge_length_fac) * scale,
                edge_length_abs=kwargs.get("edge_length_abs", 0.0),
                epsilon=float(epsilon),
                optimize=bool(optimize),
                simplify=bool(simplify),
                num_threads=int(num_threads),
                coarsen=bool(coarsen),
            )
        tv = np.array(tv, dtype=np.float64)
        tt = np.asarray(tt, dtype=np.int64)
        if len(tt) == 0:
            raise EmbeddingError("fTetWild produced an empty tet mesh")
        tv, tt = _drop_unreferenced(tv, tt)
        try:
            return embed_cage_vertices(tv, _orient_positive(tv, tt), cage, _diag=diag)
        except EmbeddingError as err:
            error = err
    raise error


def _split_at(tv, tt, p, rel_eps=1e-9):
    """Add vertex `p`, which lies in the closure of the mesh, by splitting every tet whose closure
    contains it: a tet with barycentrics `lam` is replaced by the tets obtained by replacing
    corner `k` with `p` for each `lam_k > 0` (1-to-4 inside, 1-to-3 on a face, 1-to-2 on an
    edge, consistently across shared faces)."""
    x = tv[tt]
    D = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    l123 = np.einsum("nij,nj->ni", np.linalg.inv(D), p[None, :] - x[:, 0])
    lam = np.concatenate([1.0 - l123.sum(axis=1, keepdims=True), l123], axis=1)
    hit = np.flatnonzero(lam.min(axis=1) >= -rel_eps)
    if len(hit) == 0:
        return None
    q = len(tv)
    new = []
    for t in hit:
        for k in range(4):
            if lam[t, k] > rel_eps:
                tet = tt[t].copy()
                tet[k] = q
                new.append(tet)
    keep = np.ones(len(tt), dtype=bool)
    keep[hit] = False
    return np.concatenate([tv, p[None, :]]), np.concatenate([tt[keep], np.asarray(new, dtype=np.int64)]), q


def _insert_point(tv, tt, p, fixed, snap=0.1):
    """Make `p` a vertex of the tet mesh.

    Inside the mesh, the tets around `p` are split (`_split_at`). Outside (a cage vertex beyond
    fTetWild's surface), the closest point of the mesh boundary is split in, with barycentrics
    below `snap` on its boundary face rounded to zero (so that it lands on a face, an edge or a
    vertex without creating slivers), and that new vertex is then moved out to `p`. Only the
    boundary changes: no interior vertex is exposed. Returns `None` (the caller reports it) if
    `p` is farther outside than the longest edge of that boundary face, or the boundary vertex to
    reuse is already `fixed`.
    """
    import igl

    inside = _split_at(tv, tt, p)
    if inside is not None:
        return inside
    faces = boundary_faces(tt)
    sq, f, closest = igl.point_mesh_squared_distance(p[None, :], tv, faces)
    corners = tv[faces[f[0]]]
    if np.sqrt(sq[0]) > np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1).max():
        return None
    bary = np.asarray(igl.barycentric_coordinates(closest, corners[0:1], corners[1:2], corners[2:3]))[0]
    for threshold in (snap, 1e-3 * snap):  # a fixed vertex (near-duplicate cage vertices) is not reused
        rounded = np.where(bary < threshold, 0.0, bary)
        rounded /= rounded.sum()
        v = int(faces[f[0], np.argmax(rounded)])
        if np.count_nonzero(rounded) > 1 or not fixed[v]:
            break
    else:
        return None
    if np.count_nonzero(rounded) == 1:  # the closest boundary point is a vertex: move that vertex
        tv = tv.copy()
    else:
        tv, tt, v = _split_at(tv, tt, rounded @ corners)
    tv[v] = p  # flat boundary slivers around `v` may fold: the caller drops or repairs them
    return tv, tt, v


def embed_cage_vertices(tet_vertices, tets, cage: Cage, *, _diag=None) -> tuple[np.ndarray, np.ndarray]:
    """Fix up any tet mesh of the cage interior (steps 1-4 of `tetrahedralize`)."""
    import igl

    tv = np.array(tet_vertices, dtype=np.float64)
    tt = _orient_positive(tv, tets)
    cage_v = np.array(cage.vertices, dtype=np.float64)
    tris = np.array(cage.all_triangles, dtype=np.int64)
    c = len(cage_v)
    diag = _diag if _diag is not None else float(np.linalg.norm(cage_v.max(axis=0) - cage_v.min(axis=0)))
    min_volume = 1e-14 * diag**3
    bverts = np.unique(boundary_faces(tt))
    _, _, closest = igl.point_mesh_squared_distance(tv[bverts], cage_v, tris)
    tv[bverts] = closest
    # snap each cage vertex to its nearest boundary vertex when that is close and keeps the
    # vertex's star positive; insert it by splitting otherwise
    from scipy.spatial import cKDTree

    dist, near = cKDTree(tv[bverts]).query(cage_v)
    near = bverts[near]
    edges = np.concatenate([tt[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
    edge_len = np.linalg.norm(tv[edges[:, 0]] - tv[edges[:, 1]], axis=1)
    local_h = np.bincount(edges.reshape(-1), np.repeat(edge_len, 2), minlength=len(tv))
    local_h /= np.maximum(np.bincount(edges.reshape(-1), minlength=len(tv)), 1)
    star = _vertex_tets(tt, len(tv))
    chosen = -np.ones(c, dtype=np.int64)
    taken = set()
    for j in np.argsort(dist, kind="stable"):
        v = int(near[j])
        if v in taken or dist[j] > 0.3 * local_h[v]:
            continue
        old = tv[v].copy()
        tv[v] = cage_v[j]
        if tet_volumes(tv, tt[star[v]]).min() > min_volume:
            chosen[j] = v
            taken.add(v)
        else:
            tv[v] = old
    for j in np.flatnonzero(chosen < 0):
        fixed = np.zeros(len(tv), dtype=bool)
        fixed[chosen[chosen >= 0]] = True
        inserted = _insert_point(tv, tt, cage_v[j], fixed)
        if inserted is None:
            raise EmbeddingError(
                f"cage vertex {j} cannot be added to the tet mesh (it is far outside it, or next to "
                "another cage vertex only); use a smaller edge_length_fac or epsilon"
            )
        tv, tt, chosen[j] = inserted
    bverts = np.unique(boundary_faces(tt))
    rest_b = np.setdiff1d(bverts, chosen)  # splitting can expose vertices: put them on the cage too
    if len(rest_b):
        _, _, closest = igl.point_mesh_squared_distance(tv[rest_b], cage_v, tris)
        tv[rest_b] = closest
    movable = np.ones(len(tv), dtype=bool)
    movable[bverts] = False
    movable[chosen] = False  # an inserted cage vertex may not be on the boundary yet
    for _ in range(4):
        # slivers with all four vertices on the cage, flattened (or folded by about their own
        # tiny volume) by the projection, are dropped; interior vertices are smoothed
        vol = tet_volumes(tv, tt)
        sliver = (vol <= min_volume) & np.all(~movable[tt], axis=1) & (vol > -1e-6 * diag**3)
        if sliver.any() and len(np.unique(tt[~sliver])) == len(tv):
            tt = tt[~sliver]
        tv, n_bad = _repair_inverted(tv, tt, movable, min_volume)
        if n_bad:
            tv, n_bad = _untangle(tv, tt, movable, min_volume)
        if not n_bad:
            break
    if n_bad:
        raise EmbeddingError(
            f"{n_bad} tets are inverted after moving the boundary onto the cage; "
            "use a smaller edge_length_fac or epsilon"
        )
    rest = np.setdiff1d(np.arange(len(tv)), chosen)
    order = np.concatenate([chosen, rest])
    new_index = np.empty(len(tv), dtype=np.int64)
    new_index[order] = np.arange(len(tv))
    tv = tv[order]
    tv[:c] = cage_v  # bit-exact
    return tv, new_index[tt]


def _vertex_tets(tets, m):
    """For each vertex, the indices of its incident tets."""
    owner = np.repeat(np.arange(len(tets)), 4)
    order = np.argsort(tets.reshape(-1), kind="stable")
    bounds = np.searchsorted(tets.reshape(-1)[order], np.arange(m + 1))
    return [owner[order[bounds[i] : bounds[i + 1]]] for i in range(m)]
