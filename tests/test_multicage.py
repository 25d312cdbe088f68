"""Multilevel cages (*Cages): validation, affine reproduction, C1 blend across shared faces,
exactness away from the blend zone, locality, hierarchy, files."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_l
from jax.test_util import check_grads

import cagejax as cj
from cagejax import multicage as mcj
from cagejax import shapes


@pytest.fixture(scope="module")
def split_l():
    """The L-prism split by the plane x = 1 into the boxes [0,1]x[0,2]x[0,1] and [1,2]x[0,1]x[0,1]."""
    return mcj.split_by_plane(shapes.l_prism(), [1.0, 0.0, 0.0], 1.0)


@pytest.fixture(scope="module")
def points_l():
    return random_inside_l(np.random.default_rng(0), 120, margin=0.01)


@pytest.fixture(scope="module")
def bound_mixed(split_l, points_l):
    """MVC in the large box, Green coordinates in the small one, blended over 10% of the diagonal."""
    return mcj.bind(points_l, split_l, ["mvc", "green"], blend_width=0.1)


def _smooth_deformation(v):
    return v + 0.15 * np.sin(2.3 * v[:, [1, 2, 0]]) + 0.1 * np.cos(1.7 * v)


def _line_across(x0, direction, eps):
    """Five points on a line through `x0` at steps -2, -1, 0, 1, 2 times `eps`."""
    return np.asarray(x0)[None, :] + np.arange(-2, 3)[:, None] * eps * np.asarray(direction)[None, :]


def _kink_and_jump(f, eps):
    """Jump of the one-sided difference quotients at the middle of 5 points, and the value jump."""
    left, right = (f[2] - f[1]) / eps, (f[3] - f[2]) / eps
    return float(np.abs(right - left).max()), float(np.abs(f[3] - f[1]).max())


def test_split_l_prism_structure(split_l):
    assert split_l.n_leaves == 2
    for k in range(2):
        shared = split_l.vertices[split_l.shared_faces[k]]
        np.testing.assert_allclose(shared[..., 0], 1.0)  # the shared faces lie on x = 1
    area = sum(
        0.5 * np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0]))
        for t in split_l.vertices[split_l.shared_faces[0]]
    )
    np.testing.assert_allclose(area, 1.0)  # the unit square x = 1, 0 <= y, z <= 1
    np.testing.assert_allclose(split_l.enclosing.volume(), 3.0)
    np.testing.assert_allclose([c.volume() for c in split_l.leaf_cages], [2.0, 1.0])


def test_affine_reproduction(split_l, points_l, bound_mixed):
    p = points_l
    rng = np.random.default_rng(0)
    mb = mcj.bind(p, split_l, "mvc", blend_width=0.15)
    assert 0 < len(mb.blend_point_ids) < len(p)
    a = np.eye(3) + 0.3 * rng.normal(size=(3, 3))
    t = rng.normal(size=3)
    np.testing.assert_allclose(
        mb.deform(split_l.vertices @ a.T + t), p @ a.T + t, atol=1e-10 * split_l.diagonal
    )
    # with Green coordinates in one leaf: similarities (what GC reproduces) are reproduced
    q, _ = np.linalg.qr(a)
    s = 1.3 * q * np.sign(np.linalg.det(q))
    out = bound_mixed.deform(split_l.vertices @ s.T + t)
    np.testing.assert_allclose(out, p @ s.T + t, atol=1e-10 * split_l.diagonal)


@pytest.mark.parametrize(
    "methods", [["mvc", "green"], pytest.param("mvc", marks=pytest.mark.slow)], ids=["mvc+green", "mvc"]
)
def test_c1_across_shared_face_l_prism(split_l, methods):
    eps = 1e-4
    lines = [
        _line_across([1.0, y, z], [1.0, 0.0, 0.0], eps) for y, z in ((0.43, 0.57), (0.2, 0.8), (0.7, 0.3))
    ]
    p = np.concatenate(lines)
    deformed = _smooth_deformation(split_l.vertices)
    blended = np.asarray(mcj.bind(p, split_l, methods, blend_width=0.1).deform(deformed)).reshape(3, 5, 3)
    raw = np.asarray(mcj.bind(p, split_l, methods, blend_width=0.0).deform(deformed)).reshape(3, 5, 3)
    for line_b, line_r in zip(blended, raw, strict=True):
        kink, jump = _kink_and_jump(line_b, eps)
        assert kink < 1e-3 and jump < 4 * eps  # C1: one-sided slopes agree to O(eps)
        raw_kink, _ = _kink_and_jump(line_r, eps)
        assert raw_kink > 0.05  # without the blend each leaf alone has a kink (or a jump)


@pytest.mark.slow
def test_c1_across_shared_face_spot(spot):
    mesh, cage = spot
    mc = mcj.split_by_plane(cage, [0.0, 0.0, 1.0], -0.35)
    eps = 1e-4
    # points on the cut plane, well inside the cross-section
    inside = mesh.vertices[np.abs(mesh.vertices[:, 2] + 0.35) < 0.03]
    centre = inside.mean(axis=0)
    starts = [centre + 0.5 * (q - centre) for q in inside[:3]]
    p = np.concatenate([_line_across([s[0], s[1], -0.35], [0.0, 0.0, 1.0], eps) for s in starts])
    deformed = _smooth_deformation(mc.vertices)
    mb = mcj.bind(p, mc, ["mvc", "green"], blend_width=0.05)
    f = np.asarray(mb.deform(deformed)).reshape(len(starts), 5, 3)
    for line in f:
        kink, jump = _kink_and_jump(line, eps)
        assert kink < 1e-3 and jump < 10 * eps


def test_leaf_interior_equals_single_cage(split_l, points_l, bound_mixed):
    p, mb = points_l, bound_mixed
    deformed = _smooth_deformation(split_l.vertices)
    out = np.asarray(mb.deform(deformed))
    blended = np.zeros(len(p), bool)
    blended[np.asarray(mb.blend_point_ids)] = True
    for k, method in enumerate(("mvc", "green")):
        ids = np.asarray(mb.leaf_point_ids[k])
        # the leaf's binding holds its own points against its own vertices, nothing more
        assert mb.leaf_bindings[k].weights.shape == (len(ids), len(split_l.leaf_vertex_ids[k]))
        far = ids[~blended[ids]]
        assert far.size > 10
        single = cj.bind(p[far], split_l.leaf_cages[k], method).deform(deformed[split_l.leaf_vertex_ids[k]])
        np.testing.assert_allclose(out[far], single, rtol=0, atol=1e-13 * split_l.diagonal)


def test_locality(split_l, bound_mixed):
    mb = bound_mixed
    only_b = np.setdiff1d(split_l.leaf_vertex_ids[1], split_l.leaf_vertex_ids[0])
    assert only_b.size
    moved = split_l.vertices.copy()
    moved[only_b[0]] += [0.3, -0.2, 0.4]
    diff = np.abs(np.asarray(mb.deform(moved)) - np.asarray(mb.deform(split_l.vertices))).max(axis=1)
    in_a = np.asarray(mb.leaf_point_ids[0])
    blended = np.isin(in_a, np.asarray(mb.blend_point_ids))
    assert np.all(diff[in_a[~blended]] == 0.0)
    assert diff[np.asarray(mb.leaf_point_ids[1])].max() > 1e-3  # the moved leaf's points do move


def test_deform_batched_jit_grad(split_l, points_l, bound_mixed):
    p, mb = points_l, bound_mixed
    deformed = _smooth_deformation(split_l.vertices)
    batch = np.stack([deformed, split_l.vertices, deformed + 0.1])
    out = jax.jit(lambda m, v: m.deform(v))(mb, batch)
    assert out.shape == (3, len(p), 3)
    np.testing.assert_allclose(out[1], p, atol=1e-12)
    np.testing.assert_allclose(out[0], mb.deform(deformed), atol=1e-12)
    weights = jnp.asarray(np.random.default_rng(3).normal(size=(len(p), 3)))
    loss = jax.jit(lambda v: jnp.sum(weights * mb.deform(v)))
    check_grads(loss, (jnp.asarray(deformed),), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    g = jax.grad(loss)(jnp.asarray(split_l.vertices))
    assert bool(jnp.all(jnp.isfinite(g)))


@pytest.mark.slow
def test_float32(split_l, points_l):
    p = points_l
    mb = mcj.bind(p.astype(np.float32), split_l, ["mvc", "green"], blend_width=0.1, dtype="float32")
    out = mb.deform(split_l.vertices.astype(np.float32) * 2.0)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, 2.0 * p, atol=1e-5 * split_l.diagonal)


def test_save_load_roundtrip(split_l, bound_mixed, tmp_path):
    mb = bound_mixed
    path = tmp_path / "multi.npz"
    mb.save(path)
    assert [q.name for q in tmp_path.iterdir()] == ["multi.npz"]  # no temp file left behind
    back = mcj.load(path)
    deformed = _smooth_deformation(split_l.vertices)
    np.testing.assert_array_equal(back.deform(deformed), mb.deform(deformed))
    assert back.methods == ("mvc", "green")
    (tmp_path / "bad.npz").write_bytes(b"not a file")
    with pytest.raises(cj.BindingError, match="not a cagejax multibinding"):
        mcj.load(tmp_path / "bad.npz")


@pytest.mark.slow
def test_parent_hierarchy(split_l):
    rng = np.random.default_rng(6)
    p = random_inside_l(rng, 60, margin=0.02)
    coarse = shapes.box((-0.5, -0.5, -0.5), (2.5, 2.5, 1.5))
    mb = mcj.bind(p, split_l.parent(coarse), "mvc", blend_width=0.1)
    a = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    t = rng.normal(size=3)
    moved = np.asarray(coarse.vertices) @ a.T + t
    np.testing.assert_allclose(mb.leaf_vertices(moved), split_l.vertices @ a.T + t, atol=1e-12)
    np.testing.assert_allclose(mb.deform_parent(moved), p @ a.T + t, atol=1e-10)
    # a leaf-vertex offset on top refines locally: leaf 0's points outside the blend zone stay
    only_b = np.setdiff1d(split_l.leaf_vertex_ids[1], split_l.leaf_vertex_ids[0])
    offsets = np.zeros_like(split_l.vertices)
    offsets[only_b[0]] = [0.2, 0.1, -0.3]
    refined = np.asarray(mb.deform_parent(moved, offsets))
    base = p @ a.T + t
    in_a = np.asarray(mb.leaf_point_ids[0])
    far = in_a[~np.isin(in_a, np.asarray(mb.blend_point_ids))]
    np.testing.assert_allclose(refined[far], base[far], atol=1e-10)
    assert np.abs(refined - base).max() > 1e-3
    with pytest.raises(cj.BindingError, match="no parent cage"):
        mcj.bind(p, split_l, "mvc").deform_parent(moved)


def test_points_outside(split_l):
    p = np.array([[0.5, 0.5, 0.5], [1.5, 1.5, 0.5], [3.0, 0.5, 0.5]])
    with pytest.raises(cj.BindingError, match=r"2 points lie in no leaf .*\[1, 2\]"):
        mcj.bind(p, split_l, "mvc")
    mb = mcj.bind(p, split_l, "mvc", outside="nearest")
    np.testing.assert_allclose(mb.deform(split_l.vertices), p, atol=1e-9)
    with pytest.raises(cj.BindingError, match="no exterior extension"):
        mcj.bind(p, split_l, "pmvc", outside="nearest")
    # points on the boundary of a leaf (an outer face, an edge of the shared face) belong to it
    on = np.array([[0.0, 1.0, 0.5], [1.0, 0.25, 0.0], [2.0, 0.5, 0.5], [1.0, 1.0, 1.0]])
    mb = mcj.bind(on, split_l, ["mvc", "green"], blend_width=0.1)
    np.testing.assert_allclose(mb.deform(2.0 * split_l.vertices), 2.0 * on, atol=1e-9)


def _two_boxes(shift=1.0):
    a, b = shapes.box(), shapes.box()
    va, vb = np.asarray(a.vertices), np.asarray(b.vertices) + [2.0 * shift, 0.0, 0.0]
    v = np.concatenate([va, vb])
    return v, np.asarray(a.triangles), np.asarray(b.triangles) + len(va)


def test_validation_errors(split_l):
    t0, t1 = split_l.leaves[0][0], split_l.leaves[1][0]
    with pytest.raises(mcj.MultiCageError, match="leaf 1: edge .* boundary edge: the cage is not closed"):
        mcj.MultiCage(split_l.vertices, [t0, t1[1:]])
    with pytest.raises(mcj.MultiCageError, match="leaf 0: cage is oriented inward"):
        mcj.MultiCage(split_l.vertices, [t0[:, ::-1], t1])
    v, ta, tb = _two_boxes(shift=0.7)  # the second box overlaps the first
    with pytest.raises(mcj.MultiCageError, match="overlap"):
        mcj.MultiCage(v, [ta, tb])
    with pytest.raises(mcj.MultiCageError, match="same orientation"):
        mcj.MultiCage(split_l.vertices, [t0, t0, t1])
    with pytest.raises(mcj.MultiCageError, match=r"shared vertices \[17\] belong to no leaf"):
        mcj.MultiCage(np.concatenate([split_l.vertices, [[5.0, 5.0, 5.0]]]), [t0, t1])
    with pytest.raises(mcj.MultiCageError, match="leaf 1: faces must be"):
        mcj.MultiCage(split_l.vertices, [t0, t1[:, :2]])
    with pytest.raises(cj.OptionError, match="one per leaf"):
        mcj.bind(split_l.vertices[:1] * 0 + 0.5, split_l, ["mvc"])
    assert issubclass(mcj.MultiCageError, cj.CagejaxError)


@pytest.mark.slow
def test_disjoint_leaves_touching_nowhere():
    v, ta, tb = _two_boxes(shift=1.5)
    mc = mcj.MultiCage(v, [ta, tb])
    p = np.array([[0.0, 0.0, 0.0], [3.0, 0.2, -0.1]])
    np.testing.assert_allclose(mcj.bind(p, mc, "mvc").deform(2.0 * v), 2.0 * p, atol=1e-12)


def test_point_queries_match_libigl(split_l):
    import igl

    from cagejax.multicage._geometry import point_queries

    rng = np.random.default_rng(4)
    p = rng.uniform(-0.5, 2.5, size=(300, 3))
    v = split_l.vertices
    groups = [split_l.leaf_triangles(0), split_l.leaf_triangles(1), split_l.shared_faces[0]]
    wind = np.asarray(point_queries(p, v, groups, "winding"))
    dist = np.asarray(point_queries(p, v, groups, "distance"))
    for k, tris in enumerate(groups):
        if k < 2:  # closed leaves: the generalized winding number
            np.testing.assert_allclose(wind[:, k], igl.winding_number(v, tris, p), atol=1e-10)
        sq, _, _ = igl.point_mesh_squared_distance(p, v, tris)
        np.testing.assert_allclose(dist[:, k], np.sqrt(sq), atol=1e-10 * split_l.diagonal)


@pytest.mark.slow
def test_box_grid_sparse_leaves_affine_and_local():
    mc = mcj.box_grid((2, 2, 1))
    assert mc.n_leaves == 4 and mc.n_vertices == 18
    rng = np.random.default_rng(8)
    p = rng.uniform(0.02, 0.98, size=(200, 3)) * [2.0, 2.0, 1.0]
    mb = mcj.bind(p, mc, "mvc", blend_width=0.05)
    # each leaf holds the weights of its own points against its own vertices only
    ids = [np.asarray(i) for i in mb.leaf_point_ids]
    assert sorted(np.concatenate(ids).tolist()) == list(range(len(p)))
    for k, b in enumerate(mb.leaf_bindings):
        assert b.weights.shape == (len(ids[k]), len(mc.leaf_vertex_ids[k]))
        lo = np.array(np.unravel_index(k, (2, 2, 1)), float)
        assert np.all((p[ids[k]] >= lo) & (p[ids[k]] <= lo + 1.0))
    assert mb.blend_binding.weights.shape == (len(mb.blend_point_ids), len(mc.enclosing_vertex_ids))
    a = np.eye(3) + 0.3 * rng.normal(size=(3, 3))
    t = rng.normal(size=3)
    np.testing.assert_allclose(mb.deform(mc.vertices @ a.T + t), p @ a.T + t, atol=1e-10 * mc.diagonal)
    # a vertex of leaf 3 alone moves leaf 3's points, and no point of another leaf outside the blend
    corner = int(np.flatnonzero(np.all(mc.vertices == [2.0, 2.0, 1.0], axis=1))[0])
    assert all(corner not in mc.leaf_vertex_ids[k] for k in range(3))
    moved = mc.vertices.copy()
    moved[corner] += [0.3, 0.2, -0.4]
    diff = np.abs(np.asarray(mb.deform(moved)) - np.asarray(mb.deform(mc.vertices))).max(axis=1)
    blended = np.isin(np.arange(len(p)), np.asarray(mb.blend_point_ids))
    others = np.concatenate(ids[:3])
    assert np.all(diff[others[~blended[others]]] == 0.0)
    assert diff[ids[3]].max() > 1e-2


def test_load_file_written_by_format_v1():
    """A multibinding file written by the first release of the format (MVC + Green leaves of the
    split L-prism, 22 points, 7 in the blend zone) poses as the code that wrote it did."""
    from pathlib import Path

    old = mcj.load(Path(__file__).parent / "data" / "multibinding_v1_lprism.npz")
    assert old.methods == ("mvc", "green") and old.n_points == 22
    assert np.asarray(old.blend_point_ids).tolist() == [4, 16, 17, 18, 19, 20, 21]
    v = old.rest_vertices
    posed = np.asarray(old.deform(v + 0.1 * jnp.sin(2.0 * v)))
    ref = [[0.6799388918175521, 0.6105315766444914, 0.09553397990776387],  # leaf 0
           [1.584886104551331, 0.3979379751145325, 0.44472887428354013],  # leaf 1
           [1.0268452023296202, 0.2885820126555153, 0.19222185798473052]]  # blended  # fmt: skip
    np.testing.assert_allclose(posed[[0, 14, 20]], ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(old.deform(v), _points_of(old), atol=1e-12)  # the rest pose


def _points_of(mb):
    p = np.zeros((mb.n_points, 3))
    for ids, b in zip(mb.leaf_point_ids, mb.leaf_bindings, strict=True):
        p[np.asarray(ids)] = np.asarray(b.points)
    return p
