from decimal import Decimal, getcontext
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_l
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax._numerics import vcross, vdot
from cagejax.coordinates import mvc, sbc
from cagejax.coordinates._kernels import arc_scale, frame_offsets, view_frame
from cagejax.coordinates._mvc import SMALL_ANGLE
from cagejax.coordinates._sbc import (
    NonPlanarFaceError,
    check_faces,
    gnomonic,
    pad_faces,
    short_arc_mean_terms,
)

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


# ---- far points (issue #13) -------------------------------------------------------------------

SPOT_QUADS = Path(__file__).parent / "data" / "cagemodeler" / "spot_quad_cage.obj"
FAR = np.array([1e2, 1e3, 1e4, 1e5, 1e6])


def far_points(v, n_dirs=4, seed=0):
    """``n_dirs`` random directions at each distance of `FAR` (in bounding-box diagonals) from
    the cage centre: points ``(len(FAR) * n_dirs, 3)``, their distances, and the diagonal."""
    diag = np.linalg.norm(v.max(0) - v.min(0))
    dirs = np.random.default_rng(seed).normal(size=(n_dirs, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dist = np.repeat(FAR, n_dirs)
    return v.mean(0) + dist[:, None] * diag * np.tile(dirs, (len(FAR), 1)), dist, diag


def far_tolerance(dist):
    """Reproduction relative to the distance: float64 rounding of each face's terms, amplified
    by the cancellation between the front and back of the cage (about distance / diagonal),
    is about 2e-16 * distance here (measured up to 2.6e-9 at 1e6 on Spot, as for `mvc`)."""
    return np.where(dist <= 1e5, 1e-9, 5e-9)


def _decimal_sbc(x, v, faces, digits=45):
    """SBC as in the module docstring (unit vectors, arc angles, mean vector, tan(alpha / 2)) in
    `decimal` arithmetic: a reference for far points, where the float64 form of that formula
    loses about three digits per decade of distance. Arcs must be shorter than pi / 2."""
    getcontext().prec = digits
    one = Decimal(1)

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    def cross(a, b):
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    def atan2(s, c):  # halvings, then the Taylor series of atan
        assert c > 0
        t, scale = s / c, 1
        for _ in range(4):
            t, scale = t / (one + (one + t * t).sqrt()), 2 * scale
        total, term, k = Decimal(0), t, 0
        while abs(term) > Decimal(10) ** -digits:
            total, term, k = total + term / (2 * k + 1), -term * t * t, k + 1
        return scale * total

    x = [Decimal(float(c)) for c in x]
    w = [Decimal(0)] * len(v)
    for face in faces:
        face = [int(i) for i in face if i >= 0]
        k = len(face)
        e = [[Decimal(float(c)) - xc for c, xc in zip(v[i], x, strict=True)] for i in face]
        d = [dot(a, a).sqrt() for a in e]
        u = [[c / di for c in a] for a, di in zip(e, d, strict=True)]
        mean = [Decimal(0)] * 3
        for i in range(k):
            n = cross(u[i], u[(i + 1) % k])
            length = dot(n, n).sqrt()
            theta = atan2(length, dot(u[i], u[(i + 1) % k]))
            mean = [m + theta / 2 * c / length for m, c in zip(mean, n, strict=True)]
        mean_len = dot(mean, mean).sqrt()
        axis = [m / mean_len for m in mean]
        a = [cross(axis, ui) for ui in u]
        sin = [dot(ai, ai).sqrt() for ai in a]
        nxt = [(i + 1) % k for i in range(k)]
        tan = [dot(axis, cross(a[i], a[j])) / (sin[i] * sin[j] + dot(a[i], a[j])) for i, j in enumerate(nxt)]
        lt = [(tan[i - 1] + tan[i]) / sin[i] for i in range(k)]
        denom = sum(lt[i] * dot(axis, u[i]) for i in range(k))
        for i in range(k):
            w[face[i]] += mean_len * lt[i] / denom / d[i]
    total = sum(w)
    return np.array([float(wi / total) for wi in w])


@pytest.fixture(scope="module")
def spot_quads():
    cage = cj.load_cage(SPOT_QUADS)
    return np.asarray(cage.vertices), np.asarray(cage.quads)


def test_far_points_keep_relative_accuracy_quads(spot_quads):
    """Spot's 66-quad cage, 1e2..1e6 diagonals away (issue: reproduction 7.6e-6 at 1e3, 9.1e-3
    at 1e4, 14 at 1e5 before). Weights against the `decimal` reference: measured 5e-14 at 1e2,
    3e-12 at 1e4, 4e-10 at 1e6 (relative to the largest)."""
    v, q = spot_quads
    x, dist, diag = far_points(v)
    w = np.asarray(_sbc(x, v, q))
    assert np.all(np.abs(w @ v - x).max(1) / (dist * diag) < far_tolerance(dist))
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-14 * 1e6)
    for i in range(0, len(x), 9):  # 1e2, 1e4, 1e6 (two directions each, 4 per distance)
        ref = _decimal_sbc(x[i], v, q)
        assert np.abs(w[i] - ref).max() / np.abs(ref).max() < 2e-15 * dist[i]


@pytest.mark.slow
def test_far_points_keep_relative_accuracy_triangles(spot):
    """On triangles SBC is MVC: the 120-vertex Spot cage, 1e2..1e6 diagonals away, against `mvc`
    (issue: reproduction 1.1e-5 at 1e3 before)."""
    v, t = np.asarray(spot[1].vertices), np.asarray(spot[1].triangles)
    x, dist, diag = far_points(v, seed=1)
    w = np.asarray(_sbc(x, v, t))
    assert np.all(np.abs(w @ v - x).max(1) / (dist * diag) < far_tolerance(dist))
    ref = np.asarray(mvc(x, v, t))
    # both at their float64 floor: measured up to 2.1e-14 * distance (relative to the largest)
    assert np.all(np.abs(w - ref).max(1) / np.abs(ref).max(1) < 5e-14 * dist)


def test_short_arc_mean_vector_matches_arc_form():
    """Where both are accurate (a polygon seen under 0.02..0.08 rad), the short-arc terms sum to
    the mean vector of `arc_scale`; front and back (axis into and out of the polygon)."""
    rng = np.random.default_rng(3)
    angle = np.linspace(0, 2 * np.pi, 6, endpoint=False) + 0.2 * rng.random(6)
    poly = np.stack([np.cos(angle), np.sin(angle), 0.3 * rng.random(6)], 1) * (0.2 + rng.random((6, 1)))
    for x in (np.array([0.3, -0.2, 12.0]), np.array([1.0, 2.0, -30.0]), np.array([-4.0, 1.0, 20.0])):
        e = poly - x
        frame, d0 = view_frame(tuple(jnp.asarray(e[0])))
        ef = frame_offsets(frame, d0, tuple(jnp.asarray((poly - poly[0]).T)))
        ef_next = tuple(jnp.roll(c, -1) for c in ef)
        cross = vcross(ef, ef_next)
        scale, _, theta = arc_scale(cross, vdot(ef, ef_next))
        assert float(jnp.max(theta)) < SMALL_ANGLE
        ref = np.array([float(jnp.sum(scale * c)) for c in cross])
        y, tau = gnomonic(ef)
        terms = short_arc_mean_terms(y, tau, tuple(jnp.roll(c, -1) for c in y), jnp.roll(tau, -1), theta)
        got = np.array([float(jnp.sum(c)) for c in terms])
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.linalg.norm(ref))


@pytest.mark.slow
def test_far_points_float32_and_gradients(spot_quads):
    v, q = spot_quads
    x, dist, diag = far_points(v, n_dirs=1)
    w32 = np.asarray(_sbc(jnp.asarray(x[1:2], jnp.float32), jnp.asarray(v, jnp.float32), q), np.float64)
    assert np.all(np.isfinite(w32))
    # float32 rounding times the same cancellation (~1e3): measured 5e-4 relative
    assert np.abs(w32 @ v - x[1]).max() / (1e3 * diag) < 5e-3
    g = jax.grad(lambda p: jnp.sum(_sbc(p, v, q) @ v[:, 0] ** 2))(x[[0, 4]])  # 1e2 and 1e6
    assert np.all(np.isfinite(np.asarray(g)))
