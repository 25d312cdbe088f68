import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_box, random_inside_l
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax.coordinates import mvc

# docs/formulas.md §13: cube [-1, 1]^3 at x = (0.2, -0.1, 0.4)
MVC_CUBE_REF = [0.101804993351, 0.168625239959, 0.050858960695, 0.078710805995,
                0.094040840424, 0.185528926265, 0.053295205530, 0.267135027781]  # fmt: skip


def _cages():
    return {"cube": shapes.cube(), "l_prism": shapes.l_prism(), "box": shapes.box(divisions=(2, 1, 3)),
            "sphere": shapes.icosphere(1)}  # fmt: skip


def test_regression_values(cube):
    w = mvc(np.array([[0.2, -0.1, 0.4]]), cube.vertices, cube.triangles)
    np.testing.assert_allclose(w[0], MVC_CUBE_REF, atol=1e-11)


def _ju_reference(x, v, tris, eps=1e-12):
    """Ju et al. 2005 Fig. 4 (the angle/sine formulation), a second, independent formulation."""
    d = np.linalg.norm(v - x, axis=1)
    u = (v - x) / d[:, None]
    w = np.zeros(len(v))
    for t in tris:
        l = np.array([np.linalg.norm(u[t[(i + 1) % 3]] - u[t[(i - 1) % 3]]) for i in range(3)])
        th = 2 * np.arcsin(np.clip(l / 2, -1, 1))
        h = th.sum() / 2
        c = np.array([2 * np.sin(h) * np.sin(h - th[i]) / (np.sin(th[(i + 1) % 3]) * np.sin(th[(i - 1) % 3])) - 1
                      for i in range(3)])  # fmt: skip
        s = np.sign(np.linalg.det(u[t])) * np.sqrt(np.maximum(1 - c**2, 0))
        if np.any(np.abs(s) <= eps):
            continue
        for i in range(3):
            ip, im = (i + 1) % 3, (i - 1) % 3
            w[t[i]] += (th[i] - c[ip] * th[im] - c[im] * th[ip]) / (d[t[i]] * np.sin(th[ip]) * s[im])
    return w / w.sum()


@pytest.mark.parametrize("name", ["cube", "l_prism", "sphere"])
def test_agrees_with_ju_formulation(name):
    cage = _cages()[name]
    rng = np.random.default_rng(1)
    lo, hi = np.min(np.asarray(cage.vertices), 0), np.max(np.asarray(cage.vertices), 0)
    x = random_inside_box(rng, lo, hi, 12) if name != "l_prism" else random_inside_l(rng, 12)
    w = mvc(x, cage.vertices, cage.triangles)
    ref = np.stack([_ju_reference(p, np.asarray(cage.vertices), np.asarray(cage.triangles)) for p in x])
    np.testing.assert_allclose(w, ref, atol=1e-10)


@pytest.mark.parametrize("name", ["cube", "l_prism", "box", "sphere"])
def test_reproduction_and_partition_inside_and_outside(name):
    cage = _cages()[name]
    rng = np.random.default_rng(0)
    lo, hi = np.min(np.asarray(cage.vertices), 0), np.max(np.asarray(cage.vertices), 0)
    span = hi - lo
    x = lo - 0.5 * span + 2 * span * rng.random((200, 3))  # many outside, some inside
    w = mvc(x, cage.vertices, cage.triangles)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-11)
    np.testing.assert_allclose(w @ cage.vertices, x, atol=1e-10 * np.linalg.norm(span))


@pytest.mark.slow
def test_positive_inside_convex_and_negative_in_l(cube, l_prism):
    rng = np.random.default_rng(2)
    w = mvc(random_inside_box(rng, -1, 1, 100), cube.vertices, cube.triangles)
    assert np.all(w > 0)
    # docs/formulas.md §13: MVC is negative at (1.7, 0.4, 0.3) in the L-prism, min at vertex 10
    w = mvc(np.array([[1.7, 0.4, 0.3]]), l_prism.vertices, l_prism.triangles)[0]
    assert np.argmin(w) == 10
    np.testing.assert_allclose(w.min(), -0.0012483, atol=2e-6)


@pytest.mark.parametrize("name", ["cube", "l_prism", "sphere"])
def test_lagrange_and_linear_on_faces_and_edges(name):
    cage = _cages()[name]
    v, t = np.asarray(cage.vertices), np.asarray(cage.triangles)
    w = mvc(v, v, t)
    np.testing.assert_allclose(w, np.eye(len(v)), atol=1e-14)
    rng = np.random.default_rng(3)
    b = rng.dirichlet(np.ones(3), size=len(t))
    on_face = np.einsum("tk,tkd->td", b, v[t])
    w = mvc(on_face, v, t)
    expected = np.zeros((len(t), len(v)))
    np.add.at(expected, (np.arange(len(t))[:, None], t), b)
    np.testing.assert_allclose(w, expected, atol=1e-12)
    s = rng.random(len(t))
    on_edge = s[:, None] * v[t[:, 0]] + (1 - s[:, None]) * v[t[:, 1]]
    w = mvc(on_edge, v, t)
    expected = np.zeros((len(t), len(v)))
    np.add.at(expected, (np.arange(len(t)), t[:, 0]), s)
    np.add.at(expected, (np.arange(len(t)), t[:, 1]), 1 - s)
    np.testing.assert_allclose(w, expected, atol=1e-12)


def test_near_cage_is_continuous(cube):
    """Approaching a face, an edge and a vertex from inside converges to the boundary values."""
    v, t = cube.vertices, cube.triangles
    targets = np.array([[0.3, -0.2, 1.0], [1.0, 0.25, 1.0], [1.0, 1.0, 1.0]])
    inward = -np.sign(targets) * np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1]]) / np.sqrt([[1], [2], [3]])
    at = mvc(targets, v, t)
    for h in [1e-3, 1e-6, 1e-9, 1e-12]:
        w = mvc(targets + h * inward, v, t)
        np.testing.assert_allclose(w, at, atol=20 * h + 1e-10)


def test_in_plane_of_face_outside_it(l_prism):
    """Points inside the L on the planes of the inner faces (x = 1, y = 1) are regular points."""
    x = np.array([[1.0, 0.5, 0.5], [0.5, 1.0, 0.5], [1.0, 1.0 - 1e-9, 0.5], [0.5, 1.0 + 1e-13, 0.3]])
    w = mvc(x, l_prism.vertices, l_prism.triangles)
    np.testing.assert_allclose(w @ l_prism.vertices, x, atol=1e-8)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)


def test_scale_invariance(l_prism):
    """Tolerances are relative: the same configuration at scale 1e-6 and 1e6 gives the same weights."""
    rng = np.random.default_rng(4)
    x = np.concatenate([random_inside_l(rng, 20), l_prism.vertices[:3], [[1.0, 0.5, 0.5]]])
    w = mvc(x, l_prism.vertices, l_prism.triangles)
    for s in [1e-6, 1e6]:
        ws = mvc(s * x + 3 * s, s * l_prism.vertices + 3 * s, l_prism.triangles)
        np.testing.assert_allclose(ws, w, atol=1e-9)


def test_rigid_and_affine_invariance(l_prism):
    rng = np.random.default_rng(5)
    x = random_inside_l(rng, 30)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a = q @ np.diag([1.0, 2.0, 0.5])
    w = mvc(x, l_prism.vertices, l_prism.triangles)
    w2 = mvc(x @ q.T + 1.0, l_prism.vertices @ q.T + 1.0, l_prism.triangles)
    np.testing.assert_allclose(w2, w, atol=1e-12)
    # MVC are not affine invariant: a non-uniform scale changes them
    w3 = mvc(x @ a.T, l_prism.vertices @ a.T, l_prism.triangles)
    assert np.abs(w3 - w).max() > 1e-3


@pytest.mark.slow
def test_batch_size_and_jit_vmap(spot):
    mesh, cage = spot
    p = mesh.vertices[:500]
    full = mvc(p, cage.vertices, cage.triangles, batch_size=1000)
    chunked = mvc(p, cage.vertices, cage.triangles, batch_size=37)
    np.testing.assert_allclose(chunked, full, atol=1e-10)
    jitted = jax.jit(mvc)(p, cage.vertices, cage.triangles)
    np.testing.assert_allclose(jitted, full, atol=1e-10)
    per_point = jax.vmap(lambda q: mvc(q[None], cage.vertices, cage.triangles)[0])(p[:50])
    np.testing.assert_allclose(per_point, full[:50], atol=1e-10)


@pytest.mark.slow
def test_float32(spot):
    mesh, cage = spot
    p = jnp.asarray(mesh.vertices[:300], dtype=jnp.float32)
    w = mvc(p, jnp.asarray(cage.vertices, jnp.float32), cage.triangles)
    assert w.dtype == jnp.float32
    assert np.all(np.isfinite(w))
    diag = cage.diagonal()
    np.testing.assert_allclose(np.asarray(w, np.float64) @ np.asarray(cage.vertices), mesh.vertices[:300],
                               atol=1e-5 * diag)  # fmt: skip
    v32 = jnp.asarray(cage.vertices, jnp.float32)
    np.testing.assert_allclose(mvc(v32, v32, cage.triangles), np.eye(cage.n_vertices), atol=1e-6)


@pytest.mark.slow
def test_gradients_match_finite_differences(l_prism):
    rng = np.random.default_rng(6)
    x = random_inside_l(rng, 4)
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    check_grads(lambda p: mvc(p, v, t), (x,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
    check_grads(lambda c: mvc(x, c, t), (v,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


@pytest.mark.slow
def test_gradients_finite_at_degenerate_points(cube):
    v, t = np.asarray(cube.vertices), cube.triangles
    x = np.array([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0], [0.3, 0.2, 1.0], [1.0, 1.0 + 1e-14, 0.5],
                  [2.0, 0.0, 1.0], [1.5, 1.5, 1.5]])  # fmt: skip
    jac_x = jax.jacfwd(lambda p: mvc(p, v, t))(x)
    jac_v = jax.jacrev(lambda c: mvc(x, c, t))(v)
    assert np.all(np.isfinite(jac_x)) and np.all(np.isfinite(jac_v))


def test_gradient_on_face_is_that_of_barycentric_coordinates(cube):
    """On a face MVC reduce to the face's barycentric coordinates; tangential derivatives agree."""
    v, t = np.asarray(cube.vertices), cube.triangles
    x = np.array([0.3, 0.2, 1.0])
    tangent = np.array([1.0, 0.5, 0.0])
    _, jvp = jax.jvp(lambda p: mvc(p[None], v, t)[0], (x,), (tangent,))
    h = 1e-6
    fd = (mvc((x + h * tangent)[None], v, t)[0] - mvc((x - h * tangent)[None], v, t)[0]) / (2 * h)
    np.testing.assert_allclose(jvp, fd, atol=1e-8)


@pytest.mark.slow
def test_bind_deform_matches_function(spot):
    mesh, cage = spot
    b = cj.bind(mesh.vertices, cage, method="mvc", chunk_size=1000)
    np.testing.assert_allclose(b.weights, mvc(mesh.vertices, cage.vertices, cage.triangles), atol=1e-10)
    np.testing.assert_allclose(b.deform(cage.vertices), mesh.vertices, atol=1e-12)


_mvc_jit = jax.jit(mvc)
_L = shapes.l_prism()


def _l_point(u, v, w):
    """Map the unit cube onto the L-prism interior (three unit-cube blocks), 1e-3 off the boundary."""
    block = int(u * 3) % 3
    u = (u * 3) % 1.0
    offsets = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    return offsets[block] + 1e-3 + (1 - 2e-3) * np.array([u, v, w])


unit = st.floats(0.0, 1.0, exclude_max=True, allow_nan=False)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(u=unit, v=unit, w=unit)
def test_property_reproduction_in_l_prism(u, v, w):
    x = _l_point(u, v, w)[None]
    weights = np.asarray(_mvc_jit(x, _L.vertices, _L.triangles))
    np.testing.assert_allclose(weights.sum(), 1.0, atol=1e-12)
    np.testing.assert_allclose(weights @ np.asarray(_L.vertices), x, atol=1e-11)
    assert weights.min() > -0.05  # MVC may be slightly negative in the concave L, not wildly


def test_no_recompilation_for_cages_of_the_same_size():
    from cagejax._binding import _jitted_compute

    rng = np.random.default_rng(7)
    x = random_inside_l(rng, 50)
    compiled = _jitted_compute("mvc", (("batch_size", None), ("eps", None)))
    before = compiled._cache_size()
    for scale in (1.0, 1.5, 2.0):
        cj.bind(x * scale, _L.with_vertices(np.asarray(_L.vertices) * scale))
    assert compiled._cache_size() - before <= 1


def _integral_mvc(x, v, tris, n=10):
    """MVC from its integral form ``w_k = h int_t b_k / |xi - x|^4 dA`` (Floater et al. 2005),
    by collapsed Gauss quadrature: an independent reference for points far from every face
    (smooth integrand, no cancellation within a face)."""
    g, gw = np.polynomial.legendre.leggauss(n)
    g, gw = 0.5 * (g + 1), 0.5 * gw
    a, b = np.meshgrid(g, g, indexing="ij")
    b = b * (1 - a)
    weight = (np.outer(gw, gw) * (1 - a)).reshape(-1)
    bary = np.stack([1 - a - b, a, b], -1).reshape(-1, 3)
    w = np.zeros(len(v))
    for t in tris:
        p = v[t]
        r = bary @ p - x
        h2a = (p[0] - x) @ np.cross(p[1] - p[0], p[2] - p[0])
        density = h2a * weight / np.sum(r * r, axis=1) ** 2
        np.add.at(w, t, bary.T @ density)
    return w / w.sum()


@pytest.mark.parametrize("distance", [1e2, 1e3, 1e4, 1e5, 1e6])
def test_far_points_keep_relative_accuracy(distance, spot):
    """Points 1e2..1e6 diagonals away: reproduction relative to the distance, and the weights
    against the integral form (issue: 9e-6 at 1e3, 1.2e-2 at 1e4, 0.33 at 1e5 before). The
    floor is float64 rounding of the per-triangle terms, amplified by the cancellation between
    the front and back of the cage (about distance / diagonal): measured 1.5e-9 to 7.6e-9
    at 1e6 (1e-9 up to 1e5)."""
    cage = spot[1]
    v, t = np.asarray(cage.vertices), np.asarray(cage.triangles)
    diag = np.linalg.norm(v.max(0) - v.min(0))
    dirs = np.random.default_rng(0).normal(size=(4, 3))
    x = v.mean(0) + distance * diag * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    w = np.asarray(mvc(x, v, t))
    tol = 1e-9 if distance <= 1e5 else 1e-8
    assert np.abs(w @ v - x).max() / (distance * diag) < tol
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-15 * distance * 10)
    ref = np.stack([_integral_mvc(p, v, t) for p in x])
    assert np.abs(w - ref).max() / np.abs(ref).max() < tol


def test_small_angle_form_matches_mean_vector_form():
    """Where both apply (angles below the switch), the small-angle form equals the mean-vector
    form; continuity across the switch."""
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    t = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    for dist in (8.0, 12.0, 30.0):  # the largest triangle subtends ~SMALL_ANGLE near 12
        x = np.array([[dist, 0.4 * dist, -0.3 * dist]])
        w = np.asarray(mvc(x, v, t))[0]
        ref = _integral_mvc(x[0], v, t, n=24)
        np.testing.assert_allclose(w, ref, rtol=1e-11, atol=1e-11 * np.abs(ref).max())


@pytest.mark.slow
def test_far_points_float32_and_gradients(spot):
    cage = spot[1]
    v, t = np.asarray(cage.vertices), np.asarray(cage.triangles)
    diag = np.linalg.norm(v.max(0) - v.min(0))
    x = v.mean(0) + 1e3 * diag * np.array([[0.6, 0.0, 0.8]])
    w32 = np.asarray(mvc(jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32), t), np.float64)
    assert np.all(np.isfinite(w32))
    # float32 rounding times the same cancellation (~1e3): measured 1.5e-3 relative
    assert np.abs(w32 @ v - x).max() / (1e3 * diag) < 5e-3
    g = jax.grad(lambda p: jnp.sum(mvc(p, v, t) @ v[:, 0] ** 2))(x)
    assert np.all(np.isfinite(np.asarray(g)))


def test_float32_near_the_cage(spot):
    """float32 against float64 at 0.023 diagonals inside the Spot cage (issue: weight errors up
    to 0.032, 3.2e-3 diagonals after moving one cage vertex by 0.1 diagonals). Moving any one
    vertex by 0.1 diagonals now moves every point within 1e-4 diagonals of its float64 image
    (measured 5.9e-5)."""
    cage = spot[1]
    v, t = np.asarray(cage.vertices), np.asarray(cage.triangles)
    diag = np.linalg.norm(v.max(0) - v.min(0))
    rng = np.random.default_rng(0)
    normal = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    f = rng.integers(0, len(t), 120)
    x = np.einsum("nk,nkd->nd", rng.dirichlet(np.ones(3), len(f)), v[t[f]]) - 0.023 * diag * normal[f]
    w64 = np.asarray(mvc(x, v, t))
    w32 = np.asarray(mvc(jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32), t), np.float64)
    assert 0.1 * np.abs(w32 - w64).max() < 1e-4
    assert np.abs(w32 @ v - x).max() / diag < 1e-5
