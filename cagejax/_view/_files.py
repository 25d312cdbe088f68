"""The viewer's file actions: the deformed model and cage, the binding, screenshots (all written
atomically)."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np

from .._io import save_cage, save_mesh
from ._edit import ViewerError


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


class FilesMixin:
    """The file half of `Viewer`: saving and loading, relative paths under `output_dir`."""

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
