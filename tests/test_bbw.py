import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tetmeshes import cage, prepared, tet_mesh
from conftest import random_inside_l

import cagejax as cj
from cagejax import embedding as emb
from cagejax import shapes
from cagejax._errors import OptionError
from cagejax._qp import BoxQP, QPError, box_qp_column
from cagejax.coordinates import bbw
from cagejax.coordinates._bbw import bbw_mesh_weights, bbw_problem, bilaplacian


@pytest.mark.parametrize("name", ["cube", "l_quads"])
def test_matches_libigl_bbw(name):
    V, T, bi, bv = prepared(name)
    W = np.asarray(bbw_mesh_weights(V, T, bi, bv))
    ref = igl.bbw(V, T, bi, bv)
    diff = np.abs(W - ref).max()
    print(f"{name}: max |BBW - igl.bbw| = {diff:.3g}")
    assert diff <= 1e-6
    # every route of the reduced solves gives the same weights: cached columns of a sparse LU (and a
    # cache so small that it is refilled and bypassed), and the plain method factoring each step
    Q = bilaplacian(V, T)
    for kwargs in ({"dense_limit": 0}, {"dense_limit": 0, "cache_bytes": 8 * len(V) * 5}, {"reduced": False}):
        W_other, _ = BoxQP(Q, bi, **kwargs).solve(bv)
        np.testing.assert_allclose(W_other, W, atol=1e-9, err_msg=str(kwargs))
        # the columns run on threads with one BLAS thread each; in the sparse mode each thread caches
        # its own columns of Q^-1, so only the order of a sum can change
        one, _ = BoxQP(Q, bi, workers=1, **kwargs).solve(bv)
        three, _ = BoxQP(Q, bi, workers=3, **kwargs).solve(bv)
        np.testing.assert_allclose(three, one, atol=1e-14, rtol=0, err_msg=str(kwargs))
    # with a dense inverse, the same bits whatever the number of threads
    np.testing.assert_array_equal(BoxQP(Q, bi, workers=3).solve(bv)[0], BoxQP(Q, bi, workers=1).solve(bv)[0])


def test_bilaplacian_matches_libigl_k2():
    # the unconstrained problem is igl.harmonic(..., k=2)
    V, T, bi, bv = prepared("cube")
    problem = bbw_problem(V, T, bi)
    w = np.zeros((len(V), bv.shape[1]))
    w[bi] = bv
    w[problem.f] = problem.unconstrained(bv)
    np.testing.assert_allclose(w, igl.harmonic(V, T, bi, bv, 2), atol=1e-10)


@pytest.mark.parametrize("name", ["cube", "l_quads"])
def test_invariants(name):
    c = cage(name)
    V, T, bi, bv = prepared(name)
    problem = bbw_problem(V, T, bi)
    W, inactive = problem.solve(bv)
    n = c.n_vertices
    assert W.min() >= 0 and W.max() <= 1
    np.testing.assert_array_equal(W[:n], np.eye(n))  # Lagrange
    np.testing.assert_array_equal(W[bi], bv)  # boundary values held exactly
    # KKT: gradient zero off the bounds, non-negative at 0, non-positive at 1
    Q = bilaplacian(V, T)
    g = (Q @ W)[problem.f]
    Wf = W[problem.f]
    scale = np.abs((Q @ np.where(np.isin(np.arange(len(V)), bi)[:, None], W, 0.0))[problem.f]).max()
    assert np.abs(g[(Wf > 0) & (Wf < 1)]).max() <= 1e-8 * scale  # the solver's tolerance is 1e-10
    assert g[Wf <= 0].min() >= -1e-8 * scale
    assert not inactive[bi].any()


def _box_qp_reference(Q, q, lo, hi):
    """An independent solve of a small dense box QP: SciPy's L-BFGS-B on the same objective."""
    from scipy.optimize import minimize

    res = minimize(lambda x: (0.5 * x @ Q @ x + q @ x, Q @ x + q), np.zeros(len(q)), jac=True,
                   method="L-BFGS-B", bounds=[(lo, hi)] * len(q), options={"ftol": 1e-15, "gtol": 1e-12})  # fmt: skip
    return res.x


def test_box_qp_matches_an_independent_solver_on_a_small_problem():
    rng = np.random.default_rng(0)
    n = 12
    B = rng.standard_normal((n, n))
    Q = B @ B.T + 0.1 * np.eye(n)
    q = rng.standard_normal(n) * 3
    import scipy.sparse as sp

    x, _, it, viol = box_qp_column(sp.csr_matrix(Q), q, 0.0, 1.0, np.zeros(n))
    assert viol <= 1e-10
    ref = _box_qp_reference(Q, q, 0.0, 1.0)
    np.testing.assert_allclose(x, ref, atol=1e-6)
    assert ((x <= 0) | (x >= 1)).any()  # the bounds are active somewhere


def test_rows_normalized_and_lbs_rest_pose():
    c = cage("l_prism")
    x = random_inside_l(np.random.default_rng(0), 40)
    binding = cj.bind(x, c, method="bbw", embedding=tet_mesh("l_prism"))
    W = np.asarray(binding.weights)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    assert W.min() >= 0
    np.testing.assert_allclose(binding.deform(c.vertices), x, atol=1e-12)  # rest pose exactly
    # a pure translation of the cage translates the points (LBS with translations)
    t = np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(binding.deform(np.asarray(c.vertices) + t), x + t, atol=1e-12)
    # W^T C' is not the rest pose (BBW has no linear precision) but LBS is
    assert np.abs(W @ np.asarray(c.vertices) - x).max() > 1e-6
    posed = jax.jit(lambda b, cv: b.deform(cv))(binding, c.vertices)  # pose is jit-able
    np.testing.assert_allclose(posed, x, atol=1e-12)
    g = jax.grad(lambda cv: jnp.sum(binding.deform(cv) ** 2))(jnp.asarray(c.vertices))
    assert np.all(np.isfinite(g))


def test_progress_bar_over_handles(capsys):
    c = cage("l_prism")
    x = random_inside_l(np.random.default_rng(1), 5)
    binding = cj.bind(x, c, method="bbw", embedding=tet_mesh("l_prism"), progress=True)
    err = capsys.readouterr().err
    assert "box QP" in err and f"{c.n_vertices}/{c.n_vertices}" in err
    quiet = cj.bind(x, c, method="bbw", embedding=tet_mesh("l_prism"), progress=False)
    assert "box QP" not in capsys.readouterr().err
    np.testing.assert_array_equal(binding.weights, quiet.weights)


def _interior_handle(V, T, where):
    """A point strictly inside the mesh on an interior tet face, edge or vertex (or inside a tet)."""
    from cagejax.embedding._fem import boundary_faces

    on_boundary = np.zeros(len(V), dtype=bool)
    on_boundary[boundary_faces(T).ravel()] = True
    inner = T[~on_boundary[T].any(axis=1)]  # tets with no corner on the boundary
    if where == "vertex":
        return V[inner[0, 0]]
    k = {"tet": 4, "face": 3, "edge": 2}[where]
    return V[inner[0, :k]].mean(axis=0)


@pytest.mark.parametrize("where", ["tet", "face", "edge", "vertex"])
def test_point_handles(where):
    """A handle may lie anywhere strictly inside the embedding, also on a tet face, an edge or a
    vertex of it (which of these a given point is depends on the mesh)."""
    c = cage("cube")
    V, T = tet_mesh("cube")
    handle = _interior_handle(V, T, where)[None]
    x = np.random.default_rng(4).uniform(-0.8, 0.8, (20, 3))
    binding = cj.bind(np.concatenate([x, handle]), c, method="bbw", embedding=(V, T), handles=handle)
    n_added = len(binding.extra["tet_vertices"]) - len(V)
    assert n_added == (0 if where == "vertex" else 1)
    W = np.asarray(binding.weights)
    assert W.shape == (21, 9)
    np.testing.assert_allclose(W[-1], np.eye(9)[8], atol=1e-12)  # Kronecker at the handle
    np.testing.assert_allclose(binding.deform(c.vertices), binding.points, atol=1e-12)
    # the handle follows the cage through its mean value coordinates: an affine map moves it affinely
    A = np.diag([1.2, 0.9, 1.0])
    moved = binding.deform(np.asarray(c.vertices) @ A.T)
    np.testing.assert_allclose(moved[-1], handle[0] @ A.T, atol=1e-12)
    # or explicitly
    from cagejax.coordinates._bbw import bbw_pose

    out = bbw_pose(binding, c.vertices, deformed_handles=handle + 1.0)
    np.testing.assert_allclose(out[-1], handle[0] + 1.0, atol=1e-12)


def test_gradient_wrt_boundary_values_matches_finite_differences():
    """The box-constrained solution is piecewise linear in the boundary values (linear while the
    active set stays), so the VJP is checked by central differences along directions whose steps
    stay on the active set of `g0`: there the differences are exact up to round-off. Directions
    whose steps change the active set (some weight within a step of a bound) are skipped."""
    V, T, bi, bv = prepared("cube")
    problem = bbw_problem(V, T, bi)
    rng = np.random.default_rng(5)
    probe = jnp.asarray(rng.standard_normal((len(V), 2)))
    from cagejax._qp import box_qp_solve

    g0 = jnp.asarray(bv[:, :2])

    def f(g):
        return jnp.sum(probe * box_qp_solve(problem, g) ** 2)

    grad = np.asarray(jax.grad(f)(g0))
    assert np.all(np.isfinite(grad)) and np.all(np.isfinite(jax.jit(jax.grad(f))(g0)))
    W, inactive = problem.solve(np.asarray(g0))
    eps, checked = 1e-7, 0
    for _ in range(20):
        d = rng.standard_normal(g0.shape)
        steps = [np.asarray(g0) + s * eps * d for s in (1.0, -1.0)]
        if not all(np.array_equal(problem.solve(g)[1], inactive) for g in steps):
            continue
        fd = (float(f(steps[0])) - float(f(steps[1]))) / (2 * eps)
        np.testing.assert_allclose(np.vdot(grad, d), fd, rtol=1e-6, atol=1e-8)
        checked += 1
        if checked == 4:
            break
    assert checked == 4, f"only {checked} of 20 directions kept the active set for a step of {eps}"
    # the adjoint solve through cached sparse-LU columns and through per-column factorizations agree
    r = rng.standard_normal(W.shape)
    ref = problem.adjoint(r, inactive)
    for kwargs in ({"dense_limit": 0}, {"reduced": False}):
        other = BoxQP(bilaplacian(V, T), bi, **kwargs)
        np.testing.assert_allclose(other.adjoint(r, inactive), ref, rtol=1e-8, atol=1e-10)


def test_errors():
    c = cage("cube")
    with pytest.raises(emb.EmbeddingError, match="outside"):
        bbw(np.array([[0.0, 0.0, 3.0]]), c, embedding=tet_mesh("cube"))
    with pytest.raises(QPError, match="did not converge"):
        V, T, bi, bv = prepared("cube")
        BoxQP(bilaplacian(V, T), bi, max_iter=1, tol=1e-30).solve(bv)
    with pytest.raises(OptionError, match="workers"):
        BoxQP(bilaplacian(V, T), bi, workers=0)


@pytest.mark.slow
def test_spot_matches_libigl():
    _, spot_cage = shapes.spot()
    V, T, bi, bv = emb.prepare_embedding(spot_cage, edge_length_fac=0.05)
    W = np.asarray(bbw_mesh_weights(V, T, bi, bv))
    assert np.abs(W - igl.bbw(V, T, bi, bv)).max() <= 1e-5
