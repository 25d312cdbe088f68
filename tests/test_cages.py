"""Cage generation (voxel, offset, nested) and cage quality metrics."""

import numpy as np
import pytest
import trimesh

import cagejax as cj
from cagejax import cages, shapes
from cagejax.cages import _voxel
from cagejax.cages._geometry import self_intersection_pairs, triangles_intersect
from cagejax.cli import main


def _mesh(cage):
    return np.asarray(cage.vertices, float), np.asarray(cage.all_triangles, np.int64)


@pytest.fixture(scope="module")
def box_model():
    return _mesh(shapes.box(divisions=(2, 2, 2)))


@pytest.fixture(scope="module")
def torus():
    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=24, minor_sections=12)
    return np.asarray(t.vertices), np.asarray(t.faces, np.int64)


@pytest.fixture(scope="module")
def plate():
    """A thin part: a 2 x 2 x 0.06 plate (thinner than the voxels used below)."""
    t = trimesh.creation.box(extents=(2.0, 2.0, 0.06))
    t = t.subdivide()
    return np.asarray(t.vertices), np.asarray(t.faces, np.int64)


def _assert_valid_enclosing(cage, v, f, budget):
    q = cages.quality(cage, v, f, symmetry=False, n_samples=500)
    assert q["n_vertices"] <= budget
    assert q["n_outside"] == 0
    assert q["model_intersections"] == 0
    assert q["self_intersections"] == 0
    assert q["enclosed"]
    assert q["min_clearance"] > 0
    cj.validate_cage(cage.vertices, cage.triangles, cage.quads)  # closed, manifold, outward
    return q


# -- quality metrics -------------------------------------------------------------------------


def test_quality_box_cage_around_box(box_model):
    v, f = box_model
    q = cages.quality(shapes.cube(1.1), v, f)
    assert q["enclosed"] and q["n_outside"] == 0 and q["model_intersections"] == 0
    assert q["self_intersections"] == 0
    assert q["n_vertices"] == 8 and q["n_triangles"] == 12 and q["n_quads"] == 0
    assert q["genus"] == 0 and q["n_components"] == 1
    np.testing.assert_allclose(q["min_clearance"], 0.1, rtol=1e-6)
    np.testing.assert_allclose(q["min_clearance_rel"], 0.1 / np.sqrt(12), rtol=1e-6)
    np.testing.assert_allclose(q["volume_ratio"], 1.1**3, rtol=1e-9)
    np.testing.assert_allclose(q["hausdorff"], 0.1 * np.sqrt(3), rtol=1e-6)  # cage corner to model corner
    np.testing.assert_allclose(q["model_to_cage"], 0.1, rtol=1e-6)
    # E_C: mean over the cage faces of sqrt(max(|x|-1,0)^2 + max(|y|-1,0)^2 + 0.1^2), by a midpoint rule
    x = (np.arange(2000) + 0.5) / 2000 * 2.2 - 1.1
    gx, gy = np.meshgrid(x, x)
    mean = np.mean(np.sqrt(np.maximum(np.abs(gx) - 1, 0) ** 2 + np.maximum(np.abs(gy) - 1, 0) ** 2 + 0.01))
    np.testing.assert_allclose(q["E_C"], mean / np.sqrt(12), rtol=0.02)
    # a cube is symmetric about its coordinate planes; the cage too
    assert q["model_symmetry"] < 1e-9 and q["cage_symmetry"] < 1e-9
    assert max(np.abs(q["symmetry_normal"])) == pytest.approx(1.0)


def test_quality_coincident_and_quads(box_model):
    v, f = box_model
    q = cages.quality(shapes.box(divisions=(2, 2, 2), quads=True), v, f, symmetry=False)
    assert q["n_quads"] == 24 and q["n_triangles"] == 0
    assert q["hausdorff"] < 1e-6 and q["E_C"] < 1e-6
    np.testing.assert_allclose(q["volume_ratio"], 1.0, rtol=1e-9)
    assert q["model_intersections"] == 0  # touching is not crossing


def test_quality_detects_bad_cages(box_model):
    v, f = box_model
    inner = cages.quality(shapes.cube(0.9), v, f, symmetry=False)
    assert not inner["enclosed"] and inner["n_outside"] == len(v)
    np.testing.assert_allclose(inner["min_clearance"], -0.1 * np.sqrt(3), rtol=1e-6)  # a corner
    shifted = shapes.cube(1.0).with_vertices(np.asarray(shapes.cube(1.0).vertices) + 0.5)
    q = cages.quality(shifted, v, f, symmetry=False)
    assert not q["enclosed"] and q["model_intersections"] > 0 and 0 < q["n_outside"] < len(v)


def test_self_intersections_counted():
    a = np.asarray(shapes.cube().vertices)
    t = np.asarray(shapes.cube().triangles, np.int64)
    disjoint = cj.Cage(np.concatenate([a, a + [3.0, 0, 0]]), np.concatenate([t, t + 8]))
    overlapping = cj.Cage(np.concatenate([a, a + 0.5]), np.concatenate([t, t + 8]))
    assert cages.quality(disjoint, a, t, symmetry=False)["self_intersections"] == 0
    q = cages.quality(overlapping, a, t, symmetry=False)
    assert q["self_intersections"] > 0 and q["n_components"] == 2 and q["genus"] == 0
    # every closed test surface used here is free of self-intersections
    mesh, cage = shapes.spot()
    assert len(self_intersection_pairs(np.asarray(cage.vertices), np.asarray(cage.triangles, np.int64))) == 0


def test_triangle_intersection_against_libigl():
    import igl

    rng = np.random.default_rng(0)
    A = rng.normal(size=(400, 3, 3))
    B = rng.normal(size=(400, 3, 3)) * 0.7 + 0.3
    ours = triangles_intersect(A, B, 1e-14)
    ref = np.array([igl.tri_tri_intersection_test_3d(*(x[None, :] for x in (*a, *b)))[0]
                    for a, b in zip(A, B, strict=True)])
    assert ours.sum() > 20 and (~ours).sum() > 20
    np.testing.assert_array_equal(ours, ref)


def test_spot_quality_and_symmetry(spot):
    mesh, cage = spot
    q = cages.quality(cage, mesh.vertices, mesh.faces)
    assert q["enclosed"] and q["self_intersections"] == 0 and q["n_vertices"] == 120
    assert 1.0 < q["volume_ratio"] < 3.0
    assert abs(q["symmetry_normal"][0]) > 0.99  # Spot is mirror-symmetric about x = 0
    assert q["model_symmetry"] < 0.01


def test_quality_bad_input(box_model):
    v, f = box_model
    with pytest.raises(ValueError, match="shape"):
        cages.quality(shapes.cube(1.1), v[:, :2], f)
    with pytest.raises(ValueError, match="triangles"):
        cages.quality(shapes.cube(1.1), v, f[:, :2])


# -- voxel pipeline ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_manifold_repair_gives_valid_boundary(seed):
    rng = np.random.default_rng(seed)
    occ = rng.random((7, 6, 5)) < 0.45
    occ = _voxel.make_manifold(occ)
    qv, qq = _voxel.boundary_quads(occ, np.zeros(3), 0.5)
    # the whole boundary (possibly several shells) is closed, manifold and outward
    cj.validate_cage(qv, np.zeros((0, 3), int), qq)
    # the area of the boundary is the number of occupied/empty face pairs
    p = np.pad(occ, 1)
    n_faces = sum(int((np.diff(p.astype(int), axis=k) != 0).sum()) for k in range(3))
    assert len(qq) == n_faces


def test_manifold_repair_all_block_patterns():
    """Every 2x2x2 occupancy pattern, alone or carved into a solid (cavities), repairs to a
    closed, manifold, outward boundary."""
    bits = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    for code in range(1, 255):
        for inside_solid in (False, True):
            occ = np.zeros((6, 6, 6), dtype=bool)
            if inside_solid:
                occ[1:5, 1:5, 1:5] = True
            for i, (x, y, z) in enumerate(bits):
                occ[2 + x, 2 + y, 2 + z] = bool(code >> i & 1)
            fixed = _voxel.make_manifold(occ)
            assert fixed[occ].all()
            qv, qq = _voxel.boundary_quads(fixed, np.zeros(3), 1.0)
            cj.validate_cage(qv, np.zeros((0, 3), int), qq)


def test_manifold_repair_only_adds_cells():
    occ = np.zeros((4, 4, 4), dtype=bool)
    occ[1, 1, 1] = occ[2, 2, 2] = True  # touching at a vertex only
    fixed = _voxel.make_manifold(occ)
    assert fixed[occ].all() and fixed.sum() > 2
    qv, qq = _voxel.boundary_quads(fixed, np.zeros(3), 1.0)
    cj.validate_cage(qv, np.zeros((0, 3), int), qq)


# -- constrained simplification ----------------------------------------------------------------


def _bump_cage():
    """A 2x2x2-subdivided box whose top centre vertex is pulled up to z = 2 (a pyramid bump)."""
    b = shapes.box(divisions=(2, 2, 2))
    v = np.array(b.vertices)
    top = int(np.flatnonzero(np.all(np.isclose(v, [0, 0, 1]), axis=1))[0])
    v[top] = [0, 0, 2.0]
    return v, np.asarray(b.triangles, np.int64), top


_TET_F = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 3], [1, 2, 3]])


def _tet(center, size):
    corners = np.array([[0, 0, 1], [1, 0, -0.5], [-0.5, 0.8, -0.5], [-0.5, -0.8, -0.5]])
    return np.asarray(center) + size * corners


def test_collapse_refused_when_it_would_swallow_the_model():
    from cagejax.cages._simplify import EnclosingSimplifier

    v, t, top = _bump_cage()
    inside_bump = EnclosingSimplifier(v, t, _tet([0, 0, 1.4], 0.08), _TET_F, clearance=1e-3)
    far_away = EnclosingSimplifier(v, t, _tet([0, 0, 0], 0.08), _TET_F, clearance=1e-3)
    for y in sorted(inside_bump.neighbours(top)):
        # flattening the bump sweeps the model out of the cage (no face crosses it: only the
        # swept-volume test can see it)
        assert not inside_bump.check(y, top, v[y].copy())
        assert far_away.check(y, top, v[y].copy())
    assert set(inside_bump.rejections) == {"swept"}


def test_local_winding_number_matches_libigl():
    import igl

    from cagejax.cages._simplify import _winding

    v, t, _ = _bump_cage()
    rng = np.random.default_rng(3)
    p = rng.uniform(-1.5, 2.5, size=(200, 3))
    np.testing.assert_allclose(_winding(p, v[t]), igl.winding_number(v, t, p), atol=1e-10)


def test_tighten_moves_toward_the_model_and_keeps_enclosure(box_model):
    from cagejax.cages._simplify import EnclosingSimplifier

    v, f = box_model
    cage = shapes.box(lo=(-1.5,) * 3, hi=(1.5,) * 3, divisions=(2, 2, 2))
    s = EnclosingSimplifier(np.asarray(cage.vertices), np.asarray(cage.triangles, np.int64), v, f,
                            clearance=0.01)
    assert s.tighten(3) > 0
    cv, cf = s.result()
    q = _assert_valid_enclosing(cj.Cage(cv, cf), v, f, 26)
    assert q["volume_ratio"] < 1.5**3 / 2


# -- generation ------------------------------------------------------------------------------


def test_voxel_cage_spot_coarse(spot):
    mesh, bundled = spot
    cage = cages.generate(mesh.vertices, mesh.faces, 60, "voxel", resolution=9, tighten=2)
    q = _assert_valid_enclosing(cage, mesh.vertices, mesh.faces, 60)
    assert q["volume_ratio"] < 2.5


def test_voxel_cage_l_shape_keeps_concavity():
    v, f = _mesh(shapes.l_prism())
    cage = cages.generate(v, f, 30, "voxel", resolution=8, scale=0)
    _assert_valid_enclosing(cage, v, f, 30)
    hull = trimesh.Trimesh(v, f).convex_hull.volume
    assert cage.volume() < hull  # tighter than the convex hull: the concave corner is kept


def test_per_region_scale():
    from cagejax.cages._generate import _voxel_surface

    v, f = _mesh(shapes.l_prism())
    volumes = []
    for scale in (0, lambda p: np.where(p[:, 2] > 0.5, 3, 0), 3):
        sv, sf, _ = _voxel_surface(v, f, 10, scale)
        volumes.append(cj.Cage(sv, sf).volume())
    assert volumes[0] < volumes[1] < volumes[2]  # the closing acts only where the field asks
    cage = cages.generate(v, f, 30, resolution=8, scale=lambda p: np.where(p[:, 2] > 0.5, 2, 0), tighten=0)
    _assert_valid_enclosing(cage, v, f, 30)
    with pytest.raises(ValueError, match="scale field"):
        cages.generate(v, f, 30, resolution=8, scale=lambda p: -np.ones(len(p)))


@pytest.mark.slow
def test_voxel_cage_torus_keeps_hole(torus):
    v, f = torus
    cage = cages.generate(v, f, 40, "voxel", resolution=10, scale=0)
    _assert_valid_enclosing(cage, v, f, 40)
    tris = np.asarray(cage.triangles)
    edges = {tuple(sorted(e)) for t in tris for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert cage.n_vertices - len(edges) + len(tris) == 0  # Euler characteristic of a torus
    q = cages.quality(cage, v, f, symmetry=False, n_samples=200)
    assert q["genus"] == 1 and q["n_components"] == 1
    assert not cj.cages._geometry.inside_mask(np.asarray(cage.vertices), tris, np.zeros((1, 3)))[0]


def test_voxel_cage_thin_plate(plate):
    v, f = plate
    cage = cages.generate(v, f, 24, "voxel", resolution=8)
    _assert_valid_enclosing(cage, v, f, 24)


def test_offset_cage_torus(torus):
    v, f = torus
    cage = cages.generate(v, f, 40, "offset", resolution=10, tighten=1)
    q = _assert_valid_enclosing(cage, v, f, 40)
    assert q["volume_ratio"] < 4.0


@pytest.mark.parametrize("method", ["voxel", "offset"])
def test_point_cloud_model(torus, method):
    v, _ = torus
    none = np.zeros((0, 3), int)
    cage = cages.generate(v, none, 30, method, resolution=8, tighten=1)
    q = cages.quality(cage, v, none, n_samples=500)
    assert q["n_vertices"] <= 30 and q["n_outside"] == 0 and q["enclosed"]
    assert q["self_intersections"] == 0 and q["min_clearance"] > 0
    assert q["volume_ratio"] == np.inf and q["model_intersections"] == 0


def test_density_refines_a_region(box_model):
    v, f = box_model
    dense = cages.generate(v, f, 40, "voxel", resolution=6, tighten=0,
                           density=lambda p: np.where(p[:, 0] > 0, 100.0, 1.0))
    _assert_valid_enclosing(dense, v, f, 40)
    x = np.asarray(dense.vertices)[:, 0]
    assert (x > 0.3).sum() > (x < -0.3).sum()


def test_tri_quad_output(box_model):
    v, f = box_model
    cage = cages.generate(v, f, 40, "voxel", resolution=6, tighten=0, quads=True)
    assert cage.quads.shape[0] > 0
    q = _assert_valid_enclosing(cage, v, f, 40)
    assert q["n_quads"] == cage.quads.shape[0]
    corners = np.asarray(cage.vertices)[np.asarray(cage.quads)]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    np.testing.assert_allclose(np.einsum("ij,ij->i", normal, corners[:, 3] - corners[:, 0]), 0, atol=1e-9)
    # merging keeps the surface: same enclosed volume as the triangulated cage
    np.testing.assert_allclose(cage.volume(), cage.triangulated().volume(), rtol=1e-12)


def test_merge_planar_pairs_on_a_box():
    from cagejax.cages._generate import merge_planar_pairs

    box = shapes.box(divisions=(2, 1, 1))
    tris, quads = merge_planar_pairs(np.asarray(box.vertices), np.asarray(box.triangles, np.int64))
    assert 2 * len(quads) + len(tris) == 20 and len(quads) >= 8  # greedy: most pairs merge
    merged = cj.Cage(box.vertices, tris, quads)  # valid, outward
    np.testing.assert_allclose(merged.volume(), box.volume(), rtol=1e-12)


def test_nested_cages(torus):
    v, f = torus
    fine, coarse = cages.generate_nested(v, f, [50, 30], "voxel", resolution=9, tighten=1)
    _assert_valid_enclosing(fine, v, f, 50)
    _assert_valid_enclosing(coarse, *_mesh(fine), 30)
    _assert_valid_enclosing(coarse, v, f, 30)


@pytest.mark.parametrize("factor", [1e-3, 1e3])
def test_generate_is_scale_free(box_model, factor):
    """Tolerances are relative: a tiny or a huge, far-off model gets the same cage, scaled."""
    v, f = box_model
    ref = cages.generate(v, f, 20, resolution=5, tighten=1)
    moved = factor * v + [5 * factor, 0, -3 * factor]
    cage = cages.generate(moved, f, 20, resolution=5, tighten=1)
    _assert_valid_enclosing(cage, moved, f, 20)
    assert cage.n_vertices == ref.n_vertices
    # (not bitwise: ties between equal collapse costs break differently after rounding)
    np.testing.assert_allclose(cage.volume(), factor**3 * ref.volume(), rtol=0.05)


def test_generate_errors(box_model, torus):
    v, f = box_model
    with pytest.raises(ValueError, match="method"):
        cages.generate(v, f, 20, "marching")
    with pytest.raises(ValueError, match="at least 4"):
        cages.generate(v, f, 3)
    with pytest.raises(ValueError, match="no vertices"):
        cages.generate(np.zeros((0, 3)), np.zeros((0, 3), int), 20)
    with pytest.raises(ValueError, match="density"):
        cages.generate(v, f, 20, resolution=4, density=lambda p: -np.ones(len(p)))
    # a genus-1 surface needs at least 7 vertices
    with pytest.raises(ValueError, match="non-increasing"):
        cages.generate_nested(v, f, [20, 30])
    with pytest.raises(cages.CageGenerationError, match="at most 5"):
        cages.generate(*torus, 5, resolution=6, scale=0, max_tries=1, tighten=0)


def test_cli_cage(tmp_path, capsys, box_model):
    v, f = box_model
    cj.save_mesh(tmp_path / "box.obj", v, f)
    out = tmp_path / "cage.obj"
    rc = main(["cage", str(tmp_path / "box.obj"), "-o", str(out), "--vertices", "20", "--resolution", "5",
               "--json", str(tmp_path / "q.json")])
    assert rc == 0
    cage = cj.load_cage(out)
    assert cage.n_vertices <= 20
    text = capsys.readouterr()
    assert "enclosed" in text.out and "True" in text.out
    assert "voxel grid" in text.err
    assert main(["cage", str(tmp_path / "missing.obj"), "-o", str(out)]) == 1


# -- bigger runs -----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("method", ["voxel", "offset"])
def test_spot_cages(spot, method):
    mesh, _ = spot
    cage = cages.generate(mesh.vertices, mesh.faces, 150, method)
    q = _assert_valid_enclosing(cage, mesh.vertices, mesh.faces, 150)
    assert q["volume_ratio"] < 2.0
