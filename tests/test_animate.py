"""Keyframed animation: keyframes reproduced, interpolation, glTF / OBJ export, the CLI."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax._animate import AnimationError, interpolate_keyframes
from cagejax.cli import main


@pytest.fixture(scope="module")
def scene():
    cage = shapes.cube()
    sphere = shapes.icosphere(1, radius=0.6)
    points, faces = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    v = np.asarray(cage.vertices)
    rng = np.random.default_rng(0)
    keys = {
        0.0: v,
        0.5: v * [1.3, 0.8, 1.0] + 0.1,
        1.5: v + 0.2 * rng.normal(size=v.shape),
        2.0: v[:, [1, 0, 2]] * [1, 1, -1],
    }
    return cage, points, faces, keys


@pytest.fixture(scope="module")
def bindings(scene):
    cage, points, _, _ = scene
    return {m: cj.bind(points, cage, m) for m in ("mvc", "green")}


@pytest.mark.parametrize(
    ("method", "interpolation"),
    [
        ("mvc", "catmull-rom"),
        ("green", "linear"),
        pytest.param("mvc", "linear", marks=pytest.mark.slow),
        pytest.param("green", "catmull-rom", marks=pytest.mark.slow),
    ],
)
def test_keyframes_reproduced_exactly(scene, bindings, method, interpolation):
    cage, points, _, keys = scene
    b = bindings[method]
    times = np.array([0.0, 0.25, 0.5, 1.0, 1.5, 1.75, 2.0])
    frames = cj.animate(b, keys, times, interpolation=interpolation)
    assert frames.shape == (7, len(points), 3)
    for t, k in ((0.0, 0), (0.5, 2), (1.5, 4), (2.0, 6)):
        np.testing.assert_allclose(frames[k], b.deform(keys[t]), rtol=0, atol=1e-12 * cage.diagonal())
    assert bool(jnp.all(jnp.isfinite(frames)))


def test_interpolation_values():
    kt = np.array([0.0, 1.0, 3.0])
    kv = np.array([[[0.0, 0.0, 0.0]], [[1.0, 2.0, 0.0]], [[3.0, 2.0, 4.0]]])
    lin = interpolate_keyframes(kt, kv, [-1.0, 0.5, 2.0, 5.0], "linear")
    np.testing.assert_allclose(lin[:, 0], [[0, 0, 0], [0.5, 1.0, 0], [2.0, 2.0, 2.0], [3, 2, 4]])
    # Catmull-Rom on a straight line with uniform speed is that line; on keys it interpolates
    line = np.array([[[0.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]], [[3.0, 3.0, 3.0]]])
    t = np.linspace(0.0, 3.0, 13)
    np.testing.assert_allclose(interpolate_keyframes(kt, line, t, "catmull-rom")[:, 0, 0], t, atol=1e-12)
    # C1 in time at an interior key (one-sided slopes agree), where linear has a kink
    eps = 1e-6
    for name, kink in (("catmull-rom", False), ("linear", True)):
        f = np.asarray(interpolate_keyframes(kt, kv, [1.0 - eps, 1.0, 1.0 + eps], name))[:, 0]
        gap = np.abs((f[2] - f[1]) - (f[1] - f[0])).max() / eps
        assert (gap > 0.1) if kink else (gap < 1e-4)
    with pytest.raises(cj.OptionError, match="interpolation must be one of"):
        interpolate_keyframes(kt, kv, [0.0], "cubic")


@pytest.mark.parametrize("method", ["mvc", pytest.param("green", marks=pytest.mark.slow)])
def test_animate_gradient(scene, bindings, method):
    _, _, _, keys = scene
    b = bindings[method]
    key_list = [keys[t] for t in sorted(keys)]

    def loss(stacked):
        frames = cj.animate(
            b,
            dict(zip(sorted(keys), stacked, strict=True)),
            np.array([0.3, 1.1, 1.8]),
            interpolation="catmull-rom",
        )
        return jnp.sum(jnp.sin(frames))

    check_grads(
        jax.jit(loss), (jnp.asarray(np.stack(key_list)),), order=1, modes=("rev",), atol=1e-6, rtol=1e-6
    )


def test_glb_reloads_with_trimesh(scene, bindings, tmp_path):
    import trimesh

    _, points, faces, keys = scene
    frames = np.asarray(cj.animate(bindings["mvc"], keys, 6, interpolation="catmull-rom"))
    (path,) = cj.save_animation(tmp_path / "anim.glb", frames, faces)
    assert [p.name for p in tmp_path.iterdir()] == ["anim.glb"]  # atomic: no temp file left
    loaded = trimesh.load(path, process=False)
    assert isinstance(loaded, trimesh.Scene)
    names = sorted(loaded.geometry)
    assert len(names) == 6
    for k, name in enumerate(names):
        geom = loaded.geometry[name]
        np.testing.assert_allclose(geom.vertices, frames[k], rtol=0, atol=1e-6)  # float32 positions
        np.testing.assert_array_equal(geom.faces, faces)
    data = path.read_bytes()
    assert data[:4] == b"glTF" and int.from_bytes(data[8:12], "little") == len(data)


def test_obj_sequence(scene, bindings, tmp_path):
    _, _, faces, keys = scene
    frames = np.asarray(cj.animate(bindings["mvc"], keys, 4))
    paths = cj.save_animation(tmp_path / "frames", frames, faces, prefix="spot")
    assert [p.name for p in paths] == [f"spot_{k:04d}.obj" for k in range(4)]
    for p, f in zip(paths, frames, strict=True):
        mesh = cj.load_mesh(p)
        np.testing.assert_allclose(mesh.vertices, f, rtol=1e-8, atol=1e-9)
        np.testing.assert_array_equal(mesh.faces, faces)


def test_errors(scene, bindings, tmp_path):
    _, _, faces, keys = scene
    b = bindings["mvc"]
    with pytest.raises(AnimationError, match=r"keyframe at t=1: expected cage vertices \(8, 3\)"):
        cj.animate(b, {0.0: keys[0.0], 1.0: keys[0.0][:5]})
    with pytest.raises(AnimationError, match="non-empty mapping"):
        cj.animate(b, {})
    with pytest.raises(AnimationError, match="as .glb"):
        cj.save_animation(tmp_path / "a.fbx", np.zeros((2, 3, 3)), [[0, 1, 2]])
    with pytest.raises(AnimationError, match="NaN"):
        cj.save_animation(tmp_path / "a.glb", np.full((2, 3, 3), np.nan), [[0, 1, 2]])
    assert issubclass(AnimationError, cj.CagejaxError)


def test_cli_animate(scene, tmp_path, capsys):
    import trimesh

    cage, points, faces, keys = scene
    cj.save_mesh(tmp_path / "ball.obj", points, faces)
    cj.save_cage(tmp_path / "cage.obj", cage)
    key_paths = []
    for k, t in enumerate(sorted(keys)):
        key_paths.append(str(tmp_path / f"key{k}.obj"))
        cj.save_cage(key_paths[-1], cage.with_vertices(keys[t]))
    out = tmp_path / "out.glb"
    base = [
        "animate",
        str(tmp_path / "ball.obj"),
        str(tmp_path / "cage.obj"),
        *key_paths,
        "--frames",
        "5",
        "--no-progress",
    ]
    times = ["--times", ",".join(str(t) for t in sorted(keys))]
    assert main([*base, *times, "-o", str(out)]) == 0
    loaded = trimesh.load(out, process=False)
    assert len(loaded.geometry) == 5
    binding = cj.bind(points, cage, "mvc")
    expected = np.asarray(cj.animate(binding, keys, 5, interpolation="catmull-rom"))
    np.testing.assert_allclose(loaded.geometry[sorted(loaded.geometry)[-1]].vertices, expected[-1], atol=1e-6)
    capsys.readouterr()
    # the output path is checked before any work: one error line, exit status 1
    assert main([*base, *times, "-o", str(tmp_path / "out.fbx")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cagejax animate: error:" in err[0] and ".glb" in err[0]
    assert main([*base, "--times", "0,1", "-o", str(out)]) == 1
    assert "4 keyframe cages" in capsys.readouterr().err


@pytest.mark.slow
def test_animate_multibinding():
    from cagejax import multicage

    mc = multicage.split_by_plane(shapes.l_prism(), [1.0, 0.0, 0.0], 1.0)
    p = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [0.5, 1.5, 0.5], [0.95, 0.5, 0.5]])
    mb = multicage.bind(p, mc, ["mvc", "green"], blend_width=0.1)
    frames = cj.animate(mb, {0.0: mc.vertices, 1.0: 2.0 * mc.vertices}, 3)
    np.testing.assert_allclose(frames[1], 1.5 * p, atol=1e-12)  # a uniform scale, halfway
