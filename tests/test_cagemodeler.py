"""Agreement with CageModeler (the C++ application of Ströter et al. 2024) on Spot.

`tests/data/cagemodeler/` (see its README) holds CageModeler's deformed Spot vertices for one
deformed cage per method. cagejax must agree to 1e-8 of the cage diagonal wherever CageModeler
is right, and be right where it is not: there cagejax is checked against an independent
criterion (smoothness of the deformation, reproduction of the rest pose, or a long-double
evaluation of the published formulas), never against CageModeler.
"""

from pathlib import Path

import numpy as np
import pytest

import cagejax as cj
from cagejax import shapes

DATA = Path(__file__).parent / "data" / "cagemodeler"
TOL = 1e-8  # of the cage's bounding-box diagonal


@pytest.fixture(scope="module")
def spot_data():
    mesh, cage = shapes.spot()
    return {
        "x": np.asarray(mesh.vertices, np.float64),
        "cage": cage,
        "deformed": cj.load_cage(DATA / "spot_cage_deformed.obj"),
        "quad": cj.load_cage(DATA / "spot_quad_cage.obj"),
        "quad_deformed": cj.load_cage(DATA / "spot_quad_cage_deformed.obj"),
        "cm": dict(np.load(DATA / "spot_cagemodeler.npz")),
    }


def _deformed(data, method, quad=False, points=None, **options):
    cage, deformed = (data["quad"], data["quad_deformed"]) if quad else (data["cage"], data["deformed"])
    x = data["x"] if points is None else points
    binding = cj.bind(x, cage, method=method, **options)
    return np.asarray(binding.deform(deformed.vertices)), binding


def _error(a, b, cage):
    return np.linalg.norm(a - b, axis=1) / cage.diagonal()


def test_data_matches_the_bundled_spot(spot_data):
    assert spot_data["x"].shape == (2930, 3)
    assert spot_data["deformed"].n_vertices == spot_data["cage"].n_vertices == 120
    assert spot_data["quad"].quads.shape == (66, 4) and spot_data["quad"].triangles.shape[0] == 0
    assert set(spot_data["cm"]) == {"mvc", "green", "mlc", "mec1", "somigliana_nu0.3", "somigliana_nu0",
                                    "quad_qmvc", "quad_qgc"}  # fmt: skip


def test_mvc_agrees_everywhere(spot_data):
    y, _ = _deformed(spot_data, "mvc")
    assert _error(y, spot_data["cm"]["mvc"], spot_data["cage"]).max() < TOL


@pytest.mark.slow
def test_qmvc_quad_cage_agrees_everywhere(spot_data):
    y, _ = _deformed(spot_data, "qmvc", quad=True)
    assert _error(y, spot_data["cm"]["quad_qmvc"], spot_data["quad"]).max() < TOL


@pytest.mark.slow
def test_mec1_agrees_everywhere(spot_data):
    """Eq. (19) prior with areas in the model's units, as CageModeler."""
    y, b = _deformed(spot_data, "mec")
    assert _error(y, spot_data["cm"]["mec1"], spot_data["cage"]).max() < TOL
    assert float(np.asarray(b.weights).min()) >= 0


def _second_difference(data, method, idx, quad=False, **options):
    """cagejax's deformation at `idx` and the mean of its values at `x +- h e_k` (h = 1e-4
    diagonals): equal to O(h^2) where the deformation is smooth (inside the cage)."""
    cage = data["quad"] if quad else data["cage"]
    h = 1e-4 * cage.diagonal()
    x = data["x"][idx]
    offsets = np.concatenate([np.eye(3), -np.eye(3)]) * h
    pts = np.concatenate([x, (x[:, None, :] + offsets[None]).reshape(-1, 3)])
    y, _ = _deformed(data, method, quad=quad, points=pts, **options)
    return y[: len(idx)], y[len(idx) :].reshape(len(idx), 6, 3).mean(axis=1)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("method", "key", "options"),
    [("green", "green", {}), ("somigliana", "somigliana_nu0.3", {"nu": 0.3}),
     ("somigliana", "somigliana_nu0", {"nu": 0.0})],  # fmt: skip
)
def test_closed_forms_agree_where_cagemodeler_is_right(spot_data, method, key, options):
    """CageModeler's absolute thresholds (e.g. |w| > 1e-3) break at 9 of Spot's vertices (its
    README); everywhere else the outputs agree. At those 9 cagejax is smooth (its value is the
    mean of its neighbours' to O(h^2)) while CageModeler's is about 0.2 diagonals off."""
    cage = spot_data["cage"]
    y, _ = _deformed(spot_data, method, **options)
    err = _error(y, spot_data["cm"][key], cage)
    bad = np.flatnonzero(err >= TOL)
    assert len(bad) <= 9, bad
    if len(bad) == 0:
        return
    at, mean = _second_difference(spot_data, method, bad, **options)
    np.testing.assert_allclose(at, y[bad], atol=1e-12 * cage.diagonal())
    assert _error(at, mean, cage).max() < 1e-6
    assert _error(spot_data["cm"][key][bad], mean, cage).min() > 1e-3


@pytest.mark.slow
def test_qgc_quad_cage_right_where_cagemodeler_is_not(spot_data):
    """QGC on the quad cage: CageModeler integrates the quads by a Riemann sum, off by up to
    1.6e-3 of the diagonal (median 5e-4) at the Spot vertices. Against the converged reference
    quadrature (`tests/_qgc_reference.py`, an independent NumPy evaluation of the quad integrals)
    posed with the same deformed cage, cagejax agrees to 1e-6 of the diagonal and CageModeler
    does not."""
    from _qgc_reference import qgc_quad_terms

    from cagejax.coordinates import qgc_deform

    cage, deformed = spot_data["quad"], spot_data["quad_deformed"]
    pick = np.random.default_rng(0).choice(len(spot_data["x"]), 24, replace=False)
    y, _ = _deformed(spot_data, "qgc", quad=True)
    v, q = np.asarray(cage.vertices), np.asarray(cage.quads)
    phi, psi_q = qgc_quad_terms(spot_data["x"][pick], v, q)
    ref = np.asarray(qgc_deform(phi, np.zeros((len(pick), 0)), psi_q, v, deformed.vertices,
                                np.zeros((0, 3), int), q))  # fmt: skip
    assert _error(y[pick], ref, cage).max() < 1e-6
    assert _error(spot_data["cm"]["quad_qgc"][pick], ref, cage).max() > 1e-4


# ---- MLC: an independent long-double evaluation of the report's Section 7.2 construction -----


def _mlc_longdouble(x, v, tris):
    """Published MLC at one point in long double: normalized face mean vectors
    (``t_i = sum m_f / |m_f|``), damped Newton kept in its domain, back-transform. Returns the
    coordinates (float64) and whether the convex problem has a solution (False when a Newton
    iterate separates the origin from the directions, or no convergence)."""
    ld = np.longdouble
    e = np.asarray(v, ld)[np.asarray(tris)] - np.asarray(x, ld)  # (t, 3, 3)
    c = len(v)
    normals = np.stack([np.cross(e[:, (k + 1) % 3], e[:, (k + 2) % 3]) for k in range(3)], axis=1)
    norm_n = np.sqrt((normals**2).sum(-1))
    cosines = np.stack([(e[:, (k + 1) % 3] * e[:, (k + 2) % 3]).sum(-1) for k in range(3)], axis=1)
    theta = np.arctan2(norm_n, cosines)
    m = (theta[..., None] * normals / (2 * norm_n[..., None])).sum(1)  # (t, 3)
    det = (e[:, 0] * normals[:, 0]).sum(-1)
    a = (normals * m[:, None, :]).sum(-1) / det[:, None]  # m = sum_k a_k e_k
    sign = np.sign(det)
    m, a = m * sign[:, None], a * sign[:, None]
    scale = 1 / np.sqrt((m**2).sum(-1))
    t_sum = np.zeros((c, 3), ld)
    for k in range(3):
        np.add.at(t_sum, np.asarray(tris)[:, k], m * scale[:, None])
    norms = np.sqrt((t_sum**2).sum(-1))
    w = t_sum / norms[:, None]
    eta = np.zeros(3, ld)
    ok = False
    for _ in range(100):
        s = c + w @ eta
        mu = 1 / s
        g = -(mu @ w)
        if np.sqrt(g @ g) / mu.sum() < 1e-17:
            ok = True
            break
        proj = w @ eta
        if proj.min() >= 0 and proj.max() > 0:
            break  # certificate: no solution
        hess = (w * (mu**2)[:, None]).T @ w
        step = -np.linalg.solve(hess.astype(np.float64), g.astype(np.float64)).astype(ld)
        step = step - np.linalg.solve(hess.astype(np.float64), (hess @ step + g).astype(np.float64))  # refine
        t = ld(1)
        f0 = -np.log(s).sum()
        while t > 1e-30:
            s_new = c + w @ (eta + t * step)
            if s_new.min() > 0 and -np.log(s_new).sum() <= f0 + ld(1e-4) * t * (g @ step):
                break
            t /= 2
        eta = eta + t * step
    mu = 1 / (c + w @ eta)
    lam = np.zeros(c, ld)
    corner = (mu / norms)[np.asarray(tris)].sum(1) * scale
    for k in range(3):
        np.add.at(lam, np.asarray(tris)[:, k], a[:, k] * corner)
    return np.asarray(lam / lam.sum(), np.float64), ok


@pytest.mark.slow
@pytest.mark.skipif(np.finfo(np.longdouble).eps > 1e-18, reason="needs an extended-precision long double")
def test_mlc_published_coordinates_and_fallback_against_cagemodeler(spot_data):
    """The normalized averaging is ill-conditioned on Spot's cage (needle faces seen edge-on),
    so CageModeler's float64 evaluation is off by about 1e-7 of the diagonal at most vertices;
    cagejax's agrees with the long-double evaluation to 1e-9. Where CageModeler is right (within
    5e-9 of long double: about 5% of the vertices) the two agree to 1e-8. Where the published
    coordinates do not exist (or cannot be evaluated), cagejax's fallback keeps reproduction
    and positivity, flagged."""
    x, cage, deformed = spot_data["x"], spot_data["cage"], spot_data["deformed"]
    cm = spot_data["cm"]["mlc"]
    y, b = _deformed(spot_data, "mlc")
    fallback = np.asarray(b.extra["fallback"])
    weights = np.asarray(b.weights)
    assert weights.min() >= 0
    np.testing.assert_allclose(b.deform(cage.vertices), x, atol=1e-9 * cage.diagonal())
    assert 0 < np.count_nonzero(fallback) < 0.01 * len(x)
    v, t = np.asarray(cage.vertices), np.asarray(cage.all_triangles)
    rng = np.random.default_rng(0)
    sample = rng.choice(np.flatnonzero(fallback == 0), 120, replace=False)
    ref = np.stack([_mlc_longdouble(x[i], v, t)[0] for i in sample])
    ref_y = ref @ np.asarray(deformed.vertices)
    assert _error(y[sample], ref_y, cage).max() < 1e-9
    cm_right = _error(cm[sample], ref_y, cage) < 5e-9
    assert cm_right.sum() >= 3  # about 5% of the vertices
    assert _error(y[sample][cm_right], cm[sample][cm_right], cage).max() < TOL
    assert _error(cm[sample], ref_y, cage).max() > 1e-8  # CageModeler is not right everywhere
    # no published solution: the long-double Newton finds a separating direction; CageModeler's
    # output there is far from any reproducing coordinates, cagejax's reproduce the rest pose
    flagged = np.flatnonzero(fallback)
    exists = [_mlc_longdouble(x[i], v, t)[1] for i in flagged]
    assert not all(exists)
    missing = flagged[~np.asarray(exists)]
    assert _error(cm[missing], y[missing], cage).max() > 1e-4

