"""A stand-in for one viser browser tab: the calls ``ClientUI`` makes, recorded, no browser.

It lets fast tests drive the app's event handlers (clicks, buttons, hotkeys) and check what
reaches the core and what would be drawn. The real viser and chromium path is covered by
``test_app_browser.py``; this one only has to accept the same calls.
"""

from __future__ import annotations

import itertools
from contextlib import contextmanager
from types import SimpleNamespace

import numpy as np

_ids = itertools.count(1)


class Handle:
    """A GUI or scene handle: attributes as set, callbacks kept so tests can fire them."""

    def __init__(self, kind: str, **fields) -> None:
        self.kind = kind
        self.removed = False
        self._callbacks: dict[str, list] = {}
        self.__dict__.update(fields)

    def _register(self, name: str):
        def decorator(fn):
            self._callbacks.setdefault(name, []).append(fn)
            return fn
        return decorator

    def on_click(self, fn):
        return self._register("click")(fn)

    def on_update(self, fn):
        return self._register("update")(fn)

    def on_trigger(self, fn):
        return self._register("trigger")(fn)

    def on_drag(self, button="left", *, modifier=None):
        return self._register(f"drag:{button}:{modifier}")

    def fire(self, name: str, **event) -> None:
        for fn in self._callbacks.get(name, []):
            fn(SimpleNamespace(target=self, **event))

    def remove(self) -> None:
        self.removed = True


class FakeGui:
    def __init__(self) -> None:
        self.handles: dict[str, Handle] = {}
        self.commands: dict[str, Handle] = {}

    def _add(self, kind: str, label: str, **fields) -> Handle:
        h = Handle(kind, label=label, **fields)
        self.handles[label] = h
        return h

    def add_html(self, content: str) -> Handle:
        return self._add("html", f"html{len(self.handles)}", content=content)

    def add_markdown(self, content: str) -> Handle:
        return self._add("markdown", f"md{len(self.handles)}", content=content)

    def add_number(self, label, initial_value, **kw) -> Handle:
        return self._add("number", label, value=initial_value, **kw)

    def add_dropdown(self, label, options, initial_value=None) -> Handle:
        return self._add("dropdown", label, options=tuple(options), value=initial_value or options[0])

    def add_slider(self, label, min, max, step, initial_value, **kw) -> Handle:
        return self._add("slider", label, value=initial_value, min=min, max=max, step=step)

    def add_text(self, label, initial_value, **kw) -> Handle:
        return self._add("text", label, value=initial_value, **kw)

    def add_image(self, image, label=None, **kw) -> Handle:
        return self._add("image", label or f"image{len(self.handles)}", image=image, **kw)

    def add_checkbox(self, label, initial_value, **kw) -> Handle:
        return self._add("checkbox", label, value=initial_value, **kw)

    def add_button(self, label, **kw) -> Handle:
        return self._add("button", label, **kw)

    def add_button_group(self, label, options, **kw) -> Handle:
        return self._add("button_group", label, options=tuple(options), value=options[0], **kw)

    @contextmanager
    def add_folder(self, label, **kw):
        yield self._add("folder", label)

    def add_command(self, label, hotkey=None, modifier=None) -> Handle:
        h = Handle("command", label=label, hotkey=hotkey, modifier=modifier)
        self.commands[f"{modifier}+{hotkey}" if modifier else hotkey] = h
        return h


class FakeScene:
    def __init__(self) -> None:
        self.nodes: dict[str, Handle] = {}
        self.click_callbacks: list = []
        self.rect_callbacks: list = []

    def add_point_cloud(self, name, points, colors, **kw) -> Handle:
        h = Handle("points", name=name, points=np.asarray(points), colors=np.asarray(colors), **kw)
        self.nodes[name] = h
        return h

    def add_icosphere(self, name, radius, **kw) -> Handle:
        h = Handle("icosphere", name=name, radius=radius, **kw)
        self.nodes[name] = h
        return h

    def add_image(self, name, image, *args, **kw) -> Handle:
        h = Handle("image", name=name, image=image, **kw)
        self.nodes[name] = h
        return h

    def on_click(self):
        return lambda fn: self.click_callbacks.append(fn)

    def on_rect_select(self, modifier=None):
        return lambda fn: self.rect_callbacks.append(fn)


class FakeClient:
    """One tab: ``scene``, ``gui``, ``camera``, downloads; ``press(key)`` fires a hotkey."""

    def __init__(self) -> None:
        self.client_id = next(_ids)
        self.scene = FakeScene()
        self.gui = FakeGui()
        self.camera = SimpleNamespace(position=(0.0, 0.0, 0.0), look_at=(1.0, 0.0, 0.0), up_direction=(0, 0, 1),
                                      wxyz=(1.0, 0.0, 0.0, 0.0), fov=1.0, aspect=1.6)
        self.camera_callbacks: list = []
        self.camera.on_update = self.camera_callbacks.append
        self.downloads: list[tuple[str, bytes]] = []
        self._websock_connection = SimpleNamespace(queue_message=lambda message: None)

    def move_camera(self, position, look_at) -> None:
        """The person moves the camera: viser's camera callbacks run."""
        self.camera.position, self.camera.look_at = tuple(position), tuple(look_at)
        for fn in self.camera_callbacks:
            fn(self.camera)

    def flush(self) -> None:
        pass

    def send_file_download(self, name: str, data: bytes, **kw) -> None:
        self.downloads.append((name, data))

    def press(self, key: str) -> None:
        self.gui.commands[key].fire("trigger")


def connect(app) -> "tuple[FakeClient, object]":
    """Connect a fake tab to an ``AnnotationApp`` (not started) and return it with its ``ClientUI``."""
    client = FakeClient()
    app._connect(client)
    return client, app.clients[-1]
