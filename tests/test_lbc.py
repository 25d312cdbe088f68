"""Local barycentric coordinates (ADMM total-variation solve on a tet mesh)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cagejax import shapes
from cagejax._admm import ADMMConfig
from cagejax.coordinates._lbc import (
    LBCConfig,
    LBCError,
    affine_projection,
    heat_geodesics,
    lbc_energy,
    locality_weights,
    prepare_lbc,
    solve_lbc,
)
from cagejax.embedding import p1_gradients, stiffness_matrix

KUHN = [(0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7)]


def grid_tets(lo, hi, cells, keep=None):
    """Structured Kuhn tet mesh of a box (6 tets per cube); `keep(centre)` drops cubes."""
    lo, hi, n = np.asarray(lo, float), np.asarray(hi, float), np.asarray(cells)
    axes = [np.linspace(lo[i], hi[i], n[i] + 1) for i in range(3)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(len(x)).reshape(*(n + 1))
    tets = []
    for i in range(n[0]):
        for j in range(n[1]):
            for k in range(n[2]):
                corners = [idx[i + a, j + b, k + c] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
                if keep is not None and not keep(x[corners].mean(0)):
                    continue
                tets += [[corners[q] for q in t] for t in KUHN]
    tets = np.array(tets)
    used = np.unique(tets)
    remap = -np.ones(len(x), int)
    remap[used] = np.arange(len(used))
    return x[used], remap[tets]


def cage_boundary_conditions(v, cage_v, cage_t, rel=1e-9):
    """Dirichlet rows: mesh vertices on a cage triangle get its barycentric coordinates
    (a cage vertex its Kronecker delta). Independent of `cagejax.embedding`."""
    tol = rel * np.linalg.norm(cage_v.max(0) - cage_v.min(0))
    a, b, c = (cage_v[cage_t[:, k]] for k in range(3))
    nrm = np.cross(b - a, c - a)
    area2 = np.linalg.norm(nrm, axis=1)
    nrm = nrm / area2[:, None]
    dist = np.einsum("ntd,td->nt", v[:, None, :] - a[None], nrm)

    def lam(p0, p1):
        return np.einsum("ntd,td->nt", np.cross((p1 - p0)[None], v[:, None, :] - p0[None]), nrm) / area2[None]

    l0, l1, l2 = lam(b, c), lam(c, a), lam(a, b)
    ok = (np.abs(dist) <= tol) & (l0 >= -rel) & (l1 >= -rel) & (l2 >= -rel)
    idx = np.flatnonzero(ok.any(1))
    t = ok[idx].argmax(1)
    lam3 = np.clip(np.stack([l0[idx, t], l1[idx, t], l2[idx, t]], 1), 0, None)
    lam3 /= lam3.sum(1, keepdims=True)
    vals = np.zeros((len(idx), len(cage_v)))
    np.add.at(vals, (np.repeat(np.arange(len(idx)), 3), cage_t[t].ravel()), lam3.ravel())
    return idx, vals


def _mesh(name):
    if name == "cube":  # 8 control points, 8 free vertices
        cage = shapes.cube()
        v, t = grid_tets(-np.ones(3), np.ones(3), (3, 3, 3))
    elif name == "box":  # 26 control points, 27 free vertices
        cage = shapes.box(divisions=(2, 2, 2))
        v, t = grid_tets(-np.ones(3), np.ones(3), (4, 4, 4))
    elif name == "l_prism":  # non-convex, 12 control points
        cage = shapes.l_prism()
        v, t = grid_tets(np.zeros(3), [2.0, 2.0, 1.0], (8, 8, 4), keep=lambda p: p[0] < 1 or p[1] < 1)
    else:
        raise KeyError(name)
    cv, ct = np.asarray(cage.vertices), np.asarray(cage.all_triangles)
    bi, bv = cage_boundary_conditions(v, cv, ct)
    return cage, v, t, bi, bv


_SETUPS = {}
_SOLVED = {}


def _setup(name, scheme="square", linear_solver="dense"):
    key = (name, scheme, linear_solver)
    if key not in _SETUPS:
        cage, v, t, bi, bv = _mesh(name)
        _SETUPS[key] = (cage, v, t, bi, bv, prepare_lbc(v, t, cage.vertices, bi, bv, scheme=scheme,
                                                         linear_solver=linear_solver))  # fmt: skip
    return _SETUPS[key]


def _solved(name, scheme="square"):
    if (name, scheme) not in _SOLVED:
        _SOLVED[name, scheme] = solve_lbc(_setup(name, scheme)[-1])
    return _SOLVED[name, scheme]


def _harmonic(v, t, bi, bv):
    """Harmonic coordinates by a sparse FEM solve (independent reference)."""
    import scipy.sparse.linalg as spla

    vol, grads = p1_gradients(v, t)
    k = stiffness_matrix(vol, grads, t, len(v))
    free = np.setdiff1d(np.arange(len(v)), bi)
    out = np.zeros((len(v), bv.shape[1]))
    out[bi] = bv
    out[free] = spla.spsolve(k[free][:, free].tocsc(), -(k[free][:, bi] @ bv))
    return out


@pytest.mark.parametrize("name", ["box", pytest.param("l_prism", marks=pytest.mark.slow)])
def test_properties_at_mesh_vertices(name):
    cage, v, t, bi, bv, setup = _setup(name)
    w, report = _solved(name)
    w = np.asarray(w)
    assert bool(report.converged)
    config = LBCConfig()
    assert int(report.iterations) < config.max_iter
    assert float(report.gap) <= config.gap_rtol and float(report.box_violation) <= config.box_atol
    assert float(report.lower_bound) <= float(report.energy)
    np.testing.assert_allclose(float(report.energy), float(lbc_energy(setup, w)), rtol=1e-12)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)  # partition of unity (eliminated)
    np.testing.assert_allclose(w @ np.asarray(cage.vertices), v, atol=1e-12)  # reproduction
    tol = float(report.box_violation)
    assert w.min() >= -tol and w.max() <= 1 + tol
    np.testing.assert_array_equal(w[bi], bv)  # Dirichlet rows: Lagrange and linear on faces
    cage_rows = np.argmin(np.linalg.norm(v[:, None] - np.asarray(cage.vertices)[None], axis=2), axis=0)
    np.testing.assert_allclose(w[cage_rows], np.eye(cage.n_vertices), atol=0)


@pytest.mark.parametrize("name", ["box", "l_prism"])
def test_more_local_than_harmonic(name):
    cage, v, t, bi, bv, setup = _setup(name)
    w = np.asarray(_solved(name)[0])
    hc = _harmonic(v, t, bi, bv)
    # both are coordinates of the same mesh; HC is the independent baseline
    np.testing.assert_allclose(hc @ np.asarray(cage.vertices), v, atol=1e-10)
    support_lbc = (w > 1e-4).sum(0).mean()
    support_hc = (hc > 1e-4).sum(0).mean()
    assert support_lbc < 0.8 * support_hc, (support_lbc, support_hc)
    # and it minimizes its energy: lower than at the (feasible) harmonic coordinates
    assert float(lbc_energy(setup, w)) < float(lbc_energy(setup, hc))


def _lp_lower_bound(setup, state_lambda):
    """Independent certificate: for any `Lambda` with `||Lambda_fc|| <= g_fc`, weak duality gives
    `min energy >= <Lambda, E> + sum_i min_{z in box, affine} <(G^T Lambda)_i, z>`, one small
    linear program per free vertex (SciPy HiGHS), not the solver's own bound."""
    from scipy.optimize import linprog

    p = setup.problem
    e = p.grad(p.full(jnp.zeros_like(p.particular), setup.boundary_values))
    q = np.asarray(p.grad_t_free(state_lambda))
    rows, h = np.asarray(p.rowspace), np.asarray(p.particular)
    total = float(jnp.sum(state_lambda * e))
    for i in range(p.n_free):
        res = linprog(q[i], A_eq=rows.T, b_eq=rows.T @ h[i], bounds=(0, 1), method="highs")
        assert res.status == 0
        total += res.fun
    return total


def test_certified_optimality():
    """The energy of the solution is within its reported gap of an LP-certified lower bound."""
    from cagejax._admm import _run, initial_state

    *_, setup = _setup("box")
    w, report = _solved("box")
    theta = (setup.boundary_values, setup.locality)
    state, _, rho, _ = _run(setup.problem, theta, initial_state(setup.problem, theta, setup.z_init), LBCConfig())
    lam = rho * state[2]
    norm = jnp.sqrt(jnp.sum(lam * lam, axis=1))
    lam = lam * jnp.minimum(1.0, setup.locality / jnp.maximum(norm, 1e-300))[:, None, :]
    bound = _lp_lower_bound(setup, lam)
    energy = float(lbc_energy(setup, w))
    # the LP bound is at least as tight as the solver's own bound, and certifies the gap
    assert float(report.lower_bound) <= bound * (1 + 1e-9) and bound <= energy * (1 + 1e-9)
    assert (energy - bound) / energy <= float(report.gap) + 1e-9
    # a feasible competitor (harmonic coordinates) has no lower energy than the bound
    cage, v, t, bi, bv, _ = _setup("box")
    assert float(lbc_energy(setup, _harmonic(v, t, bi, bv))) >= bound


@pytest.mark.slow
def test_energy_agrees_across_penalty_strategies():
    """The default (automatic rho, over-relaxation, balanced box split), a fixed penalty without
    over-relaxation, and the published box weight 1 reach the same optimal energy."""
    cage, v, t, bi, bv, setup = _setup("box")
    published = prepare_lbc(v, t, cage.vertices, bi, bv, box_weight=1.0)
    tight = dict(gap_rtol=1e-6, box_atol=1e-8, max_iter=100000)
    w1, rep1 = solve_lbc(setup, config=LBCConfig(**tight))
    w2, rep2 = solve_lbc(setup, config=LBCConfig(rho=0.1, alpha=1.0, **tight))
    w3, rep3 = solve_lbc(published, config=LBCConfig(**tight))
    assert bool(rep1.converged) and bool(rep2.converged) and bool(rep3.converged)
    assert float(rep2.rho) == 0.1
    assert int(rep1.iterations) < int(rep3.iterations)
    e1, e2, e3 = (float(lbc_energy(setup, w)) for w in (w1, w2, w3))
    assert abs(e1 - e2) <= 2e-6 * e1 and abs(e1 - e3) <= 2e-6 * e1, (e1, e2, e3)


@pytest.mark.parametrize("scheme", ["constant", "linear", "square", "sqrt"])
def test_all_schemes(scheme):
    cage, v, t, bi, bv, setup = _setup("box", scheme)
    w, report = _solved("box", scheme)
    assert bool(report.converged)
    w = np.asarray(w)
    np.testing.assert_allclose(w @ np.asarray(cage.vertices), v, atol=1e-12)
    assert w.min() >= -float(report.box_violation)
    g = np.asarray(setup.locality)
    if scheme == "constant":
        np.testing.assert_array_equal(g, 1.0)
    else:
        assert g.min() >= 0 and np.isclose(g.max(), 1.0)


def test_locality_weight_schemes_relation():
    cage, v, t, bi, bv = _mesh("box")
    control = np.argmin(np.linalg.norm(v[:, None] - np.asarray(cage.vertices)[None], axis=2), axis=0)
    lin = locality_weights(v, t, control, "linear")
    np.testing.assert_allclose(locality_weights(v, t, control, "square"), lin**2)
    np.testing.assert_allclose(locality_weights(v, t, control, "sqrt"), np.sqrt(lin))


def test_heat_geodesics_match_euclidean_in_convex_domain():
    v, t = grid_tets(-np.ones(3), np.ones(3), (8, 8, 8))
    src = np.array([0, len(v) - 1, np.argmin(np.linalg.norm(v, axis=1))])
    d = heat_geodesics(v, t, src)
    ref = np.linalg.norm(v[:, None, :] - v[src][None], axis=2)
    np.testing.assert_array_equal(d[src, np.arange(3)], 0.0)
    far = ref > 0.5
    assert np.median(np.abs(d[far] - ref[far]) / ref[far]) < 0.1


def test_sparse_and_dense_linear_solvers_agree():
    *_, dense = _setup("cube", "linear", "dense")
    *_, sparse = _setup("cube", "linear", "sparse")
    wd, rd = solve_lbc(dense)
    ws, rs = solve_lbc(sparse)
    assert int(rd.iterations) == int(rs.iterations)
    np.testing.assert_allclose(ws, wd, atol=1e-9)


def test_gradient_wrt_locality_weights():
    """Quick check of the implicit VJP (locality weights only, moderate tolerances)."""
    cage, v, t, bi, bv, setup = _setup("cube", "linear")
    # same static settings as the other tests on this mesh (one compilation of the forward solve)
    # implicit gradients are as accurate as the fixed point: a tight solve
    cfg = LBCConfig(gap_rtol=1e-12, box_atol=1e-13, adjoint_rtol=1e-9, max_iter=100000)
    probe = jnp.asarray(np.random.default_rng(1).standard_normal((len(v), cage.n_vertices)))
    g0 = setup.locality

    def loss(g):
        return jnp.sum(probe * solve_lbc(setup, None, g, cfg)[0] ** 2)

    dg = jnp.asarray(np.random.default_rng(2).random(g0.shape)) * 0.2
    analytic = jnp.vdot(jax.grad(loss)(g0), dg)
    fd = (loss(g0 + 1e-4 * dg) - loss(g0 - 1e-4 * dg)) / 2e-4
    np.testing.assert_allclose(float(analytic), float(fd), rtol=1e-4)


@pytest.mark.slow
def test_gradients_by_implicit_differentiation():
    """d(loss)/d(boundary values, locality weights) through the ADMM fixed point vs central FD."""
    cage, v, t, bi, bv, setup = _setup("cube", "linear")
    cfg = LBCConfig(gap_rtol=1e-12, box_atol=1e-13, max_iter=200000, adjoint_rtol=1e-11,
                    adjoint_max_iter=100000)  # fmt: skip
    rng = np.random.default_rng(0)
    probe = jnp.asarray(rng.standard_normal((len(v), cage.n_vertices)))
    zb0, g0 = setup.boundary_values, setup.locality

    def loss(zb, g):
        w, _ = solve_lbc(setup, zb, g, cfg)
        return jnp.sum(probe * w**2)

    grad_zb, grad_g = jax.grad(loss, argnums=(0, 1))(zb0, g0)
    assert np.all(np.isfinite(grad_zb)) and np.all(np.isfinite(grad_g))
    dzb = jnp.asarray(rng.standard_normal(zb0.shape)) * 0.05
    dg = jnp.asarray(rng.random(g0.shape)) * 0.2
    # the solution is piecewise smooth (active box constraints, zero gradients): small FD steps
    for direction, analytic, eps in (((dzb, 0 * dg), jnp.vdot(grad_zb, dzb), 1e-5),
                                     ((0 * dzb, dg), jnp.vdot(grad_g, dg), 1e-4)):  # fmt: skip
        fd = (loss(zb0 + eps * direction[0], g0 + eps * direction[1])
              - loss(zb0 - eps * direction[0], g0 - eps * direction[1])) / (2 * eps)  # fmt: skip
        np.testing.assert_allclose(float(analytic), float(fd), rtol=1e-5, atol=1e-9)


def test_float32():
    cage, v, t, bi, bv = _mesh("cube")
    setup = prepare_lbc(v, t, cage.vertices, bi, bv, dtype=jnp.float32)
    w, report = solve_lbc(setup, config=LBCConfig(gap_rtol=1e-3, box_atol=1e-4))
    assert bool(report.converged)
    assert w.dtype == jnp.float32
    w = np.asarray(w, float)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w @ np.asarray(cage.vertices), v, atol=1e-5)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)
    assert w.min() >= -1e-4


def test_bad_options():
    cage, v, t, bi, bv = _mesh("cube")
    with pytest.raises(LBCError, match="scheme"):
        prepare_lbc(v, t, cage.vertices, bi, bv, scheme="cubic")
    with pytest.raises(LBCError, match="linear_solver"):
        prepare_lbc(v, t, cage.vertices, bi, bv, linear_solver="cg")
    with pytest.raises(ValueError, match="alpha"):
        ADMMConfig(alpha=2.5)
    with pytest.raises(ValueError, match="rho"):
        ADMMConfig(rho=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        ADMMConfig(max_iter=0)
    with pytest.raises(ValueError, match="gap_rtol"):
        ADMMConfig(gap_rtol=0.0)
    with pytest.raises(LBCError, match="box_weight"):
        prepare_lbc(v, t, cage.vertices, bi, bv, box_weight=-1.0)
    with pytest.raises(LBCError, match="not vertices of the tet mesh"):
        prepare_lbc(v, t, np.asarray(cage.vertices) * 1.1, bi, bv)
    with pytest.raises(LBCError, match="boundary values"):
        prepare_lbc(v, t, cage.vertices, bi, bv[:, :5])
    with pytest.raises(LBCError, match="do not fix the cage vertices"):
        keep = ~np.all(np.abs(v[bi]) == 1, axis=1)
        prepare_lbc(v, t, cage.vertices, bi[keep], bv[keep])
    with pytest.raises((LBCError, TypeError), match="tets"):  # TypeError: jaxtyping at test time
        prepare_lbc(v, t[:, :3], cage.vertices, bi, bv)
    bad = t.copy()
    bad[0] = [0, 0, 1, 2]
    with pytest.raises(LBCError, match="degenerate"):
        prepare_lbc(v, bad, cage.vertices, bi, bv)


def test_bind_with_given_embedding():
    import cagejax as cj

    cage, v, t, bi, bv = _mesh("l_prism")
    rng = np.random.default_rng(3)
    pts = rng.uniform([0.05, 0.05, 0.05], [1.95, 0.95, 0.95], size=(20, 3))  # inside the L
    binding = cj.bind(pts, cage, method="lbc", embedding=(v, t), scheme="square")
    w = np.asarray(binding.weights)
    assert w.shape == (20, cage.n_vertices)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(w @ np.asarray(cage.vertices), pts, atol=1e-12)  # P1 interpolation
    assert w.min() >= -float(binding.extra["lbc_box_violation"])
    assert bool(binding.extra["lbc_converged"])
    # the plumbing: embedding boundary conditions (equal to this file's), mesh solve, interpolation
    from cagejax import embedding

    ebi, ebv = embedding.boundary_conditions(v, t, cage)
    np.testing.assert_array_equal(ebi, bi)
    np.testing.assert_allclose(ebv, bv, atol=1e-12)
    # the default float32 solve, projected back onto the affine constraints in float64
    setup32 = prepare_lbc(v, t, cage.vertices, ebi, ebv, scheme="square", dtype=jnp.float32)
    w32 = affine_projection(solve_lbc(setup32)[0], v, cage.vertices, ebi, ebv)
    np.testing.assert_allclose(w, embedding.interpolate(pts, v, t, w32), atol=1e-12)
    np.testing.assert_allclose(w32.sum(1), 1.0, atol=1e-13)
    np.testing.assert_allclose(w32 @ np.asarray(cage.vertices), v, atol=1e-13)
    # a float64 solve reaches the same energy to the certified gap
    setup = prepare_lbc(v, t, cage.vertices, ebi, ebv, scheme="square")
    w64, rep64 = solve_lbc(setup)
    e32, e64 = float(lbc_energy(setup, w32)), float(lbc_energy(setup, w64))
    assert abs(e32 - e64) <= float(LBCConfig().gap_rtol) * e64
    b64 = cj.bind(pts, cage, method="lbc", embedding=(v, t), solve_dtype="float64")
    np.testing.assert_allclose(b64.weights, embedding.interpolate(pts, v, t, w64), atol=1e-12)
    moved = np.asarray(cage.vertices) + 0.1 * rng.standard_normal(np.asarray(cage.vertices).shape)
    np.testing.assert_allclose(binding.deform(moved), w @ moved, atol=1e-12)


@pytest.mark.slow
def test_bind_tetrahedralizes_by_default():
    import cagejax as cj

    cage = shapes.cube()
    pts = np.array([[0.2, -0.1, 0.4], [0.0, 0.0, 0.0], [-0.5, 0.6, 0.1]])
    binding = cj.bind(pts, cage, method="lbc", scheme="linear")
    w = np.asarray(binding.weights)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-10)
    np.testing.assert_allclose(w @ np.asarray(cage.vertices), pts, atol=1e-8)
    assert w.min() >= -float(binding.extra["lbc_box_violation"])


def test_bind_bad_options():
    import cagejax as cj

    cage, v, t, bi, bv = _mesh("cube")
    pts = np.zeros((2, 3))
    with pytest.raises(cj.OptionError, match="scheme"):
        cj.bind(pts, cage, method="lbc", embedding=(v, t), scheme="quadratic")
    with pytest.raises(cj.OptionError, match="alpha"):
        cj.bind(pts, cage, method="lbc", embedding=(v, t), alpha=3.0)
    with pytest.raises(cj.OptionError, match="embedding"):
        cj.bind(pts, cage, method="lbc", embedding=v)
    with pytest.raises(cj.OptionError, match="unknown option"):
        cj.bind(pts, cage, method="lbc", embedding=(v, t), penalty=1.0)
    with pytest.raises(cj.OptionError, match="solve_dtype"):
        cj.bind(pts, cage, method="lbc", embedding=(v, t), solve_dtype="float16")


@pytest.mark.slow
def test_spot_size():
    """Spot's 120-vertex cage in a pytetwild embedding: converges, local, reproduces Spot."""
    import cagejax as cj
    from cagejax import embedding

    mesh, cage = shapes.spot()
    v, t = embedding.tetrahedralize(cage, edge_length_fac=0.08)
    bi, bv = embedding.boundary_conditions(v, t, cage)
    setup = prepare_lbc(v, t, cage.vertices, bi, bv, scheme="square")
    w, report = solve_lbc(setup, config=LBCConfig(max_iter=6000))
    assert bool(report.converged), report
    w = np.asarray(w)
    np.testing.assert_allclose(w @ np.asarray(cage.vertices), v, atol=1e-10)
    assert w.min() >= -float(report.box_violation)
    hc = _harmonic(v, t, bi, bv)
    assert (w > 1e-3).sum(0).mean() < 0.5 * (hc > 1e-3).sum(0).mean()
    pts = np.asarray(mesh.vertices)[::50]
    binding = cj.bind(pts, cage, method="lbc", embedding=(v, t), max_iter=6000)
    np.testing.assert_allclose(np.asarray(binding.weights) @ np.asarray(cage.vertices), pts, atol=1e-8)


def test_progress_bar(capsys):
    import cagejax as cj

    cage, v, t, bi, bv = _mesh("l_prism")
    pts = np.full((3, 3), 0.5)
    quiet = cj.bind(pts, cage, method="lbc", embedding=(v, t), progress=False)
    assert "LBC ADMM" not in capsys.readouterr().err
    shown = cj.bind(pts, cage, method="lbc", embedding=(v, t), progress=True)
    err = capsys.readouterr().err
    iterations = int(shown.extra["lbc_iterations"])
    assert "LBC ADMM" in err and "gap" in err and f"{iterations}/{iterations}" in err
    np.testing.assert_array_equal(shown.weights, quiet.weights)
