"""Where the frames of a stage are labelled: in-process, a process pool, or Ray's ``map_batches``
with ``Labeler`` as the callable class. Pool workers die with the process that started them."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
import warnings
from typing import Iterator, Optional

from ..core.errors import AnnotatorError
from ._labeler import Labeler

FrameResult = tuple[str, dict]  # (status, void points by reason), as Labeler.run_frame returns it


def run_stage(engine: str, workers: int, args: tuple, stage: int, frames: list[int],
              labeler: Labeler) -> Iterator[tuple[int, FrameResult]]:
    """(frame, result) for every frame of one stage, as they finish (in order for the pool)."""
    if not frames:
        return
    if engine == "ray":
        yield from _run_ray(args, stage, frames, workers)
    elif workers == 1:
        for i in frames:
            yield i, labeler.run_frame(i, stage)
    else:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # onnxruntime and torch do not survive fork
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_pool_init,
                                 initargs=(os.getpid(), *args)) as pool:
            yield from zip(frames, pool.map(_pool_run, frames, [stage] * len(frames)))


_POOL_LABELER: Optional[Labeler] = None


def _pool_init(parent: int, *args) -> None:
    global _POOL_LABELER
    die_with_parent(parent)
    _POOL_LABELER = Labeler(*args)


def _pool_run(i: int, stage: int) -> FrameResult:
    assert _POOL_LABELER is not None
    return _POOL_LABELER.run_frame(i, stage)


def die_with_parent(parent: int) -> None:
    """End this worker when ``parent`` dies, even by SIGKILL (which runs no clean-up of its own):
    the kernel's parent-death signal on Linux, and a watch on the parent pid everywhere."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # it died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="watch-parent").start()


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _run_ray(args: tuple, stage: int, frames: list[int], workers: int) -> Iterator[tuple[int, FrameResult]]:
    """The frames through ``ray.data``'s ``map_batches`` with ``Labeler`` as the callable class;
    Ray's own logging kept off the terminal (it would break the progress line)."""
    try:
        import ray
        import ray.data
    except ImportError:
        raise AnnotatorError("--engine ray needs Ray: pip install 'lidar-annotator[ray]'") from None
    for name in ("ray", "ray.data"):  # after importing ray.data, which sets up its own logging
        logging.getLogger(name).setLevel(logging.ERROR)
    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS"), include_dashboard=False, log_to_driver=False,
                 configure_logging=True, logging_level=logging.ERROR)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False
    items = ray.data.from_items([{"index": i, "stage": stage} for i in frames])
    with warnings.catch_warnings():  # ray_remote_args_fn is deprecated from 2.61 on, with no successor yet
        warnings.simplefilter("ignore", DeprecationWarning)
        done = items.map_batches(Labeler, fn_constructor_args=args, batch_size=1, num_cpus=1,
                                 compute=ray.data.ActorPoolStrategy(size=workers), ray_remote_args_fn=_no_restarts)
    for row in done.iter_rows():
        yield int(row["index"]), (str(row["status"]), json.loads(str(row["void"])))


def _no_restarts() -> dict:
    """A Labeler reports each frame's failure itself, so its actor need not restart (and Ray's core
    worker then prints no note about restarting actors over the progress line)."""
    return {"max_restarts": 0}
