"""The interactive cage editor: a viser server showing the model, the cage and a GUI panel, with
live posing through `Binding.deform` (jit-compiled once per binding)."""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import io
import os
import threading
import time
import uuid
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._binding import Binding, bind, load_binding
from .._cage import Cage
from .._errors import OptionError
from .._io import Mesh, load_cage, load_mesh, save_cage, save_mesh
from .._registry import get_method, methods
from . import _fields
from ._edit import CageEdits, ViewerError, quaternion_matrix

COLOR_MODES = ("shaded", "influence", "magnitude", "quality")
MODEL_COLOR = (214, 190, 160)
CAGE_COLOR = (40, 70, 160)
SELECTED_COLOR = (230, 60, 30)
BAD_FACE_COLOR = (230, 30, 30)


def _pose_and_display(binding: Binding, vertices):
    out = binding.deform(vertices)
    return out, out.astype(jnp.float32), jnp.all(jnp.isfinite(out))


@functools.cache
def _pose_fn():
    """`binding.deform` jitted with the binding as an argument (one compilation per binding
    structure: method and shapes, reused by every edit and every rebind of that method); also
    returns the float32 copy the browser gets and whether every vertex is finite."""
    return jax.jit(_pose_and_display)


def _atomic_write(path: str | os.PathLike, write) -> Path:
    """Call `write(tmp_path)` on a temporary file beside `path` (same suffix, so writers that
    pick the format by suffix still work), then move it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _as_mesh(model) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(model, Mesh):
        return np.asarray(model.vertices, dtype=np.float64), np.asarray(model.faces, dtype=np.int64)
    if isinstance(model, str | os.PathLike):
        mesh = load_mesh(model)
        return mesh.vertices, mesh.faces
    if isinstance(model, tuple) and len(model) == 2:
        v = np.asarray(model[0], dtype=np.float64)
        f = np.asarray(model[1], dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ViewerError(f"model vertices must have shape (n, 3), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ViewerError("model vertices contain NaN or Inf")
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
            raise ViewerError(f"model faces must be (f, 3) indices into the {len(v)} vertices")
        return v, f
    raise ViewerError(
        f"model must be a Mesh, a file path or a (vertices, faces) tuple, got {type(model).__name__}"
    )


def _as_cage(cage) -> Cage:
    if isinstance(cage, Cage):
        return cage
    if isinstance(cage, str | os.PathLike):
        return load_cage(cage)
    if isinstance(cage, tuple) and len(cage) in (2, 3):
        return Cage(*cage)
    raise ViewerError(
        f"cage must be a Cage, a file path or a (vertices, triangles[, quads]) tuple, "
        f"got {type(cage).__name__}"
    )


def _parse_option_text(text: str, method: str) -> dict:
    """The panel's `key=value, key=value` options of `method`, parsed like the command line's."""
    from .._cli_core import parse_method_options

    pairs = [p.strip() for p in text.replace(";", ",").split(",") if p.strip()]
    return parse_method_options(method, pairs)


def _edges(cage: Cage) -> np.ndarray:
    from ..viz import cage_edges

    return cage_edges(cage)


def _icosphere(radius: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    return np.asarray(sphere.vertices, dtype=np.float32), np.asarray(sphere.faces, dtype=np.uint32)


class Viewer:
    """Handle of a running cage editor (made by `cagejax.view`).

    **Attributes:** `url`, `port`, `server` (the `viser.ViserServer`), `binding` (current),
    `deformed_cage` `(c, 3)` and `deformed_model` `(n, 3)` (NumPy copies), `selection`,
    `color_mode`, `last_error` (message of the last failed bind, or `None`).

    **Edits** (each undoable, each re-poses the model and updates every browser): `set_cage`,
    `transform`, `select`, `set_mirror`, `undo`, `redo`, `reset`, `load_cage`. **Files**
    (written atomically): `save_model`, `save_cage`, `save_binding`, `screenshot`. **Binding**:
    `rebind(method, **options)` runs in a worker thread. `close()` stops the server.
    """

    def __init__(
        self,
        vertices,
        faces,
        cage: Cage,
        binding: Binding,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
        up: str = "+y",
        show_cage: bool = True,
        flat_shading: bool = False,
        output_dir: str | os.PathLike = ".",
        verbose: bool = False,
    ):
        import viser

        self._lock = threading.RLock()
        self._rest_vertices = np.asarray(vertices, dtype=np.float64)
        self._faces = np.asarray(faces, dtype=np.int64)
        self._cage = cage
        self._cage_tris = np.asarray(cage.all_triangles, dtype=np.int64)
        self._edge_index = _edges(cage)
        self._diag = cage.diagonal()
        self._model_diag = float(np.linalg.norm(self._rest_vertices.max(0) - self._rest_vertices.min(0)))
        self._edits = CageEdits(np.asarray(cage.vertices, dtype=np.float64))
        self._binding = binding
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="cagejax-bind"
        )
        self._bind_future: concurrent.futures.Future | None = None
        self.last_error: str | None = None
        self.color_mode = "shaded"
        self.output_dir = Path(output_dir)
        self._quality_cache: tuple[bytes, dict] | None = None
        self._closed = False
        self._display = self._pose(self._edits.vertices)

        self._verbose = verbose
        with self._quiet():  # viser prints a banner whatever `verbose` says
            self.server = viser.ViserServer(host=host, port=0 if port is None else int(port), verbose=verbose)
        self.port = int(self.server.get_port())
        self.host = host
        self.url = f"http://{host}:{self.port}"
        self.server.scene.set_up_direction(up)
        self._build_scene(show_cage, flat_shading)
        self._build_gui(show_cage, flat_shading)
        self.server.on_client_connect(self._on_connect)

    def _quiet(self):
        return contextlib.nullcontext() if self._verbose else contextlib.redirect_stdout(io.StringIO())

    # -- posing -----------------------------------------------------------------------------
    def _pose(self, cage_vertices: np.ndarray) -> np.ndarray:
        """Pose the model; keeps the full-precision result and returns the float32 display copy."""
        weights = self._binding.weights
        out, display, finite = _pose_fn()(self._binding, jnp.asarray(cage_vertices, dtype=weights.dtype))
        if not bool(finite):
            raise ViewerError("posing produced non-finite vertices")
        self._deformed_model = out
        return np.asarray(display)

    @property
    def binding(self) -> Binding:
        return self._binding

    @property
    def deformed_cage(self) -> np.ndarray:
        with self._lock:
            return self._edits.vertices.copy()

    @property
    def deformed_model(self) -> np.ndarray:
        with self._lock:
            return np.array(self._deformed_model, dtype=np.float64)

    @property
    def rest_cage(self) -> Cage:
        return self._cage

    @property
    def selection(self) -> list[int]:
        with self._lock:
            return list(self._edits.selection)

    @property
    def mirror(self) -> str | None:
        return self._edits.mirror

    # -- scene ------------------------------------------------------------------------------
    def _build_scene(self, show_cage: bool, flat_shading: bool) -> None:
        scene = self.server.scene
        scene.world_axes.visible = False
        v = self._display
        self._mesh = scene.add_mesh_simple(
            "/model",
            v,
            self._faces.astype(np.uint32),
            color=MODEL_COLOR,
            flat_shading=flat_shading,
            side="double",
        )
        self._colored = None
        self._bad_faces = None
        c = self._edits.vertices.astype(np.float32)
        self._lines = scene.add_line_segments(
            "/cage/edges",
            c[self._edge_index],
            CAGE_COLOR,
            thickness=2.0,
            thickness_units="screen",
            visible=show_cage,
        )
        sv, sf = _icosphere(0.008 * self._diag)
        n = len(c)
        self._points = scene.add_batched_meshes_simple(
            "/cage/vertices",
            sv,
            sf,
            np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
            c,
            batched_colors=np.tile(np.array(CAGE_COLOR, np.uint8), (n, 1)),
            visible=show_cage,
            lod="off",
        )
        self._points.on_click(lambda event: self._clicked(event, add=False))
        self._points.on_click(modifier="shift")(lambda event: self._clicked(event, add=True))
        self._gizmo = None
        self._gizmo_ref = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        self._drag_base: np.ndarray | None = None

    def _camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        v = self._rest_vertices
        center = 0.5 * (v.min(0) + v.max(0))
        direction = np.array([-1.2, 0.4, -1.0])
        return center + 0.9 * self._model_diag * direction / np.linalg.norm(direction), center

    def _on_connect(self, client) -> None:
        position, look_at = self._camera_pose()
        with client.atomic():
            client.camera.position = tuple(position)
            client.camera.look_at = tuple(look_at)

    def _refresh(self) -> None:
        """Re-pose the model for the current cage and push model, cage and gizmo to the clients."""
        with self._lock:
            cage_v = self._edits.vertices
            self._display = self._pose(cage_v)
            c = cage_v.astype(np.float32)
            with self.server.atomic():
                self._mesh.vertices = self._display
                self._lines.points = c[self._edge_index]
                self._points.batched_positions = c
                if self.color_mode == "quality" and self._drag_base is not None:
                    # the quality view (winding numbers, distances, intersections) is too slow
                    # for every gizmo update: shaded while dragging, recomputed on release
                    self._mesh.visible = True
                    if self._colored is not None:
                        self._colored.visible = False
                elif self.color_mode != "shaded":
                    self._recolor()
            self._status_edit()

    def _point_colors(self) -> None:
        colors = np.tile(np.array(CAGE_COLOR, np.uint8), (self._edits.n, 1))
        if self._edits.selection:
            colors[self._edits.selection] = SELECTED_COLOR
        self._points.batched_colors = colors

    def _place_gizmo(self) -> None:
        """Put the transform gizmo at the selection's centroid (identity rotation), or remove it."""
        sel = self._edits.selection
        if not sel:
            if self._gizmo is not None:
                self._gizmo.remove()
                self._gizmo = None
            return
        center = self._edits.vertices[sel].mean(axis=0)
        identity = np.array([1.0, 0.0, 0.0, 0.0])
        if self._gizmo is None:
            self._gizmo = self.server.scene.add_transform_controls(
                "/gizmo", scale=0.25 * self._diag, position=tuple(center), depth_test=False
            )
            self._gizmo.on_update(self._gizmo_moved)
        else:
            self._gizmo.position = tuple(center)
            self._gizmo.wxyz = tuple(identity)
        self._gizmo_ref = (center, identity)

    def _gizmo_moved(self, event) -> None:
        if event.client is None:  # a pose we set ourselves
            return
        with self._lock:
            if event.phase == "start" or self._drag_base is None:
                self._drag_base = self._edits.begin_drag()
            ref_p, ref_q = self._gizmo_ref
            R = quaternion_matrix(event.target.wxyz) @ quaternion_matrix(ref_q).T
            p = np.asarray(event.target.position, dtype=np.float64)
            self._edits.drag_to(self._drag_base, self._edits.selection, R, p - ref_p, ref_p)
            if event.phase == "end":
                self._drag_base = None
                self._gizmo_ref = (p, np.asarray(event.target.wxyz, dtype=np.float64))
            self._refresh()

    def _clicked(self, event, *, add: bool) -> None:
        if event.instance_index is None:
            return
        self.select([int(event.instance_index)], add=add)

    # -- colour views -----------------------------------------------------------------------
    def _colors(self) -> tuple[np.ndarray, str]:
        mode = self.color_mode
        if mode == "influence":
            sel = self._edits.selection
            if not sel:
                return np.tile(np.array(MODEL_COLOR, np.uint8), (len(self._rest_vertices), 1)), (
                    "Influence map: select a cage vertex."
                )
            i = sel[-1]
            w = np.asarray(self._binding.weights[:, i])
            colors, m = _fields.influence_colors(w)
            return colors, (
                f"Influence of cage vertex {i} ({self._binding.method}): blue < 0 < red, "
                f"range ±{m:.3g}; min weight {w.min():.3g}"
            )
        if mode == "magnitude":
            colors, top = _fields.magnitude_colors(self._rest_vertices, self.deformed_model, self._diag)
            return colors, f"Deformation magnitude |V' - V| / cage diagonal: 0 (dark) to {top:.3g} (yellow)"
        report = self._quality()
        colors, m = _fields.clearance_colors(report["clearance"])
        return colors, (
            f"Clearance to the cage (over model diagonal): min {report['clearance'].min():.3g}, "
            f"{report['n_outside']} vertices outside (red); cage faces crossing the model: "
            f"{len(report['crossing'])}, self-intersecting: {len(report['self'])} (highlighted)"
        )

    def _quality(self) -> dict:
        key = self._edits.vertices.tobytes()
        if self._quality_cache is None or self._quality_cache[0] != key:
            report = _fields.quality_view(
                self._edits.vertices, self._cage_tris, self.deformed_model, self._faces
            )
            self._quality_cache = (key, report)
        return self._quality_cache[1]

    def _recolor(self) -> None:
        import trimesh

        colors, legend = self._colors()
        mesh = trimesh.Trimesh(self._display, self._faces, vertex_colors=colors, process=False)
        if not self._mesh.flat_shading:
            mesh.vertex_normals  # cached normals go into the GLB: smooth shading  # noqa: B018
        self._colored = self.server.scene.add_mesh_trimesh("/model_colored", mesh)
        self._mesh.visible = False
        bad = None
        if self.color_mode == "quality":
            report = self._quality()
            faces = np.union1d(report["crossing"], report["self"]).astype(np.int64)
            if len(faces):
                bad = self._cage_tris[faces]
        if bad is not None:
            self._bad_faces = self.server.scene.add_mesh_simple(
                "/cage/bad_faces",
                self._edits.vertices.astype(np.float32),
                bad.astype(np.uint32),
                color=BAD_FACE_COLOR,
                opacity=0.6,
                side="double",
            )
        elif self._bad_faces is not None:
            self._bad_faces.remove()
            self._bad_faces = None
        self._gui_legend.content = legend

    def show_cage(self, visible: bool = True) -> None:
        """Show or hide the cage wireframe and its vertex markers."""
        self._lines.visible = self._points.visible = bool(visible)
        if self._gui_show_cage.value != bool(visible):
            self._gui_show_cage.value = bool(visible)

    def set_color_mode(self, mode: str) -> None:
        """Colour the model: `"shaded"`, `"influence"` (weight of the last selected cage vertex,
        diverging map), `"magnitude"` (deformation) or `"quality"` (clearance to the cage, bad
        cage faces highlighted)."""
        if mode not in COLOR_MODES:
            raise ViewerError(f"colour mode must be one of {', '.join(COLOR_MODES)}, got {mode!r}")
        with self._lock:
            self.color_mode = mode
            if self._gui_color.value != mode:
                self._gui_color.value = mode
            if mode == "shaded":
                for handle in (self._colored, self._bad_faces):
                    if handle is not None:
                        handle.remove()
                self._colored = self._bad_faces = None
                self._mesh.visible = True
                self._gui_legend.content = ""
            else:
                self._recolor()

    # -- edits ------------------------------------------------------------------------------
    def select(self, indices, *, add: bool = False) -> list[int]:
        """Select cage vertices (`add`: toggle them in the selection, like shift-click)."""
        with self._lock:
            out = self._edits.select(indices, add=add)
            self._point_colors()
            self._place_gizmo()
            if self.color_mode == "influence":
                self._recolor()
            self._status_edit()
            return out

    def set_cage(self, vertices) -> None:
        """Replace the deformed cage vertices `(c, 3)` (one undoable edit)."""
        with self._lock:
            self._edits.set(vertices)
            self._after_edit()

    def transform(self, indices=None, *, rotation=None, translation=None, center=None) -> None:
        """Move cage vertices (default: the selection) rigidly, `x -> R (x - center) + center + t`
        (`rotation` a 3x3 matrix or wxyz quaternion), mirrored when a mirror plane is set."""
        with self._lock:
            self._edits.transform(indices, rotation, translation, center)
            self._after_edit()

    def set_mirror(self, axis: str | None) -> None:
        """Symmetric editing across the rest cage's mid-plane normal to `axis` ("x", "y", "z"),
        or off (`None`)."""
        with self._lock:
            self._edits.set_mirror(axis)
            value = "off" if axis is None else axis
            if self._gui_mirror.value != value:
                self._gui_mirror.value = value
            partners = self._edits.partners
            self._gui_mirror_info.content = (
                ""
                if partners is None
                else f"{int((partners >= 0).sum())} of {self._edits.n} cage vertices have a mirror partner"
            )

    def undo(self) -> bool:
        with self._lock:
            done = self._edits.undo()
            self._after_edit()
            return done

    def redo(self) -> bool:
        with self._lock:
            done = self._edits.redo()
            self._after_edit()
            return done

    def reset(self) -> None:
        """Back to the rest cage (undoable)."""
        with self._lock:
            self._edits.reset()
            self._after_edit()

    def _after_edit(self) -> None:
        self._refresh()
        self._place_gizmo()

    # -- files ------------------------------------------------------------------------------
    def _path(self, path) -> Path:
        path = Path(path)
        return path if path.is_absolute() else self.output_dir / path

    def save_model(self, path) -> Path:
        """Write the deformed model (atomically)."""
        v = self.deformed_model
        return _atomic_write(self._path(path), lambda tmp: save_mesh(tmp, v, self._faces))

    def save_cage(self, path) -> Path:
        """Write the deformed cage (atomically)."""
        cage = self._cage.with_vertices(self.deformed_cage)
        return _atomic_write(self._path(path), lambda tmp: save_cage(tmp, cage))

    def save_binding(self, path) -> Path:
        """Write the current binding `.npz` (atomically)."""
        binding = self._binding
        return _atomic_write(self._path(path), binding.save)

    def load_cage(self, path) -> None:
        """Load a deformed cage (same vertex count and order as the rest cage) as one edit."""
        from .._io import read_polygons as _read_polygons

        vertices, _ = _read_polygons(self._path(path))
        if vertices.shape != (self._edits.n, 3):
            raise ViewerError(
                f"{path}: deformed cage has {len(vertices)} vertices, the rest cage has {self._edits.n}"
            )
        self.set_cage(vertices)

    def screenshot(self, path, *, client=None, height: int | None = None, width: int | None = None) -> Path:
        """Render the view of a connected browser (`client`, default: the first) to a PNG."""
        clients = list(self.server.get_clients().values())
        if client is None:
            if not clients:
                raise ViewerError("no browser is connected to take a screenshot from")
            client = clients[0]
        h = height or int(client.camera.image_height or 720)
        w = width or int(client.camera.image_width or 1280)
        image = client.get_render(height=h, width=w, transport_format="png", timeout=30.0)

        def write(tmp):
            from PIL import Image

            Image.fromarray(np.asarray(image)).save(tmp, format="PNG")

        return _atomic_write(self._path(path), write)

    # -- binding ----------------------------------------------------------------------------
    def rebind(self, method: str, **options) -> concurrent.futures.Future:
        """Bind the rest model to the rest cage with another method in a worker thread (the
        view stays usable); on success it replaces the binding and re-poses, on failure it
        keeps the previous binding and sets `last_error`. Returns a future of the binding."""
        get_method(method)  # unknown names fail here, in the caller
        with self._lock:
            if self._bind_future is not None and not self._bind_future.done():
                raise ViewerError("a binding is already running")
            self._bind_future = self._executor.submit(self._bind_worker, method, options)
            threading.Thread(target=self._bind_ticker, args=(self._bind_future, method), daemon=True).start()
            return self._bind_future

    def _bind_worker(self, method: str, options: dict) -> Binding:
        start = time.perf_counter()
        try:
            binding = bind(self._rest_vertices, self._cage, method=method, progress=False, **options)
            rest = jnp.asarray(self._edits.rest, dtype=binding.weights.dtype)
            jax.block_until_ready(_pose_fn()(binding, rest))  # compile now, not on the first edit
        except Exception as err:
            with self._lock:
                self.last_error = f"{method}: {err}"
                self._gui_bind_status.content = (
                    f"**Bind failed** ({method}): {err}  \nkept {self._binding.method}"
                )
            raise
        with self._lock:
            self._binding = binding
            self.last_error = None
            elapsed = time.perf_counter() - start
            n = len(self._rest_vertices)
            self._gui_bind_status.content = f"bound **{method}** in {elapsed:.2f} s ({n} points)"
            if self._gui_method.value != method:
                self._gui_method.value = method
            self._refresh()
        return binding

    def _bind_ticker(self, future, method: str) -> None:
        bar = self._gui_bind_progress
        bar.visible = True
        start = time.perf_counter()
        while not future.done() and not self._closed:
            self._gui_bind_status.content = f"binding **{method}** ... {time.perf_counter() - start:.1f} s"
            time.sleep(0.25)
        bar.visible = False

    # -- GUI --------------------------------------------------------------------------------
    def _guarded(self, fn):
        """A GUI callback that shows errors in the panel instead of raising in viser's threads."""

        def callback(event=None):
            try:
                fn(event)
                self._gui_message.content = ""
            except Exception as err:  # shown to the user, the view keeps running
                self._gui_message.content = f"**Error:** {err}"

        return callback

    def _status_edit(self) -> None:
        sel = self._edits.selection
        text = (
            f"selected: {sel[:12]}{' ...' if len(sel) > 12 else ''}"
            if sel
            else "click a cage vertex (shift: add)"
        )
        self._gui_selection.content = text
        self._gui_undo.disabled = not self._edits.can_undo
        self._gui_redo.disabled = not self._edits.can_redo

    def _build_gui(self, show_cage: bool, flat_shading: bool) -> None:
        gui = self.server.gui
        gui.configure_theme(show_share_button=False, control_width="medium")
        g = self._guarded
        with gui.add_folder("Coordinates"):
            self._gui_method = gui.add_dropdown(
                "Method", tuple(methods()), initial_value=self._binding.method
            )
            opts = ", ".join(f"{k}={v}" for k, v in self._binding.options)
            self._gui_options = gui.add_text("Options", initial_value=opts, hint="key=value, comma separated")
            self._gui_method.on_update(g(lambda _: setattr(self._gui_options, "value", "")))
            bind_button = gui.add_button("Bind")
            self._gui_bind_progress = gui.add_progress_bar(100.0, animated=True, visible=False)
            self._gui_bind_status = gui.add_markdown(f"bound **{self._binding.method}**")
            bind_button.on_click(
                g(
                    lambda _: self.rebind(
                        self._gui_method.value,
                        **_parse_option_text(self._gui_options.value, self._gui_method.value),
                    )
                )
            )
        with gui.add_folder("Edit"):
            self._gui_selection = gui.add_markdown("")
            self._gui_undo = gui.add_button("Undo", disabled=True)
            self._gui_redo = gui.add_button("Redo", disabled=True)
            reset = gui.add_button("Reset cage")
            clear = gui.add_button("Clear selection")
            self._gui_mirror = gui.add_dropdown("Mirror", ("off", "x", "y", "z"), initial_value="off")
            self._gui_mirror_info = gui.add_markdown("")
            self._gui_undo.on_click(g(lambda _: self.undo()))
            self._gui_redo.on_click(g(lambda _: self.redo()))
            reset.on_click(g(lambda _: self.reset()))
            clear.on_click(g(lambda _: self.select([])))
            self._gui_mirror.on_update(
                g(
                    lambda _: self.set_mirror(
                        None if self._gui_mirror.value == "off" else self._gui_mirror.value
                    )
                )
            )
        with gui.add_folder("View"):
            self._gui_color = gui.add_dropdown("Colour", COLOR_MODES, initial_value="shaded")
            self._gui_color.on_update(g(lambda _: self.set_color_mode(self._gui_color.value)))
            flat = gui.add_checkbox("Flat shading", flat_shading)

            def shading(_):
                self._mesh.flat_shading = flat.value
                if self.color_mode != "shaded":
                    self._recolor()

            flat.on_update(g(shading))
            self._gui_show_cage = gui.add_checkbox("Show cage", show_cage)
            self._gui_show_cage.on_update(g(lambda _: self.show_cage(self._gui_show_cage.value)))
            self._gui_legend = gui.add_markdown("")
        with gui.add_folder("Files", expand_by_default=False):
            model_path = gui.add_text("Model", initial_value="deformed_model.obj")
            gui.add_button("Save deformed model").on_click(
                g(lambda _: self._saved(self.save_model(model_path.value)))
            )
            cage_path = gui.add_text("Cage", initial_value="deformed_cage.obj")
            gui.add_button("Save deformed cage").on_click(
                g(lambda _: self._saved(self.save_cage(cage_path.value)))
            )
            binding_path = gui.add_text("Binding", initial_value="binding.npz")
            gui.add_button("Save binding").on_click(
                g(lambda _: self._saved(self.save_binding(binding_path.value)))
            )
            load_path = gui.add_text("Load cage", initial_value="deformed_cage.obj")
            gui.add_button("Load deformed cage").on_click(g(lambda _: self.load_cage(load_path.value)))
            shot_path = gui.add_text("Screenshot", initial_value="screenshot.png")
            gui.add_button("Screenshot").on_click(
                g(lambda event: self._saved(self.screenshot(shot_path.value, client=event.client)))
            )
            self._gui_saved = gui.add_markdown("")
        self._gui_message = gui.add_markdown("")
        self._status_edit()

    def _saved(self, path: Path) -> None:
        self._gui_saved.content = f"wrote `{path}`"

    # -- lifetime ---------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._executor.shutdown(wait=False, cancel_futures=True)
        with self._quiet():
            self.server.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _repr_html_(self) -> str:
        return f'<iframe src="{self.url}" width="100%" height="600" style="border:none"></iframe>'

    def __repr__(self) -> str:
        return f"Viewer({self.url}, method={self._binding.method!r}, closed={self._closed})"


def view(
    model,
    cage,
    method: str = "mvc",
    *,
    binding: Binding | str | os.PathLike | None = None,
    port: int | None = None,
    host: str = "127.0.0.1",
    open_browser: bool = False,
    up: str = "+y",
    show_cage: bool = True,
    flat_shading: bool = False,
    output_dir: str | os.PathLike = ".",
    verbose: bool = False,
    **options,
) -> Viewer:
    """Start the interactive cage editor in the browser (viser) and return its `Viewer` handle.

    **Arguments:**

    - `model`: a `Mesh`, a mesh file path, or a `(vertices (n, 3), faces (f, 3))` tuple.
    - `cage`: a `Cage`, a cage file path, or a `(vertices, triangles[, quads])` tuple.
    - `method`, `**options`: the coordinate type bound at start (see `cagejax.methods()`).
    - `binding`: a `Binding` (or `.npz` path) to reuse instead of binding; it must fit the cage.
    - `port`: the port on `host` (default: a free one); `open_browser`: open the system browser.
    - `up`: the up direction of the model; `output_dir`: where relative save paths go.

    Everything is checked (and the model bound) before the server starts, so bad input raises
    a `CagejaxError` and starts nothing. The server serves `host` only (loopback by default).
    """
    vertices, faces = _as_mesh(model)
    cage = _as_cage(cage)
    if binding is not None:
        if options:
            raise ViewerError(
                f"options {sorted(options)} given with a binding; bind options come from the binding"
            )
        if not isinstance(binding, Binding):
            binding = load_binding(binding, cage=cage)
        binding.check_cage(cage)
        if binding.n_points != len(vertices):
            raise ViewerError(
                f"binding has {binding.n_points} points, the model has {len(vertices)} vertices"
            )
        binding.check_points(vertices)  # the model's own vertices, not another model's
    else:
        unknown = sorted(set(options) - set(get_method(method).options))
        if unknown:
            allowed = ", ".join(sorted(get_method(method).options)) or "none"
            raise OptionError(f"unknown option(s) {unknown} for method {method!r}; allowed: {allowed}")
        binding = bind(vertices, cage, method=method, progress=False, **options)
    viewer = Viewer(
        vertices,
        faces,
        cage,
        binding,
        host=host,
        port=port,
        up=up,
        show_cage=show_cage,
        flat_shading=flat_shading,
        output_dir=output_dir,
        verbose=verbose,
    )
    if open_browser:
        import webbrowser

        webbrowser.open(viewer.url)
    return viewer
