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

import contextlib
import errno
import gc
import html
import io
import socket
import sys
import threading
import traceback
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np

from ..core.atomic import atomic_write_bytes
from ..core.errors import AnnotatorError
from ..core.ontology import load_ontology
from ..workspace import Workspace
from ._client import ClientUI
from ._keys import PINS_FILE, ClassKeys
from ._page import page_helper
from ._panel import class_counts
from ._suggested import Suggested, SuggestionJobs
from ._view import POINT_SIZE
from ._guard import WILDCARD_HOSTS, AccessGuard, guarded_start


SAVE_RETRY_S = 3.0  # how often labels whose save failed are written again


class AnnotationApp:
    """The annotation server of one scan, folder or dataset.

    Args:
        path: a scan file, a folder of scans or a SemanticKITTI / RELLIS-3D layout.
        labels_dir: where labels are read and written (default: beside the scans).
        ontology: ``"rellis"``, ``"semantic-kitti"`` or an ontology file.
        sensor: sensor profile name or file (default: detected).
        preset: pseudo-RGB channels of SAM and the range image (default ``"rin"``: range,
            intensity, near-range reflectivity; ``"rrr"`` for a scan without intensity).
        segmenter: the 2D segmenter (default: SAM with ``sam_threads`` onnxruntime threads;
            1 leaves a core to the browser when both run on one small machine).
        point_size: drawn point size in metres; every frame's cost grows with it on software WebGL.
        model: a pre-label model (``annotator train``): "Pre-label scan" uses it (zero-shot
            proposals without one); reloaded when the file changes.
        learn: fine-tune ``model`` in the background on the labels people accept
            (``annotator.learning``; paused while SAM encodes). The model is made on the first round.
        blink: the mask preview blinks (off: it stays, e.g. for screenshots).
        import_labels: with ``labels_dir``, a scan with no labels there yet starts from the
            dataset's own labels beside it (``Workspace``; never over existing labels, not for the demo).
        read_only: look without editing: every edit is refused and nothing is written.
    """

    def __init__(self, path: str | Path, *, labels_dir: "str | Path | None" = None, ontology: str = "rellis",
                 sensor: Optional[str] = None, preset: Optional[str] = None, segmenter=None,
                 click_tolerance_deg: float = 0.6, sam_threads: Optional[int] = None,
                 point_size: float = POINT_SIZE, model: "str | Path | None" = None, learn: bool = False,
                 blink: bool = True, import_labels: bool = True, read_only: bool = False) -> None:
        config = None
        if segmenter is None:
            from ..segmenter import SegmenterConfig, disk_cache_mb_from_env

            # Read the cache cap now, so a bad ANNOTATOR_EMBEDDING_CACHE_MB stops `serve` at start.
            # A click that waits for an encode gets every core (prompt_threads 0); the background
            # encoding keeps to sam_threads, which may leave a core to the browser.
            config = SegmenterConfig(threads=int(sam_threads) if sam_threads else None, prompt_threads=0,
                                     disk_cache_mb=disk_cache_mb_from_env())
        self.ontology = load_ontology(ontology)
        self.workspace = Workspace(path, profile=sensor, labels_dir=labels_dir, preset=preset, segmenter=segmenter,
                                   segmenter_config=config, ontology=self.ontology, import_labels=import_labels,
                                   prelabel_model=model, read_only=read_only)
        self.workspace.on_change(self._labels_changed)
        self.class_keys = ClassKeys(list(self.ontology.labels), self.workspace.class_shares(), self.ontology.content,
                                    pins_path=self._pins_path())
        self._suggestions = SuggestionJobs(self.workspace, self._suggestions_ready)
        self.click_tolerance_rad = float(np.deg2rad(click_tolerance_deg))
        self.point_size = float(point_size)
        self.blink = bool(blink)
        self.server = None
        self.host = "127.0.0.1"
        self.guard: Optional[AccessGuard] = None
        self._clients: dict[int, ClientUI] = {}
        self._lock = threading.RLock()  # guards _clients
        self._stopping = threading.Event()
        self._collector: Optional[threading.Timer] = None  # the collection after tabs left (``_collect_soon``)
        self.model_path = Path(model) if model else None
        self.learner = None
        if learn:
            from ..learning import BackgroundLearner, LearnerConfig

            if self.model_path is None:
                raise AnnotatorError("--learn needs --model: the file the background training writes")
            self.learner = BackgroundLearner(path, self.model_path, labels_dir=labels_dir,
                                             config=LearnerConfig(ontology=ontology))
            self.workspace.on_change(lambda frame, revision: self.learner.labels_changed())

    def _pins_path(self) -> Optional[Path]:
        """Where the number-key pins are kept: beside the first scan's labels (None without scans)."""
        if not len(self.workspace):
            return None
        return Path(self.workspace.frames[0].label_path).parent / PINS_FILE

    # -- lifecycle -------------------------------------------------------------------------
    def check_first_frame(self) -> None:
        """Open the first scan, build its image and try its label folder now: a bad scan, sensor or
        preset, or labels that cannot be written, raise ``AnnotatorError`` before anyone edits."""
        if len(self.workspace) == 0:
            raise AnnotatorError("no scans to serve")
        session = self.workspace.session(0)
        session.prepared.pseudo_rgb(session.preset)
        if self.workspace.read_only:
            return
        folder = session.label_path.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(folder / ".annotator-write-test", b"")
            (folder / ".annotator-write-test").unlink()
        except OSError as exc:
            raise AnnotatorError(f"{folder}: labels cannot be written there ({exc.strerror or exc}); "
                                 "give a writable folder with --labels-dir") from None

    def start(self, *, host: str = "127.0.0.1", port: int = 8080, allow_hosts: Iterable[str] = (),
              token: bool = False) -> int:
        """Start serving (non-blocking); returns the bound port (``port=0`` picks a free one).

        Every request is checked (``_guard``): beyond loopback, or with ``token`` on loopback too
        (a machine other people log in to), it needs the token of ``url``.
        ``allow_hosts`` adds host names a browser may use (a reverse proxy's). A host that
        cannot be bound or a port outside 0..65535 raises ``AnnotatorError`` at once.
        """
        import viser

        check_bind(host, port)
        self.guard = AccessGuard.for_bind(host, allow_hosts, token=token)
        self.host = host
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner shows the URL without the token
            self.server = guarded_start(lambda: viser.ViserServer(host=host, port=port, verbose=False), self.guard)
        self.server.gui.configure_theme(control_layout="fixed", control_width="large", dark_mode=True,
                                        show_share_button=False)  # docked: the canvas is not under the panel
        self.server.scene.set_up_direction("+z")
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self.workspace.prefetch(0)
        self._stopping.clear()
        threading.Thread(target=self._retry_saves, name="retry-saves", daemon=True).start()
        if self.learner is not None:
            self.learner.start()
            threading.Thread(target=self._yield_to_sam, name="learner-pause", daemon=True).start()
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        """The address to open in a browser (with the token when the server needs one)."""
        if self.host in WILDCARD_HOSTS:
            host = socket.gethostname()
        else:  # "localhost" reaches 127.0.0.1 only: another loopback address (127.0.0.2) is printed as it is
            host = "localhost" if self.host.lower() in ("localhost", "127.0.0.1") else self.host.strip("[]")
        if ":" in host:
            host = f"[{host}]"
        query = f"/?token={self.guard.token}" if self.guard.token else ""
        return f"http://{host}:{self.server.get_port()}{query}"

    def stop(self) -> None:
        """Save every dirty session and stop the server; raises ``SaveError`` when edits could not be saved."""
        self._stopping.set()
        for ui in self.clients:  # their background jobs end before the sessions are saved
            ui.close()
        self._suggestions.close()
        if self.learner is not None:
            self.learner.stop()
        try:
            self.workspace.close()
        finally:
            if self.server is not None:
                self.server.stop()
                self.server = None

    def _yield_to_sam(self) -> None:
        """Background training stops while SAM encodes a scan, so the first click is not slowed."""
        while not self._stopping.wait(0.25):
            if self.workspace.encoding():
                self.learner.pause()
            else:
                self.learner.resume()

    def _retry_saves(self) -> None:
        """Every few seconds, write again the labels whose save failed (the tab shows them unsaved
        meanwhile), and look for label files changed behind the server's back: their tabs are told."""
        conflicts: dict[int, int] = {}
        while not self._stopping.wait(SAVE_RETRY_S):
            if self.workspace.unsaved():
                self.workspace.save_all()
            now = self.workspace.check_disk()
            for ui in self.clients:
                if now.get(ui.frame) != conflicts.get(ui.frame):  # a change found, or a conflict resolved
                    try:
                        ui.refresh_panel(palette=False)
                    except Exception:  # the tab may be closing
                        traceback.print_exc()
            conflicts = now

    @property
    def clients(self) -> list[ClientUI]:
        """The connected tabs (a snapshot)."""
        with self._lock:
            return list(self._clients.values())

    def authors_except(self, ui: ClientUI) -> frozenset[str]:
        """The other connected tabs: their edits are not ``ui``'s to undo (edits of tabs that left are)."""
        return frozenset(other.author for other in self.clients if other is not ui)

    def _connect(self, client) -> None:
        hide_software_gl_warning(client)
        others = self.clients
        page_helper(client)  # the page's own part: zoom to the pointer, thinning on slow frames, crisp image, ...
        ui = ClientUI(self, client, others[0].frame if others else 0)
        with self._lock:
            self._clients[client.client_id] = ui
        # through the tab's queue (``_events``): its SAM clicks coalesce, the newest wins
        client.scene.on_click()(lambda e: ui.events.submit(ui.on_click, e.ray_origin, e.ray_direction,
                                                           getattr(e, "screen_pos", None), key=ui.click_key()))
        client.scene.on_rect_select(modifier="shift")(lambda e: ui.events.submit(ui.on_rect, e))

    def _disconnect(self, client) -> None:
        with self._lock:
            ui = self._clients.pop(client.client_id, None)
        if ui is not None:
            ui.close()
        self._collect_soon()

    def _collect_soon(self, delay_s: float = 0.5) -> None:
        """Give a tab's memory back once it left: a tab and its viser handles hold each other (callbacks),
        a cycle only Python's cyclic collector frees, and it runs rarely (RSS crept round after round
        in ``bench/load.py --churn``). One collection for several tabs leaving together."""
        with self._lock:
            if self._collector is not None:
                self._collector.cancel()
            self._collector = threading.Timer(delay_s, _collect)
            self._collector.daemon = True
            self._collector.start()

    # -- shared per-frame views -------------------------------------------------------------
    def palette_html(self, frame: int) -> str:
        """The class table of frame ``frame``: number key, colour, id, name, count and share of each
        class, the classes on number keys first (in key order), then the others most used first."""
        s = self.workspace.session(frame)
        counts = class_counts(s.labels_copy(), s.scan.valid)
        total = max(1, int(s.scan.valid.sum()))
        done = total - counts.get(0, 0)
        keyed = self.class_keys.keys()
        order = list(keyed.values()) + [c for c in self.class_keys.by_use() if c not in keyed.values()]
        rows = []
        for raw in order:
            name = self.ontology.labels[raw]
            r, g, b = (int(c) for c in self.ontology.colors([raw])[0])
            n = counts.get(raw, 0)
            key = self.class_keys.key_of(raw) or ""
            pin = " &#128204;" if key in self.class_keys.pins else ""
            rows.append(f'<tr data-class="{raw}" data-key="{key}"><td><kbd>{key}</kbd>{pin}</td><td><span style="display:inline-block;'
                        f'width:0.9em;height:0.9em;background:rgb({r},{g},{b})"></span></td><td>{raw}</td><td>{html.escape(name)}</td>'
                        f'<td style="text-align:right">{n}</td><td style="text-align:right">{100 * n / total:.1f}%</td></tr>')
        return (f'<div id="ann-progress" data-labelled="{done / total:.4f}" style="font-size:0.8em">'
                f'<b>{100 * done / total:.1f}%</b> of {total} valid points labelled'
                f'<table style="width:100%">{"".join(rows)}</table></div>')

    def pin_class(self, key: str, semantic: int) -> None:
        """Put class ``semantic`` on number key ``key``, for every tab (the pins are kept beside the labels)."""
        try:
            self.class_keys.pin(key, semantic)
        except OSError as exc:  # the pin holds until the app stops
            print(f"annotator: the key pins could not be saved ({exc})", file=sys.stderr)
        for ui in self.clients:
            ui.refresh_panel()

    # -- suggestions (made in the background, one job per frame) ----------------------------
    def suggestions(self, frame: int) -> Optional[Suggested]:
        return self._suggestions.get(frame)

    def suggestions_busy(self, frame: int) -> bool:
        return self._suggestions.busy(frame)

    def suggestion_failure(self, frame: int) -> str:
        return self._suggestions.failed.get(frame, "")

    def _suggestions_ready(self, frame: int, suggested: Optional[Suggested]) -> None:
        self._tell_tabs(frame, lambda ui: ui.suggestions_ready(suggested))

    # -- edits (shared by every tab) --------------------------------------------------------
    def _labels_changed(self, frame: int, revision: int) -> None:
        """A frame's labels changed (saved already): every tab on it redraws its colours."""
        self._tell_tabs(frame, lambda ui: ui.labels_changed())

    def _tell_tabs(self, frame: int, tell: Callable[[ClientUI], None]) -> None:
        """``tell(ui)`` for every tab still open on ``frame`` (from a session's or a worker's thread)."""
        for ui in self.clients:
            if ui.frame == frame and not ui.gone():
                try:
                    tell(ui)
                except Exception:  # one tab's failed redraw must not keep the others stale
                    if not ui.gone():  # (a tab that left meanwhile has nothing to redraw)
                        traceback.print_exc()


def _collect() -> None:
    gc.collect()
    release_free_memory()


def release_free_memory() -> None:
    """Give freed heap back to the OS (glibc keeps it otherwise: RSS grew ~80 MiB per round of
    10 tabs in ``bench/load.py`` although no Python object stayed behind)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


def limit_malloc_arenas(arenas: int = 2) -> None:
    """Let glibc keep at most ``arenas`` malloc arenas (it makes up to 8 per core, one per busy thread,
    and keeps what each freed: the server's threads held much more RSS than they used, in
    ``bench/load.py``). Process-wide, so the serve command calls it first."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-8, int(arenas))  # M_ARENA_MAX
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


def check_bind(host: str, port: int) -> None:
    """Raise ``AnnotatorError`` unless ``host:port`` can be served (viser would hang on a bad one)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise AnnotatorError(f"--port {port}: not a port number (0..65535; 0 picks a free one)")
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise AnnotatorError(f"--host {host}: not an address of this machine ({exc})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:  # viser would quietly take the next port: say so instead
                raise AnnotatorError(f"--port {port}: already in use (another server?); pick another or --port 0") from None
            raise AnnotatorError(f"--host {host} --port {port}: cannot listen there ({exc.strerror})") from None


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
