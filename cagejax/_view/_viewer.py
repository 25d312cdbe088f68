"""The interactive cage editor: a viser server showing the model, the cage and a GUI panel, with
live posing through `Binding.deform` (jit-compiled once per binding)."""

from __future__ import annotations

import concurrent.futures
import contextlib
import io
import os
import threading
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._binding import Binding, bind, load_binding
from .._cage import Cage
from .._errors import OptionError
from .._io import Mesh, load_cage, load_mesh
from .._registry import get_method
from ._edit import CageEdits, ViewerError
from ._files import FilesMixin
from ._panel import PanelMixin, _pose_fn
from ._scene import SceneMixin, _edges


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


class Viewer(SceneMixin, PanelMixin, FilesMixin):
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

    # -- lifetime ---------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the server (idempotent)."""
        with self._lock:  # after this no thread of the viewer writes to the GUI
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
