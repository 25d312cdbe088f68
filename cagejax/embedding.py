"""Volumetric embeddings: tet meshes of the cage interior and the FEM machinery on them.

Energy-based coordinates (harmonic coordinates, bounded biharmonic weights, local barycentric
coordinates) are solved on a tetrahedral mesh of the cage interior whose first `c` vertices are
the cage vertices. This module is host-side (NumPy / SciPy / libigl / pytetwild): it builds
arrays once, and jitted code only consumes them.

- `tetrahedralize`: pytetwild (fTetWild) mesh of the cage interior, fixed up so that the cage
  vertices are exactly its first `c` vertices and every boundary vertex lies on the cage.
- `boundary_conditions`: Dirichlet values of the cage's hat functions at the mesh vertices.
- `conform_embedding`: the one boundary policy for a given tet mesh: boundary vertices within
  `boundary_tol` of the cage are snapped onto it (with a warning), farther ones are refused.
- `cotangent_laplacian`, `mass_matrix`: linear FEM operators (libigl's sign conventions).
- `locate`, `interpolate`: point location in the tet mesh (uniform grid of tet bounding boxes)
  and barycentric interpolation of vertex values to arbitrary points.
- `harmonic_solve`: the Dirichlet problem `L h = 0` with a JAX custom VJP.
- `save_tet_mesh`, `load_tet_mesh`: gmsh `.msh` and medit `.mesh` files.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jaxtyping import Array, ArrayLike, Float

from ._cage import Cage
from ._errors import CagejaxError
from ._host_solve import host_solve
from ._registry import Option, choice, real


class EmbeddingError(CagejaxError):
    """A tet mesh that does not embed the cage, or points that are not inside it."""


# ------------------------------------------------------------------------------------------------
# tet meshing


def tet_volumes(tet_vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes `(x1 - x0) . ((x2 - x0) x (x3 - x0)) / 6` (positive: outward-positive)."""
    x = np.asarray(tet_vertices, dtype=np.float64)[np.asarray(tets)]
    d1, d2, d3 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    return np.einsum("ij,ij->i", d1, np.cross(d2, d3)) / 6.0


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles `(f, 3)` that belong to exactly one tet, oriented outward for positive tets."""
    tets = np.asarray(tets, dtype=np.int64)
    # faces opposite corners 0..3, each oriented outward for a positively oriented tet
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.reshape(-1)] == 1]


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


def _assign_cage_vertices(points, candidates, cage_vertices, k=32):
    """Distinct mesh vertices (from `candidates`) nearest to each cage vertex, greedily by distance."""
    from scipy.spatial import cKDTree

    k = min(k, len(candidates))
    dist, nearest = cKDTree(points[candidates]).query(cage_vertices, k=k)
    dist, nearest = dist.reshape(len(cage_vertices), k), nearest.reshape(len(cage_vertices), k)
    taken: set[int] = set()
    chosen = np.empty(len(cage_vertices), dtype=np.int64)
    for j in np.argsort(dist[:, 0], kind="stable"):
        for kk in range(k):
            cand = int(candidates[nearest[j, kk]])
            if cand not in taken:
                chosen[j] = cand
                taken.add(cand)
                break
        else:
            raise EmbeddingError(f"could not assign a distinct mesh vertex to cage vertex {j}")
    return chosen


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


def _ftetwild(vertices, triangles, *, edge_length_fac, edge_length_abs, epsilon, optimize, simplify, num_threads,
              coarsen):  # fmt: skip
    """fTetWild (Hu et al. 2020) through pytetwild's compiled module, with pytetwild's defaults."""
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
       edges of the Spot cage) it is inserted by splitting the tets containing it, or the nearest
       boundary tet when it lies just outside a chord;
    3. tets still inverted are repaired by smoothing their interior vertices; flat slivers with
       all four vertices on the cage (volume below 1e-6 diag^3) are dropped (`EmbeddingError`
       if anything else is left inverted: use a smaller `edge_length_fac`);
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
      The default `num_threads=1` makes the mesh reproducible (fTetWild's parallel runs are not).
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


def _insert_point(tv, tt, p, rel_eps=1e-9):
    """Insert `p` into the tet mesh by splitting every tet whose closure contains it.

    A tet containing `p` with barycentrics `lam` is replaced by the tets obtained by replacing
    corner `k` with `p` for each `lam_k > 0` (1-to-4 inside, 1-to-3 on a face, 1-to-2 on an edge,
    consistently across shared faces). A `p` just outside the mesh (on the cage, beyond the
    chord of a boundary face) splits the nearest boundary tet the same way, which adds the thin
    pyramid between the face and `p`.
    """
    x = tv[tt]
    D = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    l123 = np.einsum("nij,nj->ni", np.linalg.inv(D), p[None, :] - x[:, 0])
    lam = np.concatenate([1.0 - l123.sum(axis=1, keepdims=True), l123], axis=1)
    hit = np.flatnonzero(lam.min(axis=1) >= -rel_eps)
    if len(hit) == 0:  # outside: the boundary tet whose face is nearest to p
        bf_tet = np.flatnonzero(np.sum(lam < -rel_eps, axis=1) == 1)
        if len(bf_tet) == 0:
            raise EmbeddingError(f"cannot insert cage vertex {p.tolist()}: it is far outside the tet mesh")
        centre = x[bf_tet].mean(axis=1)
        hit = bf_tet[[np.argmin(np.linalg.norm(centre - p[None, :], axis=1))]]
    q = len(tv)
    tv = np.concatenate([tv, p[None, :]])
    new = []
    for t in hit:
        for k in range(4):
            if lam[t, k] > rel_eps:
                tet = tt[t].copy()
                tet[k] = q
                new.append(tet)
    keep = np.ones(len(tt), dtype=bool)
    keep[hit] = False
    return tv, np.concatenate([tt[keep], np.asarray(new, dtype=np.int64).reshape(-1, 4)]), q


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
        tv, tt, chosen[j] = _insert_point(tv, tt, cage_v[j])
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


# ------------------------------------------------------------------------------------------------
# boundary conditions


def _inverse_bilinear(p, q0, q1, q2, q3, iters=20):
    """(u, v) with `p ~ (1-u)(1-v) q0 + u(1-v) q1 + uv q2 + (1-u)v q3` (Gauss-Newton, vectorized)."""
    u = np.full(len(p), 0.5)
    v = np.full(len(p), 0.5)
    for _ in range(iters):
        x = ((1 - u) * (1 - v))[:, None] * q0 + (u * (1 - v))[:, None] * q1
        x = x + (u * v)[:, None] * q2 + ((1 - u) * v)[:, None] * q3
        du = (1 - v)[:, None] * (q1 - q0) + v[:, None] * (q2 - q3)
        dv = (1 - u)[:, None] * (q3 - q0) + u[:, None] * (q2 - q1)
        r = p - x
        a11, a12, a22 = np.einsum("ij,ij->i", du, du), np.einsum("ij,ij->i", du, dv), np.einsum("ij,ij->i", dv, dv)
        b1, b2 = np.einsum("ij,ij->i", du, r), np.einsum("ij,ij->i", dv, r)
        det = a11 * a22 - a12 * a12
        det = np.where(det == 0, 1.0, det)
        u = u + (a22 * b1 - a12 * b2) / det
        v = v + (a11 * b2 - a12 * b1) / det
    x = ((1 - u) * (1 - v))[:, None] * q0 + (u * (1 - v))[:, None] * q1
    x = x + (u * v)[:, None] * q2 + ((1 - u) * v)[:, None] * q3
    return u, v, np.linalg.norm(p - x, axis=1)


def boundary_conditions(
    tet_vertices: Float[ArrayLike, "m 3"],
    tets: ArrayLike,
    cage: Cage,
    *,
    rel_tol: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray]:
    """Dirichlet values of the cage's hat functions at the mesh vertices on the cage.

    Like `igl::boundary_conditions`, but with tolerances relative to the cage's bounding-box
    diagonal (`rel_tol * diag`) instead of libigl's absolute plane distance 0.1 (FORMULAS §14.5):
    a mesh vertex at a cage vertex gets its Kronecker delta; one on a cage triangle its
    barycentric coordinates; one on a quad its bilinear coordinates `(1-u)(1-v), u(1-v), uv,
    (1-u)v` (the quad's own parametrization, not its triangulation).

    **Returns:** `(boundary_indices (b,) int64, boundary_values (b, c) float64)`, sorted by index.
    """
    V = np.asarray(tet_vertices, dtype=np.float64)
    cage_v = np.asarray(cage.vertices, dtype=np.float64)
    c = len(cage_v)
    diag = float(np.linalg.norm(cage_v.max(axis=0) - cage_v.min(axis=0)))
    tol = rel_tol * diag
    values = np.zeros((len(V), c))
    found = np.zeros(len(V), dtype=bool)

    from scipy.spatial import cKDTree

    tree = cKDTree(V)
    dist, idx = tree.query(cage_v)
    at_vertex = dist <= tol
    values[idx[at_vertex], np.flatnonzero(at_vertex)] = 1.0
    found[idx[at_vertex]] = True

    def candidates(corners):
        centre = corners.mean(axis=0)
        radius = np.linalg.norm(corners - centre[None, :], axis=1).max() + tol
        cand = np.asarray(tree.query_ball_point(centre, radius), dtype=np.int64)
        return cand[~found[cand]]

    for tri in np.asarray(cage.triangles, dtype=np.int64):
        a, b, d = cage_v[tri]
        cand = candidates(cage_v[tri])
        if len(cand) == 0:
            continue
        n = np.cross(b - a, d - a)
        area2 = np.linalg.norm(n)
        p = V[cand]
        height = (p - a[None, :]) @ n / area2
        lam1 = np.einsum("ij,j->i", np.cross(d[None, :] - p, a[None, :] - p), n) / area2**2
        lam2 = np.einsum("ij,j->i", np.cross(a[None, :] - p, b[None, :] - p), n) / area2**2
        lam0 = 1.0 - lam1 - lam2
        lam = np.stack([lam0, lam1, lam2], axis=1)
        # lam_k is the in-plane distance to edge k over the height h_k = area2 / |edge k|
        edge_len = np.array([np.linalg.norm(d - b), np.linalg.norm(a - d), np.linalg.norm(b - a)])
        ok = (np.abs(height) <= tol) & np.all(lam >= -tol * edge_len[None, :] / area2, axis=1)
        sel = cand[ok]
        lam = np.clip(lam[ok], 0.0, None)
        lam /= lam.sum(axis=1, keepdims=True)
        values[sel[:, None], tri[None, :]] = lam
        found[sel] = True

    for quad in np.asarray(cage.quads, dtype=np.int64):
        q = cage_v[quad]
        cand = candidates(q)
        if len(cand) == 0:
            continue
        u, v, dist_q = _inverse_bilinear(V[cand], *(q[k][None, :] for k in range(4)))
        edge = min(np.linalg.norm(q[(k + 1) % 4] - q[k]) for k in range(4))
        slack = tol / edge
        ok = (dist_q <= tol) & (u >= -slack) & (u <= 1 + slack) & (v >= -slack) & (v <= 1 + slack)
        sel = cand[ok]
        u, v = np.clip(u[ok], 0.0, 1.0), np.clip(v[ok], 0.0, 1.0)
        vals = np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], axis=1)
        values[sel[:, None], quad[None, :]] = vals
        found[sel] = True

    indices = np.flatnonzero(found)
    return indices.astype(np.int64), values[indices]


def check_boundary_covered(tets, boundary_indices) -> None:
    """Raise `EmbeddingError` unless every boundary vertex of the tet mesh has a Dirichlet value."""
    bverts = np.unique(boundary_faces(np.asarray(tets)))
    missing = np.setdiff1d(bverts, boundary_indices)
    if len(missing):
        raise EmbeddingError(
            f"{len(missing)} boundary vertices of the tet mesh are not on the cage (e.g. vertices "
            f"{missing[:10].tolist()}): the tet mesh does not embed this cage"
        )


def prepare_embedding(
    cage: Cage,
    embedding=None,
    *,
    handles=None,
    edge_length_fac: float = 0.05,
    max_volume: float | None = None,
    rel_tol: float = 1e-8,
    boundary_tol: float | None = None,
):
    """The tet mesh and Dirichlet data an energy-based coordinate type is solved with.

    `embedding` is `None` (mesh with `tetrahedralize`) or a given `(tet_vertices, tets)`, made
    to conform to the cage by `conform_embedding` (`boundary_tol`); extra
    point `handles (h, 3)` strictly inside are inserted as mesh vertices (tets split around them)
    and get Kronecker columns `c .. c + h - 1`. Checks that every cage vertex is a mesh vertex
    and every boundary vertex is on the cage.

    **Returns:** `(tet_vertices, tets, boundary_indices, boundary_values (b, c + h))`.
    """
    if embedding is None:
        V, T = tetrahedralize(cage, edge_length_fac=edge_length_fac, max_volume=max_volume)
    else:
        V, T = conform_embedding(cage, embedding, boundary_tol=boundary_tol)
    c = cage.n_vertices
    handle_ids = np.zeros(0, dtype=np.int64)
    if handles is not None:
        H = np.asarray(handles, dtype=np.float64).reshape(-1, 3)
        ids = []
        for h in H:
            try:
                _, lam = locate(h[None, :], V, T, rel_tol=0.0)
            except EmbeddingError:
                lam = np.zeros((1, 4))
            if lam.min() <= 1e-9:
                raise EmbeddingError(f"handle {h.tolist()} is not strictly inside the embedding")
            V, T, q = _insert_point(V, T, h)
            ids.append(q)
        handle_ids = np.asarray(ids, dtype=np.int64)
    bi, bv = boundary_conditions(V, T, cage, rel_tol=rel_tol)
    missing = np.flatnonzero(bv.max(axis=0, initial=0.0) < 1.0 - 1e-12) if len(bv) else np.arange(c)
    if len(missing):
        raise EmbeddingError(f"cage vertices {missing[:10].tolist()} are not vertices of the embedding")
    check_boundary_covered(T, bi)
    if len(handle_ids):
        bv = np.concatenate([bv, np.zeros((len(bv), len(handle_ids)))], axis=1)
        hv = np.concatenate([np.zeros((len(handle_ids), c)), np.eye(len(handle_ids))], axis=1)
        bi = np.concatenate([bi, handle_ids])
        bv = np.concatenate([bv, hv])
        order = np.argsort(bi)
        bi, bv = bi[order], bv[order]
    return V, T, bi, bv


DEFAULT_BOUNDARY_TOL = 1e-6


def _as_embedding(embedding) -> tuple[np.ndarray, np.ndarray]:
    try:
        V, T = embedding
    except (TypeError, ValueError):
        raise EmbeddingError("embedding must be None or a (tet_vertices, tets) pair") from None
    V = np.array(V, dtype=np.float64)
    T = np.asarray(T)
    if V.ndim != 2 or V.shape[1] != 3 or T.ndim != 2 or T.shape[1] != 4:
        raise EmbeddingError(f"embedding must be (m, 3) vertices and (k, 4) tets, got {V.shape}, {T.shape}")
    if not np.all(np.isfinite(V)):
        raise EmbeddingError("embedding vertices contain NaN or Inf")
    if len(T) == 0 or not np.issubdtype(T.dtype, np.integer) or T.min() < 0 or T.max() >= len(V):
        raise EmbeddingError("embedding tets must be integer indices into its vertices")
    return V, T.astype(np.int64)


def _closest_on_cage(p: np.ndarray, cage: Cage) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each point to the cage surface (triangles, bilinear quads) and the closest point."""
    import igl

    cage_v = np.asarray(cage.vertices, dtype=np.float64)
    dist = np.full(len(p), np.inf)
    closest = p.copy()
    tris = np.asarray(cage.triangles, dtype=np.int64)
    if len(tris):
        d2, _, c = igl.point_mesh_squared_distance(p, cage_v, tris)
        dist, closest = np.sqrt(d2), np.asarray(c)
    for quad in np.asarray(cage.quads, dtype=np.int64):
        q = cage_v[quad]
        u, v, _ = _inverse_bilinear(p, *(q[k][None, :] for k in range(4)))
        u, v = np.clip(u, 0.0, 1.0), np.clip(v, 0.0, 1.0)
        x = ((1 - u) * (1 - v))[:, None] * q[0] + (u * (1 - v))[:, None] * q[1]
        x = x + (u * v)[:, None] * q[2] + ((1 - u) * v)[:, None] * q[3]
        d = np.linalg.norm(p - x, axis=1)
        better = d < dist
        dist[better], closest[better] = d[better], x[better]
    return dist, closest


def conform_embedding(
    cage: Cage, embedding, *, boundary_tol: float | None = None, orient: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The boundary policy of harmonic, bbw and lbc for a given tet mesh `(tet_vertices, tets)`.

    Every boundary vertex of the mesh must lie on the cage and every cage vertex must be a mesh
    vertex, up to `boundary_tol` (relative to the cage's bounding-box diagonal; default
    `DEFAULT_BOUNDARY_TOL`). Vertices within it are snapped onto the cage (cage vertices
    exactly), with a `RuntimeWarning` giving the largest deviation when any moved by more than
    `1e-8` of the diagonal; farther vertices raise `EmbeddingError` naming `boundary_tol`. A
    snap that flattens or inverts a tet is refused too. With `orient`, tets are oriented
    positively (otherwise they keep the given vertex order).

    **Returns:** `(tet_vertices (m, 3) float64, tets (k, 4) int64)`.
    """
    import warnings

    tol_rel = DEFAULT_BOUNDARY_TOL if boundary_tol is None else float(boundary_tol)
    if not (np.isfinite(tol_rel) and tol_rel >= 0):
        raise EmbeddingError(f"boundary_tol must be a non-negative number, got {boundary_tol!r}")
    V, T = _as_embedding(embedding)
    cage_v = np.asarray(cage.vertices, dtype=np.float64)
    diag = float(np.linalg.norm(cage_v.max(axis=0) - cage_v.min(axis=0)))
    tol = tol_rel * diag
    hint = f"boundary_tol={tol_rel:g} of the diagonal; pass a larger boundary_tol to snap them onto the cage"
    bverts = np.unique(boundary_faces(T))
    dist, closest = _closest_on_cage(V[bverts], cage)
    far = dist > tol
    if far.any():
        raise EmbeddingError(
            f"{int(far.sum())} boundary vertices of the tet mesh are off the cage by up to "
            f"{dist.max() / diag:.3g} of the diagonal (e.g. vertices {bverts[far][:10].tolist()}; {hint})"
        )
    signs = np.sign(tet_volumes(V, T))
    moved = np.where(dist > 1e-12 * diag, dist, 0.0)  # leave vertices on the cage bit-exact
    V[bverts[moved > 0]] = closest[moved > 0]
    from scipy.spatial import cKDTree

    gap, near = cKDTree(V).query(cage_v)
    if np.any(gap > tol):
        bad = np.flatnonzero(gap > tol)
        raise EmbeddingError(
            f"cage vertices {bad[:10].tolist()} are not vertices of the embedding (nearest mesh vertex "
            f"{gap.max() / diag:.3g} of the diagonal away; {hint})"
        )
    if len(np.unique(near)) < len(near):
        raise EmbeddingError("two cage vertices snap to the same vertex of the embedding")
    gap = np.where(gap > 0, gap, 0.0)
    V[near] = cage_v
    largest = max(float(moved.max(initial=0.0)), float(gap.max(initial=0.0))) / diag
    if largest > 1e-8:
        n_moved = int(np.sum(moved > 1e-8 * diag) + np.sum(gap > 1e-8 * diag))
        warnings.warn(
            f"snapped {n_moved} vertices of the tet mesh onto the cage (largest deviation {largest:.3g} "
            f"of the diagonal, within boundary_tol={tol_rel:g})",
            RuntimeWarning,
            stacklevel=2,
        )
    flipped = np.sign(tet_volumes(V, T)) != signs
    if np.any(flipped | (signs == 0)):
        raise EmbeddingError(
            f"{int(np.sum(flipped | (signs == 0)))} tets of the embedding are degenerate, or inverted by "
            "snapping the boundary onto the cage"
        )
    return V, (_orient_positive(V, T) if orient else T)


def _embedding_pair(v) -> bool:
    return len(v) == 2


def _points_array(v) -> bool:
    a = np.asarray(v, dtype=np.float64)
    return a.size > 0 and a.size % 3 == 0 and bool(np.all(np.isfinite(a)))


#: The options of the tet-mesh coordinate types (harmonic, bbw; lbc takes the first two).
EMBEDDING_OPTIONS = {
    "embedding": Option(None, (tuple, list), _embedding_pair, "(tet_vertices, tets) pair"),
    "boundary_tol": real(DEFAULT_BOUNDARY_TOL, 0.0),
    "edge_length_fac": real(0.05, 0.0, 1.0, open_low=True, open_high=True),
    "max_volume": real(None, 0.0, open_low=True),
    "outside": choice("error", ("error", "clamp")),
}
#: Extra point handles of bbw: an `(h, 3)` array.
HANDLES = Option(None, object, _points_array, "(h, 3) array of finite points")


# ------------------------------------------------------------------------------------------------
# FEM operators


def _gradients(tet_vertices, tets):
    """Volumes `(k,)` and gradients `(k, 4, 3)` of the linear hat functions of each tet:
    `grad phi_1 = (x2 - x0) x (x3 - x0) / 6V` (cyclically), `grad phi_0 = -sum`."""
    x = np.asarray(tet_vertices, dtype=np.float64)[np.asarray(tets)]
    d1, d2, d3 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    n1, n2, n3 = np.cross(d2, d3), np.cross(d3, d1), np.cross(d1, d2)
    vol6 = np.einsum("ij,ij->i", d1, n1)
    if np.any(vol6 <= 0):
        raise EmbeddingError(f"{int(np.sum(vol6 <= 0))} tets are degenerate or negatively oriented")
    G = np.stack([n1, n2, n3], axis=1) / vol6[:, None, None]
    grads = np.concatenate([-G.sum(axis=1, keepdims=True), G], axis=1)
    return vol6 / 6.0, grads


def cotangent_laplacian(tet_vertices: Float[ArrayLike, "m 3"], tets: ArrayLike) -> sp.csr_matrix:
    """Linear-FEM (cotangent) Laplacian `L (m, m)`, negative semi-definite like `igl.cotmatrix`:

    `L_ab = -sum_tets vol * grad(phi_a) . grad(phi_b)`; off-diagonal `L_ij = sum l_kl cot(theta_kl) / 6`
    over the tets around edge `ij` (`theta_kl` the dihedral angle at the opposite edge).
    """
    tets = np.asarray(tets, dtype=np.int64)
    vol, grads = _gradients(tet_vertices, tets)
    local = -vol[:, None, None] * np.einsum("tai,tbi->tab", grads, grads)
    rows = np.repeat(tets, 4, axis=1).reshape(-1)
    cols = np.tile(tets, (1, 4)).reshape(-1)
    m = len(tet_vertices)
    return sp.csr_matrix((local.reshape(-1), (rows, cols)), shape=(m, m))


def mass_matrix(tet_vertices: Float[ArrayLike, "m 3"], tets: ArrayLike, *, kind: str = "barycentric") -> sp.csr_matrix:
    """Mass matrix `M (m, m)`: `"barycentric"` (lumped, vol/4 per corner, = `igl.massmatrix`'s
    default for tets) or `"full"` (consistent linear FEM, `vol (1 + delta_ab) / 20`)."""
    tets = np.asarray(tets, dtype=np.int64)
    m = len(tet_vertices)
    vol = tet_volumes(tet_vertices, tets)
    if kind == "barycentric":
        diag = np.bincount(tets.reshape(-1), weights=np.repeat(vol / 4.0, 4), minlength=m)
        return sp.diags(diag, format="csr")
    if kind == "full":
        local = vol[:, None, None] * (np.ones((4, 4)) + np.eye(4))[None] / 20.0
        rows = np.repeat(tets, 4, axis=1).reshape(-1)
        cols = np.tile(tets, (1, 4)).reshape(-1)
        return sp.csr_matrix((local.reshape(-1), (rows, cols)), shape=(m, m))
    raise ValueError(f"unknown mass matrix kind {kind!r}; use 'barycentric' or 'full'")


# ------------------------------------------------------------------------------------------------
# point location


class _TetGrid:
    """Uniform grid over the tets' bounding boxes: each cell lists the tets overlapping it."""

    def __init__(self, V, T, pad):
        x = V[T]  # (k, 4, 3)
        lo, hi = x.min(axis=1) - pad, x.max(axis=1) + pad
        self.origin = lo.min(axis=0)
        self.h = max(float(np.mean(hi - lo)), 1e-300)
        self.dims = np.floor((hi.max(axis=0) - self.origin) / self.h).astype(np.int64) + 1
        i0 = np.floor((lo - self.origin) / self.h).astype(np.int64)
        n = np.floor((hi - self.origin) / self.h).astype(np.int64) - i0 + 1
        counts = n.prod(axis=1)
        tet_ids = np.repeat(np.arange(len(T)), counts)
        local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        ny, nz = n[tet_ids, 1], n[tet_ids, 2]
        ijk = i0[tet_ids] + np.stack([local // (ny * nz), (local // nz) % ny, local % nz], axis=1)
        cell = self._linear(ijk)
        order = np.argsort(cell, kind="stable")
        self.cell_sorted = cell[order]
        self.tets_sorted = tet_ids[order]
        D = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
        self.inv = np.linalg.inv(D)
        self.x0 = x[:, 0]

    def _linear(self, ijk):
        return (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2]

    def bary(self, p, t):
        l123 = np.einsum("nij,nj->ni", self.inv[t], p - self.x0[t])
        return np.concatenate([1.0 - l123.sum(axis=1, keepdims=True), l123], axis=1)

    def search(self, p):
        """Best tet per point (largest smallest barycentric) among its cell's tets; -1 if none."""
        ijk = np.floor((p - self.origin) / self.h).astype(np.int64)
        in_grid = np.all((ijk >= 0) & (ijk < self.dims[None, :]), axis=1)
        cell = self._linear(np.clip(ijk, 0, self.dims - 1))
        start = np.searchsorted(self.cell_sorted, cell, side="left")
        count = np.where(in_grid, np.searchsorted(self.cell_sorted, cell, side="right") - start, 0)
        best_t = -np.ones(len(p), dtype=np.int64)
        best_min = np.full(len(p), -np.inf)
        best_bary = np.zeros((len(p), 4))
        for s in range(int(count.max(initial=0))):
            act = np.flatnonzero((count > s) & (best_min < 0))
            if len(act) == 0:
                break
            t = self.tets_sorted[start[act] + s]
            lam = self.bary(p[act], t)
            lmin = lam.min(axis=1)
            better = lmin > best_min[act]
            a = act[better]
            best_t[a], best_min[a], best_bary[a] = t[better], lmin[better], lam[better]
        return best_t, best_bary


def _clamp_bary(lam):
    lam = np.clip(lam, 0.0, None)
    return lam / lam.sum(axis=1, keepdims=True)


def locate(
    points: Float[ArrayLike, "n 3"],
    tet_vertices: Float[ArrayLike, "m 3"],
    tets: ArrayLike,
    *,
    outside: str = "error",
    rel_tol: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """The tet containing each point and the point's barycentric coordinates in it.

    Candidates come from a uniform grid over the tets' bounding boxes (exact: a point inside a
    tet is inside its box), so 100k points locate in about a second. Points within
    `rel_tol` times the mesh's bounding-box diagonal of the mesh (e.g. on its boundary up to
    round-off) get clamped barycentrics in the nearest candidate tet.

    **Arguments:**

    - `outside`: what to do with points farther outside: `"error"` raises `EmbeddingError`
      saying how many there are; `"clamp"` assigns the nearest tet (among the 16 with the
      nearest centroids) with barycentrics clamped to be non-negative and renormalized (a
      constant extrapolation of the boundary values, continuous but not exact).

    **Returns:** `(tet_index (n,) int64, barycentric (n, 4) float64)`, rows summing to 1.
    """
    if outside not in ("error", "clamp"):
        raise ValueError(f"outside must be 'error' or 'clamp', got {outside!r}")
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    V = np.asarray(tet_vertices, dtype=np.float64)
    T = np.asarray(tets, dtype=np.int64)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    tol = rel_tol * diag
    grid = _TetGrid(V, T, tol)
    tet, lam = grid.search(P)
    inside = (tet >= 0) & (lam.min(axis=1) >= 0)
    near = (tet >= 0) & ~inside
    if near.any():
        clamped = _clamp_bary(lam[near])
        q = np.einsum("nk,nkj->nj", clamped, V[T[tet[near]]])
        ok = np.linalg.norm(q - P[near], axis=1) <= tol
        idx = np.flatnonzero(near)
        lam[idx[ok]] = clamped[ok]
        inside[idx[ok]] = True
    out = np.flatnonzero(~inside)
    if len(out):
        if outside == "error":
            raise EmbeddingError(
                f"{len(out)} of {len(P)} points are outside the tet mesh (e.g. points {out[:10].tolist()}); "
                "pass outside='clamp' to extrapolate from the nearest tet"
            )
        from scipy.spatial import cKDTree

        k = min(16, len(T))
        _, cand = cKDTree(V[T].mean(axis=1)).query(P[out], k=k)
        cand = cand.reshape(len(out), k)
        best = np.full(len(out), np.inf)
        for kk in range(k):
            t = cand[:, kk]
            cl = _clamp_bary(grid.bary(P[out], t))
            d = np.linalg.norm(np.einsum("nk,nkj->nj", cl, V[T[t]]) - P[out], axis=1)
            better = d < best
            best[better] = d[better]
            tet[out[better]] = t[better]
            lam[out[better]] = cl[better]
    return tet, lam


def interpolate(
    points: Float[ArrayLike, "n 3"],
    tet_vertices: Float[ArrayLike, "m 3"],
    tets: ArrayLike,
    vertex_values: Float[ArrayLike, "m c"],
    *,
    outside: str = "error",
    rel_tol: float = 1e-6,
) -> Float[Array, "n c"]:
    """Barycentric interpolation of per-vertex values `(m, c)` to `points` (see `locate`).

    The location is host work; the interpolation itself is a JAX gather and weighted sum, so it
    is differentiable (and traceable) in `vertex_values`.
    """
    tet, lam = locate(points, tet_vertices, tets, outside=outside, rel_tol=rel_tol)
    corners = np.asarray(tets, dtype=np.int64)[tet]  # (n, 4)
    if not isinstance(vertex_values, jax.core.Tracer):  # concrete: NumPy, nothing to compile
        values = np.asarray(vertex_values)
        dtype = values.dtype if np.issubdtype(values.dtype, np.floating) else np.float64
        out = np.einsum("nk,nkc->nc", lam.astype(dtype), values[corners].astype(dtype))
        return jnp.asarray(out)
    values = jnp.asarray(vertex_values)
    corners = jnp.asarray(corners)
    lam = jnp.asarray(lam, dtype=values.dtype)
    return jnp.einsum("nk,nkc->nc", lam, values[corners])


# ------------------------------------------------------------------------------------------------
# Dirichlet solve with implicit differentiation


def lu_solve_columns(lu, rhs):
    """`lu.solve` one column at a time: SciPy's SuperLU multi-right-hand-side solve is about
    10x slower than a loop over the columns (measured with SciPy 1.17)."""
    rhs = np.asarray(rhs, dtype=np.float64)
    if rhs.ndim == 1:
        return lu.solve(rhs)
    out = np.empty_like(rhs)
    for j in range(rhs.shape[1]):
        out[:, j] = lu.solve(np.ascontiguousarray(rhs[:, j]))
    return out


class DirichletSolver:
    """Factorization of `L_FF` (free rows/columns of a symmetric `L`) for `L h = 0`, `h_B = g`.

    `solve(g)` gives the full `h (m, k)`; `adjoint(r)` maps a cotangent `r (m, k)` of `h` to
    the cotangent of `g`. One sparse LU (SuperLU, symmetric ordering) serves every column.
    """

    def __init__(self, L, boundary_indices):
        L = sp.csr_matrix(L)
        m = L.shape[0]
        b = np.asarray(boundary_indices, dtype=np.int64)
        if len(np.unique(b)) != len(b):
            raise ValueError("boundary_indices contain duplicates")
        is_free = np.ones(m, dtype=bool)
        is_free[b] = False
        self.m, self.b, self.f = m, b, np.flatnonzero(is_free)
        self.L_fb = L[self.f][:, b].tocsc()
        A = (-L[self.f][:, self.f]).tocsc()  # SPD for a connected mesh with a Dirichlet boundary
        self.lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}) if len(self.f) else None

    def solve(self, g):
        g = np.asarray(g, dtype=np.float64)
        h = np.zeros((self.m, g.shape[1]))
        h[self.b] = g
        if self.lu is not None:
            h[self.f] = lu_solve_columns(self.lu, np.asarray(self.L_fb @ g))
        return h

    def adjoint(self, r):
        r = np.asarray(r, dtype=np.float64)
        out = r[self.b].copy()
        if self.lu is not None:
            out += self.L_fb.T @ lu_solve_columns(self.lu, r[self.f])
        return out


def harmonic_solve(L, boundary_indices: ArrayLike, boundary_values: Float[ArrayLike, "b k"]) -> Float[Array, "m k"]:
    """Discrete harmonic functions: `(L h)_F = 0` on the free vertices, `h_B = boundary_values`.

    `L` is a (scipy sparse) Laplacian such as `cotangent_laplacian`; the free block is factorized
    once for all columns. Differentiable in `boundary_values` (also under `jit`) through a custom
    VJP that reuses the factorization (implicit differentiation of the linear solve:
    `dh_F = L_FF^{-1} (-L_FB) dg`).
    """
    solver = L if isinstance(L, DirichletSolver) else DirichletSolver(L, boundary_indices)
    return _dirichlet_apply(solver, jnp.asarray(boundary_values))


def _dirichlet_apply(solver: DirichletSolver, g):
    dtype = g.dtype
    out = jax.ShapeDtypeStruct((solver.m, g.shape[1]), dtype)
    return host_solve(lambda x: (np.asarray(solver.solve(x), dtype=dtype),), solver.adjoint, g, out)


# ------------------------------------------------------------------------------------------------
# files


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
    from ._io import write_text_atomic

    write_text_atomic(path, "\n".join(lines) + "\n")


class TetMeshFormatError(CagejaxError):
    """A tet mesh file that cannot be parsed."""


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


__all__ = [
    "DirichletSolver",
    "EmbeddingError",
    "TetMeshFormatError",
    "boundary_conditions",
    "boundary_faces",
    "check_boundary_covered",
    "conform_embedding",
    "cotangent_laplacian",
    "embed_cage_vertices",
    "harmonic_solve",
    "interpolate",
    "load_tet_mesh",
    "locate",
    "mass_matrix",
    "prepare_embedding",
    "save_tet_mesh",
    "tet_volumes",
    "tetrahedralize",
]
