"""Binding folders: `bind(..., out=FOLDER)`, `load_binding(FOLDER, mmap=True)`, posing in chunks."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import cagejax as cj
from cagejax import embedding

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def points():
    return np.random.default_rng(0).uniform(-0.9, 0.9, (200, 3))


@pytest.fixture(scope="module")
def deformed(cube):
    rng = np.random.default_rng(1)
    return np.asarray(cube.vertices)[None] * (1 + 0.1 * rng.normal(size=(2, 8, 3)))


@pytest.mark.parametrize("method", ["mvc", pytest.param("green", marks=pytest.mark.slow)])
def test_folder_bind_and_chunked_pose_equal_in_memory(tmp_path, cube, points, deformed, method):
    memory = cj.bind(points, cube, method, chunk_size=64)
    mapped = cj.bind(points, cube, method, chunk_size=64, out=tmp_path / "b")
    assert isinstance(mapped.weights, np.memmap) and not mapped.weights.flags.writeable
    np.testing.assert_array_equal(mapped.weights, np.asarray(memory.weights))
    assert sorted(mapped.extra) == sorted(memory.extra)
    for k in memory.extra:
        np.testing.assert_array_equal(mapped.extra[k], np.asarray(memory.extra[k]))
    posed = mapped.deform(deformed, chunk_size=48)  # 200 = 4 x 48 + 8: a padded last chunk
    assert isinstance(posed, np.ndarray) and posed.shape == (2, 200, 3)
    np.testing.assert_allclose(posed, np.asarray(memory.deform(deformed)), rtol=0, atol=1e-13)
    np.testing.assert_allclose(mapped.deform(deformed[0]), np.asarray(memory.deform(deformed[0])), atol=1e-13)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_float32_storage_and_reload(tmp_path, cube, points):
    mapped = cj.bind(points, cube, "mvc", chunk_size=64, out=tmp_path / "b", dtype="float32")
    assert mapped.weights.dtype == np.float32
    loaded = cj.load_binding(tmp_path / "b", cage=cube)  # not mapped: JAX arrays
    assert not isinstance(loaded.weights, np.ndarray) and loaded.weights.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(loaded.weights), mapped.weights)
    meta = json.loads((tmp_path / "b" / "binding.json").read_text())
    assert (
        meta["method"] == "mvc"
        and meta["n_points"] == 200
        and meta["arrays"]["weights"]["dtype"] == "float32"
    )


def test_save_folder_round_trip(tmp_path, cube, points, deformed):
    memory = cj.bind(points, cube, "mvc", chunk_size=64)
    memory.save(tmp_path / "saved", folder=True)
    mapped = cj.load_binding(tmp_path / "saved", cage=cube, mmap=True)
    np.testing.assert_array_equal(mapped.weights, np.asarray(memory.weights))
    np.testing.assert_allclose(mapped.deform(deformed, chunk_size=128), np.asarray(memory.deform(deformed)),
                               atol=1e-13)  # fmt: skip
    memory.save(tmp_path / "saved", folder=True)  # replacing a binding folder is allowed


def test_failed_bind_leaves_the_old_folder(tmp_path, cube, points, monkeypatch):
    cj.bind(points, cube, "mvc", chunk_size=64, out=tmp_path / "b")
    before = (tmp_path / "b" / "weights.npy").read_bytes()
    from cagejax import _binding_folder

    calls = []

    def failing_write(self, start, values):  # the process dies after the first chunk
        calls.append(start)
        if len(calls) > 1:
            raise KeyboardInterrupt
        original(self, start, values)

    original = _binding_folder._RowWriter.write
    monkeypatch.setattr(_binding_folder._RowWriter, "write", failing_write)
    with pytest.raises(KeyboardInterrupt):
        cj.bind(points * 0.5, cube, "mvc", chunk_size=64, out=tmp_path / "b")
    assert (tmp_path / "b" / "weights.npy").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]


def test_refuses_to_overwrite_other_folders(tmp_path, cube, points):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "keep.txt").write_text("x")
    with pytest.raises(cj.BindingError, match="not a binding folder: not overwriting"):
        cj.bind(points, cube, "mvc", out=tmp_path / "data")
    assert (tmp_path / "data" / "keep.txt").exists()


def test_bad_folders_are_clear_errors(tmp_path, cube, points):
    with pytest.raises(cj.BindingError, match="no binding.json"):
        cj.load_binding(tmp_path)
    cj.bind(points, cube, "mvc", chunk_size=64, out=tmp_path / "b")
    weights = tmp_path / "b" / "weights.npy"
    np.save(weights, np.zeros((10, 8)))
    with pytest.raises(cj.BindingError, match="truncated or replaced"):
        cj.load_binding(tmp_path / "b", mmap=True)
    memory = cj.bind(points, cube, "mvc", chunk_size=64)
    memory.save(tmp_path / "b.npz")
    with pytest.raises(cj.OptionError, match="mmap=True needs a binding folder"):
        cj.load_binding(tmp_path / "b.npz", mmap=True)
    with pytest.raises(cj.OptionError, match="either devices= or out="):
        cj.bind(points, cube, "mvc", out=tmp_path / "c", devices="all")
    with pytest.raises(cj.OptionError, match="chunk_size must be a positive integer"):
        memory.deform(np.asarray(cube.vertices), chunk_size=0)


def test_wrong_cage_for_folder(tmp_path, cube, points):
    cj.bind(points, cube, "mvc", chunk_size=64, out=tmp_path / "b")
    other = cj.Cage(np.asarray(cube.vertices) * 2, cube.triangles)
    with pytest.raises(cj.BindingError, match="does not match"):
        cj.load_binding(tmp_path / "b", cage=other, mmap=True)


@pytest.mark.slow
def test_global_method_into_folder(tmp_path, cube, deformed):
    pts = np.random.default_rng(3).uniform(-0.8, 0.8, (50, 3))
    mesh = embedding.tetrahedralize(cube, edge_length_fac=0.2)  # one mesh for both
    memory = cj.bind(pts, cube, "harmonic", embedding=mesh)
    mapped = cj.bind(pts, cube, "harmonic", embedding=mesh, out=tmp_path / "h")
    np.testing.assert_allclose(mapped.weights, np.asarray(memory.weights), atol=1e-12)
    np.testing.assert_allclose(mapped.deform(deformed, chunk_size=16), np.asarray(memory.deform(deformed)),
                               atol=1e-12)  # fmt: skip


RSS_SCRIPT = """
import json, sys
import numpy as np, trimesh
import cagejax as cj


def peak_rss_mb():  # this process's own high-water mark (getrusage would report the parent's
    # peak here: Linux carries ru_maxrss over exec)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024

sphere = trimesh.creation.icosphere(subdivisions=2)  # 162 vertices, 320 triangles
cage = cj.Cage(np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.int32))
n = 2_000_000
pts = np.random.default_rng(0).uniform(-0.55, 0.55, (n, 3)).astype(np.float32)
folder = sys.argv[1]
base = peak_rss_mb()
b = cj.bind(pts, cage, "mvc", out=folder, chunk_size=8192)
peak = peak_rss_mb()
deformed = np.asarray(cage.vertices) * np.array([1.2, 0.9, 1.0], np.float32)
sample = np.arange(0, n, 997)
memory = cj.bind(pts[sample], cage, "mvc")
mapped = cj.load_binding(folder, cage=cage, mmap=True)
posed = mapped.deform(deformed, chunk_size=2**17)
print("RESULTS", json.dumps({
    "base_mb": base, "peak_mb": peak, "weights_mb": b.weights.nbytes / 2**20,
    "dtype": str(b.weights.dtype),
    "weights_err": float(np.max(np.abs(mapped.weights[sample] - np.asarray(memory.weights)))),
    "pose_err": float(np.max(np.abs(posed[sample] - np.asarray(memory.deform(deformed))))),
}))
"""


@pytest.mark.slow
def test_2m_point_bind_to_folder_bounded_memory(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(RSS_SCRIPT), str(tmp_path / "big")], env=env,
                          capture_output=True, text=True, timeout=1800)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    r = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("RESULTS ")][-1][8:])
    assert r["dtype"] == "float32" and r["weights_mb"] > 1200  # would not fit under the bound in memory
    assert r["peak_mb"] < 1536, r
    assert r["weights_err"] <= 1e-6  # float32 coordinates, other chunk shapes
    diag = float(np.sqrt(3) * 2)  # the icosphere's bounding box
    assert r["pose_err"] <= 1e-5 * diag
