import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _qgc_reference import qgc_quad_terms
from jax.test_util import check_grads

import cagejax as cj
from cagejax import Cage, shapes
from cagejax.coordinates import green, qgc, qgc_deform

N_POINTS = 6


@pytest.fixture(scope="module")
def tri_quad_cage():
    """A 2x1x1 box of quads, vertices perturbed (non-planar quads), one quad split in two."""
    box = shapes.box(lo=(-1, -0.5, -0.5), hi=(1, 0.5, 0.5), divisions=(2, 1, 1), quads=True)
    rng = np.random.default_rng(0)
    v = np.asarray(box.vertices) + 0.06 * rng.normal(size=box.vertices.shape)
    quads = np.asarray(box.quads)
    a, b, c, d = quads[0]
    return Cage(v, np.array([[a, b, c], [a, c, d]]), quads[1:])


@pytest.fixture(scope="module")
def points():
    rng = np.random.default_rng(1)
    return rng.uniform([-0.7, -0.3, -0.3], [0.7, 0.3, 0.3], size=(N_POINTS, 3))


@pytest.fixture(scope="module")
def coords(tri_quad_cage, points):
    return tuple(np.asarray(a) for a in qgc(points, tri_quad_cage.vertices, tri_quad_cage.triangles,
                                            tri_quad_cage.quads))  # fmt: skip


def test_equals_green_on_triangle_cages(l_prism, points):
    x = points + [1.0, 0.5, 0.7]  # inside the L
    phi, psi, psi_q = qgc(x, l_prism.vertices, l_prism.triangles, np.zeros((0, 4), int))
    g_phi, g_psi = green(x, l_prism.vertices, l_prism.triangles)
    assert psi_q.shape == (N_POINTS, 0, 4)
    np.testing.assert_allclose(phi, g_phi, atol=1e-13)
    np.testing.assert_allclose(psi, g_psi, atol=1e-13)


def test_reproduction_and_partition(tri_quad_cage, points, coords):
    phi, psi, psi_q = coords
    v = np.asarray(tri_quad_cage.vertices)
    np.testing.assert_allclose(phi.sum(1), 1.0, atol=1e-13)
    rec = qgc_deform(phi, psi, psi_q, v, v, tri_quad_cage.triangles, tri_quad_cage.quads)
    np.testing.assert_allclose(rec, points, atol=1e-13)


def test_quad_terms_match_reference(tri_quad_cage, points):
    """The quad terms (after the projection) against the converged reference quadrature
    (docs/formulas.md §6, accuracy): interior points and points approaching a quad's centre
    (measured <= 6e-9 in phi, <= 3e-8 diag in psi_quad)."""
    v = np.asarray(tri_quad_cage.vertices)
    tris, quads = np.asarray(tri_quad_cage.triangles), np.asarray(tri_quad_cage.quads)
    diag = np.linalg.norm(v.max(0) - v.min(0))
    centre, face = v.mean(0), v[quads[1]].mean(0)
    near = [centre + (1 - s) * (face - centre) for s in (1e-2, 1e-3)]
    x = np.concatenate([points[: N_POINTS - 2], near])  # the fixture's shape: no new compilation
    phi, _, psi_q = (np.asarray(a) for a in qgc(x, v, tris, quads))
    ref_phi, ref_psi_q = qgc_quad_terms(x, v, quads)
    g_phi, _ = green(x, v, tris)
    np.testing.assert_allclose(phi, ref_phi + np.asarray(g_phi), atol=1e-6)
    np.testing.assert_allclose(psi_q, ref_psi_q, atol=1e-6 * diag)


def test_similarity_exact_affine_not(tri_quad_cage, points, coords):
    phi, psi, psi_q = coords
    v = np.asarray(tri_quad_cage.vertices)
    t, q = tri_quad_cage.triangles, tri_quad_cage.quads
    rng = np.random.default_rng(2)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot *= np.sign(np.linalg.det(rot))
    out = qgc_deform(phi, psi, psi_q, v, 0.7 * v @ rot.T + 1.0, t, q)
    np.testing.assert_allclose(out, 0.7 * points @ rot.T + 1.0, atol=1e-12)
    aff = np.diag([1.0, 1.8, 0.6])
    assert np.abs(np.asarray(qgc_deform(phi, psi, psi_q, v, v @ aff.T, t, q)) - points @ aff.T).max() > 1e-2


@pytest.mark.slow
def test_bind_batched_pose_and_gradients(tri_quad_cage, points):
    b = cj.bind(points, tri_quad_cage, method="qgc")
    assert b.extra["psi_quad"].shape == (N_POINTS, tri_quad_cage.quads.shape[0], 4)
    v = np.asarray(tri_quad_cage.vertices)
    rng = np.random.default_rng(3)
    batch = v[None] + 0.05 * rng.normal(size=(2, *v.shape))
    out = b.deform(batch)
    np.testing.assert_allclose(out[1], b.deform(batch[1]), atol=1e-13)
    check_grads(b.deform, (batch[0],), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


def _on_cage_points(tri_quad_cage):
    v = np.asarray(tri_quad_cage.vertices)
    q = np.asarray(tri_quad_cage.quads)
    t = np.asarray(tri_quad_cage.triangles)
    pts = np.stack([v[0], 0.5 * (v[q[0, 0]] + v[q[0, 1]]), v[t[0]].mean(0), v[q[1]].mean(0),
                    0.999 * v[q[2]].mean(0), np.zeros(3)])  # fmt: skip
    return pts


def test_finite_on_and_near_the_cage(tri_quad_cage):
    pts = _on_cage_points(tri_quad_cage)
    phi, psi, psi_q = qgc(pts, tri_quad_cage.vertices, tri_quad_cage.triangles, tri_quad_cage.quads)
    assert all(np.all(np.isfinite(a)) for a in (phi, psi, psi_q))
    np.testing.assert_allclose(np.asarray(phi.sum(1))[:-1], 1.0, atol=1e-12)  # interior limit on the cage


@pytest.mark.slow
def test_binding_gradients_finite_on_the_cage(tri_quad_cage):
    pts = _on_cage_points(tri_quad_cage)
    v, t, q = (np.asarray(a) for a in (tri_quad_cage.vertices, tri_quad_cage.triangles, tri_quad_cage.quads))
    # a random projection of every output: a NaN or Inf anywhere in the Jacobian reaches the
    # gradient (one reverse pass; a forward-mode Jacobian of the quadrature compiles for far longer)
    rng = np.random.default_rng(5)
    probes = [rng.normal(size=np.shape(a)) for a in qgc(pts, v, t, q)]
    grad = jax.grad(lambda p: sum(jnp.vdot(r, a) for r, a in zip(probes, qgc(p, v, t, q), strict=True)))(pts)
    assert np.all(np.isfinite(grad))


@pytest.mark.slow
def test_quad_only_cage_in_batches(points):
    cube = shapes.cube(quads=True)
    v = np.asarray(cube.vertices)
    phi, psi, psi_q = qgc(points, v, cube.triangles, cube.quads, batch_size=4)  # lax.map path
    assert psi.shape == (N_POINTS, 0) and psi_q.shape == (N_POINTS, 6, 4)
    rec = qgc_deform(phi, psi, psi_q, v, v, cube.triangles, cube.quads)
    np.testing.assert_allclose(rec, points, atol=1e-13)
    np.testing.assert_allclose(phi.sum(1), 1.0, atol=1e-13)
    # symmetry: the centre of the cube gets equal vertex weights
    centre, _, _ = qgc(np.zeros((1, 3)), v, cube.triangles, cube.quads)
    np.testing.assert_allclose(centre[0], 1 / 8, atol=1e-13)
