"""A browser tab without a browser: a websocket client speaking viser's wire protocol to a real server.

For tests that drive ``annotator serve`` as its own process (several servers, signals, disks
that refuse writes), where chromium would be slow and the fake viser would not be the real
server. It reads the app's ``#ann-status`` element (a JSON copy of ``ClientUI.status``) and
sends what a browser sends: the camera, scene clicks (rays), hotkey commands, GUI updates::

    with ViserTab(port) as tab:
        st = tab.wait(lambda s: s["stage"] == "ready", 60)
        tab.click_point(xyz)                    # a ray from 5 m above the sensor through xyz
        tab.command("enter")                    # the hotkey's command
        tab.button("Go", "Next")                # an option of a button group

The protocol: each server frame is u64 size, u64 compressed size, zstd msgpack {"messages": [...]}
(``viser.infra._infra``); a client message is msgpack of ``Message.as_serializable_dict()``.
"""

from __future__ import annotations

import html
import json
import re
import threading
import time
from typing import Callable, Optional

import msgspec
import numpy as np
import viser
import zstandard
from viser import _messages as vm
from websockets.sync.client import connect

STATUS_RE = re.compile(r'id="ann-status" data-json="([^"]*)"')
CLICK_ORIGIN = np.array([0.0, 0.0, 5.0])


class ViserTab:
    """One connected tab; a reader thread keeps ``status`` (the newest) and the GUI's ids by label."""

    def __init__(self, port: int, *, host: str = "127.0.0.1", path: str = "/", timeout_s: float = 30.0) -> None:
        self.port = port
        self.status: Optional[dict] = None
        self.statuses: list[dict] = []
        self.gui: dict[str, str] = {}  # label -> uuid (GUI inputs and buttons)
        self.commands: dict[str, str] = {}  # hotkey -> uuid
        self.notes: list[str] = []  # html contents other than the status (warnings, the conflict offer)
        self.closed: Optional[str] = None
        self.clickable = False
        self._changed = threading.Condition()
        self.ws = connect(f"ws://{host}:{port}{path}", subprotocols=[f"viser-v{viser.__version__}"],
                          origin=f"http://{host}:{port}", max_size=None, open_timeout=timeout_s,
                          compression=None)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send(vm.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(-22.0, 0.0, 18.0), fov=1.0,
                                         near=0.01, far=1000.0, image_height=720, image_width=1280,
                                         look_at=(8.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0)))

    def __enter__(self) -> "ViserTab":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass
        self._reader.join(timeout=10)

    def send(self, message: vm.Message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    # -- reading ------------------------------------------------------------------------
    def _read(self) -> None:
        zstd = zstandard.ZstdDecompressor()
        try:
            for frame in self.ws:
                size = int.from_bytes(frame[0:8], "little")
                csize = int.from_bytes(frame[8:16], "little")
                for m in msgspec.msgpack.decode(zstd.decompress(frame[16:16 + csize], max_output_size=size))["messages"]:
                    self._handle(m)
        except Exception as exc:  # the server went away
            self.closed = f"{type(exc).__name__}: {exc}"
        else:
            self.closed = "closed"
        with self._changed:
            self._changed.notify_all()

    def _handle(self, m: dict) -> None:
        kind, content = m.get("type"), None
        if kind == "GuiHtmlMessage":
            content = m["props"]["content"]
        elif kind == "GuiUpdateMessage" and isinstance(m["updates"].get("content"), str):
            content = m["updates"]["content"]
        elif kind == "ScenePointerEnableMessage" and m["event_type"] == "click" and m["modifiers"]:
            with self._changed:
                self.clickable = True  # the app registers its click handler once the tab's UI is built
                self._changed.notify_all()
        elif kind == "RegisterCommandMessage":
            self.commands[m["props"]["hotkey"]] = m["uuid"]
        elif kind.startswith("Gui") and kind.endswith("Message") and isinstance(m.get("props"), dict) \
                and "label" in m["props"]:
            self.gui[m["props"]["label"]] = m["uuid"]
        if content is None:
            return
        found = STATUS_RE.search(content)
        with self._changed:
            if found:
                self.status = json.loads(html.unescape(found.group(1)))
                self.statuses.append(self.status)
                self.notes.append(content)
            else:
                self.notes.append(content)
            self._changed.notify_all()

    def wait(self, pred: Callable[[dict], bool] = lambda s: True, timeout_s: float = 60.0) -> dict:
        """The newest status once ``pred`` holds for it and the tab takes clicks; AssertionError after the timeout."""
        end = time.monotonic() + timeout_s
        with self._changed:
            while True:
                if self.status is not None and self.clickable and pred(self.status):
                    return self.status
                left = end - time.monotonic()
                if left <= 0 or self.closed:
                    raise AssertionError(f"no such status within {timeout_s:g} s (last: {self.status}; "
                                         f"connection: {self.closed or 'open'})")
                self._changed.wait(min(left, 0.5))

    # -- acting -------------------------------------------------------------------------
    def click_point(self, xyz) -> None:
        """A scene click whose ray runs from 5 m above the sensor through ``xyz`` (world, metres)."""
        d = np.asarray(xyz, float) - CLICK_ORIGIN
        self.send(vm.ScenePointerMessage(event_type="click", ray_origin=tuple(float(v) for v in CLICK_ORIGIN),
                                         ray_direction=tuple(float(v) for v in d / np.linalg.norm(d)),
                                         screen_pos=((0.5, 0.5),), modifier=None))

    def command(self, hotkey: str) -> None:
        self.send(vm.CommandTriggerMessage(self.commands[hotkey]))

    def button(self, label: str, option: Optional[str] = None) -> None:
        """Press a button (or ``option`` of a button group)."""
        self.send(vm.GuiUpdateMessage(self.gui[label], {"value": option if option is not None else True}))

    def set(self, label: str, value) -> None:
        self.send(vm.GuiUpdateMessage(self.gui[label], {"value": value}))


def visible_points(data, frame: int = 0) -> np.ndarray:
    """(K, 3) points of a dataset frame that own a range-image pixel (a click on them hits them)."""
    from annotator.io import open_dataset
    from annotator.prepared import PreparedScan

    prepared = PreparedScan(open_dataset(data).load(frame))
    proj = prepared.projection
    return prepared.scan.points[proj.owner[proj.filled]].astype(np.float64)
