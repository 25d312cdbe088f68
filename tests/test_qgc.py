import jax
import numpy as np
import pytest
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


def _quadrature(x, v, quads, n=48):
    """Converged Gauss-Legendre quadrature of the quad terms in the (u, v) parameter square."""
    g, w = np.polynomial.legendre.leggauss(n)
    g, w = 0.5 * (g + 1), 0.5 * w
    u, vv = (m.reshape(-1) for m in np.meshgrid(g, g, indexing="ij"))
    ww = np.outer(w, w).reshape(-1)
    b = np.stack([(1 - u) * (1 - vv), u * (1 - vv), u * vv, (1 - u) * vv], 1)
    phi, psi_q = np.zeros(len(v)), np.zeros((len(quads), 4))
    for i, q in enumerate(quads):
        p = v[q]
        du = (1 - vv)[:, None] * (p[1] - p[0]) + vv[:, None] * (p[2] - p[3])
        dv = (1 - u)[:, None] * (p[3] - p[0]) + u[:, None] * (p[2] - p[1])
        r = b @ p - x
        rn = np.linalg.norm(r, axis=1)
        double = np.sum(np.cross(du, dv) * r, 1) / (4 * np.pi * rn**3)
        for k in range(4):
            phi[q[k]] += np.sum(ww * b[:, k] * double)
            psi_q[i, k] = np.sum(ww * b[:, k] / (4 * np.pi * rn))
    return phi, psi_q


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


def test_quad_terms_match_quadrature(tri_quad_cage, points, coords):
    """The graded 7 x 7 Riemann sum (then projected) approximates the exact integrals to a few 1e-3
    (the scheme of the reference code; measured 1e-3 to 4e-3 for planar and perturbed quads)."""
    phi, _, psi_q = coords
    v = np.asarray(tri_quad_cage.vertices)
    tris, quads = np.asarray(tri_quad_cage.triangles), np.asarray(tri_quad_cage.quads)
    for i in range(2):
        ref_phi, ref_psi_q = _quadrature(points[i], v, quads)
        g_phi, _ = green(points[i : i + 1], v, tris)
        np.testing.assert_allclose(phi[i], ref_phi + np.asarray(g_phi[0]), atol=5e-3)
        np.testing.assert_allclose(psi_q[i], ref_psi_q, atol=5e-3)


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
    jac = jax.jacfwd(lambda p: qgc(p, v, t, q))(pts)
    assert all(np.all(np.isfinite(j)) for j in jax.tree_util.tree_leaves(jac))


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
