import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_inside_box
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes


@pytest.fixture(scope="module")
def cube_binding():
    rng = np.random.default_rng(0)
    points = random_inside_box(rng, -1, 1, 64)
    return cj.bind(points, shapes.cube(), method="mvc")


def test_bind_chunked_equals_unchunked(spot):
    mesh, cage = spot
    a = cj.bind(mesh.vertices[:700], cage, chunk_size=256, progress=False)
    b = cj.bind(mesh.vertices[:700], cage, chunk_size=10_000)
    np.testing.assert_allclose(a.weights, b.weights, atol=1e-10)
    assert a.weights.shape == (700, 120)


def test_bind_accepts_tuple_and_validates():
    cube = shapes.cube()
    b = cj.bind(np.zeros((1, 3)), (np.asarray(cube.vertices), np.asarray(cube.triangles)))
    np.testing.assert_allclose(b.weights.sum(), 1.0)
    with pytest.raises(cj.CageError, match="inward"):
        cj.bind(np.zeros((1, 3)), (np.asarray(cube.vertices), np.asarray(cube.triangles)[:, ::-1]))


def test_bind_errors():
    cube = shapes.cube()
    with pytest.raises(cj.OptionError, match="unknown coordinate method 'nope'.*mvc"):
        cj.bind(np.zeros((1, 3)), cube, method="nope")
    with pytest.raises(cj.OptionError, match="unknown option.*colour"):
        cj.bind(np.zeros((1, 3)), cube, colour="red")
    with pytest.raises(cj.BindingError, match=r"shape \(n, 3\)"):
        cj.bind(np.zeros((4, 2)), cube)
    with pytest.raises(cj.BindingError, match="NaN"):
        cj.bind(np.array([[0.0, np.nan, 0.0]]), cube)
    with pytest.raises((cj.CageError, TypeError), match="Cage"):  # TypeError: jaxtyping in tests
        cj.bind(np.zeros((1, 3)), "cube.obj")
    for bad in (0, True):
        with pytest.raises(cj.OptionError, match="chunk_size"):
            cj.bind(np.zeros((1, 3)), cube, chunk_size=bad)


@pytest.mark.parametrize(
    ("method", "options", "match"),
    [
        ("green", {"exterior": "no"}, r"option 'exterior' of method 'green': got 'no'; expected true or false"),
        ("green", {"exterior": 1}, "'exterior'.*true or false"),
        ("pmvc", {"n_directions": "abc"}, r"'n_directions'.*got 'abc'; expected an integer >= 6"),
        ("pmvc", {"n_directions": 3}, r"'n_directions'.*got 3; expected an integer >= 6"),
        ("mvc", {"batch_size": 2.5}, r"'batch_size'.*got 2.5; expected an integer >= 1"),
        ("mvc", {"eps": -1.0}, r"'eps'.*got -1.0; expected a finite number > 0"),
        ("mvc", {"eps": float("nan")}, "'eps'.*nan"),
        ("somigliana", {"nu": 0.5}, r"'nu'.*got 0.5; expected a finite number >= 0 and < 0.5"),
        ("somigliana", {"variant": "corotated"}, r"'variant'.*one of 'global', 'local'"),
        ("lbc", {"scheme": "quadratic"}, r"'scheme'.*one of 'constant', 'linear', 'square', 'sqrt'"),
        ("lbc", {"alpha": 3.0}, r"'alpha'.*> 0 and < 2"),
        ("lbc", {"max_iter": 10.5}, "'max_iter'.*an integer"),
        ("harmonic", {"outside": "ignore"}, "'outside'.*'error', 'clamp'"),
        ("harmonic", {"boundary_tol": -1e-3}, "'boundary_tol'.*>= 0"),
        ("mec", {"config": {"tol": 1e-3}}, "'config'.*NewtonConfig"),
    ],
)
def test_options_are_typed_and_checked_once(method, options, match):
    with pytest.raises(cj.OptionError, match=match):
        cj.bind(np.zeros((1, 3)), shapes.cube(), method=method, **options)


def test_option_parsing_from_text():
    green, pmvc = cj.get_method("green"), cj.get_method("pmvc")
    for text, value in [("no", False), ("off", False), ("false", False), ("0", False), ("yes", True), ("ON", True)]:
        assert green.parse_options({"exterior": text}) == {"exterior": value}
    with pytest.raises(cj.OptionError, match="'exterior'.*'maybe'.*true or false"):
        green.parse_options({"exterior": "maybe"})
    assert pmvc.parse_options({"n_directions": "600", "eps": "none"}) == {"n_directions": 600, "eps": None}
    with pytest.raises(cj.OptionError, match="'n_directions'.*'abc'"):
        pmvc.parse_options({"n_directions": "abc"})
    with pytest.raises(cj.OptionError, match="'batch_size'.*'2.5'"):
        pmvc.parse_options({"batch_size": "2.5"})
    with pytest.raises(cj.OptionError, match="cannot be set from the command line"):
        cj.get_method("harmonic").parse_options({"embedding": "mesh.msh"})
    # a structured option, set field by field
    mec = cj.get_method("mec")
    parsed = mec.parse_options({"config.max_steps": "20", "config.tol": "1e-8", "prior": "eq19"})
    assert parsed == {"config": cj.coordinates.NewtonConfig(max_steps=20, tol=1e-8), "prior": "eq19"}
    with pytest.raises(cj.OptionError, match=r"unknown field\(s\) \['steps'\]; allowed: tol, max_steps"):
        mec.parse_options({"config.steps": "3"})
    with pytest.raises(cj.OptionError, match="'config.max_steps'.*'2.5'.*an integer"):
        mec.parse_options({"config.max_steps": "2.5"})
    with pytest.raises(cj.OptionError, match="max_steps must be >= 1"):
        mec.parse_options({"config.max_steps": "0"})
    with pytest.raises(cj.OptionError, match="set its fields instead: config.FIELD=VALUE"):
        mec.parse_options({"config": "fast"})
    with pytest.raises(cj.OptionError, match=r"unknown option\(s\) \['colour.red'\]"):
        mec.parse_options({"colour.red": "1"})
    # one default per option, in one place: bind stores exactly the declared defaults
    b = cj.bind(np.zeros((1, 3)), shapes.cube(), method="pmvc", n_directions=600)
    assert b.options_dict == {**pmvc.defaults, "n_directions": 600}


@pytest.mark.parametrize("dtype", ["int32", "bool", "float16", "complex64", "nonsense"])
def test_bind_dtype_must_be_float(dtype):
    with pytest.raises(cj.OptionError, match="dtype"):
        cj.bind(np.zeros((1, 3)), shapes.cube(), dtype=dtype)


def test_deform_identity_batch_jit_vmap(cube_binding):
    b = cube_binding
    c = np.asarray(b.cage.vertices)
    np.testing.assert_allclose(b.deform(c), b.points, atol=1e-13)
    rng = np.random.default_rng(1)
    batch = c[None] + 0.1 * rng.normal(size=(5, 8, 3))
    out = b.deform(batch)
    assert out.shape == (5, 64, 3)
    np.testing.assert_allclose(out[2], b.weights @ batch[2], atol=1e-13)
    np.testing.assert_allclose(jax.jit(lambda bb, d: bb.deform(d))(b, batch), out, atol=1e-13)
    np.testing.assert_allclose(jax.vmap(b.deform)(batch), out, atol=1e-13)
    assert b.deform(batch.reshape(1, 5, 8, 3)).shape == (1, 5, 64, 3)
    with pytest.raises(cj.BindingError, match=r"\(\.\.\., 8, 3\)"):
        b.deform(c[:7])


def test_deform_gradient_wrt_deformed_cage(cube_binding):
    b = cube_binding
    c = np.asarray(b.cage.vertices) * 1.1
    check_grads(lambda d: jnp.sum(b.deform(d) ** 2), (c,), order=2, modes=("fwd", "rev"))
    # the batched path (one stacked product) has the same derivatives
    batch = np.stack([c, 0.9 * c, c + 0.05])
    check_grads(lambda d: jnp.sum(b.deform(d) ** 3), (batch,), order=2, modes=("fwd", "rev"))
    np.testing.assert_allclose(b.deform(batch[None])[0, 1], b.deform(batch[1]), atol=1e-13)


@pytest.mark.slow
def test_bind_differentiable_wrt_rest_cage_and_points():
    cube = shapes.cube()
    x = np.array([[0.2, -0.1, 0.4], [0.5, 0.5, -0.3]])
    target = np.asarray(cube.vertices) * 1.3

    def loss(rest, pts):
        b = cj.bind(pts, cube.with_vertices(rest))
        return jnp.sum(b.deform(target) ** 2)

    check_grads(loss, (np.asarray(cube.vertices), x), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    g = jax.grad(loss)(np.asarray(cube.vertices), x)
    assert np.all(np.isfinite(g))


def test_float32_storage(cube_binding):
    b = cj.bind(np.asarray(cube_binding.points), cube_binding.cage, dtype="float32")
    assert b.weights.dtype == jnp.float32
    np.testing.assert_allclose(b.deform(b.cage.vertices), cube_binding.points, atol=1e-6)


def test_save_load_round_trip(tmp_path, cube_binding):
    path = tmp_path / "cube.binding"
    cube_binding.save(path)
    back = cj.load_binding(path, cage=shapes.cube())
    assert back.method == "mvc" and back.options == cube_binding.options
    np.testing.assert_array_equal(back.weights, cube_binding.weights)
    np.testing.assert_array_equal(back.points, cube_binding.points)
    with pytest.raises(cj.BindingError, match="does not match"):
        cj.load_binding(path, cage=shapes.cube(half_size=2.0))
    with pytest.raises(cj.BindingError, match="does not match"):
        cj.load_binding(path, cage=shapes.cube(quads=True))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(cj.BindingError, match="not a cagejax binding"):
        cj.load_binding(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", meta=np.array('{"format": "something"}'))
    with pytest.raises(cj.BindingError, match="not a cagejax binding"):
        cj.load_binding(tmp_path / "other.npz")


def test_methods_registry():
    table = cj.methods()
    assert "mvc" in table
    info = table["mvc"].describe()
    assert info["lagrange"] and info["linear_precision"] and info["closed_form"]
    assert info["options"]["batch_size"] == {"default": None, "allowed": info["options"]["batch_size"]["allowed"]}
    assert "integer >= 1" in info["options"]["batch_size"]["allowed"]
    for m in table.values():  # every option of every method declares its type
        for name, option in m.options.items():
            assert isinstance(option, cj.Option) and option.type is not None, (m.name, name)
            assert option.convert(name, option.default, m.name) == option.default  # defaults are valid
    with pytest.raises(ValueError, match="already registered"):
        cj.register(cj.Method("mvc", "", "", table["mvc"].properties, compute=lambda p, c: {}))


def test_lbs_forms_agree():
    rng = np.random.default_rng(2)
    points = rng.normal(size=(20, 3))
    weights = rng.dirichlet(np.ones(4), size=20)
    transforms = rng.normal(size=(4, 3, 4))
    m = cj.lbs_matrix(points, weights)
    assert m.shape == (20, 16)
    np.testing.assert_allclose(m @ cj.stack_transforms(transforms), cj.lbs_deform(points, weights, transforms),
                               atol=1e-12)  # fmt: skip
    expected = np.einsum("nh,hab,nb->na", weights, transforms[:, :, :3], points) + weights @ transforms[:, :, 3]
    np.testing.assert_allclose(cj.lbs_deform(points, weights, transforms), expected, atol=1e-12)
    handles = rng.normal(size=(4, 3))
    shift = rng.normal(size=(4, 3))
    np.testing.assert_allclose(cj.lbs_pose_translations(points, weights, handles, handles), points, atol=1e-12)
    np.testing.assert_allclose(
        cj.lbs_pose_translations(points, weights, handles, handles + shift),
        cj.lbs_deform(points, weights, cj.translation_transforms(shift)),
        atol=1e-12,
    )


# --- binding files ------------------------------------------------------------------------------

DATA = Path(__file__).parent / "data"


def _members(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _write(path, members, **meta_changes):
    members = dict(members)
    if meta_changes:
        meta = json.loads(str(members["meta"]))
        meta.update(meta_changes)
        members["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as f:
        np.savez(f, **members)
    return path


@pytest.fixture(scope="module")
def green_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("bindings") / "green.npz"
    rng = np.random.default_rng(5)
    cj.bind(random_inside_box(rng, -1, 1, 8), shapes.cube(), method="green").save(path)
    return path


def test_load_validates_everything(tmp_path, green_file):
    good = _members(green_file)
    cases = {
        "meta is a list": ({**good, "meta": np.array("[1, 2]")}, {}, "not a cagejax binding file"),
        "meta not json": ({**good, "meta": np.array("{oops")}, None, "no readable metadata"),
        "unknown method": (good, {"method": "nope"}, "unknown coordinate method 'nope'"),
        "method not str": (good, {"method": ["mvc"]}, "'method' is missing or not a str"),
        "options not dict": (good, {"options": 3}, "'options' is missing or not a dict"),
        "unknown option": (good, {"options": {"colour": "red"}}, "option 'colour' is not an option"),
        "bad option value": (good, {"options": {"exterior": "no"}}, "stored option 'exterior'"),
        "version": (good, {"version": "2"}, "bad binding format version"),
        "future version": (good, {"version": 99}, "newer than this cagejax"),
        "n_points": (good, {"n_points": 7}, "inconsistent point counts: metadata 7, points 8"),
        "missing member": ({k: v for k, v in good.items() if k != "points"}, {}, r"lacks the arrays \['points'\]"),
        "weights (8, 5)": ({**good, "weights": good["weights"][:, :5]}, {}, "inconsistent cage sizes"),
        "nan weights": ({**good, "weights": np.where(np.eye(8, dtype=bool), np.nan, good["weights"])}, {},
                        "'weights' contains NaN"),
        "int weights": ({**good, "weights": good["weights"].astype(np.int32)}, {}, "'weights' has dtype int32"),
        "weights dtype": (good, {"weights_dtype": "float32"}, "metadata says float32"),
        "missing psi": ({k: v for k, v in good.items() if k != "extra__psi"}, {}, "cannot pose with this binding"),
        "short psi": ({**good, "extra__psi": good["extra__psi"][:3]}, {}, "'extra__psi' has"),
        "nan points": ({**good, "points": good["points"] * np.nan}, {}, "'points' contains NaN"),
        "moved cage": ({**good, "cage_vertices": good["cage_vertices"] * 1.01}, {}, "does not match its fingerprint"),
        "cage index": ({**good, "cage_triangles": good["cage_triangles"] + 100}, {}, "stored rest cage is not valid"),
        "moved points": ({**good, "points": good["points"] + 1e-3}, {}, "points do not match their fingerprint"),
    }
    for label, (members, changes, match) in cases.items():
        path = tmp_path / f"{label}.npz"
        if changes is None:
            with open(path, "wb") as f:
                np.savez(f, **members)
        else:
            _write(path, members, **changes)
        with pytest.raises(cj.BindingError, match=match):
            cj.load_binding(path)
    # a corrupted member of the zip archive (flipped bytes in the compressed weights)
    raw = bytearray(green_file.read_bytes())
    at = raw.find(b"weights.npy") + 200
    raw[at : at + 64] = bytes(64)
    (tmp_path / "corrupt.npz").write_bytes(bytes(raw))
    with pytest.raises(cj.BindingError, match="corrupted"):
        cj.load_binding(tmp_path / "corrupt.npz")
    (tmp_path / "truncated.npz").write_bytes(green_file.read_bytes()[:-300])
    with pytest.raises(cj.BindingError, match="not a cagejax binding file"):
        cj.load_binding(tmp_path / "truncated.npz")
    np.save(tmp_path / "array.npy", np.zeros(3))
    with pytest.raises(cj.BindingError, match="not an .npz archive"):
        cj.load_binding(tmp_path / "array.npy")
    with pytest.raises(cj.BindingError, match="no such binding file"):
        cj.load_binding(tmp_path / "missing.npz")
    with pytest.raises(cj.BindingError, match="not a binding folder"):
        cj.load_binding(tmp_path)
    assert cj.load_binding(_write(tmp_path / "same.npz", good)).method == "green"


def test_format_1_files_still_load():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, (20, 3))  # how the files were made (cagejax 0.1.0, format 1)
    green = cj.load_binding(DATA / "binding_v1_cube_green.npz", cage=shapes.cube(), points=points)
    assert green.method == "green" and green.options_dict["exterior"] is False
    deformed = np.asarray(shapes.cube().vertices) * 1.2  # Green coordinates reproduce similarities
    np.testing.assert_allclose(green.deform(deformed), 1.2 * points, atol=1e-12)
    mvc32 = cj.load_binding(DATA / "binding_v1_cube_mvc_float32.npz", cage=shapes.cube(), points=points)
    assert mvc32.weights.dtype == jnp.float32


def test_fingerprints_do_not_depend_on_dtype(tmp_path, cube_binding):
    cube = shapes.cube()
    cube32 = cj.Cage(np.asarray(cube.vertices, dtype=np.float32), cube.triangles, cube.quads)
    assert cube32.fingerprint() == cube.fingerprint()
    b32 = cj.bind(np.asarray(cube_binding.points, dtype=np.float32), cube32, dtype="float32")
    b32.save(tmp_path / "b32.npz")
    cube_binding.save(tmp_path / "b64.npz")
    points = np.asarray(cube_binding.points)
    for name in ("b32.npz", "b64.npz"):  # float32 file with the float64 cage/points and the reverse
        for cage, pts in ((cube, points), (cube32, points.astype(np.float32))):
            cj.load_binding(tmp_path / name, cage=cage, points=pts)


def test_points_fingerprint_refuses_other_points(tmp_path, cube_binding):
    path = tmp_path / "b.npz"
    cube_binding.save(path)
    other = np.asarray(cube_binding.points)[::-1]  # same count, another model
    with pytest.raises(cj.BindingError, match="not the ones this binding was made for: 64 of 64 differ"):
        cj.load_binding(path, points=other)
    with pytest.raises(cj.BindingError, match="has 64 points"):
        cj.load_binding(path, points=other[:10])
    cj.load_binding(path, points=np.asarray(cube_binding.points))


def test_interrupted_save_keeps_the_old_file(tmp_path, cube_binding, monkeypatch):
    path = tmp_path / "b.npz"
    cube_binding.save(path)
    before = path.read_bytes()

    def interrupted(f, **arrays):
        f.write(before[: len(before) // 3])  # half a file, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cube_binding.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.npz"]  # no temporary file left behind
    cj.load_binding(path)


def test_save_checks_the_output_path(tmp_path, cube_binding):
    (tmp_path / "model.obj").write_text("v 0 0 0\n")
    with pytest.raises(cj.OutputPathError, match="which is a file"):
        cube_binding.save(tmp_path / "model.obj" / "out.npz")
    with pytest.raises(cj.OutputPathError, match="is a folder"):
        cube_binding.save(tmp_path)
    cube_binding.save(tmp_path / "new" / "folder" / "b.npz")
    assert (tmp_path / "new" / "folder" / "b.npz").stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask
