import os
from pathlib import Path

import numpy as np
import pytest

import cagejax as cj
from cagejax import shapes
from cagejax._io import check_output_path


def test_bundled_example_loads(spot):
    mesh, cage = spot
    assert mesh.vertices.shape == (2930, 3) and mesh.faces.shape == (5856, 3)
    assert cage.n_vertices == 120 and cage.triangles.shape == (236, 3)


@pytest.mark.parametrize("suffix", [".obj", ".off"])
def test_quads_round_trip(tmp_path, suffix):
    cage = shapes.l_prism(quads=True)
    path = tmp_path / f"cage{suffix}"
    cj.save_cage(path, cage)
    back = cj.load_cage(path)
    assert back.quads.shape == (10, 4) and back.triangles.shape == (0, 3)
    np.testing.assert_array_equal(back.vertices, cage.vertices)
    np.testing.assert_array_equal(back.quads, cage.quads)
    tri = cj.load_cage(path, triangulate=True)
    assert tri.quads.shape == (0, 4) and tri.triangles.shape == (20, 3)


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".obj", ".off"])
def test_mesh_round_trip(tmp_path, spot, suffix):
    mesh, _ = spot
    path = tmp_path / f"spot{suffix}"
    cj.save_mesh(path, mesh.vertices, mesh.faces)
    back = cj.load_mesh(path)
    if suffix == ".stl":  # STL stores triangle soup: compare triangle corners
        np.testing.assert_allclose(back.vertices[back.faces], mesh.vertices[mesh.faces], atol=1e-6)
    else:
        np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-12)
        np.testing.assert_array_equal(back.faces, mesh.faces)


def test_load_cage_orientation(tmp_path):
    cube = shapes.cube()
    path = tmp_path / "inward.obj"
    cj.save_mesh(path, cube.vertices, np.asarray(cube.triangles)[:, ::-1])
    with pytest.raises(cj.CageError, match="inward.obj.*inward"):
        cj.load_cage(path)
    fixed = cj.load_cage(path, fix_orientation=True)
    assert fixed.volume() == pytest.approx(8.0)


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        cj.load_mesh(tmp_path / "missing.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n# a comment\nf 1 2 7\n")
    with pytest.raises(cj.MeshFormatError, match=r"bad.obj:6: face 2 refers to vertex 7, the file has 3 vertices"):
        cj.load_mesh(bad)
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\n")  # relative indices are quoted as written
    with pytest.raises(cj.MeshFormatError, match=r"bad.obj:4: face 1 refers to vertex -4, but only 3 vertices"):
        cj.load_mesh(bad)
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    with pytest.raises(cj.MeshFormatError, match=r"bad.obj:4: face 1 refers to vertex 0"):
        cj.load_mesh(bad)
    bad.write_text("f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\n")  # forward references are allowed
    assert cj.load_mesh(bad).faces.tolist() == [[0, 1, 2]]
    bad.write_text("v 0 0 zero\n")
    with pytest.raises(cj.MeshFormatError, match="bad vertex"):
        cj.load_mesh(bad)
    off = tmp_path / "bad.off"
    off.write_text("OFF\n4 2 0\n0 0 0\n")
    with pytest.raises(cj.MeshFormatError):
        cj.load_mesh(off)
    with pytest.raises(cj.MeshFormatError, match="NaN"):
        cj.save_mesh(tmp_path / "x.obj", np.full((3, 3), np.nan), [[0, 1, 2]])
    bad.write_text("v 0 nan 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(cj.MeshFormatError, match=r"vertices \[1\] \(1-based\) are NaN"):
        cj.load_mesh(bad)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "empty file, not an OBJ file"),
        (b"  \n\n", "empty file, not an OBJ file"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "binary data, not an OBJ file"),
        (b"v 0 0 0\x00\x00", "binary data, not an OBJ file"),
        (b"hello world\nthis is text\n", "bad.obj:1: not an OBJ file"),
        (b"# only a comment\n", "not an OBJ file"),
    ],
)
def test_not_an_obj_file(tmp_path, content, match):
    path = tmp_path / "bad.obj"
    path.write_bytes(content)
    with pytest.raises(cj.MeshFormatError, match=match):
        cj.load_mesh(path)
    off = tmp_path / "bad.off"
    off.write_bytes(content)
    with pytest.raises(cj.MeshFormatError, match="not an OFF file"):
        cj.load_cage(off)


@pytest.mark.parametrize("suffix", [".obj", ".off", ".ply"])
def test_interrupted_mesh_save_keeps_the_old_file(tmp_path, monkeypatch, suffix):
    path = tmp_path / f"mesh{suffix}"
    cube = shapes.cube()
    cj.save_cage(path, cube)
    before = path.read_bytes()
    real_write_text = Path.write_text

    def interrupted(self, text, *args, **kwargs):
        real_write_text(self, text[: len(text) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_text", interrupted)
    import trimesh

    def interrupted_export(self, file_obj=None, *args, **kwargs):
        Path(file_obj).write_bytes(b"ply\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(trimesh.Trimesh, "export", interrupted_export)
    with pytest.raises(KeyboardInterrupt):
        cj.save_mesh(path, np.asarray(cube.vertices) * 2, np.asarray(cube.triangles))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_output_paths_are_checked(tmp_path):
    (tmp_path / "model.obj").write_text("v 0 0 0\n")
    cube = shapes.cube()
    with pytest.raises(cj.OutputPathError, match="cannot create a folder under .*model.obj, which is a file"):
        cj.save_cage(tmp_path / "model.obj" / "out.obj", cube)
    with pytest.raises(cj.OutputPathError, match="is a folder"):
        cj.save_cage(tmp_path, cube)
    with pytest.raises(cj.OutputPathError, match="exists and is not a folder"):
        check_output_path(tmp_path / "model.obj", folder=True)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if not os.access(locked, os.W_OK):  # (root can write anywhere)
            with pytest.raises(cj.OutputPathError, match="not writable"):
                check_output_path(locked / "x.obj")
    finally:
        locked.chmod(0o700)
    assert check_output_path(tmp_path / "a" / "b" / "c.obj") == tmp_path / "a" / "b" / "c.obj"
    assert not (tmp_path / "a").exists()  # checking creates nothing
    cj.save_cage(tmp_path / "a" / "b" / "c.obj", cube)
    assert cj.load_cage(tmp_path / "a" / "b" / "c.obj").n_vertices == 8


def test_large_polygons_are_triangulated_with_a_warning(tmp_path):
    path = tmp_path / "prism.obj"
    hexagon = [[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 7)[:-1]]
    v = [[x, y, 0.0] for x, y in hexagon] + [[x, y, 1.0] for x, y in hexagon]
    lines = [f"v {a} {b} {c}" for a, b, c in v]
    lines.append("f " + " ".join(str(i + 1) for i in reversed(range(6))))
    lines.append("f " + " ".join(str(i + 7) for i in range(6)))
    lines += [f"f {i + 1} {(i + 1) % 6 + 1} {(i + 1) % 6 + 7} {i + 7}" for i in range(6)]
    path.write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match="fan-triangulated"):
        cage = cj.load_cage(path)
    assert cage.triangles.shape == (8, 3) and cage.quads.shape == (6, 4)
    assert cage.volume() == pytest.approx(1.5 * np.sqrt(3), rel=1e-12)
