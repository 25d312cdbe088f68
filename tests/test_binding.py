import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_box
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes


@pytest.fixture(scope="module")
def cube_binding():
    rng = np.random.default_rng(0)
    points = random_inside_box(rng, -1, 1, 64)
    return cj.bind(points, shapes.cube(), method="mvc")


def test_bind_chunked_equals_unchunked(spot):
    mesh, cage = spot
    a = cj.bind(mesh.vertices[:700], cage, chunk_size=256, progress=False)
    b = cj.bind(mesh.vertices[:700], cage, chunk_size=10_000)
    np.testing.assert_allclose(a.weights, b.weights, atol=1e-10)
    assert a.weights.shape == (700, 120)


def test_bind_accepts_tuple_and_validates():
    cube = shapes.cube()
    b = cj.bind(np.zeros((1, 3)), (np.asarray(cube.vertices), np.asarray(cube.triangles)))
    np.testing.assert_allclose(b.weights.sum(), 1.0)
    with pytest.raises(cj.CageError, match="inward"):
        cj.bind(np.zeros((1, 3)), (np.asarray(cube.vertices), np.asarray(cube.triangles)[:, ::-1]))


def test_bind_errors():
    cube = shapes.cube()
    with pytest.raises(KeyError, match="unknown coordinate method 'nope'.*mvc"):
        cj.bind(np.zeros((1, 3)), cube, method="nope")
    with pytest.raises(TypeError, match="unknown option.*colour"):
        cj.bind(np.zeros((1, 3)), cube, colour="red")
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        cj.bind(np.zeros((4, 2)), cube)
    with pytest.raises(ValueError, match="NaN"):
        cj.bind(np.array([[0.0, np.nan, 0.0]]), cube)
    with pytest.raises(TypeError, match="Cage"):
        cj.bind(np.zeros((1, 3)), "cube.obj")
    with pytest.raises(ValueError, match="chunk_size"):
        cj.bind(np.zeros((1, 3)), cube, chunk_size=0)


def test_deform_identity_batch_jit_vmap(cube_binding):
    b = cube_binding
    c = np.asarray(b.cage.vertices)
    np.testing.assert_allclose(b.deform(c), b.points, atol=1e-13)
    rng = np.random.default_rng(1)
    batch = c[None] + 0.1 * rng.normal(size=(5, 8, 3))
    out = b.deform(batch)
    assert out.shape == (5, 64, 3)
    np.testing.assert_allclose(out[2], b.weights @ batch[2], atol=1e-13)
    np.testing.assert_allclose(jax.jit(lambda bb, d: bb.deform(d))(b, batch), out, atol=1e-13)
    np.testing.assert_allclose(jax.vmap(b.deform)(batch), out, atol=1e-13)
    assert b.deform(batch.reshape(1, 5, 8, 3)).shape == (1, 5, 64, 3)
    with pytest.raises(cj.BindingError, match=r"\(\.\.\., 8, 3\)"):
        b.deform(c[:7])


def test_deform_gradient_wrt_deformed_cage(cube_binding):
    b = cube_binding
    c = np.asarray(b.cage.vertices) * 1.1
    check_grads(lambda d: jnp.sum(b.deform(d) ** 2), (c,), order=2, modes=("fwd", "rev"))
    # the batched path (one stacked product) has the same derivatives
    batch = np.stack([c, 0.9 * c, c + 0.05])
    check_grads(lambda d: jnp.sum(b.deform(d) ** 3), (batch,), order=2, modes=("fwd", "rev"))
    np.testing.assert_allclose(b.deform(batch[None])[0, 1], b.deform(batch[1]), atol=1e-13)


def test_bind_differentiable_wrt_rest_cage_and_points():
    cube = shapes.cube()
    x = np.array([[0.2, -0.1, 0.4], [0.5, 0.5, -0.3]])
    target = np.asarray(cube.vertices) * 1.3

    def loss(rest, pts):
        b = cj.bind(pts, cube.with_vertices(rest))
        return jnp.sum(b.deform(target) ** 2)

    check_grads(loss, (np.asarray(cube.vertices), x), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    g = jax.grad(loss)(np.asarray(cube.vertices), x)
    assert np.all(np.isfinite(g))


def test_float32_storage(cube_binding):
    b = cj.bind(np.asarray(cube_binding.points), cube_binding.cage, dtype="float32")
    assert b.weights.dtype == jnp.float32
    np.testing.assert_allclose(b.deform(b.cage.vertices), cube_binding.points, atol=1e-6)


def test_save_load_round_trip(tmp_path, cube_binding):
    path = tmp_path / "cube.binding"
    cube_binding.save(path)
    back = cj.load_binding(path, cage=shapes.cube())
    assert back.method == "mvc" and back.options == cube_binding.options
    np.testing.assert_array_equal(back.weights, cube_binding.weights)
    np.testing.assert_array_equal(back.points, cube_binding.points)
    with pytest.raises(cj.BindingError, match="does not match"):
        cj.load_binding(path, cage=shapes.cube(half_size=2.0))
    with pytest.raises(cj.BindingError, match="does not match"):
        cj.load_binding(path, cage=shapes.cube(quads=True))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(cj.BindingError, match="not a cagejax binding"):
        cj.load_binding(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", meta=np.array('{"format": "something"}'))
    with pytest.raises(cj.BindingError, match="not a cagejax binding"):
        cj.load_binding(tmp_path / "other.npz")


def test_methods_registry():
    table = cj.methods()
    assert "mvc" in table
    info = table["mvc"].describe()
    assert info["lagrange"] and info["linear_precision"] and info["closed_form"]
    with pytest.raises(ValueError, match="already registered"):
        cj.register(cj.Method("mvc", "", "", table["mvc"].properties, compute=lambda p, c: {}))


def test_lbs_forms_agree():
    rng = np.random.default_rng(2)
    points = rng.normal(size=(20, 3))
    weights = rng.dirichlet(np.ones(4), size=20)
    transforms = rng.normal(size=(4, 3, 4))
    m = cj.lbs_matrix(points, weights)
    assert m.shape == (20, 16)
    np.testing.assert_allclose(m @ cj.stack_transforms(transforms), cj.lbs_deform(points, weights, transforms),
                               atol=1e-12)  # fmt: skip
    expected = np.einsum("nh,hab,nb->na", weights, transforms[:, :, :3], points) + weights @ transforms[:, :, 3]
    np.testing.assert_allclose(cj.lbs_deform(points, weights, transforms), expected, atol=1e-12)
    handles = rng.normal(size=(4, 3))
    shift = rng.normal(size=(4, 3))
    np.testing.assert_allclose(cj.lbs_pose_translations(points, weights, handles, handles), points, atol=1e-12)
    np.testing.assert_allclose(
        cj.lbs_pose_translations(points, weights, handles, handles + shift),
        cj.lbs_deform(points, weights, cj.translation_transforms(shift)),
        atol=1e-12,
    )
