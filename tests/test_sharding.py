"""Binding and posing sharded over 4 forced host devices equal the one-device results.

JAX reads `XLA_FLAGS` at start-up, so the multi-device checks run in a subprocess (one per
test group) that prints its comparisons as JSON.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import cagejax as cj

ROOT = Path(__file__).resolve().parents[1]

PRELUDE = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import cagejax as cj
from cagejax import embedding, shapes
from jax.sharding import Mesh
assert len(jax.devices()) == 4, jax.devices()
cage = shapes.cube()
diag = float(np.linalg.norm(np.ptp(np.asarray(cage.vertices), axis=0)))
rng = np.random.default_rng(0)
deformed = np.asarray(cage.vertices) * 1.1 + 0.05 * rng.normal(size=cage.vertices.shape)
results = {}

def split_by_rows(x):
    spec = tuple(x.sharding.spec)
    return spec[:1] == ("points",) and all(a is None for a in spec[1:])

def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) / diag

def compare(method, n, chunk):
    pts = rng.uniform(-0.9, 0.9, (n, 3))
    one = cj.bind(pts, cage, method, chunk_size=chunk)
    four = cj.bind(pts, cage, method, chunk_size=chunk, devices="all")
    posed1, posed4 = one.deform(deformed), four.deform(deformed)
    results[method] = {
        "weights_sharded": split_by_rows(four.weights) and all(split_by_rows(v) for v in four.extra.values()),
        "weights_shards": len(four.weights.addressable_shards),
        "posed_sharded": split_by_rows(posed4),
        "weights_equal": bool(np.array_equal(np.asarray(one.weights), np.asarray(four.weights))),
        "weights_err": rel(one.weights, four.weights),
        "extra_err": max([rel(one.extra[k], four.extra[k]) for k in one.extra] or [0.0]),
        "extra_keys": sorted(four.extra) == sorted(one.extra),
        "pose_err": rel(posed1, posed4),
    }
"""


def run_on_4_devices(body: str) -> dict:
    script = PRELUDE + textwrap.dedent(body) + "\nprint('RESULTS', json.dumps(results))\n"
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULTS ")][-1]
    return json.loads(line[len("RESULTS ") :])


@pytest.fixture(scope="module")
def mvc_run():
    return run_on_4_devices(
        """
        compare("mvc", 4 * 2 * 32, 32)   # 2 chunks of 32 per device: the one-device chunks
        pts = rng.uniform(-0.9, 0.9, (64, 3))
        mesh = Mesh(np.array(jax.devices()).reshape(2, 2), ("poses", "points"))
        one = cj.bind(pts, cage, "mvc")
        grid = cj.bind(pts, cage, "mvc", devices=mesh)
        batch = np.asarray(cage.vertices)[None] * (1 + 0.1 * rng.normal(size=(8, 8, 3)))
        posed = grid.deform(batch)
        results["batch"] = {
            "spec": list(posed.sharding.spec),
            "err": rel(jax.vmap(one.deform)(batch), posed),
            "shards": len(posed.addressable_shards),
        }
        loss = lambda b: lambda d: jnp.sum(jnp.sin(b.deform(d)))
        g1, g4 = jax.grad(loss(one))(deformed), jax.grad(loss(grid))(deformed)
        g1, g4 = np.asarray(g1), np.asarray(g4)
        results["grad"] = {"err": float(np.max(np.abs(g1 - g4)) / np.max(np.abs(g1)))}
        try:
            cj.bind(pts[:63], cage, "mvc", devices="all")
            results["indivisible"] = "no error"
        except cj.CagejaxError as err:
            results["indivisible"] = str(err)
        try:
            grid.deform(batch[:3])
            results["bad_batch"] = "no error"
        except cj.CagejaxError as err:
            results["bad_batch"] = str(err)
        """
    )


def check_method(r: dict, bitwise: bool):
    assert r["weights_sharded"] and r["weights_shards"] == 4 and r["posed_sharded"] and r["extra_keys"], r
    if bitwise:
        assert r["weights_equal"]
    assert r["weights_err"] <= 1e-12 and r["extra_err"] <= 1e-12 and r["pose_err"] <= 1e-12


def test_mvc_sharded_bind_and_pose_equal_one_device(mvc_run):
    check_method(mvc_run["mvc"], bitwise=True)


def test_sharded_batch_of_8_poses_equals_vmap(mvc_run):
    r = mvc_run["batch"]
    assert r["spec"] == ["poses", "points", None] and r["shards"] == 4
    assert r["err"] <= 1e-12


def test_gradient_through_sharded_deform(mvc_run):
    assert mvc_run["grad"]["err"] <= 1e-12


def test_uneven_split_is_a_clear_error(mvc_run):
    assert "63 points do not split evenly over the 4 devices" in mvc_run["indivisible"]
    assert "a batch of 3 cages does not split evenly" in mvc_run["bad_batch"]


@pytest.mark.slow
def test_green_somigliana_mec_sharded_equal_one_device():
    r = run_on_4_devices(
        """
        for method in ("green", "somigliana", "mec"):
            compare(method, 4 * 2 * 16, 16)
        pts = rng.uniform(-0.9, 0.9, (64, 3))
        one, four = cj.bind(pts, cage, "green"), cj.bind(pts, cage, "green", devices="all")
        loss = lambda b: lambda d: jnp.sum(jnp.sin(b.deform(d)))
        g1, g4 = jax.grad(loss(one))(deformed), jax.grad(loss(four))(deformed)
        g1, g4 = np.asarray(g1), np.asarray(g4)
        results["grad"] = {"err": float(np.max(np.abs(g1 - g4)) / np.max(np.abs(g1)))}
        """
    )
    check_method(r["green"], bitwise=True)
    check_method(r["somigliana"], bitwise=False)  # T blocks differ in the last bit
    check_method(r["mec"], bitwise=False)
    assert r["grad"]["err"] <= 1e-12


@pytest.mark.slow
def test_global_method_solves_once_and_shards_the_weights():
    r = run_on_4_devices(
        """
        pts = rng.uniform(-0.8, 0.8, (64, 3))
        mesh = embedding.tetrahedralize(cage, edge_length_fac=0.2)  # one mesh for both
        one = cj.bind(pts, cage, "harmonic", embedding=mesh)
        four = cj.bind(pts, cage, "harmonic", embedding=mesh, devices="all")
        results["harmonic"] = {
            "split": split_by_rows(four.weights),
            "err": rel(one.weights, four.weights),
            "pose_err": rel(one.deform(deformed), four.deform(deformed)),
        }
        """
    )
    assert r["harmonic"]["split"]
    assert r["harmonic"]["err"] <= 1e-12 and r["harmonic"]["pose_err"] <= 1e-12


def test_one_device_mesh_is_the_plain_binding(cube):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.9, 0.9, (32, 3))
    plain = cj.bind(pts, cube, "mvc", chunk_size=16)
    mesh = cj.bind(pts, cube, "mvc", chunk_size=16, devices=jax.devices()[:1], progress=True)  # 2 chunks
    np.testing.assert_array_equal(np.asarray(plain.weights), np.asarray(mesh.weights))
    deformed = np.asarray(cube.vertices) * 1.2
    np.testing.assert_array_equal(np.asarray(plain.deform(deformed)), np.asarray(mesh.deform(deformed)))


def test_last_chunk_overlaps_the_one_before(cube):
    """A last chunk that does not fill up is the last `chunk_size` points, for host points and
    for points on the devices: the buffers have exactly n rows and equal a one-chunk bind."""
    from cagejax._sharding import bind_pointwise, default_mesh

    pts = np.random.default_rng(3).uniform(-0.9, 0.9, (40, 3))
    whole = cj.bind(pts, cube, "mvc", chunk_size=64)
    method = cj.methods()["mvc"]
    for p in (pts, jax.numpy.asarray(pts)):  # chunks at rows 0, 16 and 24
        out, _ = bind_pointwise(method, p, cube, method.check_options({}), 16, False, default_mesh())
        assert out["weights"].shape == (40, cube.n_vertices)
        np.testing.assert_allclose(np.asarray(out["weights"]), np.asarray(whole.weights), rtol=0, atol=1e-15)


def test_float32_storage_on_devices(cube):
    pts = np.random.default_rng(2).uniform(-0.9, 0.9, (32, 3))
    b64 = cj.bind(pts, cube, "mvc", chunk_size=16)
    b32 = cj.bind(pts, cube, "mvc", chunk_size=16, dtype="float32", devices="all")
    assert b32.weights.dtype == np.float32
    np.testing.assert_allclose(np.asarray(b32.weights), np.asarray(b64.weights), atol=1e-6)
    cage32 = cj.Cage(np.asarray(cube.vertices, np.float32), cube.triangles)
    f32 = cj.bind(pts.astype(np.float32), cage32, "mvc", chunk_size=16, devices="all")
    assert f32.weights.dtype == np.float32
    np.testing.assert_allclose(np.asarray(f32.weights), np.asarray(b64.weights), atol=1e-5)
    posed = f32.deform(np.asarray(cage32.vertices) * 1.5)
    assert posed.dtype == np.float32 and np.all(np.isfinite(np.asarray(posed)))


@pytest.mark.parametrize(
    "devices, match",
    [("some", "devices must be"), ([], "devices must be"), (42, "devices must be")],
)
def test_bad_devices_option(cube, devices, match):
    with pytest.raises(cj.OptionError, match=match):
        cj.bind(np.zeros((4, 3)), cube, "mvc", devices=devices)


def test_mesh_without_points_axis(cube):
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("rows",))
    with pytest.raises(cj.OptionError, match="axis named 'points'"):
        cj.bind(np.zeros((4, 3)), cube, "mvc", devices=mesh)


def test_traced_points_with_devices_is_an_error(cube):
    with pytest.raises(cj.OptionError, match="concrete"):
        jax.jit(lambda p: cj.bind(p, cube, "mvc", devices="all").weights)(np.zeros((4, 3)))


@pytest.mark.slow
def test_two_process_distributed_bind_equals_one_process():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "distributed_bind.py"), "--points", "256",
                           "--chunk-size", "32", "--timeout", "500"], env=env, capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:] + proc.stdout[-2000:]
    assert "equal to the one-process binding" in proc.stdout
    assert "process 0 of 2: 2 of 4 devices, rows [[0, 64], [64, 128]]" in proc.stdout
    assert "process 1 of 2: 2 of 4 devices, rows [[128, 192], [192, 256]]" in proc.stdout
