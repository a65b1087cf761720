"""``AnnotationApp``: the browser annotation tool, a thin viser front end over ``Session``.

It binds events only: clicks become point prompts for ``Session.prompt``, buttons and hotkeys
become ``assign``/``erase``/``undo``/``redo``; every accepted edit is saved at once (atomic)
and pushed to every tab on the same scan. Usable in-process::

    app = AnnotationApp("/data/sequences/00", labels_dir="/tmp/labels")
    port = app.start(port=0)
    ...
    app.stop()
"""

from __future__ import annotations

import html
import threading
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import numpy.typing as npt

from ..errors import AnnotatorError
from ..ontology import load_ontology
from . import _colors as colors
from ._client import POINT_SIZE, ClientUI, class_counts
from ._store import SegmenterFactory, SessionStore

STUFF_NAMES = {"dirt", "grass", "sky", "water", "asphalt", "concrete", "puddle", "mud", "road", "sidewalk",
               "parking", "other-ground", "terrain", "vegetation", "unlabeled", "void"}


def _sam_with_threads(threads: Optional[int]) -> SegmenterFactory:
    """Sessions' SAM segmenter with ``threads`` onnxruntime threads (1 leaves a core to the browser; None: all)."""
    from ..segmenter import SamSegmenter, SegmenterConfig, disk_cache_mb_from_env

    # Read now, so a bad ANNOTATOR_EMBEDDING_CACHE_MB stops `serve` at start, not a later click.
    config = SegmenterConfig(threads=threads, disk_cache_mb=disk_cache_mb_from_env())
    return lambda session: SamSegmenter(session.channels, config=config)


def _find_prelabel() -> Optional[Callable]:
    """``annotator.prelabel.prelabel(scan) -> (N,) uint32`` when that module exists."""
    try:
        from .. import prelabel  # type: ignore[attr-defined]
    except ImportError:
        return None
    return getattr(prelabel, "prelabel", None)


class AnnotationApp:
    """The annotation server of one scan, folder or dataset.

    Args:
        path: a scan file, a folder of scans or a SemanticKITTI / RELLIS-3D layout.
        labels_dir: where labels are read and written (default: beside the scans).
        ontology: ``"rellis"``, ``"semantic-kitti"`` or an ontology file.
        sensor: sensor profile name (default: detected).
        segmenter_factory: builds the segmenter of a session (default: ``Session``'s SAM).
        channels: pseudo-RGB preset of SAM and the range image (default ``"rir"``: range,
            intensity, near-range reflectivity from ``calibration.calibrate``).
        sam_threads: onnxruntime threads of SAM (default: every core); 1 leaves a core to the
            browser when both run on one small machine.
        point_size: drawn point size in metres; every frame's cost grows with it on software WebGL.
    """

    def __init__(self, path: str | Path, *, labels_dir: "str | Path | None" = None, ontology: str = "rellis",
                 sensor: Optional[str] = None, channels: str = "rir",
                 segmenter_factory: Optional[SegmenterFactory] = None, click_tolerance_deg: float = 0.6,
                 sam_threads: Optional[int] = None, point_size: float = POINT_SIZE) -> None:
        if segmenter_factory is None:
            segmenter_factory = _sam_with_threads(int(sam_threads) if sam_threads else None)
        self.store = SessionStore(path, sensor=sensor, labels_dir=labels_dir, channels=channels,
                                  segmenter_factory=segmenter_factory, warm=self._warm)
        self.ontology = load_ontology(ontology)
        self.stuff_classes = {k for k, v in self.ontology.labels.items() if v.lower() in STUFF_NAMES}
        self.click_tolerance_rad = float(np.deg2rad(click_tolerance_deg))
        self.point_size = float(point_size)
        self.prelabel_fn = _find_prelabel()
        self.server = None
        self.clients: dict[int, ClientUI] = {}
        self._cache: dict[tuple, np.ndarray] = {}
        self._lock = threading.RLock()

    # -- lifecycle -------------------------------------------------------------------------
    def start(self, *, host: str = "127.0.0.1", port: int = 8080) -> int:
        """Start serving (non-blocking); returns the bound port (``port=0`` picks a free one)."""
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_share_button=False)
        self.server.scene.set_up_direction("+z")
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(lambda c: self.clients.pop(c.client_id, None))
        self.store.prefetch(0)
        return int(self.server.get_port())

    def stop(self) -> None:
        """Save every dirty session and stop the server."""
        self.store.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def _connect(self, client) -> None:
        hide_software_gl_warning(client)
        frame = next(iter(self.clients.values())).frame if self.clients else 0
        ui = ClientUI(self, client, frame)
        self.clients[client.client_id] = ui
        client.scene.on_click()(lambda e: ui.on_click(e.ray_origin, e.ray_direction))
        client.scene.on_rect_select(modifier="shift")(ui.on_rect)

    # -- shared data (per frame, cached; computed ahead for the next scan) ---------------------
    def prefetch(self, frame: int) -> None:
        """Open and encode ``frame`` in the background, then compute what showing it needs."""
        self.store.prefetch(frame)

    def _warm(self, frame: int) -> None:
        with self._lock:
            keep = {frame, *(ui.frame for ui in self.clients.values())}
            for key in [k for k in self._cache if abs(k[1] - frame) > 2 and k[1] not in keep]:
                del self._cache[key]
        self.range_image(frame)

    def scalar_colors(self, frame: int, mode: str) -> npt.NDArray[np.uint8]:
        key = ("colors", frame, mode)
        if key not in self._cache:
            s = self.store.get(frame)
            refl = self.reflectivity(frame) if mode == "reflectivity" else None
            self._cache[key] = colors.scalar_colors(s.scan, mode, reflectivity=refl)
        return self._cache[key]

    def reflectivity(self, frame: int) -> npt.NDArray[np.float32]:
        """(N,) near-range reflectivity of the scan (``calibration.calibrate``)."""
        key = ("refl", frame)
        if key not in self._cache:
            self._cache[key] = colors.reflectivity_of(self.store.get(frame).scan)
        return self._cache[key]

    def range_image(self, frame: int) -> npt.NDArray[np.uint8]:
        key = ("image", frame)
        if key not in self._cache:
            s = self.store.get(frame)
            self._cache[key] = colors.range_image_rgb(s.scan, s.projection, s.channels)
        return self._cache[key]

    def palette_html(self, frame: int) -> str:
        s = self.store.get(frame)
        counts = class_counts(s.labels, s.scan.valid)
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
    def after_edit(self, frame: int, message: str) -> None:
        """Save the scan's labels (atomic) and push the new colours to every tab on it."""
        self.store.get(frame).save()
        for ui in list(self.clients.values()):
            if ui.frame == frame:
                ui.refresh_colors()
                ui.set_message(message) if ui.message != message else ui.refresh_panel()

    def undo(self, ui: ClientUI) -> None:
        edit = self.store.get(ui.frame).undo()
        if edit is None:
            ui.set_message("nothing to undo")
        else:
            self.after_edit(ui.frame, f"undid {edit.description}")

    def redo(self, ui: ClientUI) -> None:
        edit = self.store.get(ui.frame).redo()
        if edit is None:
            ui.set_message("nothing to redo")
        else:
            self.after_edit(ui.frame, f"redid {edit.description}")

    def prelabel(self, ui: ClientUI) -> None:
        if self.prelabel_fn is None:
            raise AnnotatorError("no pre-label module installed")
        s = self.store.get(ui.frame)
        labels = np.asarray(self.prelabel_fn(s.scan), dtype=np.uint32)
        keep = (labels & 0xFFFF) == 0  # never overwrite what a person labelled
        merged = np.where((s.labels & 0xFFFF) != 0, s.labels, labels)
        del keep
        s.set_labels(merged, "pre-label")
        self.after_edit(ui.frame, "pre-labelled")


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
