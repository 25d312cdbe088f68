import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_l
from jax.test_util import check_grads
from test_sbc import SPOT_QUADS, far_points, far_tolerance

import cagejax as cj
from cagejax import shapes
from cagejax.coordinates import mvc, qmvc

_qmvc = jax.jit(qmvc, static_argnames=("n_samples", "eps", "batch_size"))


def _bent_box():
    """A box cage with 6 quads whose vertices are moved so that every quad is non-planar."""
    box = shapes.box(divisions=(1, 1, 1), quads=True)
    v = np.asarray(box.vertices).copy()
    v += 0.2 * np.random.default_rng(11).uniform(-1, 1, v.shape)
    return v, np.asarray(box.quads)


def _numpy_mvc(x, v, tris):
    """Mean-vector MVC (docs/formulas.md §1.2) in plain numpy, for the oracle's large meshes."""
    e = v[tris] - x
    normals = [np.cross(e[:, (k + 1) % 3], e[:, (k + 2) % 3]) for k in range(3)]
    lens = [np.linalg.norm(n, axis=1) for n in normals]
    dots = [np.einsum("ij,ij->i", e[:, (k + 1) % 3], e[:, (k + 2) % 3]) for k in range(3)]
    theta = [np.arctan2(lens[k], dots[k]) for k in range(3)]
    m = sum(0.5 * (theta[k] / lens[k])[:, None] * normals[k] for k in range(3))
    det = np.einsum("ij,ij->i", e[:, 0], normals[0])
    w = np.zeros(len(v))
    for k in range(3):
        np.add.at(w, tris[:, k], np.einsum("ij,ij->i", normals[k], m) / det)
    return w / w.sum()


def tessellated_oracle(x, v, tris, quads, n_tess):
    """MVC of the bilinear patches tessellated into `n_tess^2` sub-quads (2 triangles each),
    sub-vertex weights distributed to the quad corners bilinearly (Thiery et al. 2018, Sec. 5):
    converges to the exact MVC integral over the bilinear patches."""
    verts, faces, spread = [v], [np.asarray(tris).reshape(-1, 3)], [np.eye(len(v))]
    offset = len(v)
    s = np.linspace(0.0, 1.0, n_tess + 1)
    uu, vv = (a.ravel() for a in np.meshgrid(s, s, indexing="ij"))
    b = np.stack([(1 - uu) * (1 - vv), uu * (1 - vv), uu * vv, (1 - uu) * vv], axis=1)
    idx = np.arange((n_tess + 1) ** 2).reshape(n_tess + 1, n_tess + 1)
    a0, a1, a2, a3 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    for q in quads:
        verts.append(b @ v[q])
        sp = np.zeros((len(b), len(v)))
        for k in range(4):
            sp[:, q[k]] += b[:, k]
        spread.append(sp)
        faces += [offset + np.stack([a0, a1, a2], 1), offset + np.stack([a0, a2, a3], 1)]
        offset += len(b)
    vv_, ff, sp = np.concatenate(verts), np.concatenate(faces), np.concatenate(spread)
    return np.stack([_numpy_mvc(p, vv_, ff) for p in x]) @ sp


def test_reproduction_and_partition_non_planar():
    v, q = _bent_box()
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-0.6, 0.6, (30, 3)), rng.uniform(-3, 3, (30, 3))])
    w = _qmvc(x, v, None, q)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(w @ v, x, atol=1e-11)
    assert np.all(w[:30] > 0)  # this bent box is still convex enough


@pytest.mark.slow
def test_agrees_with_tessellated_mvc_oracle():
    v, q = _bent_box()
    x = np.random.default_rng(1).uniform(-0.6, 0.6, (10, 3))
    oracle = tessellated_oracle(x, v, np.zeros((0, 3), int), q, 24)
    err4 = np.abs(_qmvc(x, v, None, q) - oracle).max()
    err16 = np.abs(_qmvc(x, v, None, q, n_samples=16) - oracle).max()
    split = np.abs(mvc(x, v, np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])) - oracle).max()
    # measured: 1.2e-3 (paper's n = 4), 1.1e-4 (n = 16), splitting quads into triangles 4e-2
    assert err4 < 3e-3
    assert err16 < 3e-4
    assert split > 10 * err4


def test_equals_mvc_on_triangles(l_prism):
    x = np.random.default_rng(2).uniform(-0.5, 2.5, (30, 3))
    w = _qmvc(x, l_prism.vertices, l_prism.triangles, None)
    np.testing.assert_allclose(w, mvc(x, l_prism.vertices, l_prism.triangles), atol=1e-12)


@pytest.mark.slow
def test_lagrange_bilinear_on_patches_and_continuity():
    v, q = _bent_box()
    np.testing.assert_allclose(_qmvc(v, v, None, q), np.eye(len(v)), atol=1e-14)
    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 1, (len(q), 2))
    uv[0] = [0.0, 0.3]  # on an edge
    uv[1] = [0.5, 1.0]
    u, s = uv[:, 0], uv[:, 1]
    b = np.stack([(1 - u) * (1 - s), u * (1 - s), u * s, (1 - u) * s], axis=1)
    pts = np.einsum("qk,qkd->qd", b, v[q])
    expected = np.zeros((len(q), len(v)))
    np.add.at(expected, (np.arange(len(q))[:, None], q), b)
    w = _qmvc(pts, v, None, q)
    np.testing.assert_allclose(w, expected, atol=1e-12)
    # approaching the patches from the inside (towards the centroid) converges to them
    inward = v.mean(0) - pts
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    for h in (1e-3, 1e-6):
        near = _qmvc(pts + h * inward, v, None, q)
        np.testing.assert_allclose(near, expected, atol=200 * h)


def test_planar_quads_in_plane_outside(l_prism):
    """Points inside the L on the planes of its inner faces (x = 1, y = 1) are regular points;
    points on the planar quads get bilinear weights (inverse bilinear map)."""
    lq = shapes.l_prism(quads=True)
    v, q = np.asarray(lq.vertices), np.asarray(lq.quads)
    x = np.array([[1.0, 0.5, 0.5], [0.5, 1.0, 0.5], [1.0, 1.0 - 1e-9, 0.5], [0.5, 1.0 + 1e-13, 0.3],
                  [1.5, 0.0, 0.25], [1.2, 0.7, 1.0]])  # fmt: skip
    w = _qmvc(x, v, None, q)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w @ v, x, atol=1e-8)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    # (1.5, 0, 0.25) on side quad [0, 1, 7, 6] at (u, v) = (0.75, 0.25)
    expected = np.zeros(12)
    expected[[0, 1, 7, 6]] = [0.25 * 0.75, 0.75 * 0.75, 0.75 * 0.25, 0.25 * 0.25]
    np.testing.assert_allclose(w[4], expected, atol=1e-12)


@pytest.mark.slow
def test_mixed_tri_quad_bind():
    v, q = _bent_box()
    tris = np.array([q[0, [0, 1, 2]], q[0, [0, 2, 3]]])
    cage = cj.Cage(v, tris, q[1:])
    x = np.random.default_rng(4).uniform(-0.5, 0.5, (20, 3))
    b = cj.bind(x, cage, method="qmvc")
    np.testing.assert_allclose(b.deform(v), x, atol=1e-12)
    np.testing.assert_allclose(b.weights, _qmvc(x, v, tris, q[1:]), atol=1e-13)
    props = cj.get_method("qmvc").properties
    assert props.faces == "tri-quad" and props.lagrange and props.linear_precision


@pytest.mark.slow
def test_float32_and_batching():
    v, q = _bent_box()
    x = np.random.default_rng(5).uniform(-0.6, 0.6, (40, 3))
    w64 = _qmvc(x, v, None, q)
    w = _qmvc(jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32), None, q)
    assert w.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(w, np.float64) @ v, x, atol=1e-5 * 4)
    np.testing.assert_allclose(w, w64, atol=1e-4)
    v32 = jnp.asarray(v, jnp.float32)
    np.testing.assert_allclose(_qmvc(v32, v32, None, q), np.eye(len(v)), atol=1e-6)
    np.testing.assert_allclose(_qmvc(x, v, None, q, batch_size=7), w64, atol=1e-13)


@pytest.mark.slow
def test_gradients():
    v, q = _bent_box()
    x = np.random.default_rng(6).uniform(-0.5, 0.5, (2, 3))
    check_grads(lambda p: _qmvc(p, v, None, q), (x,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    degenerate = np.array([v[3], 0.5 * (v[0] + v[1]), 0.25 * v[q[2]].sum(0), [5.0, 0.1, 0.2]])
    # a random projection of the weights: a NaN or Inf anywhere in the Jacobian reaches the
    # gradient (one reverse pass; forward-mode Jacobians of this kernel take minutes to compile)
    probe = np.random.default_rng(7).normal(size=(len(degenerate), len(v)))
    grad = jax.grad(lambda p: jnp.vdot(probe, _qmvc(p, v, None, q)))(degenerate)
    assert np.all(np.isfinite(grad))


@pytest.mark.slow
def test_gradients_cage_vertices():
    v, q = _bent_box()
    x = np.random.default_rng(6).uniform(-0.5, 0.5, (2, 3))
    check_grads(lambda c: _qmvc(x, c, None, q), (v,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    degenerate = np.array([v[3], 0.5 * (v[0] + v[1]), 0.25 * v[q[2]].sum(0), [5.0, 0.1, 0.2]])
    probe = np.random.default_rng(8).normal(size=(len(degenerate), len(v)))
    grad = jax.grad(lambda c: jnp.vdot(probe, _qmvc(degenerate, c, None, q)))(v)
    assert np.all(np.isfinite(grad))


def test_errors():
    v, q = _bent_box()
    with pytest.raises(ValueError, match="at least one"):
        qmvc(np.zeros((1, 3)), v, None, None)
    with pytest.raises(ValueError, match="n_samples"):
        qmvc(np.zeros((1, 3)), v, None, q, n_samples=0)


@pytest.mark.slow
def test_l_prism_quads_interior(l_prism):
    lq = shapes.l_prism(quads=True)
    x = random_inside_l(np.random.default_rng(7), 10)
    oracle = tessellated_oracle(x, np.asarray(lq.vertices), np.zeros((0, 3), int), np.asarray(lq.quads), 24)
    assert np.abs(_qmvc(x, lq.vertices, None, lq.quads) - oracle).max() < 1e-2


# ---- far points (issue #13) -------------------------------------------------------------------


@pytest.fixture(scope="module")
def spot_quads():
    cage = cj.load_cage(SPOT_QUADS)
    return np.asarray(cage.vertices), np.asarray(cage.quads)


@pytest.mark.slow
def test_far_points_keep_relative_accuracy(spot_quads):
    """Spot's 66-quad cage, 1e2..1e6 diagonals away (issue: reproduction 3.7e-6 at 1e3, 4.4e-3
    at 1e4, 4.4 at 1e5 before); reproduction is exact by construction, so it checks the mean
    vectors and the null-space decomposition. Triangles go through `mvc` (its own far test)."""
    v, q = spot_quads
    x, dist, diag = far_points(v)
    w = np.asarray(_qmvc(x, v, None, q))
    assert np.all(np.abs(w @ v - x).max(1) / (dist * diag) < far_tolerance(dist))
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-14 * 1e6)


@pytest.mark.slow
def test_far_points_tri_cage(spot):
    """A triangle cage (qmvc is `mvc` there), 1e2..1e6 diagonals away."""
    v, t = np.asarray(spot[1].vertices), np.asarray(spot[1].triangles)
    x, dist, diag = far_points(v)  # the directions of `mvc`'s far test, and its tolerance (its
    # floor is direction dependent: 1.9e-9 at 1e5 and 6.8e-9 at 1e6 seen with seed 2)
    w = np.asarray(_qmvc(x, v, t, None))
    assert np.all(np.abs(w @ v - x).max(1) / (dist * diag) < np.where(dist <= 1e5, 1e-9, 1e-8))


@pytest.mark.slow
def test_far_points_float32_and_gradients(spot_quads):
    v, q = spot_quads
    x, dist, diag = far_points(v, n_dirs=1)
    x32, v32 = jnp.asarray(x[1:2], jnp.float32), jnp.asarray(v, jnp.float32)
    w32 = np.asarray(_qmvc(x32, v32, None, q), np.float64)
    assert np.all(np.isfinite(w32))
    assert np.abs(w32 @ v - x[1]).max() / (1e3 * diag) < 5e-3
    g = jax.grad(lambda p: jnp.sum(_qmvc(p, v, None, q) @ v[:, 0] ** 2))(x[[0, 4]])  # 1e2 and 1e6
    assert np.all(np.isfinite(np.asarray(g)))
