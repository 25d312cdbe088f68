import igl
import jax.numpy as jnp
import numpy as np
import pytest
from _tetmeshes import cage, prepared, tet_mesh
from conftest import random_inside_l

import cagejax as cj
from cagejax import embedding as emb
from cagejax import shapes
from cagejax.coordinates import harmonic
from cagejax.coordinates._harmonic import harmonic_mesh_weights


@pytest.mark.parametrize("name", ["cube", "l_quads"])
def test_matches_libigl_harmonic(name):
    V, T, bi, bv = prepared(name)
    H = np.asarray(harmonic_mesh_weights(V, T, bi, bv))
    ref = igl.harmonic(V, T, bi, bv, 1)
    diff = np.abs(H - ref).max()
    print(f"{name}: max |HC - igl.harmonic| = {diff:.3g}")
    assert diff <= 1e-10


@pytest.mark.parametrize("name", ["cube", "l_prism", "l_quads"])
def test_invariants_at_mesh_vertices(name):
    c = cage(name)
    V, T, bi, bv = prepared(name)
    H = np.asarray(harmonic_mesh_weights(V, T, bi, bv))
    n = c.n_vertices
    np.testing.assert_allclose(H.sum(axis=1), 1.0, atol=1e-12)  # partition of unity
    np.testing.assert_allclose(H @ np.asarray(c.vertices), V, atol=1e-12)  # linear reproduction
    np.testing.assert_array_equal(H[:n], np.eye(n))  # Lagrange at the cage vertices
    # non-negative up to the mesh's violation of the discrete maximum principle
    assert H.min() > -0.02


def test_bind_and_pose_l_prism():
    c = cage("l_prism")
    emb_mesh = tet_mesh("l_prism")
    x = random_inside_l(np.random.default_rng(0), 40)
    binding = cj.bind(x, c, method="harmonic", embedding=emb_mesh)
    W = np.asarray(binding.weights)
    assert W.shape == (40, 12)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(binding.deform(c.vertices), x, atol=1e-12)  # rest pose
    # an affine cage deformation moves the points affinely (linear precision)
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.2]])
    t = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(binding.deform(np.asarray(c.vertices) @ A.T + t), x @ A.T + t, atol=1e-12)
    assert set(binding.extra) == {"tet_vertices", "tets", "mesh_weights"}
    # the public function gives the same weights
    np.testing.assert_allclose(harmonic(x, c, embedding=emb_mesh), W, atol=1e-14)


def test_cage_vertex_points_are_lagrange():
    c = cage("cube")
    W = harmonic(np.asarray(c.vertices), c, embedding=tet_mesh("cube"))
    np.testing.assert_allclose(W, np.eye(8), atol=1e-14)


def test_float32_weights():
    c = cage("cube")
    x = np.random.default_rng(1).uniform(-0.8, 0.8, (10, 3))
    binding = cj.bind(x, c, method="harmonic", embedding=tet_mesh("cube"), dtype="float32")
    assert binding.weights.dtype == jnp.float32
    np.testing.assert_allclose(binding.deform(jnp.asarray(c.vertices, jnp.float32)), x, atol=1e-5)


def test_errors():
    c = cage("cube")
    with pytest.raises(emb.EmbeddingError, match="outside the tet mesh"):
        harmonic(np.array([[2.0, 0.0, 0.0]]), c, embedding=tet_mesh("cube"))
    W = harmonic(np.array([[2.0, 0.0, 0.0]]), c, embedding=tet_mesh("cube"), outside="clamp")
    np.testing.assert_allclose(W.sum(), 1.0)
    with pytest.raises(cj.OptionError, match="unknown option"):
        cj.bind(np.zeros((1, 3)), c, method="harmonic", eps=1e-3)


@pytest.mark.slow
def test_spot_matches_libigl():
    mesh, spot_cage = shapes.spot()
    V, T, bi, bv = emb.prepare_embedding(spot_cage, edge_length_fac=0.035)
    H = np.asarray(harmonic_mesh_weights(V, T, bi, bv))
    ref = igl.harmonic(V, T, bi, bv, 1)
    # fTetWild's meshes vary from run to run (it is not reproducible); on some the free block is so
    # ill-conditioned that two direct solvers differ by up to 7e-7 (1e-14 on most) while both reproduce
    # linear functions to 1e-11: the difference lies along a near-null direction. So the weights are
    # compared within 1e-5 (they lie in [0, 1]) and the accuracy is checked by linear reproduction
    assert np.abs(H - ref).max() <= 1e-5
    np.testing.assert_allclose(H @ np.asarray(spot_cage.vertices), V, atol=1e-9)
    binding = cj.bind(np.asarray(mesh.vertices), spot_cage, method="harmonic", embedding=(V, T), outside="clamp")
    np.testing.assert_allclose(binding.deform(spot_cage.vertices), mesh.vertices, atol=1e-9)


def test_gradient_wrt_boundary_values_matches_finite_differences():
    import jax
    from jax.test_util import check_grads

    V, T, bi, bv = prepared("cube")
    probe = jnp.asarray(np.random.default_rng(2).standard_normal((len(V), 2)))

    def f(g):
        return jnp.sum(probe * harmonic_mesh_weights(V, T, bi, g) ** 2)

    g0 = jnp.asarray(bv[:, :2])
    check_grads(f, (g0,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6, eps=1e-6)
    np.testing.assert_allclose(jax.jit(f)(g0), f(g0), rtol=1e-12)  # the traced (callback) path
