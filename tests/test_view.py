"""The interactive editor (`cagejax.view`, `cagejax view`): editing state, files, binding in a
worker thread, and the picture a real headless Chromium draws (Playwright), checked by pixels."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import cagejax as cj
from cagejax import shapes
from cagejax._view import CageEdits, ViewerError
from cagejax._view._edit import mirror_partners, quaternion_matrix

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--no-sandbox",
]
VIEWPORT = {"width": 800, "height": 600}
# viser's notice about software WebGL comes and goes on its own: keep it out of the pictures
HIDE_NOTICES = ".mantine-Notification-root, .mantine-Notifications-root { display: none !important; }"


# -- editing state (no server) --------------------------------------------------------------
def test_mirror_partners_of_a_cube():
    cube = shapes.cube()  # vertex 4 ix + 2 iy + iz
    v = np.asarray(cube.vertices)
    for axis, bit in ((0, 4), (1, 2), (2, 1)):
        np.testing.assert_array_equal(mirror_partners(v, axis), np.arange(8) ^ bit)


def test_edits_transform_mirror_undo_redo_reset():
    cube = shapes.cube()
    edits = CageEdits(np.asarray(cube.vertices))
    rest = edits.vertices.copy()
    edits.select([5])  # (+x, -y, +z)
    edits.set_mirror("x")
    edits.transform(translation=[0.5, 0.2, 0.1])
    expected = rest.copy()
    expected[5] += [0.5, 0.2, 0.1]
    expected[1] += [-0.5, 0.2, 0.1]  # mirror partner of 5 across x = 0
    np.testing.assert_allclose(edits.vertices, expected)
    R = quaternion_matrix([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # 0.6 rad about z
    edits.set_mirror(None)
    edits.transform([0, 1], rotation=R, center=[0.0, 0.0, 0.0])
    np.testing.assert_allclose(edits.vertices[[0, 1]], expected[[0, 1]] @ R.T)
    assert edits.undo() and np.allclose(edits.vertices, expected)
    assert edits.undo() and np.allclose(edits.vertices, rest)
    assert not edits.undo()
    assert edits.redo() and np.allclose(edits.vertices, expected)
    edits.reset()
    np.testing.assert_allclose(edits.vertices, rest)
    assert edits.undo() and np.allclose(edits.vertices, expected)  # reset is undoable
    edits.select([2], add=True)
    edits.select([5], add=True)  # shift-click toggles
    assert edits.selection == [2]
    with pytest.raises(ViewerError, match="out of range"):
        edits.select([8])
    with pytest.raises(ViewerError, match="NaN"):
        edits.set(np.full((8, 3), np.nan))
    with pytest.raises(ViewerError, match="mirror axis"):
        edits.set_mirror("w")


def test_vertex_on_mirror_plane_stays_on_it():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0]])
    edits = CageEdits(v)
    edits.set_mirror("x")
    edits.transform([3], translation=[0.4, 0.5, 0.0])
    np.testing.assert_allclose(edits.vertices[3], [0.0, 1.5, 0.0])


def test_influence_colours_diverge_around_zero():
    from cagejax._view._fields import influence_colors

    colors, m = influence_colors(np.array([-0.5, 0.0, 1.0, 0.25]))
    assert m == 1.0
    blue, white, red, pink = colors.astype(int)
    assert blue[2] > blue[0] + 60 and red[0] > red[2] + 60  # negative blue, positive red
    assert white.min() > 230 and pink[0] > pink[2]


def test_quality_view_finds_faces_through_the_model():
    import trimesh

    from cagejax._view._fields import quality_view

    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    cube = shapes.cube()
    v = np.asarray(cube.vertices)
    tris = np.asarray(cube.all_triangles)
    ok = quality_view(v, tris, ball.vertices, ball.faces)
    assert len(ok["crossing"]) == 0 and len(ok["self"]) == 0 and ok["n_outside"] == 0
    # inside the cube [-1, 1]^3 the distance to its surface is 1 - max |x_i|
    expected = (1.0 - np.abs(ball.vertices).max()) / np.linalg.norm(np.ptp(ball.vertices, axis=0))
    np.testing.assert_allclose(ok["clearance"].min(), expected, rtol=1e-9)
    dented = v.copy()
    dented[7] = [0.1, 0.1, 0.1]  # a corner pushed through the ball
    bad = quality_view(dented, tris, ball.vertices, ball.faces)
    touching = np.flatnonzero((tris == 7).any(axis=1))
    assert len(bad["crossing"]) > 0 and set(bad["crossing"]) <= set(touching)
    assert bad["n_outside"] > 0 and bad["clearance"].min() < 0


def test_view_rejects_bad_input_before_serving(spot):
    mesh, cage = spot
    with pytest.raises(cj.CagejaxError, match="unknown option"):
        cj.view(mesh, cage, method="mvc", no_such_option=1)
    with pytest.raises(cj.CagejaxError, match="model vertices"):
        cj.view((np.zeros((4, 2)), np.zeros((0, 3), int)), cage)
    c = cage.n_vertices
    binding = cj.Binding(
        method="mvc",
        options=(),
        cage=cage,
        points=jnp.zeros((5, 3)),
        weights=jnp.full((5, c), 1.0 / c),
        extra={},
    )
    with pytest.raises(cj.CagejaxError, match="binding has 5 points"):
        cj.view(mesh, cage, binding=binding)


# -- a running editor: Spot bound with MVC, a server, a headless Chromium ---------------------
@pytest.fixture(scope="module")
def editor(spot, tmp_path_factory):
    mesh, cage = spot
    viewer = cj.view(mesh, cage, method="mvc", show_cage=False, output_dir=tmp_path_factory.mktemp("view"))
    yield viewer
    viewer.close()


def _head_vertices(cage) -> np.ndarray:
    """Cage vertices of Spot's head (it faces -z)."""
    v = np.asarray(cage.vertices)
    return np.flatnonzero(v[:, 2] < v[:, 2].min() + 0.25 * np.ptp(v[:, 2]))


def test_server_binds_loopback_and_arrays_follow_edits(editor, spot):
    mesh, cage = spot
    assert editor.url.startswith("http://127.0.0.1:")
    np.testing.assert_allclose(editor.deformed_model, mesh.vertices, atol=1e-9 * cage.diagonal())
    editor.select(_head_vertices(cage))
    editor.transform(translation=[0.0, 0.1 * cage.diagonal(), 0.0])
    edited = editor.deformed_cage
    head = _head_vertices(cage)
    np.testing.assert_allclose(
        edited[head] - np.asarray(cage.vertices)[head],
        np.broadcast_to([0.0, 0.1 * cage.diagonal(), 0.0], (len(head), 3)),
        atol=1e-12 * cage.diagonal(),
    )
    expected = np.asarray(editor.binding.deform(edited))
    np.testing.assert_allclose(editor.deformed_model, expected, atol=1e-12 * cage.diagonal())
    editor.undo()
    np.testing.assert_allclose(editor.deformed_cage, np.asarray(cage.vertices))
    np.testing.assert_allclose(editor.deformed_model, mesh.vertices, atol=1e-9 * cage.diagonal())
    editor.select([])
    assert f'<iframe src="{editor.url}"' in editor._repr_html_()  # shown inline in a notebook


def test_gizmo_rotation_turns_the_selection_about_its_centroid(editor, spot):
    from types import SimpleNamespace

    _, cage = spot
    v = np.asarray(cage.vertices)
    sel = [int(i) for i in _head_vertices(cage)]
    editor.select(sel)
    center = v[sel].mean(axis=0)
    q = np.array([np.cos(0.2), 0.0, np.sin(0.2), 0.0])  # 0.4 rad about y
    shift = np.array([0.0, 0.0, 0.05 * cage.diagonal()])
    client = object()  # events from a browser carry a client; the editor's own moves do not
    editor.set_color_mode("quality")
    for phase, wxyz, position in (("start", [1.0, 0, 0, 0], center), ("update", q, center + 0.5 * shift),
                                  ("end", q, center + shift)):  # fmt: skip
        target = SimpleNamespace(wxyz=np.asarray(wxyz, float), position=np.asarray(position))
        editor._gizmo_moved(SimpleNamespace(client=client, phase=phase, target=target))
        if phase == "update":  # the quality view waits for the release
            assert editor._mesh.visible and not editor._colored.visible
    assert editor._colored.visible and not editor._mesh.visible
    editor.set_color_mode("shaded")
    expected = v.copy()
    expected[sel] = (v[sel] - center) @ quaternion_matrix(q).T + center + shift
    np.testing.assert_allclose(editor.deformed_cage, expected, atol=1e-12 * cage.diagonal())
    np.testing.assert_allclose(
        editor.deformed_model, np.asarray(editor.binding.deform(expected)), atol=1e-12 * cage.diagonal()
    )
    editor.undo()  # one undo step for the drag
    np.testing.assert_allclose(editor.deformed_cage, v)
    editor.select([])


def test_float32_binding_poses_in_float32(editor, spot):
    mesh, cage = spot
    binding = cj.bind(mesh.vertices, cage, method="mvc", dtype="float32")
    with cj.view(mesh, cage, binding=binding, show_cage=False) as viewer:
        edited = np.asarray(cage.vertices) * 1.1
        viewer.set_cage(edited)
        assert viewer.binding.weights.dtype == jnp.float32
        np.testing.assert_allclose(
            viewer.deformed_model, np.asarray(editor.binding.deform(edited)), atol=1e-5 * cage.diagonal()
        )
    assert viewer._closed


def test_panel_option_text_parses_like_the_command_line():
    from cagejax._view._panel import _parse_option_text

    assert _parse_option_text("eps=1e-9, batch_size=None; exterior=true", "green") == {
        "eps": 1e-9,
        "batch_size": None,
        "exterior": True,
    }
    assert _parse_option_text("  ", "mvc") == {}
    with pytest.raises(cj.OptionError, match="KEY=VALUE"):
        _parse_option_text("eps", "mvc")
    with pytest.raises(cj.OptionError, match="exterior"):
        _parse_option_text("exterior=true", "mvc")


@pytest.mark.slow
def test_files_are_written_and_read_back(editor, spot):
    mesh, cage = spot
    rng = np.random.default_rng(0)
    edited = np.asarray(cage.vertices) + 0.01 * cage.diagonal() * rng.normal(size=(cage.n_vertices, 3))
    editor.set_cage(edited)
    model_path = editor.save_model("out/model.obj")
    cage_path = editor.save_cage("out/cage.obj")
    binding_path = editor.save_binding("out/binding.npz")
    assert sorted(p.name for p in model_path.parent.iterdir()) == ["binding.npz", "cage.obj", "model.obj"]
    np.testing.assert_allclose(cj.load_mesh(model_path).vertices, editor.deformed_model)
    np.testing.assert_allclose(cj.load_mesh(cage_path).vertices, edited)
    np.testing.assert_allclose(cj.load_binding(binding_path, cage=cage).weights, editor.binding.weights)
    editor.reset()
    editor.load_cage(cage_path)
    np.testing.assert_allclose(editor.deformed_cage, edited)
    with pytest.raises(cj.CagejaxError, match="vertices"):
        cj.save_cage(model_path.parent / "small.obj", shapes.cube())
        editor.load_cage(model_path.parent / "small.obj")
    editor.reset()


@pytest.mark.slow
def test_global_bind_runs_in_a_worker_while_editing_goes_on(editor, spot):
    mesh, cage = spot
    before = editor.binding
    future = editor.rebind("harmonic", edge_length_fac=0.1)
    edited = np.asarray(cage.vertices) * 1.02
    try:
        editor.set_cage(edited)  # the view stays usable: posed with the previous binding meanwhile
        if not future.done():
            assert editor.binding is before and editor._gui_bind_progress.visible
        binding = future.result(timeout=600)
        assert editor.binding is binding and binding.method == "harmonic" and editor.last_error is None
        expected = np.asarray(binding.deform(edited))
        np.testing.assert_allclose(editor.deformed_model, expected, atol=1e-12 * cage.diagonal())
        rest = np.asarray(binding.deform(cage.vertices))
        np.testing.assert_allclose(rest, mesh.vertices, atol=1e-6 * cage.diagonal())
    finally:
        future.exception(timeout=600)  # finished either way
        editor.rebind("mvc").result(timeout=600)
        editor.reset()


def test_failed_bind_keeps_the_previous_binding(editor):
    before = editor.binding
    future = editor.rebind("qmvc", n_samples=0)
    with pytest.raises(ValueError, match="n_samples"):
        future.result(timeout=120)
    assert editor.binding is before
    assert "n_samples" in editor.last_error
    with pytest.raises(cj.CagejaxError, match="unknown coordinate method"):
        editor.rebind("nosuch")


def test_closing_while_a_bind_runs_writes_nothing_to_the_stopped_server(tmp_path):
    """The progress ticker and the bind worker outlive `close`: neither may write to the GUI of
    the stopped server (viser warns, a warning is an error in the tests)."""
    sphere = shapes.icosphere(1, radius=0.5)
    raised = []
    hook, threading.excepthook = threading.excepthook, lambda args: raised.append(args.exc_value)
    try:
        for _ in range(3):  # the close lands at different points of the ticker's sleep
            viewer = cj.view((np.asarray(sphere.vertices), np.asarray(sphere.triangles)), shapes.cube(),
                             show_cage=False, output_dir=tmp_path)  # fmt: skip
            future = viewer.rebind("mvc", eps=1e-9)
            time.sleep(0.1)
            viewer.close()
            future.exception(timeout=60)
            time.sleep(0.4)  # longer than the ticker's sleep
    finally:
        threading.excepthook = hook
    assert not raised, raised


# -- the picture in a real browser ----------------------------------------------------------
@pytest.fixture(scope="module")
def page(editor):
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(editor.url)
        page.wait_for_selector("canvas", timeout=60_000)
        page.add_style_tag(content=HIDE_NOTICES)
        deadline = time.time() + 30
        while not editor.server.get_clients() and time.time() < deadline:
            time.sleep(0.1)
        editor.server.gui.main_panel.minimize()
        yield page
        browser.close()


def _screenshot(page, editor, settle: float = 1.0) -> np.ndarray:
    """A picture of the page once the scene has settled (two equal screenshots in a row)."""
    from io import BytesIO

    from PIL import Image

    editor.server.flush()
    time.sleep(settle)
    last = None
    for _ in range(10):
        image = np.asarray(Image.open(BytesIO(page.screenshot())).convert("RGB")).astype(np.int16)
        if last is not None and (np.abs(image - last).sum(axis=2) > 30).sum() < 20:
            return image
        last = image
        time.sleep(0.3)
    return last


def _screenshot_until(page, editor, done, timeout: float = 30.0) -> np.ndarray:
    """Settled pictures until `done(picture)` holds or `timeout` seconds pass (the last one then)."""
    deadline = time.monotonic() + timeout
    image = _screenshot(page, editor)
    while not done(image) and time.monotonic() < deadline:
        image = _screenshot(page, editor, settle=0.5)
    return image


def _foreground(image: np.ndarray) -> np.ndarray:
    """Pixels that differ from the (white) background."""
    return np.abs(image - 255).sum(axis=2) > 30


def _scene_area() -> np.ndarray:
    """The view without viser's overlays (the minimised panel at the top, the axes bottom left)."""
    h, w = VIEWPORT["height"], VIEWPORT["width"]
    area = np.ones((h, w), dtype=bool)
    area[:70] = False
    area[h - 90 :, :90] = False
    return area


def _project(editor, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates `(u, v)` of world points in the browser's camera (OpenCV frame)."""
    client = next(iter(editor.server.get_clients().values()))
    cam = client.camera
    R = quaternion_matrix(cam.wxyz)
    p = (np.asarray(points) - np.asarray(cam.position)) @ R
    h, w = VIEWPORT["height"], VIEWPORT["width"]
    f = 0.5 * h / np.tan(0.5 * cam.fov)
    return np.stack([f * p[:, 0] / p[:, 2] + 0.5 * w, f * p[:, 1] / p[:, 2] + 0.5 * h], axis=1)


def _raster(uv: np.ndarray, faces: np.ndarray, radius: int = 2) -> np.ndarray:
    """Pixels covered by the projected triangles `uv[faces]`, grown by `radius` pixels."""
    from PIL import Image, ImageDraw
    from scipy.ndimage import binary_dilation

    canvas = Image.new("1", (VIEWPORT["width"], VIEWPORT["height"]), 0)
    draw = ImageDraw.Draw(canvas)
    for tri in uv[faces]:
        draw.polygon([tuple(p) for p in tri], fill=1, outline=1)
    mask = np.asarray(canvas, dtype=bool)
    return binary_dilation(mask, iterations=radius) if radius else mask


@pytest.mark.slow
def test_browser_draws_the_model(editor, page, spot):
    mesh, _ = spot
    image = _screenshot(page, editor)
    fg = _foreground(image) & _scene_area()
    model = _raster(_project(editor, mesh.vertices), mesh.faces)
    # the model covers a good part of the view, what is drawn is where the model projects, and
    # where it projects is drawn
    assert 0.05 < fg.mean() < 0.7, fg.mean()
    assert (fg & ~model).sum() < 0.02 * fg.sum(), ((fg & ~model).sum(), fg.sum())
    assert (fg & model).sum() > 0.9 * (model & _scene_area()).sum()
    # shaded in the model's colour (warm: red > blue)
    drawn = image[fg & model]
    assert np.median(drawn[:, 0] - drawn[:, 2]) > 10


@pytest.mark.slow
def test_browser_picture_changes_only_where_the_model_moved(editor, page, spot):
    mesh, cage = spot
    before = _screenshot(page, editor)
    head = _head_vertices(cage)
    editor.select(head)
    editor.transform(translation=[0.0, 0.12 * cage.diagonal(), 0.0])
    editor.select([])  # no gizmo in the picture
    # on a busy machine the update can reach the page after a first settled picture: wait for it
    after = _screenshot_until(page, editor, lambda im: (np.abs(im - before).sum(axis=2) > 30).sum() > 500)
    np.testing.assert_allclose(
        editor.deformed_model,
        np.asarray(editor.binding.deform(editor.deformed_cage)),
        atol=1e-12 * cage.diagonal(),
    )
    changed = (np.abs(after - before).sum(axis=2) > 30) & _scene_area()
    uv0, uv1 = _project(editor, mesh.vertices), _project(editor, editor.deformed_model)
    moved = np.linalg.norm(uv1 - uv0, axis=1) > 1.0
    assert moved.any() and not moved.all()
    faces = mesh.faces[moved[mesh.faces].any(axis=1)]  # triangles with a vertex that moved on screen
    where_moved = _raster(uv0, faces) | _raster(uv1, faces)
    assert changed.sum() > 500, changed.sum()
    assert (changed & ~where_moved).sum() < 0.02 * changed.sum(), (
        (changed & ~where_moved).sum(),
        changed.sum(),
    )
    still = _raster(uv0, mesh.faces, 0) & ~where_moved  # the part of the model that stayed
    assert still.sum() > 1000 and (changed & still).sum() < 0.01 * still.sum()
    editor.reset()
    limit = 0.01 * changed.sum()
    back = _screenshot_until(page, editor, lambda im: (np.abs(im - before).sum(axis=2) > 30).sum() < limit)
    assert (np.abs(back - before).sum(axis=2) > 30).sum() < limit


@pytest.mark.slow
def test_browser_influence_map_shows_weights(editor, page, spot):
    mesh, cage = spot
    head = _head_vertices(cage)
    editor.select([int(head[0])])
    editor.set_color_mode("influence")
    image = _screenshot(page, editor)
    w = np.asarray(editor.binding.weights[:, head[0]])
    uv = _project(editor, mesh.vertices)
    strong = _raster(uv, mesh.faces[(w[mesh.faces] > 0.5 * w.max()).all(axis=1)], 0)
    weak = _raster(uv, mesh.faces[(w[mesh.faces] < 0.05 * w.max()).any(axis=1)], 2)
    fg = _foreground(image)
    red = image[fg & strong & ~weak]
    assert len(red) > 20 and np.median(red[:, 0] - red[:, 2]) > 60  # red where the weight is large
    editor.set_color_mode("shaded")
    editor.select([])


@pytest.mark.slow
def test_screenshot_renders_the_browser_view_to_png(editor, page, spot, tmp_path):
    from PIL import Image

    editor.set_color_mode("magnitude")
    try:
        _screenshot(page, editor)
        path = editor.screenshot(tmp_path / "shot.png", height=300, width=400)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.png"]  # no temporary left
        image = np.asarray(Image.open(path).convert("RGB")).astype(int)
        assert image.shape == (300, 400, 3)
        assert image.std() > 5  # something drawn, not a blank frame
    finally:
        editor.set_color_mode("shaded")


@pytest.mark.slow
def test_browser_click_and_shift_click_select_cage_vertices(editor, page, spot):
    _, cage = spot
    client = next(iter(editor.server.get_clients().values()))
    v = np.asarray(cage.vertices)
    near = np.argsort(np.linalg.norm(v - np.asarray(client.camera.position), axis=1))  # unoccluded
    first, second = (
        int(near[0]),
        int(next(i for i in near[1:] if np.linalg.norm(v[i] - v[near[0]]) > 0.1 * cage.diagonal())),
    )
    editor.show_cage(True)
    try:
        _screenshot(page, editor)
        uv = _project(editor, v)
        page.mouse.click(*uv[first])
        _wait_for(lambda: editor.selection == [first])
        page.keyboard.down("Shift")
        page.mouse.click(*uv[second])
        page.keyboard.up("Shift")
        _wait_for(lambda: editor.selection == [first, second])
    finally:
        editor.select([])
        editor.show_cage(False)


@pytest.mark.slow
def test_browser_gizmo_drag_moves_the_selection_live(editor, page, spot):
    _, cage = spot
    client = next(iter(editor.server.get_clients().values()))
    v = np.asarray(cage.vertices)
    first = int(np.argmin(np.linalg.norm(v - np.asarray(client.camera.position), axis=1)))
    editor.select([first])
    try:
        _screenshot(page, editor)
        # grab the gizmo's y arrow (the gizmo's size is 0.25 of the cage diagonal) and drag it up
        grab = _project(editor, (v[first] + [0.0, 0.125 * cage.diagonal(), 0.0])[None])[0]
        page.mouse.move(*grab)
        page.mouse.down()
        for k in range(1, 11):
            page.mouse.move(grab[0], grab[1] - 4 * k)
            time.sleep(0.05)
        page.mouse.up()
        _wait_for(lambda: editor._drag_base is None and not np.allclose(editor.deformed_cage, v))
        moved = editor.deformed_cage - v
        assert moved[first, 1] > 0.02 * cage.diagonal()  # up along the arrow, nothing else
        np.testing.assert_allclose(np.delete(moved, first, axis=0), 0.0, atol=1e-12)
        np.testing.assert_allclose(moved[first, [0, 2]], 0.0, atol=1e-6 * cage.diagonal())
        expected = np.asarray(editor.binding.deform(editor.deformed_cage))
        np.testing.assert_allclose(editor.deformed_model, expected, atol=1e-12 * cage.diagonal())
        editor.undo()  # the whole drag is one edit
        np.testing.assert_allclose(editor.deformed_cage, v)
    finally:
        editor.select([])
        editor.reset()


def _wait_for(condition, timeout: float = 15.0) -> None:
    deadline = time.time() + timeout
    while not condition():
        assert time.time() < deadline, "timed out"
        time.sleep(0.1)


@pytest.mark.slow
def test_browser_undo_button(editor, page, spot):
    _, cage = spot
    editor.transform(np.arange(cage.n_vertices), translation=[0.05 * cage.diagonal(), 0.0, 0.0])
    editor.server.gui.main_panel.expand()
    page.get_by_role("button", name="Undo").click(timeout=10_000)
    deadline = time.time() + 10
    while time.time() < deadline and not np.allclose(editor.deformed_cage, np.asarray(cage.vertices)):
        time.sleep(0.1)
    np.testing.assert_allclose(editor.deformed_cage, np.asarray(cage.vertices))
    editor.server.gui.main_panel.minimize()


# -- the command line -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_files(tmp_path_factory):
    import trimesh

    root = tmp_path_factory.mktemp("view_cli")
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.6)
    cj.save_mesh(root / "ball.obj", sphere.vertices, sphere.faces)
    cj.save_cage(root / "cube.obj", shapes.cube())
    return root


def test_cli_bad_input_fails_before_serving(small_files, capsys):
    from cagejax.cli import main

    assert (
        main(["view", str(small_files / "ball.obj"), str(small_files / "missing.obj"), "--no-browser"]) == 1
    )
    assert "no such mesh file" in capsys.readouterr().err
    args = ["view", str(small_files / "ball.obj"), str(small_files / "cube.obj"), "--no-browser"]
    assert main([*args, "-m", "nosuch"]) == 1
    assert "unknown coordinate method" in capsys.readouterr().err
    assert main([*args, "-O", "bogus=1"]) == 1
    assert "unknown option" in capsys.readouterr().err
    other = shapes.cube(2.0)  # a binding made for another rest cage
    binding = cj.Binding(method="mvc", options=(), cage=other, points=jnp.zeros((4, 3)),
                         weights=jnp.full((4, 8), 0.125), extra={})  # fmt: skip
    binding.save(small_files / "other.npz")
    assert main([*args, "--binding", str(small_files / "other.npz")]) == 1
    assert "does not match" in capsys.readouterr().err
    assert main([*args, "--port", "70000"]) == 1
    assert "--port must be in 1..65535" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_serves_and_stops_on_ctrl_c(small_files):
    import urllib.request

    env = {**os.environ, "PYTHONPATH": str(Path(cj.__file__).parents[1])}
    args = [
        sys.executable,
        "-m",
        "cagejax",
        "view",
        str(small_files / "ball.obj"),
        str(small_files / "cube.obj"),
        "--no-browser",
    ]
    with subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) as proc:
        try:
            line = proc.stdout.readline()
            assert "serving http://127.0.0.1:" in line, (
                line,
                proc.stderr.read() if proc.poll() is not None else "",
            )
            url = line.split("serving ")[1].split()[0]
            with urllib.request.urlopen(url, timeout=30) as response:
                assert response.status == 200
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=30) == 0
            assert "stopped" in proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
