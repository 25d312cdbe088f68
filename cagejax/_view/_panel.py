"""The viewer's GUI panel (coordinates, edit, view and file folders) and the binding worker behind
its Bind button."""

from __future__ import annotations

import concurrent.futures
import functools
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from .._binding import Binding, bind
from .._registry import get_method, methods
from ._edit import ViewerError
from ._scene import COLOR_MODES


def _pose_and_display(binding: Binding, vertices):
    out = binding.deform(vertices)
    return out, out.astype(jnp.float32), jnp.all(jnp.isfinite(out))


@functools.cache
def _pose_fn():
    """`binding.deform` jitted with the binding as an argument (one compilation per binding
    structure: method and shapes, reused by every edit and every rebind of that method); also
    returns the float32 copy the browser gets and whether every vertex is finite."""
    return jax.jit(_pose_and_display)


def _parse_option_text(text: str, method: str) -> dict:
    """The panel's `key=value, key=value` options of `method`, parsed like the command line's."""
    from ..cli._core import parse_method_options

    pairs = [p.strip() for p in text.replace(";", ",").split(",") if p.strip()]
    return parse_method_options(method, pairs)


class PanelMixin:
    """The GUI half of `Viewer`: the panel's widgets and callbacks, and rebinding in a worker thread."""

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
            self._gui_bind_progress.visible = True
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
                if self._closed:
                    raise
                self._gui_bind_status.content = (
                    f"**Bind failed** ({method}): {err}  \nkept {self._binding.method}"
                )
            raise
        with self._lock:
            self._binding = binding
            self.last_error = None
            if self._closed:
                return binding
            elapsed = time.perf_counter() - start
            n = len(self._rest_vertices)
            self._gui_bind_status.content = f"bound **{method}** in {elapsed:.2f} s ({n} points)"
            if self._gui_method.value != method:
                self._gui_method.value = method
            self._refresh()
        return binding

    def _bind_ticker(self, future, method: str) -> None:
        # GUI writes hold the lock and check `_closed` (set under it by `close`): none reaches a
        # stopped server
        start = time.perf_counter()
        while True:
            with self._lock:
                if self._closed:
                    return
                if future.done():
                    self._gui_bind_progress.visible = False
                    return
                self._gui_bind_status.content = f"binding **{method}** ... {time.perf_counter() - start:.1f} s"
            time.sleep(0.25)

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
