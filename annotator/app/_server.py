"""``AnnotationApp``: the browser annotation tool, a thin viser front end over ``Session``.

It binds events only: clicks go to the tab's prompt handle (``Session.prompt``), buttons and
hotkeys become ``assign``/``erase``/``undo``/``redo`` on the frame's session in the
``Workspace``; sessions save every edit at once (atomic) and the workspace tells every tab on
the same scan. Usable in-process::

    app = AnnotationApp("/data/sequences/00", labels_dir="/tmp/labels")
    port = app.start(port=0)
    ...
    app.stop()
"""

from __future__ import annotations

import html
import threading
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.ontology import load_ontology
from ..workspace import Workspace
from ._client import POINT_SIZE, ClientUI, class_counts


class AnnotationApp:
    """The annotation server of one scan, folder or dataset.

    Args:
        path: a scan file, a folder of scans or a SemanticKITTI / RELLIS-3D layout.
        labels_dir: where labels are read and written (default: beside the scans).
        ontology: ``"rellis"``, ``"semantic-kitti"`` or an ontology file.
        sensor: sensor profile name or file (default: detected).
        preset: pseudo-RGB channels of SAM and the range image (default ``"rin"``: range,
            intensity, near-range reflectivity).
        segmenter: the 2D segmenter (default: SAM with ``sam_threads`` onnxruntime threads;
            1 leaves a core to the browser when both run on one small machine).
        point_size: drawn point size in metres; every frame's cost grows with it on software WebGL.
    """

    def __init__(self, path: str | Path, *, labels_dir: "str | Path | None" = None, ontology: str = "rellis",
                 sensor: Optional[str] = None, preset: str = "rin", segmenter=None,
                 click_tolerance_deg: float = 0.6, sam_threads: Optional[int] = None,
                 point_size: float = POINT_SIZE) -> None:
        config = None
        if segmenter is None:
            from ..segmenter import SegmenterConfig, disk_cache_mb_from_env

            # Read the cache cap now, so a bad ANNOTATOR_EMBEDDING_CACHE_MB stops `serve` at start.
            config = SegmenterConfig(threads=int(sam_threads) if sam_threads else None,
                                     disk_cache_mb=disk_cache_mb_from_env())
        self.workspace = Workspace(path, profile=sensor, labels_dir=labels_dir, preset=preset, segmenter=segmenter,
                                   segmenter_config=config)
        self.workspace.on_change(self._labels_changed)
        self.ontology = load_ontology(ontology)
        self.click_tolerance_rad = float(np.deg2rad(click_tolerance_deg))
        self.point_size = float(point_size)
        self.server = None
        self._clients: dict[int, ClientUI] = {}
        self._lock = threading.RLock()  # guards _clients

    # -- lifecycle -------------------------------------------------------------------------
    def start(self, *, host: str = "127.0.0.1", port: int = 8080) -> int:
        """Start serving (non-blocking); returns the bound port (``port=0`` picks a free one)."""
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_share_button=False)
        self.server.scene.set_up_direction("+z")
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self.workspace.prefetch(0)
        return int(self.server.get_port())

    def stop(self) -> None:
        """Save every dirty session and stop the server."""
        self.workspace.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    @property
    def clients(self) -> list[ClientUI]:
        """The connected tabs (a snapshot)."""
        with self._lock:
            return list(self._clients.values())

    def _connect(self, client) -> None:
        hide_software_gl_warning(client)
        others = self.clients
        ui = ClientUI(self, client, others[0].frame if others else 0)
        with self._lock:
            self._clients[client.client_id] = ui
        client.scene.on_click()(lambda e: ui.on_click(e.ray_origin, e.ray_direction))
        client.scene.on_rect_select(modifier="shift")(ui.on_rect)

    def _disconnect(self, client) -> None:
        with self._lock:
            ui = self._clients.pop(client.client_id, None)
        if ui is not None:
            ui.close()

    # -- shared per-frame views -------------------------------------------------------------
    def palette_html(self, frame: int) -> str:
        s = self.workspace.session(frame)
        counts = class_counts(s.labels_copy(), s.scan.valid)
        total = max(1, int(s.scan.valid.sum()))
        done = total - counts.get(0, 0)
        rows = []
        for raw, name in sorted(self.ontology.labels.items()):
            if raw == 0:
                continue
            r, g, b = (int(c) for c in self.ontology.colors([raw])[0])
            n = counts.get(raw, 0)
            rows.append(f'<tr><td><span style="display:inline-block;width:0.9em;height:0.9em;'
                        f'background:rgb({r},{g},{b})"></span></td><td>{raw}</td><td>{html.escape(name)}</td>'
                        f'<td style="text-align:right">{n}</td><td style="text-align:right">{100 * n / total:.1f}%</td></tr>')
        return (f'<div id="ann-progress" data-labelled="{done / total:.4f}" style="font-size:0.8em">'
                f'<b>{100 * done / total:.1f}%</b> of {total} valid points labelled'
                f'<table style="width:100%">{"".join(rows)}</table></div>')

    # -- edits (shared by every tab) --------------------------------------------------------
    def _labels_changed(self, frame: int, revision: int) -> None:
        """A frame's labels changed (saved already): every tab on it redraws its colours."""
        for ui in self.clients:
            if ui.frame == frame:
                ui.labels_changed()


def hide_software_gl_warning(client) -> None:
    """Close viser's "Software WebGL rendering detected" notice in this tab.

    viser shows it on every software renderer (headless chromium, VMs) with no option to turn
    it off; it is a client notification with a fixed id, so a remove message for that id
    closes it. Uses viser's message type (no public API for another component's notice).
    """
    try:
        from viser._messages import RemoveNotificationMessage

        client._websock_connection.queue_message(RemoveNotificationMessage("webgl-software-rendering"))
    except Exception:  # a viser without this message or attribute: the notice stays
        pass
