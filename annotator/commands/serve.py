"""``annotator serve PATH``: label a scan, a folder or a dataset in the browser."""

from __future__ import annotations

import argparse
import signal
from pathlib import Path
import sys
import time

from ..core.errors import AnnotatorError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve", help="open a scan, folder or dataset in the browser annotation tool",
        description="Serve the browser annotation tool: SAM click prompts, box tools, undo/redo, "
                    "autosave of SemanticKITTI .label files after every edit.")
    p.add_argument("path", metavar="PATH", help="scan file, folder of scans, or SemanticKITTI/RELLIS-3D dataset")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only; any other needs the printed URL's token)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="another host name browsers use to reach the server, e.g. a reverse proxy's (repeatable)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 picks a free one)")
    p.add_argument("--labels-dir", metavar="DIR", default=None, help="read and write labels here instead of beside the scans")
    p.add_argument("--ontology", default="rellis", help="rellis, semantic-kitti or an ontology file (default rellis)")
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
    from ..app import AnnotationApp
    from ..app._guard import is_loopback
    from ..app._server import check_bind

    # Everything a user can get wrong fails here, in one line, before the URL is printed.
    check_bind(args.host, args.port)
    if args.sam_threads is not None and args.sam_threads < 1:
        raise AnnotatorError(f"--sam-threads {args.sam_threads}: must be at least 1")
    if not args.point_size > 0 or args.point_size == float("inf"):
        raise AnnotatorError(f"--point-size {args.point_size}: must be a positive number of metres")
    app = AnnotationApp(args.path, labels_dir=args.labels_dir, ontology=args.ontology, sensor=args.sensor,
                        preset=args.preset, sam_threads=args.sam_threads,
                        point_size=args.point_size, model=args.model, learn=args.learn)
    if args.model and not args.learn:
        if not Path(args.model).is_file():
            raise AnnotatorError(f"{args.model}: no such model file (train one with annotator train, or add --learn)")
        app.workspace.prelabeler()  # a bad model file fails here, in one line
    app.check_first_frame()
    from ..core.sensors import unfitted_warning

    first = app.workspace.session(0)
    shows_reflectivity = bool(set(first.preset) & set("ne"))  # the warning is about what reflectivity shows
    unfitted = unfitted_warning(first.prepared.profile) if shows_reflectivity else None
    if unfitted:
        print(f"annotator: warning: {unfitted}", file=sys.stderr)
    signal.signal(signal.SIGTERM, _interrupt)  # `kill` saves like Ctrl-C does
    app.start(host=args.host, port=args.port, allow_hosts=args.allow_host)
    if not is_loopback(args.host):
        print(f"annotator: warning: serving beyond this machine on {args.host or 'every interface'} without "
              "encryption; anyone with the URL (it holds the access token) can edit the labels", file=sys.stderr)
    print(f"annotator: serving {len(app.workspace)} scan(s) from {args.path} at {app.url}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()  # a SaveError here (edits not on disk) exits 2 with the frames named
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
