import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_l
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax.coordinates import mvc, sbc
from cagejax.coordinates._sbc import NonPlanarFaceError, check_faces, pad_faces

# docs/formulas.md §13: SBC on the 6-quad cube [-1, 1]^3 at x = (0.2, -0.1, 0.4)
SBC_CUBE_REF = [0.066839554203, 0.152239532368, 0.056358390058, 0.124562523371,
                0.096530823565, 0.234390089864, 0.080271232174, 0.188807854397]  # fmt: skip


# jitted once per shape: eager evaluation dispatches every primitive separately (slow)
_sbc = jax.jit(sbc, static_argnames=("eps", "planarity_tol", "batch_size"))


def _l_hexagon_caps():
    """The L-prism with its two caps as single (non-convex, planar) hexagons: 8 faces."""
    cage = shapes.l_prism(quads=True)
    faces = [[0, 5, 4, 3, 2, 1], [6, 7, 8, 9, 10, 11]] + np.asarray(cage.quads)[4:].tolist()
    return np.asarray(cage.vertices), pad_faces(faces)


def _mvc_2d(p, x):
    """Floater's 2D mean value coordinates of x in polygon p (numpy, tan of half angles)."""
    e = p - x
    d = np.linalg.norm(e, axis=1)
    k = len(p)
    t = np.zeros(k)
    for i in range(k):
        a, b = e[i], e[(i + 1) % k]
        ang = np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)
        t[i] = np.tan(ang / 2)
    w = (np.roll(t, 1) + t) / d
    return w / w.sum()


def test_regression_values():
    cube = shapes.cube(quads=True)
    w = _sbc(np.array([[0.2, -0.1, 0.4]]), cube.vertices, cube.quads)
    np.testing.assert_allclose(w[0], SBC_CUBE_REF, atol=1e-11)
    b = cj.bind(np.array([[0.2, -0.1, 0.4]]), cube, method="sbc")
    np.testing.assert_allclose(b.weights[0], SBC_CUBE_REF, atol=1e-11)


def test_equals_mvc_on_triangles(l_prism):
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.5, 2.5, (60, 3))  # inside and outside
    w = _sbc(x, l_prism.vertices, l_prism.triangles)
    np.testing.assert_allclose(w, mvc(x, l_prism.vertices, l_prism.triangles), atol=1e-11)


def test_reproduction_partition_mixed_polygons():
    v, faces = _l_hexagon_caps()
    rng = np.random.default_rng(1)
    x = np.concatenate([random_inside_l(rng, 40), rng.uniform(-1, 3, (40, 3))])
    w = _sbc(x, v, faces)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(w @ v, x, atol=1e-11)
    # a list of index sequences is the same input as the faces array
    as_list = [[int(i) for i in f if i >= 0] for f in faces]
    np.testing.assert_array_equal(pad_faces(as_list), faces)
    # splitting a planar hexagon cap into two planar quads changes nothing on the other cap's
    # side only approximately: SBC depends on the face partition, but both are valid coordinates
    quads = shapes.l_prism(quads=True)
    wq = _sbc(x, quads.vertices, quads.quads)
    np.testing.assert_allclose(wq @ v, x, atol=1e-11)
    assert np.abs(wq - w).max() > 1e-4


def test_mixed_triangles_and_quads_bind():
    """A cube with one side split into two triangles: bind uses the Cage's triangles and quads."""
    cube = shapes.cube(quads=True)
    q = np.asarray(cube.quads)
    tris = np.array([q[0, [0, 1, 2]], q[0, [0, 2, 3]]])
    cage = cj.Cage(cube.vertices, tris, q[1:])
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.9, 0.9, (30, 3))
    b = cj.bind(x, cage, method="sbc")
    np.testing.assert_allclose(b.deform(cage.vertices), x, atol=1e-12)
    assert np.all(b.weights > 0)  # convex cage


def test_lagrange_edges_and_faces():
    v, faces = _l_hexagon_caps()
    np.testing.assert_allclose(_sbc(v, v, faces), np.eye(len(v)), atol=1e-14)
    rng = np.random.default_rng(3)
    # on edges: linear interpolation
    polygons = [[int(i) for i in f if i >= 0] for f in faces]
    edges = [(f[i], f[(i + 1) % len(f)]) for f in polygons for i in range(len(f))]
    s = rng.random(len(edges))
    pts = np.array([(1 - t) * v[a] + t * v[b] for (a, b), t in zip(edges, s, strict=True)])
    expected = np.zeros((len(edges), len(v)))
    for r, ((a, b), t) in enumerate(zip(edges, s, strict=True)):
        expected[r, a] += 1 - t
        expected[r, b] += t
    np.testing.assert_allclose(_sbc(pts, v, faces), expected, atol=1e-12)
    # on faces: the 2D mean value coordinates of the polygon (incl. the non-convex hexagon)
    pts = np.array([[0.3, 0.6, 0.0], [1.5, 0.5, 1.0], [0.6, 1.6, 1.0], [1.4, 0.0, 0.7], [0.0, 1.2, 0.4]])
    face_of = [0, 1, 1, 2, 7]
    w = _sbc(pts, v, faces)
    for r, fi in enumerate(face_of):
        f = polygons[fi]
        p = v[f]
        normal = np.cross(p[1] - p[0], p[2] - p[0])
        keep = np.argsort(np.abs(normal))[:2]  # project on the two other axes
        expected = np.zeros(len(v))
        expected[f] = _mvc_2d(p[:, keep], pts[r, keep])
        np.testing.assert_allclose(w[r], expected, atol=1e-12)
        # approaching from inside converges to the face values
        inward = -normal / np.linalg.norm(normal)
        for h in (1e-4, 1e-8):
            near = _sbc((pts[r] + h * inward)[None], v, faces)[0]
            np.testing.assert_allclose(near, w[r], atol=50 * h)


def test_in_plane_of_face_outside_it():
    """Points inside the L on the planes of its inner faces (x = 1, y = 1) are regular points."""
    v, faces = _l_hexagon_caps()
    x = np.array([[1.0, 0.5, 0.5], [0.5, 1.0, 0.5], [1.0, 1.0 - 1e-9, 0.5], [0.5, 1.0 + 1e-13, 0.3]])
    w = _sbc(x, v, faces)
    np.testing.assert_allclose(w @ v, x, atol=1e-8)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)


def test_non_planar_face_errors():
    cube = shapes.cube(quads=True)
    v = np.asarray(cube.vertices).copy()
    v[7] += [0.0, 0.0, 0.01]  # lifts vertex 7 out of the plane z = 1 of face 5 only
    with pytest.raises(NonPlanarFaceError, match=r"face 5 \[1, 5, 7, 3\] is not planar.*0\.00072"):
        sbc(np.zeros((1, 3)), v, cube.quads)
    with pytest.raises(ValueError, match="face 5"):
        cj.bind(np.zeros((1, 3)), cj.Cage(v, None, cube.quads), method="sbc")
    # a loose tolerance accepts it
    check_faces(v, np.asarray(cube.quads), 1e-2)
    with pytest.raises(ValueError, match="at least 3"):
        sbc(np.zeros((1, 3)), v, [[0, 1, 2, 3], [0, 1]])
    with pytest.raises(ValueError, match="padding"):
        sbc(np.zeros((1, 3)), v, np.array([[0, -1, 1, 2]]))


@pytest.mark.slow
def test_float32_and_jit_vmap():
    v, faces = _l_hexagon_caps()
    rng = np.random.default_rng(4)
    x = random_inside_l(rng, 50)
    w64 = _sbc(x, v, faces)
    w = _sbc(jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32), faces)
    assert w.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(w, np.float64) @ v, x, atol=1e-5 * 3)
    np.testing.assert_allclose(w, w64, atol=2e-5)
    v32 = jnp.asarray(v, jnp.float32)
    np.testing.assert_allclose(_sbc(v32, v32, faces), np.eye(len(v)), atol=1e-6)
    jitted = jax.jit(sbc)(x, v, faces)
    np.testing.assert_allclose(jitted, w64, atol=1e-13)
    per_point = jax.vmap(lambda p: _sbc(p[None], v, faces)[0])(x[:10])
    np.testing.assert_allclose(per_point, w64[:10], atol=1e-13)
    np.testing.assert_allclose(_sbc(x, v, faces, batch_size=7), w64, atol=1e-13)


@pytest.mark.slow
def test_gradients():
    v, faces = _l_hexagon_caps()
    rng = np.random.default_rng(5)
    x = random_inside_l(rng, 3)
    check_grads(lambda p: _sbc(p, v, faces), (x,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
    check_grads(lambda c: _sbc(x, c, faces, planarity_tol=None), (v,), order=1, modes=("rev",),
                atol=1e-6, rtol=1e-6)  # fmt: skip
    degenerate = np.array([v[3], 0.5 * (v[0] + v[1]), [0.3, 0.6, 0.0], [1.0, 0.5, 0.5], [3.0, 0.2, 0.5]])
    jac_x = jax.jacfwd(lambda p: _sbc(p, v, faces))(degenerate)
    jac_v = jax.jacrev(lambda c: _sbc(degenerate, c, faces, planarity_tol=None))(v)
    assert np.all(np.isfinite(jac_x)) and np.all(np.isfinite(jac_v))


def test_registry_properties():
    props = cj.get_method("sbc").properties
    assert props.faces == "polygons" and props.lagrange and props.exterior and props.closed_form


@pytest.mark.slow
def test_jitted_gradients_match_finite_differences(l_prism):
    """Regression: XLA:CPU miscompiled the differentiated atan series under jit (MVC and SBC)."""
    x = np.array([[0.3, 0.4, 0.6], [1.5, 0.2, 0.3]])
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    check_grads(jax.jit(lambda p: mvc(p, v, t)), (x,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
