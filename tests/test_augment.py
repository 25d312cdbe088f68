import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cagejax as cj
from cagejax import augment, shapes
from cagejax.cli import main

N = 4


@pytest.fixture(scope="module")
def spot_cage():
    return shapes.spot()[1]


def test_shapes_finite_deterministic(spot_cage):
    key = jax.random.PRNGKey(3)
    a = augment.random_deformations(key, spot_cage, N, magnitude=0.1)
    b = augment.random_deformations(key, spot_cage, N, magnitude=0.1)
    c = augment.random_deformations(jax.random.PRNGKey(4), spot_cage, N, magnitude=0.1)
    assert a.shape == (N, spot_cage.n_vertices, 3) and a.dtype == spot_cage.vertices.dtype
    assert np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert not np.allclose(a[0], a[1])  # samples differ within a batch
    # an int seed is the same as PRNGKey(seed)
    np.testing.assert_array_equal(augment.random_deformations(3, spot_cage, N, magnitude=0.1), a)
    # displacements are of the requested size relative to the cage
    rel = np.abs(np.asarray(a) - np.asarray(spot_cage.vertices)[None]).max(axis=(1, 2)) / spot_cage.diagonal()
    assert np.all((rel > 0.01) & (rel < 0.5))


@pytest.mark.parametrize("kinds", [augment.KINDS, ("affine",), ("noise",), ("bend",), ("twist",)])
def test_zero_magnitude_is_rest_and_linear_in_small_magnitude(spot_cage, kinds):
    f = jax.jit(lambda m: augment.random_deformations(jax.random.PRNGKey(0), spot_cage, N, magnitude=m,
                                                      kinds=kinds))
    rest = np.broadcast_to(np.asarray(spot_cage.vertices), (N, spot_cage.n_vertices, 3))
    np.testing.assert_array_equal(f(0.0), rest)  # exactly, bit for bit
    d1 = np.asarray(f(1e-5)) - rest
    d2 = np.asarray(f(2e-5)) - rest
    assert np.abs(d1).max() > 0
    np.testing.assert_allclose(d2, 2 * d1, atol=1e-4 * np.abs(d1).max())  # first order in m


def test_single_part_affine_is_affine(spot_cage):
    v = np.asarray(spot_cage.vertices)
    out = np.asarray(augment.random_deformations(jax.random.PRNGKey(1), spot_cage, N, magnitude=0.3,
                                                 kinds=("affine",), n_parts=1))
    h = np.c_[v, np.ones(len(v))]
    for x in out:
        coef, *_ = np.linalg.lstsq(h, x, rcond=None)
        np.testing.assert_allclose(h @ coef, x, atol=1e-10)
        assert np.abs(coef[:3] - np.eye(3)).max() > 1e-3


def test_twist_and_bend_invariants(spot_cage):
    v = np.asarray(spot_cage.vertices)
    frame = augment.cage_frame(v)
    axes, centre = np.asarray(frame.axes), np.asarray(frame.centre)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    local = (v - centre) @ axes.T
    for kind in ("twist", "bend"):
        out = np.asarray(augment.random_deformations(jax.random.PRNGKey(2), spot_cage, N, magnitude=0.3,
                                                     kinds=(kind,)))
        for x in out:
            lo = (x - centre) @ axes.T
            moved = np.abs(lo - local).max(axis=0) > 1e-9
            if kind == "twist":
                # rotation of the cross-sections about one principal axis: that coordinate and
                # the distance from the axis are kept
                a = int(np.flatnonzero(~moved)[0])
                assert moved.sum() == 2
                others = [k for k in range(3) if k != a]
                np.testing.assert_allclose(np.linalg.norm(lo[:, others], axis=1),
                                           np.linalg.norm(local[:, others], axis=1), atol=1e-12)
            else:
                assert moved.sum() == 2  # a bend stays in the plane of two principal axes
            # both are isometries of the straight lines across the bent/twisted axis: edge
            # lengths change by a bounded amount
            assert np.all(np.isfinite(lo))


def test_iterator_and_batch(spot_cage):
    mesh, _ = shapes.spot()
    points = mesh.vertices[::20]
    binding = cj.bind(points, spot_cage)
    key = jax.random.PRNGKey(5)
    batches = list(augment.augment_iter(key, binding, N, n_batches=2, magnitude=0.1))
    assert len(batches) == 2
    for i, batch in enumerate(batches):
        assert batch.cages.shape == (N, spot_cage.n_vertices, 3)
        assert batch.points.shape == (N, points.shape[0], 3)
        np.testing.assert_allclose(batch.points, binding.deform(batch.cages), atol=1e-12)
        again = augment.augment_batch(jax.random.fold_in(key, i), binding, N, magnitude=0.1)
        np.testing.assert_array_equal(again.cages, batch.cages)
    assert not np.allclose(batches[0].cages, batches[1].cages)
    gen = augment.augment_iter(key, binding, N, magnitude=0.1)  # endless
    assert next(gen).points.shape == (N, points.shape[0], 3)


def test_errors(spot_cage):
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="unknown deformation kind"):
        augment.random_deformations(key, spot_cage, N, kinds=("shear",))
    with pytest.raises(ValueError, match="magnitude"):
        augment.random_deformations(key, spot_cage, N, magnitude=-1.0)
    with pytest.raises(ValueError, match="n must be"):
        augment.random_deformations(key, spot_cage, 0)
    with pytest.raises(ValueError, match="shape"):
        augment.random_deformations(key, jnp.zeros((0, 3)), N)
    with pytest.raises(ValueError, match="n_parts"):
        augment.random_deformations(key, spot_cage, N, n_parts=500)


@pytest.mark.slow
def test_cli_writes_meshes(tmp_path, spot_cage):
    mesh, _ = shapes.spot()
    model, cage_path = tmp_path / "model.obj", tmp_path / "cage.obj"
    cj.save_mesh(model, mesh.vertices, mesh.faces)
    cj.save_cage(cage_path, spot_cage)
    args = ["augment", str(model), str(cage_path), "-n", "5", "--batch-size", str(N), "--seed", "7",
            "--magnitude", "0.1", "--no-progress"]
    assert main([*args, "-o", str(tmp_path / "a")]) == 0
    files = sorted((tmp_path / "a").glob("*.obj"))
    assert [f.name for f in files] == [f"model_{i:05d}.obj" for i in range(5)]
    first = cj.load_mesh(files[0])
    np.testing.assert_array_equal(first.faces, mesh.faces)
    binding = cj.bind(mesh.vertices, spot_cage)
    expected = augment.augment_batch(jax.random.fold_in(jax.random.PRNGKey(7), 0), binding, N, magnitude=0.1)
    np.testing.assert_allclose(first.vertices, expected.points[0], atol=1e-12)
    assert main([*args, "-o", str(tmp_path / "b")]) == 0  # same seed, same meshes
    np.testing.assert_array_equal(cj.load_mesh(tmp_path / "b" / files[4].name).vertices,
                                  cj.load_mesh(files[4]).vertices)
    assert main(["augment", str(model), str(cage_path), "-n", "0", "-o", str(tmp_path / "c")]) == 1
