"""MEC (Hormann & Sukumar 2008) and MLC (Chang, Deng, Hormann 2023).

Compile time dominates: every call goes through one jitted function per method and cage with
a fixed number of points (`N`), padded.
"""

import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_box, random_inside_l
from jax.test_util import check_grads
from scipy.optimize import minimize

import cagejax as cj
from cagejax import shapes
from cagejax.coordinates import NewtonConfig, OutsideCageError, mec, mlc

# docs/formulas.md §13: MEC-1 on the triangulated cube [-1, 1]^3 at x = (0.2, -0.1, 0.4)
MEC_CUBE_REF = [0.005490410027, 0.183797117424, 0.084709262254, 0.126003210296,
                0.108266431187, 0.252446041360, 0.101533896550, 0.137753630903]  # fmt: skip
N = 32
CUBE = shapes.cube()
L = shapes.l_prism()
CUBE_Q = shapes.cube(quads=True)
L_Q = shapes.l_prism(quads=True)


def _faces(cage):
    return cage.triangles if cage.quads.shape[0] == 0 else (cage.triangles, cage.quads)


@jax.jit
def _mec_tri(p, v, t):
    return mec(p, v, t, return_info=True)


@jax.jit
def _mec_tq(p, v, t, q):
    return mec(p, v, (t, q), return_info=True)


@jax.jit
def _mlc_tri(p, v, t):
    return mlc(p, v, t, return_info=True)


def run(method, cage, points):
    """Weights and info of `points` (padded to N rows) through the jitted function."""
    points = np.asarray(points, float)
    n = len(points)
    assert n <= N
    padded = np.concatenate([points, np.repeat(points[:1], N - n, axis=0)])
    v = np.asarray(cage.vertices)
    if method == "mlc":
        w, info = _mlc_tri(padded, v, np.asarray(cage.all_triangles))
    elif cage.quads.shape[0] == 0:
        w, info = _mec_tri(padded, v, np.asarray(cage.triangles))
    else:
        w, info = _mec_tq(padded, v, np.zeros((0, 3), np.int32) if cage.triangles.shape[0] == 0
                          else np.asarray(cage.triangles), np.asarray(cage.quads))  # fmt: skip
    return np.asarray(w)[:n], {k: np.asarray(a)[:n] for k, a in info.items()}


# ---- independent float64 references: the same convex problems, naive NumPy + scipy.optimize --


def _mec_reference(x, v, faces, prior="eq19"):
    diag = np.linalg.norm(v.max(0) - v.min(0))
    unit = 1.0 if prior == "eq19" else diag**2 / 12
    log_m = np.zeros(len(v))
    for f in faces:
        p = v[f]
        sub = sum(0.5 * np.linalg.norm(np.cross(p[k] - x, p[(k + 1) % len(f)] - x)) for k in range(len(f)))
        area = 0.5 * np.linalg.norm(sum(np.cross(p[k], p[(k + 1) % len(f)]) for k in range(len(f))))
        log_m[f] -= np.log((sub - area) / unit)
    m = np.exp(log_m - log_m.max())
    vt = v - x

    def lam(xi):
        z = np.log(m) - vt @ xi
        z = np.exp(z - z.max())
        return z / z.sum()

    def fun(xi):
        z = np.log(m) - vt @ xi
        return z.max() + np.log(np.exp(z - z.max()).sum())

    def jac(xi):
        return -lam(xi) @ vt

    def hess(xi):
        la = lam(xi)
        g = la @ vt
        return (vt * la[:, None]).T @ vt - np.outer(g, g)

    res = minimize(fun, np.zeros(3), jac=jac, hess=hess, method="trust-exact", options={"gtol": 1e-13})
    return lam(res.x)


def _mlc_reference(x, v, tris, normalized=True):
    """Ströter et al. 2024, Section 7.2 (docs/formulas.md §12), naive NumPy: per-face mean vectors
    ``m_f`` with their coefficients, averaged normalized (``t_i = sum m_f / |m_f|``) or not, the
    convex MLC on the averaged directions by damped Newton kept inside its domain, and the
    back-transform. Returns the coordinates and whether the Newton solve converged."""
    e = v - x
    c = len(v)
    t_sum = np.zeros((c, 3))
    faces = []
    for t in tris:
        q = e[t]
        normals = [np.cross(q[(k + 1) % 3], q[(k + 2) % 3]) for k in range(3)]
        theta = [np.arctan2(np.linalg.norm(normals[k]), q[(k + 1) % 3] @ q[(k + 2) % 3]) for k in range(3)]
        m = sum(theta[k] * normals[k] / (2 * np.linalg.norm(normals[k])) for k in range(3))
        det = q[0] @ normals[0]
        a = np.array([normals[k] @ m / det for k in range(3)])  # m = sum_k a_k e_k
        if det < 0:
            m, a = -m, -a
        scale = 1 / np.linalg.norm(m) if normalized else 1.0
        faces.append((t, a * scale))
        t_sum[t] += m * scale
    norms = np.linalg.norm(t_sum, axis=1)
    w = t_sum / norms[:, None]
    eta = np.zeros(3)
    for _ in range(200):
        s = c + w @ eta
        mu = 1 / s
        g = -mu @ w
        if np.linalg.norm(g) / mu.sum() < 1e-13:
            break
        step = -np.linalg.solve((w * (mu**2)[:, None]).T @ w, g)
        t = 1.0
        while t > 1e-14:
            s_new = c + w @ (eta + t * step)
            if np.all(s_new > 0) and -np.log(s_new).sum() <= -np.log(s).sum() + 1e-4 * t * g @ step:
                break
            t *= 0.5
        eta = eta + t * step
    mu = 1 / (c + w @ eta)
    converged = np.linalg.norm(mu @ w) / mu.sum() < 1e-11
    lam = np.zeros(c)
    for t, a in faces:
        lam[t] += a * (mu[t] / norms[t]).sum()
    return lam / lam.sum(), converged


# ---------------------------------------------------------------------------------------------


def test_mec_regression_values():
    w, info = run("mec", CUBE, [[0.2, -0.1, 0.4]])
    np.testing.assert_allclose(w[0], MEC_CUBE_REF, atol=1e-9)
    assert info["converged"].all()


def _interior(name, n, seed=0, margin=0.02):
    rng = np.random.default_rng(seed)
    return random_inside_l(rng, n, margin) if name == "l" else random_inside_box(rng, -1, 1, n, margin)


@pytest.mark.parametrize("method", ["mec", "mlc"])
@pytest.mark.parametrize("name", ["cube", pytest.param("l", marks=pytest.mark.slow)])
def test_reproduction_partition_positivity_and_reference(method, name):
    cage = {"cube": CUBE, "l": L}[name]
    x = _interior(name, N, seed=1)
    w, info = run(method, cage, x)
    v = np.asarray(cage.vertices)
    tol = NewtonConfig().tolerance(np.float64)
    assert info["converged"].all()
    assert info["steps"].max() < 25
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-13)
    assert np.all(w >= 0)
    diag = cage.diagonal()
    np.testing.assert_allclose(w @ v, x, atol=tol * diag * (4 if method == "mec" else 1))
    np.testing.assert_allclose(info["residual"], np.linalg.norm(w @ v - x, axis=1) / diag, atol=1e-15)
    t = np.asarray(cage.triangles)
    for i in range(8):
        if method == "mec":
            np.testing.assert_allclose(w[i], _mec_reference(x[i], v, t), atol=1e-8)
            continue
        ref, ok = _mlc_reference(x[i], v, t)
        assert ok == (info["fallback"][i] == 0)  # the published solve exists exactly there
        if not ok:
            ref, ok = _mlc_reference(x[i], v, t, normalized=False)
        assert ok
        np.testing.assert_allclose(w[i], ref, atol=1e-8)


@pytest.mark.parametrize("method", ["mec", pytest.param("mlc", marks=pytest.mark.slow)])
def test_lagrange_at_vertices_faces_and_edges(method):
    """L-prism: delta at every vertex (including the concave ones 3 and 9), barycentric on faces,
    linear on edges."""
    v, t = np.asarray(L.vertices), np.asarray(L.triangles)
    rng = np.random.default_rng(3)
    b = rng.dirichlet(np.ones(3), size=8)
    faces = rng.choice(len(t), 8, replace=False)
    on_face = np.einsum("tk,tkd->td", b, v[t[faces]])
    s = rng.random(8)
    on_edge = s[:, None] * v[t[faces, 0]] + (1 - s[:, None]) * v[t[faces, 1]]
    w, info = run(method, L, np.concatenate([v, on_face, on_edge]))
    assert info["converged"].all()
    np.testing.assert_allclose(w[:12], np.eye(12), atol=1e-14)
    expected = np.zeros((8, 12))
    np.add.at(expected, (np.arange(8)[:, None], t[faces]), b)
    np.testing.assert_allclose(w[12:20], expected, atol=1e-12)
    expected = np.zeros((8, 12))
    np.add.at(expected, (np.arange(8), t[faces, 0]), s)
    np.add.at(expected, (np.arange(8), t[faces, 1]), 1 - s)
    np.testing.assert_allclose(w[20:], expected, atol=1e-12)


@pytest.mark.parametrize("method", ["mec", "mlc"])
def test_near_faces_of_non_convex_cage(method):
    """Approaching the L-prism's faces (the reflex ones too) from inside: converged, reproducing,
    and continuous with the face coordinates on the face."""
    targets = np.array([[1.0, 1.5, 0.5], [1.5, 1.0, 0.3], [0.5, 0.5, 0.0], [0.3, 1.7, 1.0]])
    inward = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]])
    hs = [1e-2, 1e-4, 1e-6, 1e-9, 1e-12]
    x = np.concatenate([targets] + [targets + h * inward for h in hs])
    w, info = run(method, L, x)
    assert info["converged"].all()
    np.testing.assert_allclose(w @ np.asarray(L.vertices), x, atol=1e-9)
    assert np.all(w >= 0)
    at = w[:4]
    for k, h in enumerate(hs):
        np.testing.assert_allclose(w[4 * (k + 1) : 4 * (k + 2)], at, atol=50 * h + 1e-9)


def test_pure_functions_flag_points_outside():
    """Called directly (no host-side check), points outside get NaN rows flagged as failed."""
    x = np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 1.5], [0.3, 0.2, 0.1]])
    w, info = run("mec", CUBE, x)
    assert list(info["converged"]) == [False, False, True]
    assert np.all(np.isnan(w[:2])) and np.all(np.isfinite(w[2]))


def test_mlc_outside_is_flagged_or_valid():
    x = np.array([[3.0, 0.2, 0.1], [1.2, 0.0, 0.0], [0.0, -5.0, 2.0]])
    w, info = run("mlc", CUBE, x)
    for wi, ok, xi in zip(w, info["converged"], x, strict=True):
        if ok:
            np.testing.assert_allclose(wi @ np.asarray(CUBE.vertices), xi, atol=1e-8)
        else:
            assert np.all(np.isnan(wi))


@pytest.mark.slow
@pytest.mark.parametrize("cage", [CUBE_Q, L_Q], ids=["cube", "l"])
def test_mec_quads_bilinear_on_faces(cage):
    v, q = np.asarray(cage.vertices), np.asarray(cage.quads)
    rng = np.random.default_rng(4)
    uv = rng.random((8, 2))
    faces = rng.choice(len(q), 8, replace=len(q) < 8)
    bil = np.stack([(1 - uv[:, 0]) * (1 - uv[:, 1]), uv[:, 0] * (1 - uv[:, 1]), uv[:, 0] * uv[:, 1],
                    (1 - uv[:, 0]) * uv[:, 1]], axis=1)  # fmt: skip
    on_face = np.einsum("fk,fkd->fd", bil, v[q[faces]])
    inside = _interior("l" if cage is L_Q else "cube", 12, seed=5)
    x = np.concatenate([on_face, v, inside])
    w, info = run("mec", cage, x)
    assert info["converged"].all()
    expected = np.zeros((8, len(v)))
    np.add.at(expected, (np.arange(8)[:, None], q[faces]), bil)
    np.testing.assert_allclose(w[:8], expected, atol=1e-12)
    np.testing.assert_allclose(w[8 : 8 + len(v)], np.eye(len(v)), atol=1e-14)
    np.testing.assert_allclose(w @ v, x, atol=1e-9)
    assert np.all(w >= 0)
    ref = np.stack([_mec_reference(p, v, q) for p in inside[:4]])
    np.testing.assert_allclose(w[8 + len(v) : 12 + len(v)], ref, atol=1e-8)


@pytest.mark.slow
def test_mec_polygon_faces():
    """A hexagonal prism with hexagon caps: polygon faces of arity 6 next to quads."""
    ang = np.arange(6) * np.pi / 3
    ring = np.c_[np.cos(ang), np.sin(ang)]
    v = np.concatenate([np.c_[ring, np.zeros(6)], np.c_[ring, np.ones(6)]])
    caps = np.array([[5, 4, 3, 2, 1, 0], [6, 7, 8, 9, 10, 11]])
    sides = np.array([[i, (i + 1) % 6, (i + 1) % 6 + 6, i + 6] for i in range(6)])
    x = np.array([[0.1, 0.2, 0.5], [-0.3, 0.4, 0.9], [0.2, -0.1, 1.0], [0.0, 0.0, 0.0]])
    w, info = jax.jit(lambda p: mec(p, v, (sides, caps), return_info=True))(x)
    assert np.asarray(info["converged"]).all()
    np.testing.assert_allclose(np.asarray(w) @ v, x, atol=1e-9)
    np.testing.assert_allclose(np.asarray(w).sum(1), 1.0, atol=1e-13)
    assert np.all(np.asarray(w) >= 0)
    # on a cap only the cap's vertices carry weight
    np.testing.assert_allclose(np.asarray(w)[2, :6], 0.0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(w)[3, 6:], 0.0, atol=1e-14)
    ref = _mec_reference(x[0], v, list(sides) + list(caps))
    np.testing.assert_allclose(np.asarray(w)[0], ref, atol=1e-8)


@pytest.mark.slow
@pytest.mark.parametrize("fn", [mec, mlc], ids=["mec", "mlc"])
def test_gradients_match_finite_differences(fn):
    """Through the implicit adjoint, w.r.t. the points and the cage vertices (reverse mode under
    jit; the vertices are perturbed so that the bounding box has no ties)."""
    rng = np.random.default_rng(6)
    x = random_inside_l(rng, 3, margin=0.1)
    v = np.asarray(L.vertices) + 0.01 * rng.normal(size=(12, 3))
    t = np.asarray(L.triangles)
    both = jax.jit(lambda p, c: fn(p, c, t))
    check_grads(lambda p: both(p, v), (x,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6, eps=1e-6)
    check_grads(lambda c: both(x, c), (v,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6, eps=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("fn", [mec, mlc], ids=["mec", "mlc"])
def test_gradients_finite_on_the_cage(fn):
    v, t = np.asarray(L.vertices), np.asarray(L.triangles)
    x = np.array([[1.0, 1.0, 0.5], [0.5, 0.5, 0.0], [1.0, 1.5, 0.5], [2.0, 0.0, 0.0]])
    jac = jax.jit(jax.jacrev(lambda p: fn(p, v, t)))(x)
    assert np.all(np.isfinite(jac))


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mec", "mlc"])
def test_float32(method):
    v = jnp.asarray(L.vertices, jnp.float32)
    t = np.asarray(L.triangles)
    x = _interior("l", N, seed=7, margin=0.01).astype(np.float32)
    x[:4] = [[1.0, 1.5, 0.5], [1.5, 1.0, 0.3], [1.0, 1.0, 0.5], [0.0, 0.0, 0.0]]  # on the cage
    fn = mec if method == "mec" else mlc
    w, info = jax.jit(lambda p: fn(p, v, t, return_info=True))(x)
    assert w.dtype == jnp.float32
    assert np.asarray(info["converged"]).all()
    w = np.asarray(w, np.float64)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(w @ np.asarray(L.vertices), x, atol=1e-4 * L.diagonal())


@pytest.mark.slow
def test_mec_prior_eq19_by_default_and_scale_invariant_option():
    """Eq. (19) measures areas in the model's units, so scaling a cage whose vertices have
    different valences changes the coordinates; the "scale_invariant" prior does not."""
    x = _interior("l", 8, seed=8)
    v, t = np.asarray(L.vertices), np.asarray(L.triangles)
    s, shift = 1e2, 5.0
    eq19 = jax.jit(lambda p, c: mec(p, c, t))
    inv = jax.jit(lambda p, c: mec(p, c, t, prior="scale_invariant"))
    w = np.asarray(eq19(x, v))
    np.testing.assert_allclose(w[:3], np.stack([_mec_reference(p, v, t) for p in x[:3]]), atol=1e-8)
    w_scaled = np.asarray(eq19(s * x + shift, s * v + shift))
    np.testing.assert_allclose(w_scaled[:3], np.stack([_mec_reference(s * p + shift, s * v + shift, t)
                                                       for p in x[:3]]), atol=1e-8)  # fmt: skip
    assert np.abs(w_scaled - w).max() > 1e-3  # not scale invariant, as published
    wi = np.asarray(inv(x, v))
    np.testing.assert_allclose(wi[:3], np.stack([_mec_reference(p, v, t, "scale_invariant") for p in x[:3]]),
                               atol=1e-8)  # fmt: skip
    np.testing.assert_allclose(np.asarray(inv(s * x + shift, s * v + shift)), wi, atol=1e-8)
    with pytest.raises(cj.OptionError, match="prior"):
        mec(x, v, t, prior="unit")


def test_mlc_published_coordinates_missing_falls_back_and_flags():
    """docs/formulas.md §12: on the 12-triangle cube the origin is outside the hull of the averaged
    normalized directions at x = (0.0236, 0.9009, -0.7117); the point gets the unnormalized
    averaging (reproducing, positive), flagged in the binding."""
    v, t = np.asarray(CUBE.vertices), np.asarray(CUBE.triangles)
    bad = np.array([0.0236, 0.9009, -0.7117])
    _, ok = _mlc_reference(bad, v, t)
    assert not ok
    x = np.stack([bad, [0.2, -0.1, 0.4]])
    w, info = run("mlc", CUBE, x)
    assert info["converged"].all()
    assert list(info["fallback"]) == [1, 0]
    np.testing.assert_allclose(w @ v, x, atol=1e-10 * CUBE.diagonal())
    assert np.all(w >= 0)
    ref, ok = _mlc_reference(bad, v, t, normalized=False)
    assert ok
    np.testing.assert_allclose(w[0], ref, atol=1e-8)
    b = cj.bind(x, CUBE, method="mlc")
    assert b.extra["fallback"].tolist() == [1, 0]
    np.testing.assert_allclose(b.deform(CUBE.vertices), x, atol=1e-10 * CUBE.diagonal())


@pytest.mark.parametrize("method", ["mec", pytest.param("mlc", marks=pytest.mark.slow)])
def test_just_outside_a_face_behaves_like_on_it(method):
    """Points outside a face by 1e-13 .. 1e-10 diagonals (within `outside_tol`): the coordinates
    of their projection, as the other interpolating methods give to that accuracy."""
    v = np.asarray(L.vertices)
    diag = L.diagonal()
    targets = np.array([[2.0, 0.5, 0.5], [0.5, 0.5, 0.0], [1.0, 1.5, 0.5], [0.3, 1.7, 1.0]])  # on faces
    outward = np.array([[1.0, 0, 0], [0, 0, -1.0], [1.0, 0, 0], [0, 0, 1.0]])
    hs = [1e-13, 1e-12, 1e-10]
    x = np.concatenate([targets] + [targets + h * diag * outward for h in hs])
    w, info = run(method, L, x)
    assert info["converged"].all()
    assert np.all(w >= 0)
    for k, h in enumerate(hs):
        rows = slice(4 * (k + 1), 4 * (k + 2))
        np.testing.assert_allclose(w[rows], w[:4], atol=1e-9)
        np.testing.assert_allclose(w[rows] @ v, x[rows], atol=2 * h * diag + 1e-14)
    b = cj.bind(x, L, method=method)  # the host-side check accepts them
    np.testing.assert_allclose(b.weights, w, atol=1e-12)


@pytest.mark.parametrize("method", ["mec", "mlc"])
def test_points_outside_are_refused_before_computing(method):
    """A clear `CagejaxError` naming how many points and which, not a runtime error from the
    compiled solve. MEC is defined in the convex hull (also outside a non-convex cage)."""
    notch = [1.5, 1.5, 0.5]  # outside the L-prism, inside its convex hull
    x = np.array([[0.5, 0.5, 0.5], [3.0, 0.2, 0.1], notch, [0.5, 0.5, 1.0 + 1e-6], [0.5, -2.0, 0.5]])
    far = [1, 3, 4] if method == "mec" else [1, 2, 3, 4]
    with pytest.raises(OutsideCageError, match=rf"{len(far)} of 5 points lie outside") as err:
        cj.bind(x, L, method=method)
    assert isinstance(err.value, cj.CagejaxError)
    assert f"(points {', '.join(map(str, far))};" in str(err.value)
    assert "outside_tol" in str(err.value)
    if method == "mec":
        b = cj.bind(x[[0, 2]], L, method="mec")
        np.testing.assert_allclose(b.deform(L.vertices), x[[0, 2]], atol=1e-9)


def test_cli_reports_outside_points_in_one_line(tmp_path):
    cube = shapes.cube()
    model = tmp_path / "model.obj"
    cj.save_mesh(model, np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 2.0], [0.5, 0.5, 0.5]]), np.array([[0, 1, 2]]))
    cage = tmp_path / "cage.obj"
    cj.save_mesh(cage, cube.vertices, cube.triangles)
    out = tmp_path / "b.npz"
    out.write_bytes(b"keep")
    proc = subprocess.run([sys.executable, "-m", "cagejax", "bind", str(model), str(cage), "--method", "mlc",
                           "-o", str(out)], capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 1
    assert "1 of 3 points lie outside the cage (points 1;" in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert out.read_bytes() == b"keep"


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mec", "mlc"])
def test_bind_and_deform(method):
    x = _interior("l", 20, seed=9)
    b = cj.bind(x, L, method=method)
    np.testing.assert_allclose(b.deform(L.vertices), x, atol=1e-9)
    assert b.weights.shape == (20, 12)
    assert cj.methods()[method].properties.positive


def test_config_validation():
    with pytest.raises(cj.OptionError, match="shrink"):
        NewtonConfig(shrink=1.5)
    with pytest.raises(cj.OptionError, match="tol"):
        NewtonConfig(tol=-1.0)
    assert NewtonConfig().tolerance(np.float32) == pytest.approx(250 * np.finfo(np.float32).eps)
    assert isinstance(NewtonConfig(), eqx.Module)
    with pytest.raises(ValueError, match="faces"):
        mec(np.zeros((1, 3)), CUBE.vertices, np.zeros((3, 2), int))


@pytest.mark.slow
def test_config_max_steps_reported_in_info():
    cfg = NewtonConfig(max_steps=1)
    _, info = jax.jit(lambda p: mec(p, CUBE.vertices, CUBE.triangles, config=cfg, return_info=True))(
        np.array([[0.2, -0.1, 0.4]])
    )
    assert not bool(info["converged"][0]) and int(info["steps"][0]) == 1
