import os
import subprocess
import sys

import numpy as np
import pytest

import cagejax as cj
from cagejax import shapes
from cagejax.cli import main
from cagejax.cli._core import demo_deformed_cage


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    mesh, cage = shapes.spot()
    model = d / "spot.obj"
    cj.save_mesh(model, mesh.vertices[:400], np.zeros((0, 3), int))  # a point cloud is a valid model
    cj.save_cage(d / "cage.obj", cage)
    cj.save_cage(d / "deformed.obj", cage.with_vertices(demo_deformed_cage(np.asarray(cage.vertices))))
    return d


def test_methods_lists_mvc(capsys):
    assert main(["methods"]) == 0
    out = capsys.readouterr().out
    assert "mvc" in out and "lagrange" in out
    assert main(["methods", "--json"]) == 0
    assert '"name": "mvc"' in capsys.readouterr().out


def test_bind_then_deform(files, capsys):
    d = files
    assert main(["bind", str(d / "spot.obj"), str(d / "cage.obj"), "-o", str(d / "b.npz"), "--no-progress"]) == 0
    binding = cj.load_binding(d / "b.npz")
    assert binding.weights.shape == (400, 120)
    assert main(["deform", str(d / "spot.obj"), str(d / "cage.obj"), str(d / "deformed.obj"), "-o",
                 str(d / "out.obj"), "--binding", str(d / "b.npz")]) == 0  # fmt: skip
    out = cj.load_mesh(d / "out.obj").vertices
    expected = binding.deform(cj.load_mesh(d / "deformed.obj").vertices)
    np.testing.assert_allclose(out, expected, atol=1e-12)
    assert main(["deform", str(d / "spot.obj"), str(d / "cage.obj"), str(d / "deformed.obj"), "-o",
                 str(d / "out2.obj"), "-O", "eps=1e-12"]) == 0  # fmt: skip
    np.testing.assert_allclose(cj.load_mesh(d / "out2.obj").vertices, out, atol=1e-10)


def test_bad_input_gives_message_and_exit_code(files, capsys):
    d = files
    assert main(["bind", str(d / "missing.obj"), str(d / "cage.obj"), "-o", str(d / "x.npz")]) == 1
    assert "no such mesh file" in capsys.readouterr().err
    assert main(["bind", str(d / "spot.obj"), str(d / "cage.obj"), "-o", str(d / "x.npz"), "-m", "nope"]) == 1
    assert "unknown coordinate method" in capsys.readouterr().err
    assert main(["bind", str(d / "spot.obj"), str(d / "cage.obj"), "-o", str(d / "x.npz"), "-O", "bad"]) == 1
    assert "KEY=VALUE" in capsys.readouterr().err
    small = d / "small.obj"
    cj.save_cage(small, shapes.cube())
    assert main(["deform", str(d / "spot.obj"), str(d / "cage.obj"), str(small), "-o", str(d / "y.obj")]) == 1
    assert "8 vertices" in capsys.readouterr().err
    inward = d / "inward.obj"
    cube = shapes.cube()
    cj.save_mesh(inward, cube.vertices, np.asarray(cube.triangles)[:, ::-1])
    assert main(["bind", str(d / "spot.obj"), str(inward), "-o", str(d / "z.npz")]) == 1
    assert "inward" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["bind"])
    assert exc.value.code == 2


def test_demo_writes_outputs(tmp_path):
    assert main(["demo", "-o", str(tmp_path)]) == 0
    for name in ["spot_deformed.obj", "spot_cage_deformed.obj", "spot_mvc.npz", "spot_deformation.png"]:
        assert (tmp_path / name).stat().st_size > 0
    mesh, cage = shapes.spot()
    out = cj.load_mesh(tmp_path / "spot_deformed.obj")
    np.testing.assert_array_equal(out.faces, mesh.faces)
    moved = np.linalg.norm(out.vertices - mesh.vertices, axis=1)
    assert moved.max() > 0.1 * cage.diagonal()  # a visible deformation


def test_console_script_entry_point():
    out = subprocess.run([sys.executable, "-m", "cagejax", "methods"], capture_output=True, text=True, check=True)
    assert "mvc" in out.stdout


# --- bad input through the real command line: exit code 1, one line, existing files untouched ----


def run_cli(*args, cwd=None, env=None, **kwargs):
    environ = {**os.environ, "CAGEJAX_COMPILE_CACHE": "0", **(env or {})}
    return subprocess.run([sys.executable, "-m", "cagejax", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=environ, **kwargs)  # fmt: skip


def assert_one_line_error(proc, *fragments):
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr  # one line, no traceback
    assert "Traceback" not in proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture()
def existing(tmp_path):
    """A pre-existing output file whose bytes must survive a failed command."""
    path = tmp_path / "existing.npz"
    path.write_bytes(b"precious bytes")
    return path


@pytest.fixture(scope="module")
def bound(files):
    path = files / "bound.npz"
    mesh = cj.load_mesh(files / "spot.obj")
    cj.bind(mesh.vertices, cj.load_cage(files / "cage.obj")).save(path)
    return path


def test_cli_typed_option_is_refused_before_work(files, existing):
    proc = run_cli("bind", files / "spot.obj", files / "cage.obj", "-o", existing, "-m", "green",
                   "-O", "exterior=maybe")  # fmt: skip
    assert_one_line_error(proc, "option 'exterior' of method 'green'", "'maybe'", "true or false")
    assert existing.read_bytes() == b"precious bytes"


def test_cli_options_parse_by_declared_type():
    from cagejax.cli._core import parse_method_options

    options = parse_method_options("green", ["exterior=no", "batch-size=64", "eps=none"])
    assert options == {"exterior": False, "batch_size": 64, "eps": None}  # not the string "no"
    assert parse_method_options("somigliana", ["nu=0.25", "variant=local"]) == {"nu": 0.25, "variant": "local"}


def test_cli_deform_with_binding_checks_the_method(files, bound, existing):
    d = files
    proc = run_cli("deform", d / "spot.obj", d / "cage.obj", d / "deformed.obj", "-o", existing, "--binding", bound,
                   "--method", "green")  # fmt: skip
    assert_one_line_error(proc, "--method green contradicts the binding", "made with mvc")
    assert existing.read_bytes() == b"precious bytes"


@pytest.mark.slow
def test_cli_deform_with_binding_checks_options_and_points(files, bound, existing):
    d = files
    other = d / "other.obj"  # another model with the same vertex count
    cj.save_mesh(other, cj.load_mesh(d / "spot.obj").vertices[::-1], np.zeros((0, 3), int))
    proc = run_cli("deform", other, d / "cage.obj", d / "deformed.obj", "-o", existing, "--binding", bound,
                   "-O", "eps=1e-9")  # fmt: skip
    assert_one_line_error(proc, "-O eps=1e-09 contradicts the binding")
    proc = run_cli("deform", other, d / "cage.obj", d / "deformed.obj", "-o", existing, "--binding", bound)
    assert_one_line_error(proc, "not the ones this binding was made for")
    assert existing.read_bytes() == b"precious bytes"


@pytest.mark.slow
def test_cli_override_and_float32_after_subcommand(files, bound, tmp_path):
    d = files
    other = d / "other.obj"
    cj.save_mesh(other, cj.load_mesh(d / "spot.obj").vertices[::-1], np.zeros((0, 3), int))
    proc = run_cli("deform", other, d / "cage.obj", d / "deformed.obj", "-o", tmp_path / "o.obj", "--binding", bound,
                   "--allow-other-points")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    cache = tmp_path / "cache"
    proc = run_cli("bind", d / "spot.obj", d / "cage.obj", "-o", tmp_path / "b32.npz", "--no-progress", "--float32",
                   env={"CAGEJAX_COMPILE_CACHE": str(cache)})  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert any(f.is_file() for f in cache.rglob("*"))  # the persistent compilation cache was filled
    b32 = cj.load_binding(tmp_path / "b32.npz", cage=cj.load_cage(d / "cage.obj"), points=cj.load_mesh(d / "spot.obj").vertices)
    assert b32.weights.dtype == np.float32
    # a float32 binding used by a float64 deform (and the reverse): the fingerprints agree
    proc = run_cli("deform", d / "spot.obj", d / "cage.obj", d / "deformed.obj", "-o", tmp_path / "p.obj",
                   "--binding", tmp_path / "b32.npz")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("--float32", "deform", d / "spot.obj", d / "cage.obj", d / "deformed.obj", "-o",
                   tmp_path / "q.obj", "--binding", bound)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "--float32" in run_cli("bind", "--help").stdout


@pytest.mark.slow
@pytest.mark.parametrize(
    ("case", "fragments"),
    [
        ("batch0", ["--batch-size must be a positive integer, got 0"]),
        ("demo_foo", ["unknown coordinate method 'foo'"]),
        ("inside_file", ["which is a file"]),
        ("bad_index", ["bad.obj:6: face 2 refers to vertex 9, the file has 4 vertices"]),
        ("empty", ["empty file, not an OBJ file"]),
        ("binary", ["binary data, not an OBJ file"]),
        ("corrupt_binding", ["not a cagejax binding file"]),
        ("n_directions", ["option 'n_directions' of method 'pmvc': got 'abc'; expected an integer >= 6"]),
        ("unknown_option", ["unknown option(s) ['colour'] for method 'mvc'"]),
        ("solver", ["mec: the Newton solve failed for some points"]),
    ],
)
def test_cli_bad_input_one_line(files, existing, tmp_path, case, fragments):
    d = files
    model, cage = d / "spot.obj", d / "cage.obj"
    if case == "batch0":
        proc = run_cli("augment", model, cage, "-n", 2, "-o", tmp_path / "aug", "--batch-size", 0)
        assert not (tmp_path / "aug").exists()
    elif case == "demo_foo":
        proc = run_cli("demo", "--method", "foo", "-o", tmp_path / "demo_out")
        assert not (tmp_path / "demo_out").exists()  # nothing left behind
    elif case == "inside_file":
        proc = run_cli("bind", model, cage, "-o", model / "out.npz")
        assert "bound" not in proc.stderr  # refused before the bind
    elif case in ("bad_index", "empty", "binary"):
        bad = tmp_path / "bad.obj"
        content = {"bad_index": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 9\n", "empty": b"",
                   "binary": bytes(range(256))}[case]  # fmt: skip
        bad.write_bytes(content)
        proc = run_cli("bind", bad, cage, "-o", existing)
    elif case == "corrupt_binding":
        junk = tmp_path / "junk.npz"
        junk.write_bytes(b"PK\x03\x04 not really a zip")
        proc = run_cli("deform", model, cage, d / "deformed.obj", "-o", existing, "--binding", junk)
    elif case == "n_directions":
        proc = run_cli("bind", model, cage, "-o", existing, "-m", "pmvc", "-O", "n_directions=abc")
    elif case == "solver":  # a check inside a compiled solve: one line too, no traceback
        inside = tmp_path / "inside.obj"
        cj.save_mesh(inside, np.array([[0.5, 0.3, 0.0], [0.1, 0.0, 0.0]]), np.zeros((0, 3), int))
        cj.save_cage(tmp_path / "cube.obj", shapes.cube())  # one Newton step cannot converge
        proc = run_cli("bind", inside, tmp_path / "cube.obj", "-o", existing, "-m", "mec", "-O",
                       "config.max_steps=1")  # fmt: skip
    else:
        proc = run_cli("bind", model, cage, "-o", existing, "-O", "colour=red")
    assert_one_line_error(proc, *fragments)
    assert existing.read_bytes() == b"precious bytes"


def _assert_interrupted(script, existing, timeout=None):
    """Run `script` (a `bind` command that gets interrupted) in a subprocess: one line, exit 130,
    the existing output untouched."""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "CAGEJAX_COMPILE_CACHE": "0"})  # fmt: skip
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip() == "cagejax bind: interrupted"
    assert existing.read_bytes() == b"precious bytes"


def test_cli_interrupt_swallowed_by_library_code_still_keeps_the_output(files, existing):
    # a real SIGINT that lands in a bare `except:` (as in some optional-import guards) is gone
    # for Python, but the command line latched it: the bind runs, the save does not happen
    script = (
        "import os, signal, sys, time, cagejax\n"
        "real_load = cagejax.load_mesh\n"
        "def load_mesh(*a, **k):\n"
        "    try:\n        os.kill(os.getpid(), signal.SIGINT)\n        time.sleep(1.0)\n"
        "    except:  # noqa: E722\n        pass\n"
        "    return real_load(*a, **k)\n"
        "cagejax.load_mesh = load_mesh\n"
        "from cagejax.cli import main\n"
        f"sys.exit(main(['bind', {str(files / 'spot.obj')!r}, {str(files / 'cage.obj')!r}, '-o', {str(existing)!r}]))\n"
    )
    _assert_interrupted(script, existing)


def test_cli_interrupt_prints_one_line_and_exits_130(files, existing):
    script = (
        "import sys, cagejax, cagejax.cli._core as core\n"
        "def interrupted(*a, **k):\n    raise KeyboardInterrupt\n"
        "cagejax.bind = interrupted\n"
        "from cagejax.cli import main\n"
        f"sys.exit(main(['bind', {str(files / 'spot.obj')!r}, {str(files / 'cage.obj')!r}, '-o', {str(existing)!r}]))\n"
    )
    _assert_interrupted(script, existing)


def test_cli_interrupt_while_jax_imports(files, existing):
    # `import cagejax.cli` imports no JAX; a SIGINT that lands while the command imports it
    # (raised here by an import hook, so that the timing cannot vary) is one line and exit 130
    script = (
        "import os, signal, sys\n"
        "import cagejax, cagejax.cli\n"
        "assert 'jax' not in sys.modules, 'import cagejax imported jax'\n"
        "class Hook:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'jax':\n"
        "            os.kill(os.getpid(), signal.SIGINT)\n"
        "sys.meta_path.insert(0, Hook())\n"
        f"sys.argv = ['cagejax', 'bind', {str(files / 'spot.obj')!r}, {str(files / 'cage.obj')!r}, '-o', "
        f"{str(existing)!r}]\n"
        "sys.exit(cagejax.cli.main())\n"
    )
    _assert_interrupted(script, existing)


def test_cli_interrupt_after_the_tet_mesher(files, existing):
    # fTetWild resets the process's SIGINT handler to the default; a Ctrl-C after it (here sent the
    # moment the mesher returns) must still be handled, not terminate the process without a word
    script = (
        "import os, signal, sys\n"
        "import cagejax.embedding._tetrahedralize as tet\n"
        "real = tet._ftetwild\n"
        "def meshed(*a, **k):\n    out = real(*a, **k)\n    os.kill(os.getpid(), signal.SIGINT)\n    return out\n"
        "tet._ftetwild = meshed\n"
        "from cagejax.cli import main\n"
        f"sys.exit(main(['bind', {str(files / 'spot.obj')!r}, {str(files / 'cage.obj')!r}, '-o', {str(existing)!r}, "
        "'-m', 'harmonic', '-O', 'edge_length_fac=0.2', '--no-progress']))\n"
    )
    _assert_interrupted(script, existing, timeout=300)


@pytest.mark.slow
def test_cli_sigint_during_work(files, existing):
    # a real SIGINT, sent to the process 3 s into the command (after the imports, so that the
    # signal lands in the work: binding with many PMVC directions)
    script = (
        "import os, signal, sys, threading\n"
        "from cagejax.cli import main\n"
        "threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGINT)).start()\n"
        f"sys.argv = ['cagejax', 'bind', {str(files / 'spot.obj')!r}, {str(files / 'cage.obj')!r}, '-o', "
        f"{str(existing)!r}, '-m', 'pmvc', '-O', 'n_directions={6 * 64 * 64}', '--no-progress']\n"
        "sys.exit(main())\n"
    )
    _assert_interrupted(script, existing, timeout=900)


@pytest.mark.slow
def test_cli_version():
    proc = run_cli("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"cagejax {cj.__version__}"


def test_compile_cache_folder(monkeypatch, tmp_path):
    from cagejax.cli import compile_cache_dir

    monkeypatch.delenv("CAGEJAX_COMPILE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache_dir() == tmp_path / "cagejax" / "jax"
    assert compile_cache_dir(disabled=True) is None
    monkeypatch.setenv("CAGEJAX_COMPILE_CACHE", "off")
    assert compile_cache_dir() is None
    monkeypatch.setenv("CAGEJAX_COMPILE_CACHE", str(tmp_path / "elsewhere"))
    assert compile_cache_dir() == tmp_path / "elsewhere"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.delenv("CAGEJAX_COMPILE_CACHE")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compile_cache_dir() == tmp_path / "home" / ".cache" / "cagejax" / "jax"
