import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import cagejax as cj
from cagejax import augment, fit, shapes


def _fast_methods():
    """Registered pointwise closed-form methods (others solve globally and are slow to bind). MVC runs
    by default; the others (merged in parallel) compile their own fits, so they are marked slow."""
    names = [name for name, m in cj.methods().items()
             if m.properties.pointwise and m.properties.closed_form and not m.properties.needs_embedding]
    return [pytest.param(n, marks=() if n == "mvc" else pytest.mark.slow) for n in names]


@pytest.fixture(scope="module")
def setup():
    cage = shapes.box(divisions=(2, 2, 2))  # 26 vertices, symmetric about x = 0
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.85, 0.85, (150, 3))
    truth = np.asarray(augment.random_deformations(jax.random.PRNGKey(1), cage, 1, magnitude=0.1)[0])
    return cage, points, truth


@pytest.mark.parametrize("method", _fast_methods())
def test_recovers_known_cage(setup, method):
    cage, points, truth = setup
    binding = cj.bind(points, cage, method)
    target = binding.deform(truth)
    res = fit.fit_cage(binding, target, optimizer="lbfgs", steps=100)
    assert res.loss_history.shape == (100,)
    assert np.all(np.diff(res.loss_history[::10]) <= 0)
    if cj.get_method(method).pose is None:  # linear in the cage: W has full column rank here
        assert res.loss < 1e-14 * res.loss_history[0]
        np.testing.assert_allclose(res.points, target, atol=1e-6 * cage.diagonal())
        np.testing.assert_allclose(res.cage_vertices, truth, atol=1e-5 * cage.diagonal())
    else:  # normal-control poses are nonlinear in the cage: converge, not to round-off
        assert res.loss < 1e-4 * res.loss_history[0]
        np.testing.assert_allclose(res.points, target, atol=1e-3 * cage.diagonal())
    assert res.converged_step() < 100 and res.cage.n_vertices == cage.n_vertices


def test_adam_and_symmetry(setup):
    cage, points, truth = setup
    binding = cj.bind(points, cage)
    partner, normal, offset = fit.mirror_map(np.asarray(cage.vertices), "x")
    np.testing.assert_allclose(np.r_[normal, offset], [1.0, 0, 0, 0], atol=1e-12)
    flip = np.array([-1.0, 1.0, 1.0])
    sym_truth = 0.5 * (truth + truth[partner] * flip)
    target = binding.deform(sym_truth)
    res = fit.fit_cage(binding, target, symmetry="x", learning_rate=5e-3, steps=300, smoothness=1e-6)
    assert res.loss < 1e-3 * res.loss_history[0]
    assert set(res.terms) == {"data", "smoothness", "edge_length", "rigidity"}
    assert np.abs(res.cage_vertices - sym_truth).max() < 0.05 * np.abs(truth - np.asarray(cage.vertices)).max()
    # the fitted cage is exactly mirror symmetric about x = 0
    v = res.cage_vertices
    np.testing.assert_allclose(v, v[partner] * flip, atol=1e-12)
    with pytest.raises(ValueError, match="not symmetric"):
        fit.mirror_map(np.asarray(cage.vertices) + np.array([0.3, 0, 0]) * (np.asarray(cage.vertices)[:, :1] > 0),
                       "x")


@pytest.mark.parametrize("loss", ["correspondence", "chamfer", "point_to_surface"])
def test_loss_gradients_match_finite_differences(setup, loss):
    cage, points, truth = setup
    binding = cj.bind(points[:60], cage)
    sphere = shapes.icosphere(1, radius=0.7)
    if loss == "correspondence":
        target, faces = np.asarray(binding.deform(truth)), None
    else:
        target, faces = np.asarray(sphere.vertices) * np.array([1.1, 0.9, 1.0]), np.asarray(sphere.triangles)
    constraints = (np.array([0, 5]), points[[0, 5]] + 0.05)
    f = jax.jit(lambda x: fit.fitting_loss(binding, x, target, loss=loss, target_faces=faces,
                                           constraints=constraints, smoothness=0.3, edge_length=0.2,
                                           rigidity=0.5, symmetry="x")[0])
    x0 = 0.5 * (np.asarray(cage.vertices) + truth)
    assert np.isfinite(f(x0))
    check_grads(f, (x0,), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_regularizers_vanish_at_rest_and_rigid_motions(setup):
    cage, _, _ = setup
    topo = fit.CageTopology.of(cage)
    v = jnp.asarray(cage.vertices)
    angle = 0.7
    rot = jnp.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1.0]])
    moved = v @ rot.T + jnp.array([[0.3, -0.2, 0.1]])
    for x in (v, moved):
        assert float(fit.edge_length_energy(topo, v, x)) < 1e-24
        assert float(fit.rigidity_energy(topo, v, x)) < 1e-24
    assert float(fit.smoothness_energy(topo, v, v + jnp.array([[0.3, -0.2, 0.1]]), 1.0)) < 1e-24
    stretched = v * jnp.array([[1.3, 1.0, 1.0]])
    assert float(fit.edge_length_energy(topo, v, stretched)) > 1e-3
    assert float(fit.rigidity_energy(topo, v, stretched)) > 1e-3


def test_distances_against_libigl():
    import igl

    sphere = shapes.icosphere(1)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.triangles).astype(np.int64)
    rng = np.random.default_rng(2)
    q = np.concatenate([rng.normal(size=(40, 3)) * 0.9, v[:4], 0.5 * (v[f[:4, 0]] + v[f[:4, 1]])])
    d = np.asarray(fit._surface_sq(jnp.asarray(q), jnp.asarray(v[f])))
    np.testing.assert_allclose(d, igl.point_mesh_squared_distance(q, v, f)[0], atol=1e-13)
    w = np.asarray(fit.winding_number(q[:40], v[f]))
    np.testing.assert_allclose(w, igl.winding_number(v, f, q[:40]), atol=1e-12)
    sd = np.asarray(fit.signed_distance(q[:40], sphere))
    inside = np.linalg.norm(q[:40], axis=1) < 0.9
    assert np.all(sd[inside] > 0) and np.all(sd[np.linalg.norm(q[:40], axis=1) > 1.01] < 0)


def test_fit_rest_cage_tightens_and_keeps_enclosing():
    cage = shapes.box(divisions=(2, 2, 2))
    model = shapes.icosphere(1, radius=0.6)
    points = np.asarray(model.vertices) * np.array([1.0, 0.8, 0.6])
    res = fit.fit_rest_cage(points, cage, steps=120, learning_rate=5e-3)
    assert res.loss < 0.6 * res.loss_history[0]
    assert res.final_terms["volume"] < 0.7  # volume relative to the initial cage
    sd = np.asarray(fit.signed_distance(points, res.cage))
    assert sd.min() > 0  # every model point still inside
    cj.validate_cage(res.cage_vertices, np.asarray(cage.triangles), np.asarray(cage.quads))


def test_rest_cage_loss_gradient_through_binding():
    cage = shapes.box(divisions=(2, 2, 2))
    points = np.random.default_rng(3).uniform(-0.5, 0.5, (30, 3))
    deformed = np.asarray(cage.vertices) * np.array([1.2, 1.0, 0.9])
    target = points * np.array([1.25, 1.0, 0.9])
    res = fit.fit_rest_cage(points, cage, deformed_cage=deformed, target=target, tightness=0.0, steps=2)
    assert "data" in res.terms
    data = fit._RestData(
        method="mvc", options=tuple(sorted(cj.get_method("mvc").defaults.items())), cage=cage,
        points=jnp.asarray(points), rest=cage.vertices, scale=jnp.asarray(cage.diagonal()),
        volume=jnp.asarray(cage.volume()), gap=jnp.asarray(1.0), topology=fit.CageTopology.of(cage),
        weights={k: jnp.asarray(1.0) for k in ("tightness", "volume", "enclosure", "data", "smoothness",
                                               "edge_length", "rigidity")},
        margin=jnp.asarray(0.01), deformed_cage=jnp.asarray(deformed), target=jnp.asarray(target), symmetry=None)
    f = jax.jit(lambda u: fit._rest_loss(u, data)[0])
    u0 = 0.01 * np.random.default_rng(4).normal(size=(cage.n_vertices, 3))
    check_grads(f, (u0,), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_errors(setup):
    cage, points, _ = setup
    binding = cj.bind(points[:20], cage)
    with pytest.raises(ValueError, match="unknown loss"):
        fit.fit_cage(binding, points[:20], loss="l1")
    with pytest.raises(ValueError, match="one target point per bound point"):
        fit.fit_cage(binding, points[:10])
    with pytest.raises(ValueError, match="target_faces"):
        fit.fit_cage(binding, points[:10], loss="point_to_surface")
    with pytest.raises(ValueError, match="NaN"):
        fit.fit_cage(binding, np.full((20, 3), np.nan))
    with pytest.raises(ValueError, match="constraints"):
        fit.fit_cage(binding, points[:20], constraints=([0, 1], np.zeros((3, 3))))
    with pytest.raises(ValueError, match="unknown optimizer"):
        fit.fit_cage(binding, points[:20], optimizer="newton")
    with pytest.raises(TypeError, match="Binding"):
        fit.fit_cage(cage, points[:20])
    with pytest.raises(ValueError, match="both deformed_cage and target"):
        fit.fit_rest_cage(points, cage, target=points)
