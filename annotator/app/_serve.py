"""``annotator serve PATH``: label a scan, a folder or a dataset in the browser.

The app's own sub-command: ``annotator.cli`` registers it beside ``annotator/commands/``
(the commands never import the app, nor the app the commands).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .._stop import STOP
from ..core.errors import AnnotatorError
from ..core.lock import file_lock, folder_lock, writer_lock
from ..core.sensors import unfitted_warning
from ._guard import is_loopback
from ._server import AnnotationApp, check_bind, limit_malloc_arenas


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve", help="open a scan, folder or dataset in the browser annotation tool",
        description="Serve the browser annotation tool: SAM click prompts, box tools, undo/redo, "
                    "autosave of SemanticKITTI .label files after every edit.")
    p.add_argument("path", metavar="PATH", help="scan file, folder of scans, or SemanticKITTI/RELLIS-3D dataset")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only; any other needs the printed URL's token)")
    p.add_argument("--token", action="store_true",
                   help="ask for the printed URL's secret token on loopback too (a machine shared with other users)")
    p.add_argument("--read-only", action="store_true",
                   help="look without editing: no lock is taken, nothing is written (another process may be writing the labels)")
    p.add_argument("--restore", action="store_true",
                   help="put back the labels an earlier run could not save (its recovery file), as undoable edits")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="another host name browsers use to reach the server, e.g. a reverse proxy's (repeatable)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 picks a free one)")
    p.add_argument("--labels-dir", metavar="DIR", default=None, help="read and write labels here instead of beside the scans")
    p.add_argument("--ontology", default=None,
                   help="rellis, semantic-kitti or an ontology file (default: the packaged one that holds every "
                        "class id of the labels there, rellis when there are none or both do)")
    p.add_argument("--sensor", default=None, metavar="NAME|JSON",
                   help="sensor profile name or .json, e.g. one from 'annotator calibrate fit' (default: detected)")
    p.add_argument("--preset", default=None,
                   help="three channel letters of the pseudo-RGB image SAM and the range image show "
                        "(default rin: range, intensity, near-range reflectivity, and rrr for a scan without "
                        "intensity; also iii, nnn, hhh, xyz, ...)")
    p.add_argument("--sam-threads", type=int, default=None, metavar="N",
                   help="onnxruntime threads for SAM (default: every core; 1 leaves a core to a browser on the same machine)")
    p.add_argument("--point-size", type=float, default=0.05, metavar="M",
                   help="drawn point size in metres (default 0.05; smaller draws faster without a GPU)")
    p.add_argument("--model", default=None, metavar="MODEL",
                   help="pre-label model (.pt/.onnx from annotator train) for the Pre-label scan button "
                        "(default: zero-shot proposals)")
    p.add_argument("--learn", action="store_true",
                   help="fine-tune --model in the background on accepted labels (one thread, niced, paused "
                        "while SAM encodes; made on the first round when the file does not exist yet)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM: either, at any moment, ends in a clean stop that saves every edit
    (exit 0), or names the edits it could not save and the recovery file that holds them (exit 2)."""
    try:
        return _serve(args, STOP.install())
    finally:
        STOP.ignore()  # stopped: a late Ctrl-C while the interpreter exits must not kill it (exit -2)


def _ontology(args: argparse.Namespace) -> tuple[str, str]:
    """(ontology, what to say about it): ``--ontology``, else the one the labels are in (``labels_ontology``)."""
    from ..io import labels_ontology

    if args.ontology is not None:
        return args.ontology, ""
    name, detected = labels_ontology(args.path, labels_dir=args.labels_dir)
    return name, f"annotator: ontology {name} (from the labels' class ids; --ontology to choose)" if detected else ""


def _serve(args: argparse.Namespace, stop) -> int:
    limit_malloc_arenas()
    # Everything a user can get wrong fails here, in one line, before the URL is printed.
    check_bind(args.host, args.port)
    if args.sam_threads is not None and args.sam_threads < 1:
        raise AnnotatorError(f"--sam-threads {args.sam_threads}: must be at least 1")
    if not args.point_size > 0 or args.point_size == float("inf"):
        raise AnnotatorError(f"--point-size {args.point_size}: must be a positive number of metres")
    if args.read_only and (args.restore or args.learn):
        raise AnnotatorError("--read-only writes nothing: it cannot --restore or --learn")
    ontology, chosen = _ontology(args)
    app = AnnotationApp(args.path, labels_dir=args.labels_dir, ontology=ontology, sensor=args.sensor,
                        preset=args.preset, sam_threads=args.sam_threads,
                        point_size=args.point_size, model=args.model, learn=args.learn, read_only=args.read_only)
    # the folder named, and every folder a label file is written in (the same files reached another way)
    written = [folder_lock(f.label_path.parent) for f in app.workspace.frames] + \
        ([folder_lock(args.labels_dir)] if args.labels_dir else []) + ([file_lock(args.model)] if args.learn else [])
    written = [] if args.read_only else written
    with writer_lock(written, "serve", hint="or add --read-only to look without editing"):
        if args.model and not args.learn:
            if not Path(args.model).is_file():
                raise AnnotatorError(f"{args.model}: no such model file (train one with annotator train, or add --learn)")
            app.workspace.prelabeler()  # a bad model file fails here, in one line
        app.check_first_frame()
        _warn_unfitted(app)
        _offer_recovery(app, restore=args.restore)
        if stop.requested:
            app.stop()
            return 0
        app.start(host=args.host, port=args.port, allow_hosts=args.allow_host, token=args.token)
        try:
            if chosen:  # said once started, so that an error before stays one line
                print(chosen, file=sys.stderr)
            if not is_loopback(args.host):
                print(f"annotator: warning: serving beyond this machine on {args.host or 'every interface'} without "
                      "encryption; anyone with the URL (it holds the access token) can edit the labels", file=sys.stderr)
            mode = " read-only" if args.read_only else ""
            print(f"annotator: serving {len(app.workspace)} scan(s){mode} from {args.path} at {app.url}", flush=True)
            stop.wait()
        finally:
            app.stop()  # a SaveError here (edits not on disk) exits 2 with the frames and the recovery file named
    return 0


def _warn_unfitted(app) -> None:
    first = app.workspace.session(0)
    shows_reflectivity = bool(set(first.preset) & set("ne"))  # the warning is about what reflectivity shows
    unfitted = unfitted_warning(first.prepared.profile) if shows_reflectivity else None
    if unfitted:
        print(f"annotator: warning: {unfitted}", file=sys.stderr)


def _offer_recovery(app, *, restore: bool) -> None:
    """Restore, or name, the labels earlier runs could not save (``Workspace.recoveries``)."""
    ws = app.workspace
    if restore:
        lines = ws.restore()
        for line in lines:
            print(f"annotator: {line}", file=sys.stderr)
        if not lines:
            print("annotator: --restore: no recovery file holds labels of these scans", file=sys.stderr)
        return
    for path, hits in ws.recoveries():
        names = ", ".join(ws.name(i) for i, _, _ in hits[:5]) + (", ..." if len(hits) > 5 else "")
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(max(e.written for _, e, _ in hits)))
        print(f"annotator: note: {path} holds labels of {len(hits)} frame(s) ({names}) that a run on {when} could "
              "not save; start with --restore to put them back (undoable), or delete the file", file=sys.stderr)
