import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _cage_positions import cage_positions, rounding_bound
from conftest import random_inside_box, random_inside_l
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax._numerics import safe_sqrt, vcross
from cagejax.coordinates import somigliana, somigliana_deform
from cagejax.coordinates._green import lipman_stretch, unit_normals
from cagejax.coordinates._kernels import triangle_set as face_set
from cagejax.coordinates._rotations import similarity_registration
from cagejax.coordinates._somigliana import (
    _areas,
    _deform_rows,
    _face_derivatives,
    _face_frames,
    _hessian_entries,
    _swept_volumes,
    check_nu,
)

# docs/formulas.md §13 (cube [-1, 1]^3, x = (0.2, -0.1, 0.4), nu = 0.3, mu = 1)
T0_REF = [[0.125055508512, 0.018097448912, 0.044807037151], [0.024969688273, 0.118409640097, 0.036322011384],
          [0.040773217917, 0.024801552129, 0.135367318447]]  # fmt: skip
K0_REF = [[0.107359898609, 0.004863420893, 0.000363091824], [0.004863420893, 0.079620657787, 0.001810016487],
          [0.000363091824, 0.001810016487, 0.078432662109]]  # fmt: skip
NU = 0.3
N_POINTS = 8  # one compiled shape for the L-prism tests


def _gradients(y, faces, g):
    """Closed-form ``grad psibar_t`` and ``grad psi_t^k`` at ``y``, stacked ``(4, 3, t)``."""
    grads, _, _ = _face_derivatives(y, faces, g)
    return jnp.stack([jnp.stack(gr) for gr in grads])


def _hessians(y, faces, g):
    """Closed-form Hessians of ``psibar_t`` and ``psi_t^k`` at ``y``, ``(4, 3, t, 3)`` (the layout
    of ``jax.jacfwd(_gradients)``)."""
    _, factors, (_, psi, h) = _face_derivatives(y, faces, g)
    hess = _hessian_entries(factors, psi, h, faces, g)
    return jnp.stack([jnp.stack([jnp.stack(row, axis=-1) for row in hm]) for hm in hess])


@pytest.fixture(scope="module")
def l_coords(l_prism):
    rng = np.random.default_rng(0)
    x = np.concatenate([[[0.5, 0.5, 0.5], [1.5, 0.45, 0.55]], random_inside_l(rng, N_POINTS - 2, margin=0.1)])
    t_vertex, k_face = somigliana(x, l_prism.vertices, l_prism.triangles, nu=NU)
    return x, np.asarray(t_vertex), np.asarray(k_face)


def _quadrature(x, v, tris, nu, n=16):
    """docs/formulas.md §7.2: each triangle split into 3 quads, n x n Gauss-Legendre per quad."""
    a = 1.0 / (4 * np.pi)
    b = a / (4 * (1 - nu))
    g, w = np.polynomial.legendre.leggauss(n)
    g, w = 0.5 * (g + 1), 0.5 * w
    uu, vv = (m.reshape(-1) for m in np.meshgrid(g, g, indexing="ij"))
    ww = np.outer(w, w).reshape(-1)
    t_out = np.zeros((len(v), 3, 3))
    k_out = np.zeros((len(tris), 3, 3))
    for f, tri in enumerate(tris):
        p = v[tri]
        bc = np.eye(3)
        nrm = np.cross(p[1] - p[0], p[2] - p[0])
        nrm /= np.linalg.norm(nrm)
        mid = lambda i, j: 0.5 * (bc[i] + bc[j])  # noqa: E731
        cen = np.full(3, 1 / 3)
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            quad = [bc[i], mid(i, j), cen, mid(k, i)]  # barycentric corners
            lam = ((1 - uu) * (1 - vv))[:, None] * quad[0] + (uu * (1 - vv))[:, None] * quad[1]
            lam += (uu * vv)[:, None] * quad[2] + ((1 - uu) * vv)[:, None] * quad[3]
            xi = lam @ p
            du = (1 - vv)[:, None] * (quad[1] - quad[0]) + vv[:, None] * (quad[2] - quad[3])
            dv = (1 - uu)[:, None] * (quad[3] - quad[0]) + uu[:, None] * (quad[2] - quad[1])
            jac = np.linalg.norm(np.cross(du @ p, dv @ p), axis=1) * ww
            r = xi - x
            rn = np.linalg.norm(r, axis=1)
            rr = np.einsum("qa,qb->qab", r, r)
            nr = r @ nrm
            kk = ((a - b) / rn)[:, None, None] * np.eye(3) + (b / rn**3)[:, None, None] * rr
            skew = np.einsum("a,qb->qab", nrm, r) - np.einsum("qa,b->qab", r, nrm)
            tt = ((a - 2 * b) / rn**3)[:, None, None] * (nr[:, None, None] * np.eye(3) + skew)
            tt += (6 * b * nr / rn**5)[:, None, None] * rr
            k_out[f] += np.einsum("q,qab->ab", jac, kk)
            for c in range(3):
                t_out[tri[c]] += np.einsum("q,qab->ab", jac * lam[:, c], tt)
    return t_out, k_out


CUBE_POINTS = np.array([[0.2, -0.1, 0.4], [0.3, -0.2, 1.0], [0.3, -0.2, 1.0 - 1e-9], [1.0, 0.25, 1.0],
                        [1.0, 1.0, 1.0], [0.999, 0.999, 0.5], [0.0, 0.0, 0.0]])  # fmt: skip


@pytest.fixture(scope="module")
def cube_coords(cube):
    return somigliana(CUBE_POINTS, cube.vertices, cube.triangles, nu=NU)


def test_regression_values(cube_coords):
    t_vertex, k_face = cube_coords
    np.testing.assert_allclose(t_vertex[0, 0], T0_REF, atol=1e-12)
    np.testing.assert_allclose(k_face[0, 0], K0_REF, atol=1e-12)


def test_closed_form_matches_quadrature(l_prism, l_coords):
    x, t_vertex, k_face = l_coords
    v, t = np.asarray(l_prism.vertices), np.asarray(l_prism.triangles)
    for i in range(2):  # points 0.45 from the cage: 3 x 16^2 points per face converge to 1e-12
        t_ref, k_ref = _quadrature(x[i], v, t, NU)
        np.testing.assert_allclose(t_vertex[i], t_ref, atol=1e-11)
        np.testing.assert_allclose(k_face[i], k_ref, atol=1e-11)


def test_partition_of_unity_and_identity(l_prism, l_coords):
    x, t_vertex, k_face = l_coords
    np.testing.assert_allclose(t_vertex.sum(1), np.broadcast_to(np.eye(3), (N_POINTS, 3, 3)), atol=1e-12)
    tau0 = 2 * (1 + NU) / (1 - 2 * NU)
    n = np.asarray(unit_normals(l_prism.vertices, l_prism.triangles))
    rec = np.einsum("ncab,cb->na", t_vertex, np.asarray(l_prism.vertices)) + tau0 * np.einsum(
        "ntab,tb->na", k_face, n
    )
    np.testing.assert_allclose(rec, x, atol=1e-12)


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


VARIANTS = [("global", 1.0, 0.0), ("global", 1.0, 1.5), ("local", 1.0, 0.0), ("local", 0.5, 1.0)]


@pytest.mark.parametrize("variant,blend,bulging", VARIANTS)
def test_similarity_exact_rigid_invariant(l_prism, l_coords, variant, blend, bulging):
    x, t_vertex, k_face = l_coords
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    rng = np.random.default_rng(1)

    def pose(d):
        return np.asarray(somigliana_deform(t_vertex, k_face, v, d, t, nu=NU, variant=variant, blend=blend,
                                            bulging=bulging))  # fmt: skip

    np.testing.assert_allclose(pose(v), x, atol=1e-12)
    q = _rotation(rng)
    np.testing.assert_allclose(pose(1.8 * v @ q.T + [1, 2, 3]), 1.8 * x @ q.T + [1, 2, 3], atol=1e-11)
    deformed = v + 0.15 * rng.normal(size=v.shape)
    y = pose(deformed)
    np.testing.assert_allclose(pose(deformed @ q.T - 2.0), y @ q.T - 2.0, atol=1e-11)
    aff = np.diag([1.0, 2.0, 0.6])
    assert np.abs(pose(v @ aff.T) - x @ aff.T).max() > 1e-2  # not affine-exact
    if variant == "local" or bulging:
        plain = somigliana_deform(t_vertex, k_face, v, deformed, t, nu=NU)
        assert np.abs(y - plain).max() > 1e-4  # the variant changes the result


def _cayley(m):
    eye = jnp.broadcast_to(jnp.eye(3, dtype=m.dtype), m.shape)
    return jnp.linalg.solve((eye + m).swapaxes(-1, -2), (eye - m).swapaxes(-1, -2)).swapaxes(-1, -2)


def _reference_deform(t_vertex, k_face, rest_vertices, deformed_vertices, triangles, *, nu=0.3,
                       variant="global", blend=1.0, bulging=0.0):  # fmt: skip
    """main's pose before the GEMM rewrite (per-point einsums), kept as the reference."""
    nu = check_nu(nu)
    if variant not in ("global", "local"):
        raise ValueError(f"variant must be 'global' or 'local', got {variant!r}")
    t_vertex, k_face = jnp.asarray(t_vertex), jnp.asarray(k_face)
    deformed = jnp.asarray(deformed_vertices)
    dtype = jnp.result_type(t_vertex.dtype, deformed.dtype)
    rest = jnp.asarray(rest_vertices).astype(dtype)
    deformed = deformed.astype(dtype)
    t_vertex, k_face = t_vertex.astype(dtype), k_face.astype(dtype)
    triangles = jnp.asarray(triangles, dtype=jnp.int32)
    blend = float(blend) if variant == "local" else 0.0

    r, s_g, trans = similarity_registration(rest, deformed)
    n0 = unit_normals(rest, triangles)
    area0 = _areas(rest, triangles)
    t_count = triangles.shape[0]
    if blend == 0.0:
        r_face = jnp.broadcast_to(r, (t_count, 3, 3))
        s_f = jnp.broadcast_to(s_g, (t_count,))
    else:
        frame_rest = _face_frames(rest, triangles)
        frame_def = _face_frames(deformed, triangles)
        r_local = frame_def @ frame_rest.swapaxes(-1, -2)
        rel = jnp.einsum("ba,tbc->tac", r, r_local)  # R^T r_f
        r_face = jnp.einsum("ab,tbc->tac", r, _cayley(blend * _cayley(rel)))
        stretch = lipman_stretch(rest, deformed, triangles)
        ratio = _areas(deformed, triangles) / area0
        s_f = blend * 0.5 * safe_sqrt(2.0 * stretch * stretch + 2.0 * ratio) + (1.0 - blend) * s_g
    h_f = s_f
    if float(bulging) != 0.0:
        registered = s_g * rest @ r.T + trans[None, :]
        a, b, c = (rest[triangles[:, k]] for k in range(3))
        vol0 = jnp.sum(a * jnp.cross(b, c)) / 6.0 * s_g**3
        h_f = s_f * jnp.exp(float(bulging) ** 2 * _swept_volumes(registered, deformed, triangles) / vol0)
    lam = nu / (1.0 - 2.0 * nu)
    tau = 2.0 * (h_f + lam * (2.0 * s_f + h_f))
    # force balance: least change (in the A_f-weighted norm) with sum_f A_f tau_f R_f n_f = 0
    dirs = jnp.einsum("tab,tb->ta", r_face, n0)
    gram = jnp.einsum("t,ta,tb->ab", area0, dirs, dirs)
    force = jnp.einsum("t,t,ta->a", area0, tau, dirs)
    tau = tau - dirs @ jnp.linalg.solve(gram, force)
    load = tau[:, None] * n0  # tau_f in the rest frame of each face

    if blend == 0.0:
        local_v = deformed @ r  # rows R^T v'_i
        y = jnp.einsum("ncab,cb->na", t_vertex, local_v) + jnp.einsum("ntab,tb->na", k_face, load)
        return y @ r.T

    skew = _cayley(jnp.einsum("ba,tbc->tac", r, r_face))
    adjacency = jnp.sum(jax.nn.one_hot(triangles, rest.shape[0], dtype=dtype), axis=1)  # (t, c)
    weight = adjacency * area0[:, None]
    mean_skew = jnp.einsum("tc,tab->cab", weight, skew) / jnp.sum(weight, axis=0)[:, None, None]
    r_vertex = jnp.einsum("ab,cbd->cad", r, _cayley(mean_skew))
    local_v = jnp.einsum("cba,cb->ca", r_vertex, deformed)  # R_i^T v'_i
    ty = jnp.einsum("cab,ncb->na", r_vertex, jnp.einsum("ncab,cb->nca", t_vertex, local_v))
    ky = jnp.einsum("tab,ntb->na", r_face, jnp.einsum("ntab,tb->nta", k_face, load))
    mat = jnp.einsum("cab,ncbd,ced->nae", r_vertex, t_vertex, r_vertex)
    return jnp.linalg.solve(mat, (ty + ky)[..., None])[..., 0]


@pytest.mark.slow
def test_pose_matches_reference(l_prism, l_coords):
    """The GEMM pose equals the per-point einsums it replaced, to rounding, also under a vmap."""
    _, t_vertex, k_face = l_coords
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    rng = np.random.default_rng(6)
    batch = v[None] + 0.15 * rng.normal(size=(2, *v.shape))
    batch[1] = 1.3 * batch[1] @ _rotation(rng).T
    for variant, blend, bulging in VARIANTS:
        kw = {"nu": NU, "variant": variant, "blend": blend, "bulging": bulging}
        ref = np.stack([_reference_deform(t_vertex, k_face, v, d, t, **kw) for d in batch])
        out = np.stack([somigliana_deform(t_vertex, k_face, v, d, t, **kw) for d in batch])
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-13 * l_prism.diagonal())
    # the last variant (local, bulging) batched
    out = jax.vmap(lambda d: somigliana_deform(t_vertex, k_face, v, d, t, **kw))(batch)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-13 * l_prism.diagonal())


@pytest.mark.slow
def test_pose_gradients(l_prism, l_coords):
    _, t_vertex, k_face = l_coords
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    rng = np.random.default_rng(2)
    deformed = v + 0.1 * rng.normal(size=v.shape)
    for kw in ({"variant": "global", "bulging": 1.0}, {"variant": "local", "blend": 0.7}):
        check_grads(lambda d: somigliana_deform(t_vertex[:2], k_face[:2], v, d, t, nu=NU, **kw), (deformed,),
                    order=1, modes=("rev",), atol=1e-5, rtol=1e-5)  # fmt: skip
    # the identity pose has repeated singular values in the registration: still finite
    grad = jax.grad(lambda d: somigliana_deform(t_vertex, k_face, v, d, t, nu=NU).sum())(v)
    assert np.all(np.isfinite(grad))
    # a global binding's pose, which reads sum_f K_f n_f only
    t_rows = jnp.asarray(np.moveaxis(t_vertex[:2], 1, 2))
    kn_sum = jnp.asarray(np.einsum("ntab,tb->na", k_face[:2], np.asarray(unit_normals(jnp.asarray(v), jnp.asarray(t)))))

    def pose(d):
        return _deform_rows(t_rows, None, kn_sum, v, d, t, nu=NU, blend=0.0, bulging=0.0)

    check_grads(pose, (deformed,), order=1, modes=("rev",), atol=1e-5, rtol=1e-5)
    assert np.all(np.isfinite(jax.grad(lambda d: pose(d).sum())(v)))


@pytest.mark.slow
def test_bind_deform_batched_float32_and_errors(l_prism):
    rng = np.random.default_rng(3)
    x = random_inside_l(rng, N_POINTS, margin=0.2)
    b = cj.bind(x, l_prism, method="somigliana", dtype="float32")
    c, t = l_prism.n_vertices, l_prism.triangles.shape[0]
    assert b.extra["T_rows"].shape == (N_POINTS, 3, c, 3) and b.extra["KN_sum"].shape == (N_POINTS, 3)
    assert b.extra["T_rows"].dtype == jnp.float32
    np.testing.assert_allclose(b.weights.sum(1), 1.0, atol=1e-5)  # weights: the GC phi = tr(T) / 3
    np.testing.assert_allclose(b.weights, np.einsum("naia->ni", b.extra["T_rows"]) / 3, atol=1e-5)
    v = np.asarray(l_prism.vertices, np.float32)
    batch = np.stack([v, 2 * v + 1])
    out = b.deform(batch)
    assert out.shape == (2, N_POINTS, 3) and out.dtype == jnp.float32
    np.testing.assert_allclose(out[0], x, atol=1e-5 * l_prism.diagonal())
    np.testing.assert_allclose(out[1], 2 * x + 1, atol=1e-5 * l_prism.diagonal())
    local = cj.bind(x, l_prism, method="somigliana", variant="local", dtype="float32")
    assert local.extra["KN_rows"].shape == (N_POINTS, 3, t) and local.extra["KN_rows"].dtype == jnp.float32
    np.testing.assert_allclose(local.deform(batch[1]), 2 * x + 1, atol=1e-5 * l_prism.diagonal())
    for nu in (0.5, -0.1, 0.7):
        with pytest.raises(ValueError, match="nu"):
            cj.bind(x, l_prism, method="somigliana", nu=nu)
    with pytest.raises(ValueError, match="variant"):
        cj.bind(x, l_prism, method="somigliana", variant="corotated")


def test_finite_on_and_near_the_cage(cube_coords):
    t_vertex, k_face = (np.asarray(a[1:]) for a in cube_coords)
    assert np.all(np.isfinite(t_vertex)) and np.all(np.isfinite(k_face))
    # on a face the coordinates are the limits from inside
    np.testing.assert_allclose(t_vertex[0], t_vertex[1], atol=1e-6)
    np.testing.assert_allclose(k_face[0], k_face[1], atol=1e-6)


def _face_data(cage):
    v = jnp.asarray(cage.vertices, jnp.float64)
    faces = face_set(v, jnp.asarray(cage.all_triangles, jnp.int32))
    area_sq = faces.area2 * faces.area2
    g = [tuple(c / area_sq for c in vcross(faces.edge[k], faces.normal2)) for k in range(3)]
    return faces, g


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cube", "spot"])
def test_closed_form_hessians_match_autodiff(name):
    """The closed-form Hessians equal the forward-mode derivatives of the closed-form gradients
    (which the quadrature test validates), inside and outside the cage."""
    cage = shapes.cube() if name == "cube" else shapes.spot()[1]
    faces, g = _face_data(cage)
    v = np.asarray(cage.vertices)
    lo, hi = v.min(0), v.max(0)
    x = lo + (hi - lo) * (1.6 * np.random.default_rng(4).random((16, 3)) - 0.3)  # ~half outside
    if name == "cube":
        x[0] = [0.2, -0.1, 0.4]
    ref = jax.jit(jax.vmap(jax.jacfwd(lambda y: _gradients(y, faces, g))))(x)
    hess = jax.jit(jax.vmap(lambda y: _hessians(y, faces, g)))(x)
    ref, hess = np.asarray(ref), np.asarray(hess)
    assert np.all(np.isfinite(hess))
    for i in range(4):  # H(psibar), H(psi^0), H(psi^1), H(psi^2), each (n, 3, t, 3)
        # both round off alike (~1e-12 absolute on far faces, checked against quadrature)
        scale = np.abs(ref[:, i]).max()
        np.testing.assert_allclose(hess[:, i], ref[:, i], rtol=0, atol=1e-10 * scale)
    sym = np.moveaxis(hess, 3, 2)  # (n, 4, t, 3, 3): Hessians are symmetric
    np.testing.assert_allclose(sym, np.swapaxes(sym, -1, -2), rtol=0, atol=1e-10 * np.abs(sym).max())


@pytest.mark.slow
def test_bind_gradients_wrt_points(cube):
    """Binding is differentiable in the query points (reverse mode through the closed-form
    Hessians), with finite gradients on faces, edges and vertices."""
    rng = np.random.default_rng(5)
    wt = rng.normal(size=(cube.n_vertices, 3, 3))
    wk = rng.normal(size=(cube.triangles.shape[0], 3, 3))

    def loss(x):
        t_vertex, k_face = somigliana(x, cube.vertices, cube.triangles, nu=NU)
        return jnp.einsum("ncab,cab->", t_vertex, wt) + jnp.einsum("ntab,tab->", k_face, wk)

    inside = CUBE_POINTS.copy()
    inside[1:] = random_inside_box(rng, [-1, -1, -1], [1, 1, 1], len(CUBE_POINTS) - 1, margin=0.1)
    # one compile each (check_grads would compile more): reverse mode against central differences
    grad, value = jax.jit(jax.grad(loss)), jax.jit(loss)
    d = rng.normal(size=inside.shape)
    step = 1e-5
    fd = (value(inside + step * d) - value(inside - step * d)) / (2 * step)
    np.testing.assert_allclose(np.sum(grad(inside) * d), fd, rtol=1e-7)
    assert np.all(np.isfinite(grad(CUBE_POINTS)))  # on a face, an edge, a vertex


def _position_cage(name):
    return shapes.box(divisions=(2, 2, 2)) if name == "box" else shapes.spot()[1]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["box", "spot"])
def test_every_face_edge_vertex_on_and_off_the_cage(name):
    """Face centroids, edge midpoints and vertices, on the cage and 1e-10..1e-4 diag off it on
    either side: inside, sum T = I and the rest pose maps each point to itself (both variants);
    outside, sum T = 0 and sum T v + tau0 sum K n = 0 (Somigliana identity, free term 0); on
    the cage, the limit of the values 1e-10 diag inside. Spot's edges used to map up to 0.15
    diag away (the free term at an edge is a full matrix)."""
    cage = _position_cage(name)
    x, kind, offset, inside = cage_positions(cage, per_kind=None if name == "box" else 40)
    v, t = np.asarray(cage.vertices), np.asarray(cage.all_triangles)
    diag = cage.diagonal()
    t_vertex, k_face = (np.asarray(a) for a in somigliana(x, v, t, nu=NU))
    assert np.all(np.isfinite(t_vertex)) and np.all(np.isfinite(k_face))
    bound = rounding_bound(offset, 1e2 if name == "box" else 1e3)
    pou = t_vertex.sum(1) - np.where(inside, 1.0, 0.0)[:, None, None] * np.eye(3)
    assert np.all(np.abs(pou).max(axis=(1, 2)) <= bound)
    tau0 = 2 * (1 + NU) / (1 - 2 * NU)
    n = np.asarray(unit_normals(jnp.asarray(v), jnp.asarray(t)))
    rec = np.einsum("ncab,cb->na", t_vertex, v) + tau0 * np.einsum("ntab,tb->na", k_face, n)
    assert np.all(np.abs(rec - np.where(inside[:, None], x, 0.0)).max(1) <= bound * diag)
    for variant in ("global", "local"):
        rest = np.asarray(somigliana_deform(t_vertex, k_face, v, v, t, nu=NU, variant=variant))
        assert np.all(np.abs(rest - x)[inside].max(1) <= bound[inside] * diag), variant
    on = offset == 0
    near = (offset == -1e-10) & inside  # the limit converges like distance (log distance)
    assert near.sum() == on.sum()  # -1e-10: inward, at every position
    np.testing.assert_allclose(t_vertex[on], t_vertex[near], rtol=0, atol=1e-4)
    np.testing.assert_allclose(k_face[on], k_face[near], rtol=0, atol=1e-5)
    assert set(kind[on]) == {"face", "edge", "vertex"}


def _with_options(binding, **options):
    opts = {**binding.options_dict, **options}
    return cj.Binding(binding.method, tuple(sorted(opts.items())), binding.cage, binding.points,
                      binding.weights, binding.extra)  # fmt: skip


@pytest.mark.slow
def test_binding_layout_and_pose(l_prism, l_coords, tmp_path):
    """A binding stores ``T`` by rows and ``K_f n_f`` by rows, or only their sum for the global
    variant without bulging: its pose equals the full-blocks pose to rounding in every variant;
    float32 storage of a float64 bind poses to 1e-6 diag; bindings saved with vertex blocks
    (before the row layout) still load and pose alike."""
    x, t_vertex, k_face = l_coords
    v, t = np.asarray(l_prism.vertices), l_prism.triangles
    n = np.asarray(unit_normals(jnp.asarray(v), jnp.asarray(t)))
    kn = np.einsum("ntab,tb->nta", k_face, n)
    glob = cj.bind(x, l_prism, method="somigliana", nu=NU)
    assert set(glob.extra) == {"T_rows", "KN_sum"}
    np.testing.assert_allclose(glob.extra["T_rows"], np.moveaxis(t_vertex, 1, 2), rtol=0, atol=1e-14)
    np.testing.assert_allclose(glob.extra["KN_sum"], kn.sum(1), rtol=0, atol=1e-14)
    compute = cj.methods()["somigliana"].compute
    expected = {"weights": (len(x), len(v)), "T_rows": (len(x), 3, len(v), 3), "KN_rows": (len(x), 3, len(t))}
    for opts in ({"variant": "local"}, {"bulging": 1.0}):  # per-face tractions: K_f n_f by rows
        out = jax.eval_shape(lambda p, o=opts: compute(p, l_prism, nu=NU, **o), x)
        assert {k: a.shape for k, a in out.items()} == expected
    extra = {"T_rows": glob.extra["T_rows"], "KN_rows": jnp.asarray(kn.swapaxes(1, 2))}
    local = cj.Binding(glob.method, glob.options, glob.cage, glob.points, glob.weights, extra)
    glob32 = cj.bind(x, l_prism, method="somigliana", nu=NU, dtype="float32")
    assert glob32.extra["T_rows"].dtype == jnp.float32
    old = cj.Binding(local.method, local.options, local.cage, local.points, local.weights,
                     {"T": jnp.asarray(t_vertex), "KN": jnp.asarray(kn)})  # fmt: skip
    old.save(tmp_path / "old.npz")
    old = cj.load_binding(tmp_path / "old.npz")
    rng = np.random.default_rng(8)
    deformed = v + 0.15 * rng.normal(size=v.shape)
    for variant, blend, bulging in VARIANTS:
        kw = {"nu": NU, "variant": variant, "blend": blend, "bulging": bulging}
        ref = somigliana_deform(t_vertex, k_face, v, deformed, t, **kw)
        opts = {"variant": variant, "blend": blend, "bulging": bulging}
        per_face = variant == "local" or bulging
        for b in (local, old) if per_face else (glob, local, old):
            out = _with_options(b, **opts).deform(deformed)
            np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12 * l_prism.diagonal())
        if not per_face:
            out32 = glob32.deform(deformed)
            assert out32.dtype == jnp.float64  # float32 GEMMs, float64 cage quantities and result
            np.testing.assert_allclose(out32, ref, rtol=0, atol=1e-6 * l_prism.diagonal())
        else:
            with pytest.raises(cj.CagejaxError, match="only sum_f K_f n_f"):
                _with_options(glob, **opts).deform(deformed)
