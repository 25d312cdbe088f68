"""Cage editing state of the viewer, independent of any server: the deformed cage, the
selection, undo / redo / reset, and symmetric (mirrored) edits."""

from __future__ import annotations

import numpy as np

from .._errors import CagejaxError

AXES = {"x": 0, "y": 1, "z": 2}


class ViewerError(CagejaxError):
    """Bad input to the interactive viewer (an edit, a selection, a file, a mirror plane)."""


def quaternion_matrix(wxyz) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion `(w, x, y, z)`."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def mirror_partners(rest: np.ndarray, axis: int, *, rtol: float = 1e-3) -> np.ndarray:
    """For each rest-cage vertex, the index of its mirror image across the plane through the
    cage's bounding-box centre normal to `axis`, or -1 where no vertex lies within
    `rtol * diagonal` of that image. A vertex on the plane is its own partner."""
    from scipy.spatial import cKDTree

    lo, hi = rest.min(axis=0), rest.max(axis=0)
    mirrored = rest.copy()
    mirrored[:, axis] = (lo[axis] + hi[axis]) - rest[:, axis]
    dist, idx = cKDTree(rest).query(mirrored)
    tol = rtol * float(np.linalg.norm(hi - lo))
    return np.where(dist <= tol, idx, -1).astype(np.int64)


def _check_vertices(vertices, shape: tuple[int, ...], what: str) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    if v.shape != shape:
        raise ViewerError(f"{what} must have shape {shape}, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ViewerError(f"{what} contain NaN or Inf")
    return v


class CageEdits:
    """The deformed cage under edit, with an undo history.

    Every edit (`set`, `transform`) pushes the previous vertices on the undo stack and clears
    the redo stack; `reset` is an edit back to the rest cage (so it can be undone)."""

    def __init__(self, rest_vertices: np.ndarray, *, max_history: int = 200):
        self.rest = np.array(rest_vertices, dtype=np.float64)
        self.vertices = self.rest.copy()
        self.selection: list[int] = []
        self.mirror: str | None = None
        self._partners: np.ndarray | None = None
        self._undo: list[np.ndarray] = []
        self._redo: list[np.ndarray] = []
        self._max_history = max_history

    @property
    def n(self) -> int:
        return self.rest.shape[0]

    # -- selection and mirror ---------------------------------------------------------------
    def select(self, indices, *, add: bool = False) -> list[int]:
        """Select cage vertices (`add`: toggle them in the current selection)."""
        idx = [int(i) for i in np.atleast_1d(np.asarray(indices, dtype=np.int64))]
        bad = [i for i in idx if not 0 <= i < self.n]
        if bad:
            raise ViewerError(f"cage vertex indices out of range 0..{self.n - 1}: {bad[:10]}")
        if not add:
            self.selection = list(dict.fromkeys(idx))
        else:
            for i in idx:
                if i in self.selection:
                    self.selection.remove(i)
                else:
                    self.selection.append(i)
        return list(self.selection)

    def set_mirror(self, axis: str | None) -> None:
        """Mirror every edit across the rest cage's symmetry plane normal to `axis` (x, y, z),
        or stop mirroring (`None`)."""
        if axis is not None and axis not in AXES:
            raise ViewerError(f"mirror axis must be one of x, y, z or None, got {axis!r}")
        self.mirror = axis
        self._partners = None if axis is None else mirror_partners(self.rest, AXES[axis])

    @property
    def partners(self) -> np.ndarray | None:
        return self._partners

    # -- edits ------------------------------------------------------------------------------
    def _push(self) -> None:
        self._undo.append(self.vertices.copy())
        del self._undo[: -self._max_history]
        self._redo.clear()

    def set(self, vertices) -> None:
        """Replace the whole deformed cage (an undoable edit)."""
        v = _check_vertices(vertices, self.rest.shape, "deformed cage vertices")
        self._push()
        self.vertices = v.copy()

    def moved(self, base: np.ndarray, indices, rotation=None, translation=None, center=None) -> np.ndarray:
        """`base` with the vertices `indices` moved rigidly: `x -> R (x - center) + center + t`
        (`center`: their centroid by default); with a mirror plane, each moved vertex's partner
        gets the mirrored displacement (a vertex on the plane keeps its normal coordinate)."""
        idx = np.unique(np.asarray(indices, dtype=np.int64).reshape(-1))
        if idx.size and (idx.min() < 0 or idx.max() >= self.n):
            raise ViewerError(f"cage vertex indices out of range 0..{self.n - 1}")
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        if R.shape == (4,):
            R = quaternion_matrix(R)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ViewerError(f"rotation must be a 3x3 matrix or a wxyz quaternion, got shape {R.shape}")
        t = np.zeros(3) if translation is None else _check_vertices(translation, (3,), "translation")
        out = np.array(base, dtype=np.float64)
        if idx.size == 0:
            return out
        c = out[idx].mean(axis=0) if center is None else _check_vertices(center, (3,), "center")
        out[idx] = (out[idx] - c) @ R.T + c + t
        if self._partners is not None:
            axis = AXES[self.mirror]
            moved = set(idx.tolist())
            for i in idx:
                j = int(self._partners[i])
                if j < 0:
                    continue
                d = out[i] - base[i]
                d[axis] = -d[axis]
                if j == i:
                    out[i, axis] = base[i, axis]  # stays on the plane
                elif j not in moved:
                    out[j] = base[j] + d
        return out

    def transform(self, indices=None, rotation=None, translation=None, center=None) -> None:
        """Move `indices` (default: the selection) rigidly, as one undoable edit."""
        indices = self.selection if indices is None else indices
        out = self.moved(self.vertices, indices, rotation, translation, center)
        self._push()
        self.vertices = out

    def begin_drag(self) -> np.ndarray:
        """Start an interactive drag: push one undo step and return the base vertices that the
        drag's updates (`drag_to`) transform."""
        self._push()
        return self.vertices.copy()

    def drag_to(self, base: np.ndarray, indices, rotation, translation, center) -> None:
        self.vertices = self.moved(base, indices, rotation, translation, center)

    def _step(self, source: list, sink: list) -> bool:
        """Restore the last state of `source`, keeping the current one in `sink`."""
        if not source:
            return False
        sink.append(self.vertices)
        self.vertices = source.pop()
        return True

    def undo(self) -> bool:
        return self._step(self._undo, self._redo)

    def redo(self) -> bool:
        return self._step(self._redo, self._undo)

    def reset(self) -> None:
        self.set(self.rest)

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)
