import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import cagejax as cj
from cagejax import augment, fit, shapes
from cagejax.fit._losses import _surface_sq
from cagejax.fit._rest import _rest_loss, _RestData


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


@pytest.mark.parametrize("loss", ["correspondence", "chamfer", pytest.param("point_to_surface", marks=pytest.mark.slow)])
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
    # the same objective as one frozen value, its fields overridden by keywords
    objective = fit.FitObjective(loss=loss, target_faces=faces, constraints=constraints, smoothness=0.3,
                                 edge_length=0.2, rigidity=0.1, symmetry="x")
    total, terms = fit.fitting_loss(binding, x0, target, objective, rigidity=0.5)
    np.testing.assert_allclose(total, f(x0), rtol=1e-12)
    assert set(terms) == {"data", "constraints", "smoothness", "edge_length", "rigidity"}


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


@pytest.mark.slow
def test_distances_against_libigl():
    import igl

    sphere = shapes.icosphere(1)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.triangles).astype(np.int64)
    rng = np.random.default_rng(2)
    q = np.concatenate([rng.normal(size=(40, 3)) * 0.9, v[:4], 0.5 * (v[f[:4, 0]] + v[f[:4, 1]])])
    d = np.asarray(_surface_sq(jnp.asarray(q), jnp.asarray(v[f])))
    np.testing.assert_allclose(d, igl.point_mesh_squared_distance(q, v, f)[0], atol=1e-13)
    w = np.asarray(fit.winding_number(q[:40], v[f]))
    np.testing.assert_allclose(w, igl.winding_number(v, f, q[:40]), atol=1e-12)
    sd = np.asarray(fit.signed_distance(q[:40], sphere))
    inside = np.linalg.norm(q[:40], axis=1) < 0.9
    assert np.all(sd[inside] > 0) and np.all(sd[np.linalg.norm(q[:40], axis=1) > 1.01] < 0)


@pytest.mark.slow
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


@pytest.mark.slow
def test_rest_cage_loss_gradient_through_binding():
    cage = shapes.box(divisions=(2, 2, 2))
    points = np.random.default_rng(3).uniform(-0.5, 0.5, (30, 3))
    deformed = np.asarray(cage.vertices) * np.array([1.2, 1.0, 0.9])
    target = points * np.array([1.25, 1.0, 0.9])
    res = fit.fit_rest_cage(points, cage, deformed_cage=deformed, target=target, tightness=0.0, steps=2)
    assert "data" in res.terms
    data = _RestData(
        method="mvc", options=tuple(sorted(cj.get_method("mvc").defaults.items())), cage=cage,
        points=jnp.asarray(points), rest=cage.vertices, scale=jnp.asarray(cage.diagonal()),
        volume=jnp.asarray(cage.volume()), gap=jnp.asarray(1.0), topology=fit.CageTopology.of(cage),
        weights={k: jnp.asarray(1.0) for k in ("tightness", "volume", "enclosure", "data", "smoothness",
                                               "edge_length", "rigidity")},
        margin=jnp.asarray(0.01), deformed_cage=jnp.asarray(deformed), target=jnp.asarray(target), symmetry=None)
    f = jax.jit(lambda u: _rest_loss(u, data)[0])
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
    with pytest.raises(ValueError, match="unknown fitting options lr"):
        fit.fit_cage(binding, points[:20], lr=0.1)
    with pytest.raises((TypeError, cj.CagejaxError), match="Binding"):
        fit.fit_cage(cage, points[:20])
    with pytest.raises(ValueError, match="both deformed_cage and target"):
        fit.fit_rest_cage(points, cage, target=points)


# ----------------------------------------------------------------------------- scans (unordered clouds)


def _hausdorff(a, b):
    from scipy.spatial import cKDTree

    return max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())


@pytest.fixture(scope="module")
def scan_case():
    """A lumpy, asymmetric blob (642 vertices) in a 26-vertex box cage, a smooth known deformation
    (bend and shear), and 600 of its deformed vertices in random order."""
    cage = shapes.box(divisions=(2, 2, 2))
    u = np.asarray(shapes.icosphere(3).vertices)
    lumps = 1.0 + 0.25 * np.sin(3 * u[:, 0] + 1) * np.cos(2 * u[:, 1]) + 0.15 * u[:, 2] ** 3 + 0.1 * u[:, 0] * u[:, 1]
    model = 0.7 * u * lumps[:, None] * np.array([1.0, 0.8, 0.6])
    v = np.asarray(cage.vertices)
    truth = v + np.stack([0.15 * v[:, 1] ** 2, 0.2 * np.sin(1.5 * v[:, 0]), 0.1 * v[:, 0] * v[:, 1]], axis=1)
    binding = cj.bind(model, cage)
    posed = np.asarray(binding.deform(truth))
    rng = np.random.default_rng(0)
    cloud = posed[rng.permutation(len(posed))[:600]]
    return cage, binding, truth, posed, cloud, rng.bit_generator.state


def _rng(state):
    """A generator in the fixture's state: each test draws the same numbers whatever ran before."""
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    return rng


def _errors(res, truth, posed, cage):
    """Mean cage-vertex error (the box's corners, far from the model, are weakly determined) and the
    model's symmetric Hausdorff error, relative to the diagonal."""
    return (np.linalg.norm(res.cage_vertices - truth, axis=1).mean() / cage.diagonal(),
            _hausdorff(res.points, posed) / cage.diagonal())


@pytest.mark.parametrize("noise", [0.0, pytest.param(0.002, marks=pytest.mark.slow)])
def test_scan_recovers_known_cage_from_shuffled_cloud(scan_case, noise):
    cage, binding, truth, posed, cloud, rng_state = scan_case
    rng = _rng(rng_state)
    rest_err = np.linalg.norm(truth - np.asarray(cage.vertices), axis=1).mean() / cage.diagonal()
    target = cloud + rng.normal(size=cloud.shape) * noise * cage.diagonal()
    res = fit.fit_cage(binding, target, loss="chamfer")
    cage_err, model_err = _errors(res, truth, posed, cage)
    bound = 1.0 if noise == 0 else 2.0
    assert model_err < 1e-2 * bound and cage_err < 0.8 * rest_err, (cage_err, model_err, rest_err)
    assert np.all(np.isfinite(res.loss_history)) and res.loss < 0.05 * res.loss_history[0]


@pytest.mark.slow
def test_scan_outliers_need_robust(scan_case):
    cage, binding, truth, posed, cloud, rng_state = scan_case
    rng = _rng(rng_state)
    target = cloud.copy()
    k = len(cloud) // 20
    target[rng.choice(len(cloud), k, replace=False)] = rng.uniform(posed.min(0), posed.max(0), (k, 3))
    cage_err, model_err = _errors(fit.fit_cage(binding, target, loss="chamfer", robust=True), truth, posed, cage)
    assert model_err < 2e-2, (cage_err, model_err)
    schedule = fit.ScanSchedule(rigidity=(1.0, 0.0), samples=(None, None), plane=(1000.0, 0.0), iterations=5,
                                robust_restart=False)
    plain = fit.fit_cage(binding, target, loss="chamfer", solver=schedule)
    plain_err = _errors(plain, truth, posed, cage)
    assert plain_err[1] > 2 * model_err  # without a robust penalty the outliers pull the model
    # the robust restart runs the same stages with Geman-McClure residuals and keeps the cage with the lower
    # plain loss. Outliers count in the plain loss, so here it keeps the plain cage: robust=True is the cure
    restart = dataclasses.replace(schedule, robust_restart=True)
    for tgt in (target, cloud):
        runs = [fit.fit_cage(binding, tgt, loss="chamfer", solver=schedule),
                fit.fit_cage(binding, tgt, loss="chamfer", solver=schedule, robust=True)]
        plain_losses = [float(fit.fitting_loss(binding, r.cage_vertices, tgt, loss="chamfer")[0]) for r in runs]
        kept = runs[int(np.argmin(plain_losses))]
        restarted = fit.fit_cage(binding, tgt, loss="chamfer", solver=restart)
        np.testing.assert_allclose(restarted.cage_vertices, kept.cage_vertices, rtol=0, atol=1e-12)
        np.testing.assert_allclose(restarted.loss, min(plain_losses), rtol=1e-9)


@pytest.mark.slow
def test_scan_partial_one_sided(scan_case):
    cage, binding, truth, posed, cloud, _ = scan_case
    seen = cloud[cloud[:, 0] > -0.2]  # the scanner sees a bit more than half
    res = fit.fit_cage(binding, seen, loss="chamfer", one_sided=True)
    visible = posed[:, 0] > 0.0
    from scipy.spatial import cKDTree

    seen_err = cKDTree(res.points).query(posed[visible])[0].max() / cage.diagonal()
    rest_err = cKDTree(np.asarray(binding.points)).query(posed[visible])[0].max() / cage.diagonal()
    assert seen_err < 2e-2 and seen_err < 0.5 * rest_err, (seen_err, rest_err)


@pytest.mark.slow
def test_scan_point_to_surface(scan_case):
    """A deformed triangle mesh with its vertices shuffled (faces renumbered): `point_to_surface`
    matches posed points to the nearest target triangles (libigl's AABB tree)."""
    cage, binding, truth, posed, _, rng_state = scan_case
    rng = _rng(rng_state)
    faces = np.asarray(shapes.icosphere(3).triangles)
    order = rng.permutation(len(posed))
    new_index = np.empty_like(order)
    new_index[order] = np.arange(len(order))
    schedule = fit.ScanSchedule(rigidity=(1.0, 0.01, 0.0), samples=(None,) * 3, plane=(0.0,) * 3, iterations=6)
    res = fit.fit_cage(binding, posed[order], loss="point_to_surface", target_faces=new_index[faces], solver=schedule)
    cage_err, model_err = _errors(res, truth, posed, cage)
    rest_err = np.linalg.norm(truth - np.asarray(cage.vertices), axis=1).mean() / cage.diagonal()
    assert model_err < 1e-2 and cage_err < 0.8 * rest_err, (cage_err, model_err, rest_err)
    assert np.all(np.isfinite(res.loss_history)) and np.isfinite(res.cage_vertices).all()


def _surface_samples(vertices, faces, n, rng):
    corners = vertices[faces]
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    tri = corners[rng.choice(len(faces), n, p=area / area.sum())]
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    return tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])


def test_model_faces_term_vanishes_at_the_true_pose():
    """A cloud sampled anywhere on a posed surface: with `model_faces` the target-to-model term is
    zero at the true pose; to the nearest vertices it is not, and it prefers a shrunk model."""
    sphere = shapes.icosphere(3)
    v, faces = np.asarray(sphere.vertices) * [1.0, 0.8, 0.6], np.asarray(sphere.triangles)
    cloud = _surface_samples(v, faces, 3000, np.random.default_rng(3))
    cage = shapes.box(divisions=(2, 2, 2))
    binding = cj.bind(v, cage)
    x = np.asarray(cage.vertices)

    def loss(vertices, **kw):
        return float(fit.fitting_loss(binding, vertices, cloud, loss="chamfer", one_sided=True, **kw)[0])

    on_surface, to_vertices = loss(x, model_faces=faces), loss(x)
    assert on_surface < 1e-28 and to_vertices > 1e-5, (on_surface, to_vertices)
    assert loss(0.995 * x) < to_vertices  # nearest vertices: a shrunk model fits better than the truth
    assert loss(0.995 * x, model_faces=faces) > 1e-7


def test_model_faces_gradients_match_finite_differences(setup):
    from cagejax.fit._losses import Matches, data_term

    cage, _, truth = setup
    sphere = shapes.icosphere(1, radius=0.7)
    model, faces = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    binding = cj.bind(model, cage)
    rng = np.random.default_rng(8)
    target = _surface_samples(model * [1.1, 0.9, 1.0], faces, 50, rng)
    x0 = 0.5 * (np.asarray(cage.vertices) + truth)
    for one_sided in (False, True):
        f = jax.jit(lambda x, one_sided=one_sided: fit.fitting_loss(
            binding, x, target, loss="chamfer", model_faces=faces, one_sided=one_sided, rigidity=0.5)[0])
        check_grads(f, (x0,), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-5)
    # the scan solver's matches: fixed barycentric points on the posed triangles, with a point-to-plane term
    weights = rng.dirichlet(np.ones(3), 50)
    normals = rng.normal(size=(50, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    matched_faces = faces[rng.integers(0, len(faces), 50)]
    matches = Matches(jnp.asarray(rng.integers(0, 50, len(model))), jnp.asarray(matched_faces),
                      plane=jnp.asarray(10.0), model_normals=jnp.asarray(normals),
                      scales=jnp.asarray([0.3, 0.05]), target_weights=jnp.asarray(weights))
    g = jax.jit(lambda x: data_term("chamfer", binding.deform(x), jnp.asarray(target), None, 2.0,
                                    robust="geman_mcclure", one_sided=True, matches=matches))
    check_grads(g, (x0,), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-5)
    with pytest.raises(cj.CagejaxError, match="model_faces must be"):
        fit.fitting_loss(binding, x0, target, loss="chamfer", model_faces=faces + len(model))
    with pytest.raises(cj.OptionError, match="model_faces applies"):
        fit.fitting_loss(binding, x0, binding.deform(x0), model_faces=faces)


@pytest.mark.slow
def test_scan_fit_to_surface_samples(scan_case):
    """A cloud sampled on the deformed surface: `one_sided` with `model_faces` brings the posed
    surface closer to the true one than two-sided `chamfer` to the nearest vertices."""
    from scipy.spatial import cKDTree

    cage, binding, truth, posed, _, rng_state = scan_case
    faces = np.asarray(shapes.icosphere(3).triangles)
    cloud = _surface_samples(posed, faces, 1500, _rng(rng_state))
    schedule = fit.ScanSchedule(rigidity=(1.0, 0.01, 1e-3), samples=(None,) * 3, plane=(1000.0, 100.0, 10.0),
                                iterations=8, robust_restart=False)
    errors = []
    for kw in ({}, {"model_faces": faces, "one_sided": True}):
        res = fit.fit_cage(binding, cloud, loss="chamfer", solver=schedule, **kw)
        assert np.isfinite(res.cage_vertices).all() and np.all(np.isfinite(res.loss_history))
        errors.append(cKDTree(posed).query(res.points)[0].max() / cage.diagonal())
    assert errors[1] < 0.6 * errors[0], errors


def test_align_to_scan_recovers_a_similarity():
    rng = np.random.default_rng(5)
    u = np.asarray(shapes.icosphere(2).vertices)
    points = u * (1.0 + 0.25 * np.sin(3 * u[:, 0] + 1) * np.cos(2 * u[:, 1]) + 0.15 * u[:, 2] ** 3)[:, None]
    angle = 0.1
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1.0]])
    target = 1.2 * points @ rot.T + np.array([0.1, -0.05, 0.2])
    s, r, t = fit.align_to_scan(points, target[rng.permutation(len(target))], iterations=40, trim=0.0)
    np.testing.assert_allclose([s, *r.ravel(), *t], [1.2, *rot.ravel(), 0.1, -0.05, 0.2], atol=1e-8)


def test_cloud_normals_of_a_sphere_and_a_moving_cloud():
    from cagejax.fit._neighbours import MovingCloudNormals, cloud_normals

    u = np.asarray(shapes.icosphere(3).vertices)
    np.testing.assert_allclose(np.abs(np.sum(cloud_normals(u) * u, axis=1)), 1.0, atol=1e-3)
    normals = MovingCloudNormals()
    np.testing.assert_array_equal(normals(u), cloud_normals(u))
    stretched = u * [1.5, 1.0, 0.7]  # the neighbours of the sphere, kept: still the ellipsoid's normals
    exact = u / np.array([1.5, 1.0, 0.7])
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    kept, fresh = (np.abs(np.sum(n * exact, axis=1)) for n in (normals(stretched), cloud_normals(stretched)))
    assert kept.min() > 0.998 and fresh.min() > 0.99, (kept.min(), fresh.min())
    assert normals.neighbours is not None and len(normals(u[:100])) == 100  # another cloud: new neighbours


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_closed_form_normals_match_lapack(scale):
    from cagejax.fit._neighbours import _least_eigenvectors, cloud_normals

    rng = np.random.default_rng(7)
    n, k = 400, 12
    spread = np.stack([np.ones(n), rng.uniform(0.05, 1, n), rng.uniform(0, 0.5, n)], axis=1)
    spread[:100, 2] = 0.0  # planar neighbourhoods
    spread[100:150, 2] = 1e-9  # nearly planar
    spread[150:200, 1:] = 0.0  # collinear: the least eigenvalue repeats
    spread[200:210] = 0.0  # one point repeated k times
    frames = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    nb = scale * np.einsum("nkj,nij->nki", rng.normal(size=(n, k, 3)) * spread[:, None], frames)
    nb += scale * rng.normal(size=(n, 1, 3))
    points = nb.reshape(-1, 3)
    idx = np.arange(n * k).reshape(n, k)
    normals = cloud_normals(points, neighbours=idx)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    centred = nb - nb.mean(axis=1, keepdims=True)
    vals, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    simple = (vals[:, 1] - vals[:, 0]) > 1e-3 * vals[:, 2]
    assert simple[:150].all() and not simple[150:210].any() and simple.sum() > 300
    np.testing.assert_allclose(np.abs(np.sum(normals * vecs[:, :, 0], axis=1))[simple], 1.0, atol=1e-10)
    line = vecs[150:200, :, 2]  # collinear: any unit vector across the line
    np.testing.assert_allclose(np.sum(normals[150:200] * line, axis=1), 0.0, atol=1e-6)
    _, ok = _least_eigenvectors(np.stack([np.einsum("nk,nk->n", centred[..., i], centred[..., j])
                                          for i, j in [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]]))
    assert ok[:150].all() and not ok[150:210].any() and ok[210:].all()


@pytest.mark.parametrize("loss,robust,one_sided", [("chamfer", "geman_mcclure", False), ("chamfer", "huber", True),
                                                   ("point_to_surface", "trimmed", False)])
def test_robust_loss_gradients_match_finite_differences(setup, loss, robust, one_sided):
    cage, points, truth = setup
    binding = cj.bind(points[:60], cage)
    sphere = shapes.icosphere(1, radius=0.7)
    target, faces = np.asarray(sphere.vertices) * np.array([1.1, 0.9, 1.0]), np.asarray(sphere.triangles)
    f = jax.jit(lambda x: fit.fitting_loss(binding, x, target, loss=loss, target_faces=faces, robust=robust,
                                           robust_scale=0.05, one_sided=one_sided, rigidity=0.5)[0])
    x0 = 0.5 * (np.asarray(cage.vertices) + truth)
    check_grads(f, (x0,), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_fixed_match_data_term_gradients(setup):
    from cagejax.fit._losses import Matches, data_term

    cage, points, truth = setup
    binding = cj.bind(points[:60], cage)
    rng = np.random.default_rng(6)
    target = jnp.asarray(rng.uniform(-0.8, 0.8, (40, 3)))
    normals = rng.normal(size=(100, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    matches = Matches(jnp.asarray(rng.integers(0, 40, 60)), jnp.asarray(rng.integers(0, 60, 40)),
                      jnp.asarray(normals[:60]), jnp.asarray(10.0), model_normals=jnp.asarray(normals[60:]),
                      scales=jnp.asarray([0.3, 0.05]))
    f = jax.jit(lambda x: data_term("chamfer", binding.deform(x), target, None, 2.0, robust="geman_mcclure",
                                    robust_scale=0.1, matches=matches))
    check_grads(f, (0.5 * (np.asarray(cage.vertices) + truth),), order=1, modes=("rev",), eps=1e-6, atol=1e-6,
                rtol=1e-5)


def test_scan_option_errors(setup):
    cage, points, _ = setup
    binding = cj.bind(points[:20], cage)
    with pytest.raises(cj.OptionError, match="apply to solver='descent'"):
        fit.fit_cage(binding, points[:10], loss="chamfer", steps=10)
    with pytest.raises(cj.OptionError, match="one value per stage"):
        fit.ScanSchedule(rigidity=(1.0,), samples=(None, None))
    with pytest.raises(cj.OptionError, match="align"):
        fit.ScanSchedule(align="affine")
    with pytest.raises(cj.OptionError, match="robust"):
        fit.fit_cage(binding, points[:10], loss="chamfer", robust="cauchy")
    with pytest.raises(cj.OptionError, match="correspondences"):
        fit.fit_cage(binding, points[:20], solver=fit.ScanSchedule())
