"""The viewer's 3D scene: model, cage wireframe and vertex markers, the transform gizmo, and the
colour views (influence, deformation magnitude, cage quality)."""

from __future__ import annotations

import numpy as np

from .._cage import Cage
from . import _fields
from ._edit import ViewerError, quaternion_matrix

COLOR_MODES = ("shaded", "influence", "magnitude", "quality")
MODEL_COLOR = (214, 190, 160)
CAGE_COLOR = (40, 70, 160)
SELECTED_COLOR = (230, 60, 30)
BAD_FACE_COLOR = (230, 30, 30)


def _edges(cage: Cage) -> np.ndarray:
    from ..viz import cage_edges

    return cage_edges(cage)


def _icosphere(radius: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    return np.asarray(sphere.vertices, dtype=np.float32), np.asarray(sphere.faces, dtype=np.uint32)


class SceneMixin:
    """The scene half of `Viewer`: building and updating what the browser shows."""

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
