import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_l
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax.coordinates import mvc, pmvc
from cagejax.coordinates._pmvc import cube_map_directions

_pmvc = jax.jit(pmvc, static_argnames=("n_directions", "eps", "batch_size"))
N_DIR = 6 * 12 * 12


def test_direction_set_is_symmetric():
    dirs, omega = cube_map_directions(7)
    np.testing.assert_allclose(omega.sum(), 4 * np.pi, rtol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, rtol=1e-15)
    np.testing.assert_array_equal(dirs[49:98], -dirs[:49])  # side 1 mirrors side 0
    np.testing.assert_allclose(omega @ dirs, 0.0, atol=1e-15)


def test_positive_and_reproducing_in_non_convex_cage(l_prism):
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    x = np.concatenate([[[1.7, 0.4, 0.3]], random_inside_l(np.random.default_rng(0), 23)])
    w = _pmvc(x, v, t, n_directions=N_DIR)
    # docs/formulas.md §13: MVC is negative here (vertex 10), PMVC is not
    assert mvc(x[:1], v, t)[0, 10] < -1e-3
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-13)
    np.testing.assert_allclose(w @ v, x, atol=1e-12)  # symmetric directions: exact


@pytest.mark.slow
def test_equals_mvc_in_kernel_and_converges(l_prism):
    """In the kernel [0, 1]^2 x [0, 1] of the L-prism the whole cage is visible: PMVC = MVC up
    to the quadrature, whose error falls like 1/r^2 (measured: 6.1e-4, 1.5e-4, 3.8e-5 at
    r = 8, 16, 32 at the centre of the kernel)."""
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    x = np.random.default_rng(1).uniform(0.2, 0.8, (6, 3))
    ref = mvc(x, v, t)
    errs = [float(np.abs(_pmvc(x, v, t, n_directions=6 * r * r) - ref).max()) for r in (6, 12, 24)]
    assert errs[2] < 3e-4
    assert errs[1] < 0.5 * errs[0] and errs[2] < 0.5 * errs[1]


def test_interpolates_at_the_cage(cube):
    v, t = np.asarray(cube.vertices), np.asarray(cube.triangles)
    b = np.random.default_rng(2).dirichlet(np.ones(3), size=len(t))
    pts = np.concatenate([v, np.einsum("tk,tkd->td", b, v[t])])
    expected = np.zeros((len(pts), len(v)))
    expected[: len(v)] = np.eye(len(v))
    np.add.at(expected, (len(v) + np.arange(len(t))[:, None], t), b)
    np.testing.assert_allclose(_pmvc(pts, v, t, n_directions=N_DIR), expected, atol=1e-12)


def test_bind_and_float32(l_prism):
    x = random_inside_l(np.random.default_rng(3), 20)
    b = cj.bind(x, shapes.l_prism(quads=True), method="pmvc", n_directions=N_DIR)
    np.testing.assert_allclose(b.deform(l_prism.vertices), x, atol=1e-12)
    assert cj.get_method("pmvc").properties.positive
    v32 = jnp.asarray(l_prism.vertices, jnp.float32)
    w = _pmvc(jnp.asarray(x, jnp.float32), v32, l_prism.triangles, n_directions=N_DIR)
    assert w.dtype == jnp.float32 and np.all(np.asarray(w) >= 0)
    np.testing.assert_allclose(np.asarray(w, np.float64) @ np.asarray(l_prism.vertices), x, atol=1e-5 * 3)


@pytest.mark.slow
def test_gradients(cube):
    """In a convex cage no visibility event occurs: the discretized PMVC is smooth between the
    kinks of the hat functions, and its gradient matches finite differences."""
    v, t = np.asarray(cube.vertices), cube.triangles
    x = np.array([[0.21, -0.13, 0.37], [-0.4, 0.52, 0.11]])
    f = lambda p: _pmvc(p, v, t, n_directions=6 * 4 * 4)
    check_grads(f, (x,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)
    lq = shapes.l_prism()
    y = np.array([[1.7, 0.4, 0.3], [1.0, 0.5, 0.5], [1.0, 1.0, 1.0], [0.5, 0.5, 0.0]])
    jac = jax.jacfwd(lambda p: _pmvc(p, lq.vertices, lq.triangles, n_directions=6 * 4 * 4))(y)
    assert np.all(np.isfinite(jac))


def test_errors(cube):
    with pytest.raises(ValueError, match="n_directions"):
        pmvc(np.zeros((1, 3)), cube.vertices, cube.triangles, n_directions=3)


def test_refuses_points_outside_the_cage(cube, l_prism):
    from cagejax import OutsideCageError as PointsOutsideCageError

    v, t = np.asarray(cube.vertices), np.asarray(cube.triangles)
    inside = np.array([[0.1, 0.2, -0.3], [1.0, 0.0, 0.0], [1.0, 1.0, 1.0]])  # inside, on a face, at a vertex
    outside = np.array([[1.5, 0.0, 0.0], [0.0, 0.0, 1.0 + 1e-9]])
    with pytest.raises(PointsOutsideCageError, match=r"2 of 5 points are outside the cage \(points 3, 4;"):
        pmvc(np.concatenate([inside, outside]), v, t, n_directions=6 * 4 * 4)
    assert issubclass(PointsOutsideCageError, cj.CagejaxError)
    w = pmvc(inside, v, t, n_directions=6 * 4 * 4)  # on the cage is inside
    np.testing.assert_allclose(w @ v, inside, atol=1e-12)
    # bind checks on the host before the jitted compute; in the L's notch is outside
    with pytest.raises(PointsOutsideCageError, match="points 0"):
        cj.bind(np.array([[1.5, 1.5, 0.5], [0.5, 0.5, 0.5]]), l_prism, method="pmvc", n_directions=96)


def test_exterior_points_under_jit_are_not_flagged(cube):
    """What the docstring promises under an outer jit, where the host check cannot run."""
    v, t = np.asarray(cube.vertices), np.asarray(cube.triangles)
    x = np.array([[0.1, 0.2, -0.1], [3.0, 0.2, 0.1], [1.5, 1.5, 1.5], [0.0, 0.0, 30.0]])
    w = np.asarray(jax.jit(lambda p: pmvc(p, v, t, n_directions=N_DIR))(x))
    assert np.all(np.isfinite(w)) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), [1.0, 1.0, 1.0, 0.0], atol=1e-12)
    residual = np.linalg.norm(w @ v - x, axis=1) / np.linalg.norm(v.max(0) - v.min(0))
    assert residual[0] < 1e-12 and np.all(residual[1:] > 0.1)
