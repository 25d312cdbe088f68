import subprocess
import sys
from pathlib import Path

import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tetmeshes import cage, prepared, tet_mesh
from jax.test_util import check_grads

import cagejax as cj
from cagejax import embedding as emb
from cagejax import shapes


@pytest.mark.parametrize("name", ["cube", "l_prism", "l_quads"])
def test_tetrahedralize_keeps_cage_vertices_first(name):
    c = cage(name)
    V, T = tet_mesh(name)
    assert V.dtype == np.float64 and np.issubdtype(T.dtype, np.integer)
    np.testing.assert_array_equal(V[: c.n_vertices], np.asarray(c.vertices))
    vol = emb.tet_volumes(V, T)
    assert vol.min() > 0, "tets must be positively oriented"
    # the mesh fills the cage: boundary vertices on the cage, volume within the chord error
    np.testing.assert_allclose(vol.sum(), c.volume(), rtol=1e-3)
    bverts = np.unique(emb.boundary_faces(T))
    d, _, _ = igl.point_mesh_squared_distance(V[bverts], np.asarray(c.vertices, float),
                                              np.asarray(c.all_triangles, np.int64))  # fmt: skip
    assert np.sqrt(d.max()) <= 1e-12 * c.diagonal()
    assert len(np.unique(T)) == len(V)


def test_tetrahedralize_resolution_knob(tmp_path, monkeypatch):
    # fTetWild's tet counts vary from run to run, so the knob is checked where it is
    # deterministic: what reaches fTetWild, and the invariants of the mesh it returns
    c = cage("cube")
    calls = []
    real = emb._tetrahedralize._ftetwild

    def recording(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(emb._tetrahedralize, "_ftetwild", recording)
    monkeypatch.chdir(tmp_path)
    V, T = emb.tetrahedralize(c, max_volume=0.0015)  # a regular tet of edge 0.2366 (= 0.068 diag)
    assert calls[0]["edge_length_abs"] == pytest.approx((6 * np.sqrt(2) * 0.0015) ** (1 / 3))
    np.testing.assert_array_equal(V[:8], np.asarray(c.vertices))
    assert emb.tet_volumes(V, T).min() > 0
    assert 0.9 * 8.0 < emb.tet_volumes(V, T).sum() <= 8.0 + 1e-9  # inside the (convex) cube, filling it
    calls.clear()
    monkeypatch.setattr(emb._tetrahedralize, "_ftetwild", lambda *a, **k: calls.append(k) or real(*a, **k))
    emb.tetrahedralize(c, edge_length_fac=0.3)
    assert calls[0]["edge_length_fac"] == 0.3 and calls[0]["edge_length_abs"] == 0.0
    assert list(tmp_path.iterdir()) == []  # nothing written to the working directory
    with pytest.raises(ValueError, match="edge_length_fac"):
        emb.tetrahedralize(c, edge_length_fac=2.0)


def test_no_vtk_imported():
    # pytetwild's package imports pyvista (and VTK, 566 MB); cagejax loads only its mesher
    script = (
        "import sys, cagejax\n"
        "from cagejax import shapes\n"
        "from cagejax.embedding import tetrahedralize\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('vtk', 'vtkmodules', 'pyvista')], 'import'\n"
        "V, T = tetrahedralize(shapes.cube(), optimize=False)\n"  # the mesher's code path, quickly
        "assert len(T) > 0\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('vtk', 'vtkmodules', 'pyvista')]\n"
        "assert not bad, bad[:5]\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=Path(__file__).parent)
    assert proc.returncode == 0, proc.stderr


def test_embed_cage_vertices_inserts_missing_vertices():
    # a mesh of a slightly smaller cube: no vertex is at a cage corner, so the fix-up must
    # snap or insert them; boundary vertices are projected onto the faces (edges become chords)
    c = cage("cube")
    V, T = tet_mesh("cube")
    shrunk = V * 0.999
    V2, T2 = emb.embed_cage_vertices(shrunk, T, c)
    np.testing.assert_array_equal(V2[:8], np.asarray(c.vertices))
    assert emb.tet_volumes(V2, T2).min() > 0
    np.testing.assert_allclose(emb.tet_volumes(V2, T2).sum(), 8.0, rtol=1e-3)


@pytest.mark.parametrize("recorded", ["ftetwild_spot_a", "ftetwild_spot_b", "ftetwild_spot_c"])
def test_embed_cage_vertices_fixes_up_recorded_ftetwild_meshes(recorded):
    # fTetWild meshes of the Spot cage (edge_length_fac=0.1, 0.1, 0.035) that are hard to fix
    # up: some cage vertices lie just outside the mesh, some are near-duplicates (1e-5 of the
    # diagonal apart), snapping folds boundary slivers, and (c) has a tet whose three boundary
    # vertices are nearly collinear. fTetWild's output changes from run to run, so these are
    # recorded rather than regenerated.
    _, c = shapes.spot()
    data = np.load(Path(__file__).parent / "data" / f"{recorded}.npz")
    V, T = emb.embed_cage_vertices(data["vertices"], data["tets"], c)
    np.testing.assert_array_equal(V[: c.n_vertices], np.asarray(c.vertices, np.float64))
    assert emb.tet_volumes(V, T).min() > 0
    assert len(np.unique(T)) == len(V)
    faces = emb.boundary_faces(T)
    d, _, _ = igl.point_mesh_squared_distance(V[np.unique(faces)], np.asarray(c.vertices, float),
                                              np.asarray(c.all_triangles, np.int64))  # fmt: skip
    assert np.sqrt(d.max()) <= 1e-12 * c.diagonal()
    # the boundary is one closed surface (every edge in two faces, Euler characteristic 2 for
    # Spot's genus-0 cage): no interior vertex was exposed and no hole opened
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    assert len(np.unique(faces)) - len(counts) + len(faces) == 2
    np.testing.assert_allclose(emb.tet_volumes(V, T).sum(), c.volume(), rtol=5e-3)


@pytest.mark.parametrize("name", ["cube", "l_quads"])
def test_boundary_conditions(name):
    c = cage(name)
    V, T = tet_mesh(name)
    bi, bv = emb.boundary_conditions(V, T, c)
    n = c.n_vertices
    # Kronecker at the cage vertices
    np.testing.assert_array_equal(bi[:n], np.arange(n))
    np.testing.assert_array_equal(bv[:n], np.eye(n))
    # values are a partition of unity, reproduce positions on planar faces, are non-negative
    np.testing.assert_allclose(bv.sum(axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(bv @ np.asarray(c.vertices), V[bi], atol=1e-13)
    assert bv.min() >= 0
    emb.check_boundary_covered(T, bi)
    # every boundary vertex, and no interior vertex, is constrained
    np.testing.assert_array_equal(bi, np.unique(emb.boundary_faces(T)))


def test_boundary_conditions_quad_bilinear():
    # a non-planar quad face: mesh vertices placed on its bilinear patch get (u, v) weights
    c = shapes.box(divisions=(1, 1, 1), quads=True)
    v = np.asarray(c.vertices).copy()
    quad = np.asarray(c.quads)[0]
    u, w = 0.3, 0.6
    p = (1 - u) * (1 - w) * v[quad[0]] + u * (1 - w) * v[quad[1]] + u * w * v[quad[2]] + (1 - u) * w * v[quad[3]]
    bi, bv = emb.boundary_conditions(np.concatenate([v, p[None, :]]), np.zeros((0, 4), int), c)
    assert bi[-1] == len(v)
    expected = np.zeros(len(v))
    expected[quad] = [(1 - u) * (1 - w), u * (1 - w), u * w, (1 - u) * w]
    np.testing.assert_allclose(bv[-1], expected, atol=1e-14)


def test_boundary_conditions_tolerance_is_relative():
    c = shapes.cube(half_size=1e-3)
    p = np.array([[1e-3, 0.2e-3, 0.1e-3], [1e-3 + 1e-6, 0.0, 0.0]])  # on a face; 1e-3 diag off it
    bi, _ = emb.boundary_conditions(np.concatenate([np.asarray(c.vertices), p]), np.zeros((0, 4), int), c)
    assert 8 in bi and 9 not in bi  # libigl's absolute 0.1 would also take point 9


def test_laplacian_and_mass_match_libigl():
    V, T = tet_mesh("l_prism")
    L = emb.cotangent_laplacian(V, T)
    Li = igl.cotmatrix(V, T)
    assert abs(L - Li).max() <= 1e-12 * abs(Li).max()
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    M = emb.mass_matrix(V, T)
    Mi = igl.massmatrix(V, T)
    assert abs(M - Mi).max() <= 1e-15
    Mf = emb.mass_matrix(V, T, kind="full")
    np.testing.assert_allclose(Mf.sum(), 3.0, rtol=1e-4)
    one = np.ones(len(V))
    np.testing.assert_allclose(one @ (Mf @ one), M.diagonal().sum(), rtol=1e-12)


def _brute_force_locate(P, V, T):
    x = V[T]
    D = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    inv = np.linalg.inv(D)
    lam = np.einsum("tij,ntj->nti", inv, P[:, None, :] - x[None, :, 0])
    lam = np.concatenate([1 - lam.sum(-1, keepdims=True), lam], axis=-1)
    return lam.min(-1).max(-1)  # largest smallest barycentric over all tets


def test_locate_against_brute_force():
    V, T = tet_mesh("l_prism")
    rng = np.random.default_rng(0)
    P = rng.uniform([0, 0, 0], [2, 2, 1], size=(400, 3))
    inside = _brute_force_locate(P, V, T) >= 0
    P = np.concatenate([P[inside], V[:12], V[T[:5]].mean(axis=1)])  # cage vertices, centroids
    tet, lam = emb.locate(P, V, T)
    np.testing.assert_allclose(lam.sum(axis=1), 1.0, atol=1e-14)
    assert lam.min() >= -1e-12
    np.testing.assert_allclose(np.einsum("nk,nkj->nj", lam, V[T[tet]]), P, atol=1e-12)


def test_locate_outside():
    V, T = tet_mesh("cube")
    P = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 1.0 + 1e-3, 0.0]])
    with pytest.raises(emb.EmbeddingError, match="2 of 3 points are outside"):
        emb.locate(P, V, T)
    tet, lam = emb.locate(P, V, T, outside="clamp")
    assert lam.min() >= 0
    q = np.einsum("nk,nkj->nj", lam, V[T[tet]])
    np.testing.assert_allclose(q[0], 0.0, atol=1e-12)
    assert np.abs(q[1] - [1.0, 0, 0]).max() < 0.6 and np.abs(q[2] - [0, 1.0, 0]).max() < 0.6
    with pytest.raises(ValueError, match="outside must be"):
        emb.locate(P, V, T, outside="nearest")


def test_locate_many_points_fast():
    import time

    V, T = tet_mesh("cube")
    P = np.random.default_rng(1).uniform(-0.99, 0.99, size=(100_000, 3))
    start = time.perf_counter()
    tet, lam = emb.locate(P, V, T)
    assert time.perf_counter() - start < 20.0  # about a second on an idle machine
    np.testing.assert_allclose(np.einsum("nk,nkj->nj", lam, V[T[tet]]), P, atol=1e-12)


def test_interpolate_linear_exactly_and_differentiable():
    V, T = tet_mesh("cube")
    P = np.random.default_rng(2).uniform(-0.9, 0.9, size=(50, 3))
    values = np.c_[V, V @ [1.0, -2.0, 0.5] + 3.0]
    out = emb.interpolate(P, V, T, values)
    np.testing.assert_allclose(out, np.c_[P, P @ [1.0, -2.0, 0.5] + 3.0], atol=1e-12)
    check_grads(lambda v: emb.interpolate(P[:5], V, T, v), (jnp.asarray(values),), order=1, modes=("rev",))


@pytest.mark.parametrize("suffix", [".msh", ".mesh"])
def test_tet_mesh_file_round_trip(tmp_path, suffix):
    V, T = tet_mesh("cube")
    path = tmp_path / f"m{suffix}"
    emb.save_tet_mesh(path, V, T)
    V2, T2 = emb.load_tet_mesh(path)
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(T2, T)
    # libigl reads what we write
    if suffix == ".mesh":
        Vi, Ti, _ = igl.readMESH(str(path))
    else:
        Vi, _, Ti = igl.readMSH(str(path))[:3]
    np.testing.assert_allclose(Vi, V, rtol=1e-15)
    np.testing.assert_array_equal(Ti, T)


def test_load_libigl_written_mesh(tmp_path):
    V, T = tet_mesh("cube")
    igl.writeMESH(str(tmp_path / "a.mesh"), V, T, np.zeros((0, 3), np.int64))
    V2, T2 = emb.load_tet_mesh(tmp_path / "a.mesh")
    np.testing.assert_allclose(V2, V, rtol=1e-7)
    np.testing.assert_array_equal(T2, T)


def test_load_gmsh4(tmp_path):
    text = """$MeshFormat
4.1 0 8
$EndMeshFormat
$Nodes
1 4 1 4
3 1 0 4
1
2
3
4
0 0 0
1 0 0
0 1 0
0 0 1
$EndNodes
$Elements
1 1 1 1
3 1 4 1
1 1 2 3 4
$EndElements
"""
    (tmp_path / "g.msh").write_text(text)
    V, T = emb.load_tet_mesh(tmp_path / "g.msh")
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(T, [[0, 1, 2, 3]])


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        emb.load_tet_mesh(tmp_path / "none.msh")
    (tmp_path / "bad.msh").write_text("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n3\n1 0 0\n$EndNodes\n")
    with pytest.raises(emb.TetMeshFormatError):
        emb.load_tet_mesh(tmp_path / "bad.msh")
    with pytest.raises(ValueError, match="format"):
        emb.save_tet_mesh(tmp_path / "x.vtk", np.zeros((4, 3)), np.zeros((1, 4), int))


def test_harmonic_solve_gradient():
    V, T, bi, bv = prepared("cube")
    L = emb.cotangent_laplacian(V, T)
    H = emb.harmonic_solve(L, bi, bv)
    np.testing.assert_allclose(H, igl.harmonic(V, T, bi, bv, 1), atol=1e-12)
    rng = np.random.default_rng(3)
    probe = jnp.asarray(rng.standard_normal((len(V), bv.shape[1])))
    f = jax.jit(lambda g: jnp.sum(probe * emb.harmonic_solve(L, bi, g) ** 2))
    check_grads(f, (jnp.asarray(bv),), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)


def test_prepare_embedding_errors():
    c = cage("cube")
    V, T = tet_mesh("cube")
    with pytest.raises(emb.EmbeddingError, match="off the cage by up to 0.144 of the diagonal.*boundary_tol"):
        emb.prepare_embedding(c, (V * 0.5, T))
    with pytest.raises(emb.EmbeddingError, match="embedding must be"):
        emb.prepare_embedding(c, V)
    with pytest.raises(emb.EmbeddingError, match="outside the embedding"):
        emb.prepare_embedding(c, (V, T), handles=[[5.0, 0, 0]])
    for on_boundary in ([1.0, 0.2, -0.1], [1.0, 1.0, 0.3], list(c.vertices[0])):  # a face, an edge, a corner
        with pytest.raises(emb.EmbeddingError, match="on the boundary of the embedding"):
            emb.prepare_embedding(c, (V, T), handles=[on_boundary])
    with pytest.raises(emb.EmbeddingError, match="coincides with another handle"):
        emb.prepare_embedding(c, (V, T), handles=[[0.1, 0.2, -0.1], [0.1, 0.2, -0.1]])


def _tetgen_like(deviation):
    """The cube's tet mesh with 12 boundary vertices (inside faces) moved `deviation * diag` off
    the cage, as an exporter with limited precision or another mesher would leave them."""
    c = cage("cube")
    V, T = tet_mesh("cube")
    V = V.copy()
    on_one_face = np.flatnonzero(np.sum(np.isclose(np.abs(V), 1.0), axis=1) == 1)
    chosen = on_one_face[:12]
    axis = np.argmax(np.isclose(np.abs(V[chosen]), 1.0), axis=1)
    V[chosen, axis] *= 1.0 + deviation * c.diagonal()  # |x| = 1 on that face: outward by deviation * diag
    return c, V, T


@pytest.mark.parametrize("method", ["harmonic", "bbw", "lbc"])
def test_one_boundary_policy_refuses_off_cage_vertices(method):
    c, V, T = _tetgen_like(1e-3)
    with pytest.raises(emb.EmbeddingError, match=r"12 boundary vertices .* off the cage by up to 0.001 of the "
                       r"diagonal.*boundary_tol=1e-06"):  # fmt: skip
        cj.bind(np.zeros((1, 3)), c, method=method, embedding=(V, T))


def test_direct_lbc_call_has_the_same_boundary_policy():
    from cagejax.coordinates import lbc

    c, V, T = _tetgen_like(1e-3)
    with pytest.raises(emb.EmbeddingError, match=r"12 boundary vertices .*boundary_tol=1e-06"):
        lbc(np.zeros((1, 3)), c, embedding=(V, T))


def test_boundary_tol_snaps_with_a_warning():
    c, V, T = _tetgen_like(1e-3)
    with pytest.warns(RuntimeWarning, match=r"snapped 12 vertices .*largest deviation 0.001 of the diagonal"):
        V2, T2 = emb.conform_embedding(c, (V, T), boundary_tol=2e-3)
    exact = tet_mesh("cube")[0]
    np.testing.assert_allclose(V2, exact, atol=1e-15)
    np.testing.assert_array_equal(V2[:8], np.asarray(c.vertices))
    x = np.array([[0.2, -0.3, 0.1], [0.9, 0.0, 0.5]])
    with pytest.warns(RuntimeWarning, match="snapped 12 vertices"):
        b = cj.bind(x, c, method="harmonic", embedding=(V, T), boundary_tol=2e-3)
    np.testing.assert_allclose(b.weights @ np.asarray(c.vertices), x, atol=1e-10)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a conforming mesh: no warning, bit-exact
        V3, _ = emb.conform_embedding(c, tet_mesh("cube"))
    np.testing.assert_array_equal(V3, tet_mesh("cube")[0])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bbw", "lbc"])
def test_boundary_tol_snaps_for_bbw_and_lbc(method):
    c, V, T = _tetgen_like(1e-3)
    x = np.array([[0.2, -0.3, 0.1]])
    with pytest.warns(RuntimeWarning, match="snapped 12 vertices"):
        b = cj.bind(x, c, method=method, embedding=(V, T), boundary_tol=2e-3, progress=False)
    np.testing.assert_allclose(b.weights.sum(), 1.0, atol=1e-6)
