import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import inside_mask, random_inside_l
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax.coordinates import green, green_deform
from cagejax.coordinates._green import unit_normals

# docs/formulas.md §13: cube [-1, 1]^3 at x = (0.2, -0.1, 0.4)
GC_PHI_REF = [0.126277489018, 0.143941601953, 0.069101306346, 0.092248265941,
              0.100324088530, 0.163962965042, 0.072353587535, 0.231790695634]  # fmt: skip
GC_PSI_REF = [0.116118283096, 0.123799541695, 0.124639061669, 0.118113608164, 0.094924377930,
              0.182506903695, 0.100586223904, 0.156042291822, 0.135245985323, 0.110783727916,
              0.101999915779, 0.150530332875]  # fmt: skip


def _similarity(rng, scale=1.7):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return scale * q, rng.normal(size=3)


def test_regression_values(cube):
    phi, psi = green(np.array([[0.2, -0.1, 0.4]]), cube.vertices, cube.triangles)
    np.testing.assert_allclose(phi[0], GC_PHI_REF, atol=1e-12)
    np.testing.assert_allclose(psi[0], GC_PSI_REF, atol=1e-12)


def _quadrature_psi(x, v, tris, n=24):
    """psi_t = int_t 1/(4 pi |xi - x|) by a Duffy-free tensor Gauss rule (x far from the cage)."""
    g, w = np.polynomial.legendre.leggauss(n)
    g, w = 0.5 * (g + 1), 0.5 * w
    uu, vv = np.meshgrid(g, g, indexing="ij")
    ww = np.outer(w, w) * (1 - uu)  # (u, v(1-u)) map of the unit square onto the triangle
    out = []
    for t in tris:
        a, b, c = v[t]
        pts = a + uu[..., None] * (b - a) + (vv * (1 - uu))[..., None] * (c - a)
        area2 = np.linalg.norm(np.cross(b - a, c - a))
        out.append(np.sum(ww * area2 / (4 * np.pi * np.linalg.norm(pts - x, axis=-1))))
    return np.array(out)


@pytest.mark.slow
def test_psi_matches_quadrature(l_prism):
    x = np.array([0.5, 0.4, 0.5])
    _, psi = green(x[None], l_prism.vertices, l_prism.triangles)
    ref = _quadrature_psi(x, np.asarray(l_prism.vertices), np.asarray(l_prism.triangles))
    np.testing.assert_allclose(psi[0], ref, rtol=1e-6)


@pytest.mark.parametrize("exterior", [False, True])
def test_reproduction_inside_and_outside(l_prism, exterior):
    rng = np.random.default_rng(0)
    x = rng.uniform([-0.5, -0.5, -0.5], [2.5, 2.5, 1.5], size=(300, 3))
    inside = inside_mask(l_prism, x)
    assert 20 < inside.sum() < 280
    phi, psi = green(x, l_prism.vertices, l_prism.triangles, exterior=exterior)
    assert np.all(np.isfinite(phi)) and np.all(np.isfinite(psi))
    rec = np.asarray(phi @ l_prism.vertices + psi @ unit_normals(l_prism.vertices, l_prism.triangles))
    np.testing.assert_allclose(rec[inside], x[inside], atol=1e-12)
    np.testing.assert_allclose(np.asarray(phi.sum(1))[inside], 1.0, atol=1e-12)
    if exterior:
        np.testing.assert_allclose(rec[~inside], x[~inside], atol=1e-12)
        np.testing.assert_allclose(np.asarray(phi.sum(1))[~inside], 1.0, atol=1e-12)
    else:  # raw exterior values: sum phi = 0 and the boundary integrals reproduce 0
        np.testing.assert_allclose(rec[~inside], 0.0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(phi.sum(1))[~inside], 0.0, atol=1e-12)


def test_on_the_cage_interior_limit(cube):
    """On faces, edges and vertices the coordinates are the limits from inside."""
    v, t = np.asarray(cube.vertices), cube.triangles
    pts = np.array([[0.3, -0.2, 1.0], [1.0, 0.25, 1.0], [1.0, 1.0, 1.0], [0.5, 0.5, 1.0], [-1, 0.2, 0.3]])
    inward = -np.sign(pts) * (np.abs(pts) == 1)
    phi, psi = green(pts, v, t)
    n = unit_normals(cube.vertices, cube.triangles)
    np.testing.assert_allclose(phi.sum(1), 1.0, atol=1e-13)
    np.testing.assert_allclose(phi @ v + psi @ n, pts, atol=1e-13)
    near_phi, near_psi = green(pts + 1e-7 * inward, v, t)
    np.testing.assert_allclose(near_psi, psi, atol=1e-5)
    np.testing.assert_allclose(near_phi, phi, atol=1e-4)  # C_v J_v.n ~ h log h near edges


@pytest.mark.slow
def test_exterior_continuous_across_faces(l_prism):
    """With the extension the deformation is continuous across the face a point exits by."""
    rng = np.random.default_rng(1)
    v = np.asarray(l_prism.vertices)
    deformed = v + 0.1 * rng.normal(size=v.shape)
    t = l_prism.triangles
    base = np.array([[1.5, 0.4, 1.0], [0.3, 1.6, 0.0], [2.0, 0.5, 0.6], [1.0, 1.4, 0.5]])
    normal = np.array([[0, 0, 1.0], [0, 0, -1], [1, 0, 0], [1, 0, 0]])
    out = []
    for s in (-1e-7, 1e-7):
        phi, psi = green(base + s * normal, v, t, exterior=True)
        out.append(np.asarray(green_deform(phi, psi, v, deformed, t)))
    np.testing.assert_allclose(out[0], out[1], atol=1e-5)


@pytest.mark.slow
def test_similarity_exact_and_affine_not(l_prism):
    rng = np.random.default_rng(2)
    x = np.concatenate([random_inside_l(rng, 30), rng.uniform(-1, 3, size=(30, 3))])
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    phi, psi = green(x, v, t, exterior=True)
    a, b = _similarity(rng)
    np.testing.assert_allclose(green_deform(phi, psi, v, v @ a.T + b, t), x @ a.T + b, atol=1e-11)
    aff = np.diag([1.0, 2.0, 0.5])
    err = np.abs(np.asarray(green_deform(phi, psi, v, v @ aff.T, t)) - x @ aff.T).max()
    assert err > 1e-2  # general affine maps are not reproduced (docs/formulas.md §5.5)


@pytest.mark.slow
def test_bind_and_deform_batched(spot):
    mesh, cage = spot
    p = mesh.vertices[::10]
    b = cj.bind(p, cage, method="green", exterior=True, chunk_size=128)
    assert b.extra["psi"].shape == (len(p), cage.all_triangles.shape[0])
    np.testing.assert_allclose(b.deform(cage.vertices), p, atol=1e-11)
    rng = np.random.default_rng(3)
    batch = np.asarray(cage.vertices)[None] + 0.01 * rng.normal(size=(3, cage.n_vertices, 3))
    out = jax.jit(cj.Binding.deform)(b, batch)
    assert out.shape == (3, len(p), 3)
    np.testing.assert_allclose(out[1], b.deform(batch[1]), atol=1e-12)
    b32 = cj.bind(p, cage, method="green", dtype="float32")
    assert b32.weights.dtype == jnp.float32 and b32.extra["psi"].dtype == jnp.float32
    posed = b32.deform(jnp.asarray(cage.vertices, jnp.float32))
    np.testing.assert_allclose(posed, p, atol=1e-5 * cage.diagonal())


def test_pose_gradients(l_prism):
    rng = np.random.default_rng(4)
    x = random_inside_l(rng, 5)
    b = cj.bind(x, l_prism, method="green")
    v = np.asarray(l_prism.vertices) + 0.05 * rng.normal(size=(12, 3))
    check_grads(b.deform, (v,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


@pytest.mark.slow
def test_bind_gradients_and_finite_at_degenerate(cube):
    rng = np.random.default_rng(5)
    v, t = np.asarray(cube.vertices), cube.triangles
    x = rng.uniform(-0.8, 0.8, size=(3, 3))
    check_grads(lambda p: green(p, v, t), (x,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    check_grads(lambda c: green(x, c, t), (v,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    deg = np.array([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0], [0.3, 0.2, 1.0], [1.0, 1.0 + 1e-14, 0.5],
                    [2.0, 0.0, 1.0], [1.5, 1.5, 1.5], [3.0, 0.0, 0.0]])  # fmt: skip
    for ext in (True,):  # the exterior path contains the interior one
        phi, psi = green(deg, v, t, exterior=ext)
        assert np.all(np.isfinite(phi)) and np.all(np.isfinite(psi))
        jx = jax.jacfwd(lambda p: green(p, v, t, exterior=ext))(deg)
        jv = jax.jacrev(lambda c: green(deg, c, t, exterior=ext))(v)
        assert all(np.all(np.isfinite(j)) for j in jax.tree_util.tree_leaves((jx, jv)))


@pytest.mark.slow
def test_scale_invariance_and_float32(l_prism):
    rng = np.random.default_rng(6)
    x = np.concatenate([random_inside_l(rng, 10), [[1.0, 0.5, 0.5], [3.0, 0.2, 0.1]]])
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    phi, psi = green(x, v, t, exterior=True)
    for s in (1e-5, 1e5):
        phi_s, psi_s = green(s * x + s, s * v + s, t, exterior=True)
        np.testing.assert_allclose(phi_s, phi, atol=1e-9)
        np.testing.assert_allclose(psi_s / s, psi, atol=1e-9)
    p32, s32 = green(jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32), t, exterior=True)
    assert p32.dtype == jnp.float32
    np.testing.assert_allclose(p32, phi, atol=2e-4)
    np.testing.assert_allclose(s32, psi, atol=2e-4)


@pytest.mark.parametrize("name", ["box", pytest.param("spot", marks=pytest.mark.slow)])
def test_every_face_edge_vertex_on_and_off_the_cage(name):
    """Face centroids, edge midpoints and vertices, on the cage and 1e-10..1e-4 diag off it:
    inside (and on it) reproduction and sum phi = 1; outside 0 and 0, or x and 1 with
    `exterior`; on the cage, the limit of the values 1e-10 diag inside."""
    from _cage_positions import cage_positions, rounding_bound

    cage = shapes.box(divisions=(2, 2, 2)) if name == "box" else shapes.spot()[1]
    x, kind, offset, inside = cage_positions(cage, per_kind=None if name == "box" else 40)
    v, t = np.asarray(cage.vertices), np.asarray(cage.all_triangles)
    n = np.asarray(unit_normals(jnp.asarray(v), jnp.asarray(t)))
    bound = rounding_bound(offset, 1e2 if name == "box" else 1e3)
    for exterior in (False, True):
        phi, psi = (np.asarray(a) for a in green(x, v, t, exterior=exterior))
        assert np.all(np.isfinite(phi)) and np.all(np.isfinite(psi))
        target = inside | exterior
        assert np.all(np.abs(phi.sum(1) - target) <= bound)
        err = np.abs(phi @ v + psi @ n - np.where(target[:, None], x, 0.0)).max(1)
        assert np.all(err <= bound * cage.diagonal()), exterior
    on, near = offset == 0, (offset == -1e-10) & inside  # converges like distance (log distance)
    assert near.sum() == on.sum() and set(kind[on]) == {"face", "edge", "vertex"}
    np.testing.assert_allclose(phi[on], phi[near], rtol=0, atol=1e-4)
    np.testing.assert_allclose(psi[on], psi[near], rtol=0, atol=1e-5)


@pytest.mark.slow
def test_bind_gradients_on_edges_and_vertices():
    """Gradients in the points and the rest cage at an edge midpoint and a vertex of a
    subdivided box (finite), and 1e-4 diag inside them (equal to central differences)."""
    cage = shapes.box(divisions=(2, 2, 2))
    v, t = np.asarray(cage.vertices), np.asarray(cage.all_triangles)
    x0 = np.array([[1.0, 0.5, 1.0], [1.0, 1.0, 1.0], [0.5, 0.0, 1.0], [0.0, 0.0, 1.0]])
    x = np.concatenate([x0, x0 * (1 - 1e-4 * cage.diagonal())])
    rng = np.random.default_rng(7)
    wp, ws = rng.normal(size=(len(x), len(v))), rng.normal(size=(len(x), len(t)))

    def loss(p, c):
        phi, psi = green(p, c, t)
        return jnp.sum(phi * wp) + jnp.sum(psi * ws)

    grad, value = jax.jit(jax.grad(loss, argnums=(0, 1))), jax.jit(loss)
    gx, gv = (np.asarray(g) for g in grad(x, v))
    assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gv))
    step, smooth = 1e-6, np.arange(len(x)) >= len(x0)
    dx = rng.normal(size=x.shape) * smooth[:, None]
    dv = rng.normal(size=v.shape)
    fd_x = (value(x + step * dx, v) - value(x - step * dx, v)) / (2 * step)
    np.testing.assert_allclose(np.sum(gx * dx), fd_x, rtol=1e-5)  # (step / distance)^2 ~ 1e-5
    xs = x[smooth]

    def loss_cage(c):
        phi, psi = green(xs, c, t)
        return jnp.sum(phi * wp[smooth]) + jnp.sum(psi * ws[smooth])

    g_cage = np.asarray(jax.grad(loss_cage)(v))
    fd_v = (loss_cage(v + step * dv) - loss_cage(v - step * dv)) / (2 * step)
    np.testing.assert_allclose(np.sum(g_cage * dv), fd_v, rtol=1e-5)
