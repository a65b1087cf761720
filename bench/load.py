"""Load on the annotation server: simulated tabs speaking viser's websocket protocol click and accept.

The real server runs as its own process (``python -m annotator serve DATA --port 0``) with real
SAM. Each simulated tab is a websocket client that speaks viser's wire protocol (no browser):
it sends a camera, then every 1/rate seconds a scene click (a ray from 5 m above the sensor
at a random point that owns a range-image pixel), and every fifth action an accept (the "Enter"
command). A tab waits for its previous action's answer; a tick that finds it still waiting is
skipped (counted). Tabs tick out of step (tab k starts k/clients of a period late).

Measured per tab, from the ``#ann-status`` element the app sends (its ``mask_seq`` and
``revision``):
  click latency  click sent -> the first status whose mask_seq rose (the mask was drawn)
  ack latency    accept sent -> the first status with the accept's message and a higher revision
                 (the edit was journalled and saved; another tab's edit landing between the
                 accept and its own save can end one early)
  errors         an answer "error: ..." / "internal error ...", a dropped connection, an
                 answer that did not come within --timeout (status lines that turned to an
                 error for any reason are counted too)
  memory         the server's VmRSS / VmHWM (/proc/PID/status) before and after each phase,
                 sampled every 0.5 s through it, and once the tabs have left
  CPU            seconds the server and the simulated tabs used (the machine's load is printed:
                 other work on the same cores stretches every latency)

Two more phases (``--flood``, ``--churn``):
  flood          one tab sends --flood-clicks clicks as fast as it can, without waiting for any
                 answer, while --observers other tabs click at the usual pace and a new tab
                 connects every 2 s: the observers' click latency and each new tab's delay to its
                 first status say whether one tab can starve the others
  churn          --churn-rounds rounds of --churn-tabs tabs that connect, wait for their first
                 status and leave: the server's RSS after each round, idle, must not creep up

``--repo A --repo B`` runs every phase against a server of each checkout in turn, in one run
(e.g. the commit before a change, as a ``git worktree``, and this one), and prints B/A ratios.

Every accept labels the mask as a thing class with a new instance and "Protect labelled points"
off, so each accept changes every masked point and lands in the undo history (the worst case
for its size). A baseline of 1 tab for 10 s runs first in the same server; the ratios
loaded/baseline of p50 and p95 are printed. Usage::

    python bench/load.py [--clients 10] [--rate 5] [--seconds 60] [--data SCAN_OR_DATASET]
                         [--points 2100000] [--rounds 3] [--timeout 30]
                         [--flood] [--churn] [--repo BEFORE --repo AFTER]

``--points N`` serves a synthetic unorganised N-point scan built from the data's first frame
(../shared/data has no multi-million-point scan); ``--rounds R`` runs the load R times with new
tabs, to see whether memory keeps growing.

Default data: the synthetic demo (2 frames, generated once under the temp folder). SAM
embeddings are cached across runs in $ANNOTATOR_EMBEDDING_CACHE (default /tmp/load-emb).
"""

from __future__ import annotations

import argparse
import asyncio
import html
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import msgspec
import numpy as np
import viser
import websockets
import zstandard
from viser import _messages as vm

REPO = Path(__file__).resolve().parents[1]
CLICK_ORIGIN = np.array([0.0, 0.0, 5.0])  # rays start 5 m above the sensor, like a camera looking down on the scan
STATUS_RE = re.compile(r'id="ann-status" data-json="([^"]*)"')


# -- viser wire format ------------------------------------------------------------------------
def decode_frame(frame: bytes, zstd: zstandard.ZstdDecompressor) -> list[dict]:
    """Messages (dicts with a "type") of one server->client websocket frame.

    Layout (viser.infra._infra._message_producer): u64 decompressed size, u64 compressed size,
    zstd msgpack {"messages": [...]}, then raw binary buffers, which are not needed here.
    """
    size = int.from_bytes(frame[0:8], "little")
    csize = int.from_bytes(frame[8:16], "little")
    inner = msgspec.msgpack.decode(zstd.decompress(frame[16:16 + csize], max_output_size=size))
    return inner["messages"]


def encode(message: vm.Message) -> bytes:
    """A client->server message, as viser's browser client sends it."""
    return msgspec.msgpack.encode(message.as_serializable_dict())


def camera_message() -> vm.ViewerCameraMessage:
    """The first camera a browser reports; viser calls the app's on-connect only after it."""
    return vm.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(-22.0, 0.0, 18.0), fov=1.0, near=0.01,
                                  far=1000.0, image_height=720, image_width=1280, look_at=(8.0, 0.0, 0.0),
                                  up_direction=(0.0, 0.0, 1.0))


# -- one simulated tab --------------------------------------------------------------------------
@dataclass
class Stats:
    """What the tabs of one phase measured."""

    clicks: int = 0
    answered: int = 0
    missed: int = 0  # "no point under the click": answered, without a mask
    accepts: int = 0
    acked: int = 0
    nothing: int = 0  # "nothing to accept": answered, no edit
    skipped: int = 0  # ticks that found the previous action still waiting
    lost: int = 0  # actions whose tab's connection dropped before the answer (the drop is the error)
    error_lines: int = 0  # status lines that turned to an error message, whatever caused them
    t_drive: float = 0.0  # perf_counter when the tabs, connected and set up, began to click
    points_changed: int = 0
    click_ms: list[float] = field(default_factory=list)
    ack_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


class Tab:
    """One simulated browser tab: a websocket client that tracks the app's status element."""

    def __init__(self, name: str, port: int, stats: Stats, timeout_s: float) -> None:
        self.name, self.port, self.stats, self.timeout_s = name, port, stats, timeout_s
        self.status: Optional[dict] = None
        self.uuids: dict[str, str] = {}  # "accept", "class", "protect" -> GUI / command uuid
        self.class_options: tuple[str, ...] = ()
        self.changed = asyncio.Event()  # set on every new status
        self.ws = None
        self._reader: Optional[asyncio.Task] = None
        self.closed_reason: Optional[str] = None

    async def connect(self) -> None:
        url = f"ws://127.0.0.1:{self.port}"
        self.ws = await websockets.connect(
            url, subprotocols=[f"viser-v{viser.__version__}"], origin=f"http://127.0.0.1:{self.port}",
            max_size=None, open_timeout=30, ping_interval=None, compression=None)
        self._reader = asyncio.create_task(self._read())
        await self.ws.send(encode(camera_message()))

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._reader is not None:
            await asyncio.gather(self._reader, return_exceptions=True)

    async def _read(self) -> None:
        zstd = zstandard.ZstdDecompressor()
        try:
            async for frame in self.ws:
                for m in decode_frame(frame, zstd):
                    self._handle(m)
        except websockets.ConnectionClosed as exc:
            self.closed_reason = f"connection closed ({exc})"
        except Exception as exc:  # a frame this client cannot read: a bench bug, say so
            self.closed_reason = f"reader failed ({type(exc).__name__}: {exc})"
        else:
            self.closed_reason = "connection closed by the server"
        self.changed.set()

    def _handle(self, m: dict) -> None:
        kind = m.get("type")
        content = None
        if kind == "GuiHtmlMessage":  # the status element is made empty, then filled by updates
            content = m["props"]["content"]
        elif kind == "GuiUpdateMessage" and isinstance(m["updates"].get("content"), str):
            content = m["updates"]["content"]
        elif kind == "RegisterCommandMessage" and m["props"]["hotkey"] == "enter":
            self.uuids["accept"] = m["uuid"]
        elif kind == "GuiDropdownMessage" and m["props"]["label"] == "Class":
            self.uuids["class"], self.class_options = m["uuid"], tuple(m["props"]["options"])
        elif kind == "GuiCheckboxMessage" and m["props"]["label"] == "Protect labelled points":
            self.uuids["protect"] = m["uuid"]
        if content is not None and 'id="ann-status"' in content:
            found = STATUS_RE.search(content)
            if found:
                before = self.status
                self.status = json.loads(html.unescape(found.group(1)))
                self.status["t"] = time.perf_counter()
                if self._error_in(self.status) and (before is None or before["message"] != self.status["message"]):
                    self.stats.error_lines += 1
                self.changed.set()

    async def wait_for(self, pred, timeout_s: float) -> Optional[dict]:
        """The first status (this one included) for which ``pred`` holds, or None after the timeout / a drop."""
        end = time.perf_counter() + timeout_s
        while True:
            if self.status is not None and pred(self.status):
                return self.status
            if self.closed_reason is not None:
                return None
            left = end - time.perf_counter()
            if left <= 0:
                return None
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), left)
            except asyncio.TimeoutError:
                pass

    async def setup(self, thing_class: str) -> None:
        """Wait for the GUI, then pick a thing class and turn "Protect labelled points" off."""
        st = await self.wait_for(lambda s: True, self.timeout_s)
        if st is None or not {"accept", "class", "protect"} <= set(self.uuids):
            raise RuntimeError(f"{self.name}: no status / GUI from the server ({self.closed_reason or 'timeout'})")
        await self.ws.send(encode(vm.GuiUpdateMessage(self.uuids["class"], {"value": thing_class})))
        await self.ws.send(encode(vm.GuiUpdateMessage(self.uuids["protect"], {"value": False})))

    def _error_in(self, st: dict) -> Optional[str]:
        msg = st.get("message", "")
        return msg if msg.startswith(("error:", "internal error")) else None

    async def click(self, target: np.ndarray) -> None:
        st0 = self.status
        seq0, t0 = st0["mask_seq"], time.perf_counter()
        d = target - CLICK_ORIGIN
        msg = vm.ScenePointerMessage(event_type="click", ray_origin=tuple(float(v) for v in CLICK_ORIGIN),
                                     ray_direction=tuple(float(v) for v in d / np.linalg.norm(d)),
                                     screen_pos=((0.5, 0.5),), modifier=None)
        self.stats.clicks += 1
        await self.ws.send(encode(msg))
        st = await self.wait_for(lambda s: s is not st0 and (s["mask_seq"] > seq0 or self._error_in(s)
                                                             or s["message"] == "no point under the click"),
                                 self.timeout_s)
        self._answer(st, t0, "click", lambda s: s["mask_seq"] > seq0)

    async def accept(self) -> None:
        st0 = self.status
        rev0, t0 = st0["revision"], time.perf_counter()
        self.stats.accepts += 1
        await self.ws.send(encode(vm.CommandTriggerMessage(self.uuids["accept"])))
        st = await self.wait_for(lambda s: s is not st0 and (
            (s["revision"] > rev0 and s["message"].startswith("labelled "))
            or self._error_in(s) or s["message"].startswith("nothing to accept")), self.timeout_s)
        self._answer(st, t0, "accept", lambda s: s["revision"] > rev0 and s["message"].startswith("labelled "))

    def _answer(self, st: Optional[dict], t0: float, what: str, ok) -> None:
        if st is None:
            if self.closed_reason is not None:
                self.stats.lost += 1  # drive() reports the drop
            else:
                self.stats.errors.append(f"{self.name}: {what}: no answer in {self.timeout_s:g} s")
            return
        err = self._error_in(st)
        if err:
            self.stats.errors.append(f"{self.name}: {what}: {err}")
            return
        ms = (st["t"] - t0) * 1000
        if what == "click":
            self.stats.answered += 1
            if ok(st):
                self.stats.click_ms.append(ms)
            else:
                self.stats.missed += 1
        elif ok(st):
            self.stats.acked += 1
            self.stats.ack_ms.append(ms)
            self.stats.points_changed += int(st["message"].split()[1])
        else:
            self.stats.nothing += 1


async def drive(tab: Tab, targets: np.ndarray, rate: float, seconds: float, seed: int, offset_s: float) -> None:
    """Tick at ``rate``, from ``offset_s`` on: the next action (4 clicks, then an accept) when the last one is answered."""
    rng = np.random.default_rng(seed)
    busy: Optional[asyncio.Task] = None
    n = 0
    start = time.perf_counter() + offset_s
    k = 0
    while True:
        tick = start + k / rate
        if tick >= start + seconds:
            break
        await asyncio.sleep(max(0.0, tick - time.perf_counter()))
        k += 1
        if tab.closed_reason is not None:
            break
        if busy is not None and not busy.done():
            tab.stats.skipped += 1
            continue
        if n % 5 == 4 and tab.status and tab.status["mask_points"] > 0:
            busy = asyncio.create_task(tab.accept())
        else:
            busy = asyncio.create_task(tab.click(targets[rng.integers(len(targets))]))
        n += 1
    if busy is not None:
        await busy  # its answer or its timeout
    if tab.closed_reason is not None:
        tab.stats.errors.append(f"{tab.name}: dropped: {tab.closed_reason}")


async def run_phase(port: int, clients: int, rate: float, seconds: float, targets: np.ndarray, thing_class: str,
                    timeout_s: float, seed: int) -> Stats:
    """Connect ``clients`` tabs, set them up, drive them for ``seconds``, close them; what they measured."""
    stats = Stats()
    tabs = [Tab(f"tab{k}", port, stats, timeout_s) for k in range(clients)]
    try:
        await asyncio.gather(*(t.connect() for t in tabs))
        await asyncio.gather(*(t.setup(thing_class) for t in tabs))
        await asyncio.sleep(1.0)  # the class and protect updates reach the server first
        stats.t_drive = time.perf_counter()
        # people do not click in step: tab k's ticks are k/clients of a period later
        await asyncio.gather(*(drive(t, targets, rate, seconds, seed + k, k / (clients * rate))
                               for k, t in enumerate(tabs)))
    finally:
        await asyncio.gather(*(t.close() for t in tabs), return_exceptions=True)
    return stats


async def wait_ready(port: int, timeout_s: float) -> dict:
    """Connect probe tabs until the first frame's status says stage "ready"."""
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end:
        tab = Tab("probe", port, Stats(), 30)
        await tab.connect()
        st = await tab.wait_for(lambda s: True, 30)
        await tab.close()
        if st is None:
            raise RuntimeError(f"probe tab got no status ({tab.closed_reason or 'timeout'})")
        if st["stage"] == "failed":
            raise RuntimeError(f"first frame failed: {st['preparation_error']}")
        if st["stage"] == "ready":
            return st
        await asyncio.sleep(5.0)
    raise RuntimeError(f"first frame not ready after {timeout_s:g} s")


# -- one tab floods, the others measure ---------------------------------------------------------------
@dataclass
class FloodStats:
    """What the flood phase measured."""

    sent: int = 0  # the flooder's clicks
    flood_s: float = 0.0  # how long sending them took
    drained_s: float = float("nan")  # from the last click sent to the flooder's status going quiet
    observers: Stats = field(default_factory=Stats)  # the other tabs' clicks meanwhile
    first_status_ms: list[float] = field(default_factory=list)  # tabs that connected meanwhile
    errors: list[str] = field(default_factory=list)


async def flood_clicks(tab: Tab, targets: np.ndarray, n: int, seed: int) -> float:
    """Send ``n`` clicks as fast as the socket takes them, waiting for nothing; seconds it took."""
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for _ in range(n):
        d = targets[rng.integers(len(targets))] - CLICK_ORIGIN
        await tab.ws.send(encode(vm.ScenePointerMessage(
            event_type="click", ray_origin=tuple(float(v) for v in CLICK_ORIGIN),
            ray_direction=tuple(float(v) for v in d / np.linalg.norm(d)), screen_pos=((0.5, 0.5),), modifier=None)))
    return time.perf_counter() - t0


async def run_flood(port: int, observers: int, clicks: int, rate: float, seconds: float, targets: np.ndarray,
                    thing_class: str, timeout_s: float, seed: int) -> FloodStats:
    """One tab floods while ``observers`` tabs click at ``rate`` for ``seconds`` and a tab connects every 2 s."""
    out = FloodStats()
    flooder = Tab("flooder", port, Stats(), timeout_s)
    tabs = [Tab(f"observer{k}", port, out.observers, timeout_s) for k in range(observers)]
    newcomers: list[Tab] = []

    async def newcomer(k: int) -> None:
        tab = Tab(f"new{k}", port, Stats(), timeout_s)
        newcomers.append(tab)
        t0 = time.perf_counter()
        await tab.connect()
        st = await tab.wait_for(lambda s: True, timeout_s)
        if st is None:
            out.errors.append(f"new{k}: no first status in {timeout_s:g} s")
            out.first_status_ms.append(timeout_s * 1000)
        else:
            out.first_status_ms.append((st["t"] - t0) * 1000)

    async def arrivals() -> None:
        jobs = []
        for k in range(int(seconds // 2)):
            await asyncio.sleep(2.0)
            jobs.append(asyncio.create_task(newcomer(k)))
        await asyncio.gather(*jobs)

    try:
        await asyncio.gather(*(t.connect() for t in [flooder, *tabs]))
        await asyncio.gather(*(t.setup(thing_class) for t in [flooder, *tabs]))
        await asyncio.sleep(1.0)
        out.observers.t_drive = time.perf_counter()
        out.sent = clicks
        flood = asyncio.create_task(flood_clicks(flooder, targets, clicks, seed))
        await asyncio.gather(arrivals(), *(drive(t, targets, rate, seconds, seed + k + 1, k / (max(1, observers) * rate))
                                           for k, t in enumerate(tabs)))
        out.flood_s = await flood
        t_last = time.perf_counter()
        quiet_since = time.perf_counter()  # the flooder's status stops changing: its queue is drained
        last = flooder.status
        while time.perf_counter() - quiet_since < 5.0 and time.perf_counter() - t_last < 600:
            await asyncio.sleep(0.25)
            if flooder.status is not last:
                last, quiet_since = flooder.status, time.perf_counter()
        out.drained_s = quiet_since - t_last
    finally:
        await asyncio.gather(*(t.close() for t in [flooder, *tabs, *newcomers]), return_exceptions=True)
    out.errors += out.observers.errors
    return out


async def run_churn(port: int, rounds: int, per_round: int, timeout_s: float, pid: int) -> list[int]:
    """``rounds`` of ``per_round`` tabs that connect, get their first status and leave; RSS (MiB) after each, idle."""
    rss = []
    for r in range(rounds):
        tabs = [Tab(f"churn{r}.{k}", port, Stats(), timeout_s) for k in range(per_round)]
        try:
            await asyncio.gather(*(t.connect() for t in tabs))
            got = await asyncio.gather(*(t.wait_for(lambda s: True, timeout_s) for t in tabs))
            if any(g is None for g in got):
                raise RuntimeError(f"churn round {r}: {sum(g is None for g in got)} tab(s) got no status")
        finally:
            await asyncio.gather(*(t.close() for t in tabs), return_exceptions=True)
        await asyncio.to_thread(wait_idle, pid, limit_s=60)
        rss.append(proc_status(pid)["VmRSS"])
    return rss


# -- the server process ---------------------------------------------------------------------------
def proc_status(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a process, in MiB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) // 1024
    return out


class MemorySampler:
    """VmRSS of a process every ``period_s`` in a thread: (perf_counter, MiB) pairs."""

    def __init__(self, pid: int, period_s: float = 0.5) -> None:
        self.pid, self.period_s = pid, period_s
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "MemorySampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while True:
            try:
                self.samples.append((time.perf_counter(), proc_status(self.pid)["VmRSS"]))
            except (OSError, KeyError):  # the server exited
                return
            if self._stop.wait(self.period_s):
                return

    def at(self, t: float) -> int:
        """RSS of the last sample at or before ``t`` (the first sample if none)."""
        k = max(0, int(np.searchsorted([x for x, _ in self.samples], t, side="right")) - 1)
        return self.samples[k][1]


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_idle(pid: int, *, busy_below: float = 0.15, limit_s: float = 180.0) -> None:
    """Wait until the server uses under ``busy_below`` of a core over a second (e.g. the next frame's prefetch is done)."""
    end = time.time() + limit_s
    while time.time() < end:
        c0 = cpu_seconds(pid)
        time.sleep(1.0)
        if cpu_seconds(pid) - c0 < busy_below:
            return


def start_server(data: Path, labels: Path, log, repo: Path = REPO) -> tuple[subprocess.Popen, int]:
    """``annotator serve DATA --port 0`` of checkout ``repo``, as its own process; (process, port from its URL)."""
    env = dict(os.environ)
    env.setdefault("ANNOTATOR_EMBEDDING_CACHE", "/tmp/load-emb")
    env["PYTHONPATH"] = str(repo)  # that checkout only
    proc = subprocess.Popen([sys.executable, "-m", "annotator", "serve", str(data), "--port", "0",
                             "--labels-dir", str(labels)], stdout=subprocess.PIPE, stderr=log, text=True, env=env,
                            cwd=repo)
    line = proc.stdout.readline()
    found = re.search(r"serving .* at http://[^:/]+:(\d+)", line)
    if not found:
        proc.kill()
        raise RuntimeError(f"server did not print its URL: {line.strip()!r} (log: {log.name})")
    return proc, int(found.group(1))


def click_targets(data: Path) -> np.ndarray:
    """(K, 3) points of the first frame a click may aim at: those owning a range-image pixel (visible)."""
    from annotator.io import open_dataset
    from annotator.prepared import PreparedScan

    prepared = PreparedScan(open_dataset(data).load(0))
    proj = prepared.projection
    return prepared.scan.points[proj.owner[proj.filled]].astype(np.float64)


def big_scan(data: Path, points: int, out: Path) -> Path:
    """A synthetic unorganised KITTI-style .bin of ``points`` points: the first frame's returns
    repeated, each copy turned about z and scaled by 0.9-1.1 (no such scan in ../shared/data)."""
    from annotator.io import open_dataset

    scan = open_dataset(data).load(0)
    v = scan.points[scan.valid].astype(np.float32)
    i = scan.intensity[scan.valid].astype(np.float32)
    rng = np.random.default_rng(0)
    copies = []
    for _ in range(-(-points // len(v))):
        a, k = rng.uniform(0, 2 * np.pi), rng.uniform(0.9, 1.1)
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32) * k
        copies.append(np.column_stack([v @ rot.T, i]))
    np.concatenate(copies)[:points].astype(np.float32).tofile(out)
    return out


def thing_option(tab_options: tuple[str, ...]) -> str:
    """The first class of the dropdown that has instances (serve's default ontology, rellis)."""
    from annotator.core.ontology import load_ontology

    ont = load_ontology("rellis")
    for opt in tab_options:
        if not ont.is_stuff(int(opt.split(" ", 1)[0])):
            return opt
    return tab_options[0]


async def class_options(port: int) -> tuple[str, ...]:
    """The options of the app's class dropdown, read by a probe tab."""
    tab = Tab("probe", port, Stats(), 30)
    await tab.connect()
    await tab.wait_for(lambda s: True, 30)
    await tab.close()
    return tab.class_options


# -- report ---------------------------------------------------------------------------------------
def pct(xs: list[float], q: float) -> float:
    """The q-th percentile, NaN when nothing was measured."""
    return float(np.percentile(xs, q)) if xs else float("nan")


def report(name: str, s: Stats, clients: int, seconds: float, mem: dict, sampler: MemorySampler) -> None:
    print(f"\n{name}: {clients} tab(s), {seconds:g} s")
    print(f"  clicks sent {s.clicks}, answered {s.answered} (no point hit {s.missed}), skipped ticks {s.skipped}")
    print(f"  accepts sent {s.accepts}, acknowledged {s.acked} (nothing to accept {s.nothing}), "
          f"points changed {s.points_changed} ({s.points_changed * 16 / 2**20:.1f} MiB of history at 16 B/point)")
    print(f"  errors {len(s.errors)} (actions lost with a dropped tab {s.lost}; "
          f"status lines that turned to an error message {s.error_lines})")
    for e in s.errors[:10]:
        print(f"    {e}")
    print(f"  click latency p50 {pct(s.click_ms, 50):.0f} ms, p95 {pct(s.click_ms, 95):.0f} ms "
          f"(max {max(s.click_ms, default=float('nan')):.0f})")
    print(f"  ack latency   p50 {pct(s.ack_ms, 50):.0f} ms, p95 {pct(s.ack_ms, 95):.0f} ms "
          f"(max {max(s.ack_ms, default=float('nan')):.0f})")
    print(f"  server RSS {mem['before']['VmRSS']} -> {mem['after']['VmRSS']} MiB, "
          f"peak (VmHWM) {mem['before']['VmHWM']} -> {mem['after']['VmHWM']} MiB "
          f"(+{mem['after']['VmHWM'] - mem['before']['VmHWM']} MiB)")
    if not sampler.samples:
        return
    marks = [sampler.at(s.t_drive + f * seconds) for f in (0, 0.25, 0.5, 0.75, 1.0)]
    print(f"  server RSS when the tabs were connected {marks[0]} MiB; at 25/50/75/100 % of the run "
          f"{'/'.join(str(m) for m in marks[1:])} MiB; sampled max {max(m for _, m in sampler.samples)} MiB")


def report_flood(f: FloodStats, observers: int) -> None:
    o = f.observers
    print(f"\nflood: one tab sent {f.sent} clicks in {f.flood_s:.1f} s without waiting; its last answer came "
          f"{f.drained_s:.1f} s after its last click")
    print(f"  {observers} other tab(s) meanwhile: clicks answered {o.answered} of {o.clicks}, latency p50 "
          f"{pct(o.click_ms, 50):.0f} ms, p95 {pct(o.click_ms, 95):.0f} ms (max {max(o.click_ms, default=float('nan')):.0f})")
    print(f"  tabs connecting meanwhile: {len(f.first_status_ms)}, first status after p50 {pct(f.first_status_ms, 50):.0f} ms, "
          f"max {max(f.first_status_ms, default=float('nan')):.0f} ms")
    print(f"  errors {len(f.errors)}")
    for e in f.errors[:10]:
        print(f"    {e}")


def bench_checkout(repo: Path, data: Path, args, tmp: Path, targets: np.ndarray) -> dict:
    """Every phase against a server of checkout ``repo``; what they measured, and whether all went well."""
    print(f"\n=== {repo} (git {_head(repo)}) ===")
    log = open(tmp / f"server-{repo.name}.log", "w")
    t0 = time.perf_counter()
    proc, port = start_server(data, tmp / f"labels-{repo.name}", log, repo)
    out: dict = {"ok": False}
    try:
        st = asyncio.run(wait_ready(port, 600))
        wait_idle(proc.pid)
        print(f"server pid {proc.pid} port {port}: {st['name']} ready after {time.perf_counter() - t0:.1f} s; "
              f"{len(targets)} click targets; log {log.name}")
        thing = thing_option(asyncio.run(class_options(port)))
        out["rss_start"] = proc_status(proc.pid)["VmRSS"]
        phases = []
        if args.baseline_seconds > 0:
            phases.append(("baseline", 1, args.baseline_seconds))
        phases += [("load" if r == 0 else f"load round {r + 1}", args.clients, args.seconds) for r in range(args.rounds)]
        results, errors = {}, []
        for k, (name, clients, seconds) in enumerate(phases):
            before, cpu0, own0 = proc_status(proc.pid), cpu_seconds(proc.pid), time.process_time()
            load0 = os.getloadavg()[0]
            with MemorySampler(proc.pid) as sampler:
                stats = asyncio.run(run_phase(port, clients, args.rate, seconds, targets, thing, args.timeout,
                                              args.seed + 100 * k))
            if proc.poll() is not None:
                stats.errors.append(f"server exited with code {proc.returncode}")
            mem = {"before": before, "after": proc_status(proc.pid) if proc.poll() is None else before}
            report(name, stats, clients, seconds, mem, sampler)
            if proc.poll() is None:
                print(f"  CPU: server {cpu_seconds(proc.pid) - cpu0:.1f} s, these simulated tabs "
                      f"{time.process_time() - own0:.1f} s; machine load average {load0:.1f} -> "
                      f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
            results[name] = stats
            errors += stats.errors
            out[f"{name}_rss_max"] = max((m for _, m in sampler.samples), default=0)
            out[f"{name}_hwm"] = mem["after"]["VmHWM"]
            wait_idle(proc.pid, limit_s=60)
            if proc.poll() is None:
                out[f"{name}_rss_idle"] = proc_status(proc.pid)["VmRSS"]
                print(f"  server RSS once the tabs had left and it was idle: {out[f'{name}_rss_idle']} MiB")
        out["phases"] = results
        if "baseline" in results:
            b, lo = results["baseline"], results["load"]
            print(f"\nratios {args.clients} tabs / 1 tab: click p50 {pct(lo.click_ms, 50) / pct(b.click_ms, 50):.2f}x, "
                  f"p95 {pct(lo.click_ms, 95) / pct(b.click_ms, 95):.2f}x; ack p50 "
                  f"{pct(lo.ack_ms, 50) / pct(b.ack_ms, 50):.2f}x, p95 {pct(lo.ack_ms, 95) / pct(b.ack_ms, 95):.2f}x")
        if args.flood:
            out["flood"] = asyncio.run(run_flood(port, args.observers, args.flood_clicks, args.rate / 2,
                                                 args.flood_seconds, targets, thing, args.timeout, args.seed + 7))
            report_flood(out["flood"], args.observers)
            errors += out["flood"].errors
            wait_idle(proc.pid, limit_s=120)
        if args.churn:
            out["churn"] = asyncio.run(run_churn(port, args.churn_rounds, args.churn_tabs, args.timeout, proc.pid))
            print(f"\nchurn: {args.churn_rounds} rounds of {args.churn_tabs} tabs connecting and leaving; server RSS "
                  f"after each, idle: {' '.join(str(m) for m in out['churn'])} MiB")
        print(f"accepted class {thing!r}, protect off; thing class: every accept a new instance")
        log.flush()
        out["tracebacks"] = (tmp / log.name).read_text(errors="replace").count("Traceback (most recent call last)")
        print(f"server log: {out['tracebacks']} tracebacks")
        out["errors"] = errors
        out["ok"] = not out["tracebacks"] and not errors
    finally:
        proc.terminate()
        try:
            rc = proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
        log.close()
        print(f"server stopped, exit code {rc}")
        out["ok"] = out["ok"] and rc == 0
    return out


def warm_up(repo: Path, data: Path, tmp: Path) -> None:
    """Serve once, until every frame a tab prefetches is encoded, and stop: each measured server then
    starts with the same warm SAM embedding cache (the first one would otherwise encode, and hold
    onnxruntime's encoder memory, the others not)."""
    with open(tmp / "warm-up.log", "w") as log:
        proc, port = start_server(data, tmp / "labels-warm-up", log, repo)
        try:
            asyncio.run(wait_ready(port, 600))
            wait_idle(proc.pid, limit_s=300)
        finally:
            proc.terminate()
            proc.wait(60)


def _head(repo: Path) -> str:
    found = subprocess.run(["git", "-C", str(repo), "log", "-1", "--format=%h"], capture_output=True, text=True)
    return found.stdout.strip() or "?"


def compare(repos: list[Path], outs: list[dict], args) -> None:
    """Side by side: each later checkout against the first, as ratios (later / first)."""
    def row(name: str, values: list[float], unit: str) -> None:
        cells = "  ".join(f"{v:10.0f}" for v in values)
        ratios = "  ".join(f"{v / values[0]:6.2f}x" if values[0] else "     -" for v in values[1:])
        print(f"  {name:42s} {cells} {unit:4s}  {ratios}")

    print(f"\n=== before/after ({' vs '.join(f'{r.name} {_head(r)}' for r in repos)}; ratio = later / first) ===")
    load = [o["phases"]["load"] for o in outs]
    row(f"load {args.clients} tabs: click p50", [pct(s.click_ms, 50) for s in load], "ms")
    row("load: click p95", [pct(s.click_ms, 95) for s in load], "ms")
    row("load: accept ack p50", [pct(s.ack_ms, 50) for s in load], "ms")
    row("load: accept ack p95", [pct(s.ack_ms, 95) for s in load], "ms")
    row("load: clicks answered", [s.answered for s in load], "")
    row("load: server RSS sampled max", [o["load_rss_max"] for o in outs], "MiB")
    row("load: server RSS idle after", [o["load_rss_idle"] for o in outs], "MiB")
    if args.flood:
        floods = [o["flood"] for o in outs]
        row("flood: other tabs' click p50", [pct(f.observers.click_ms, 50) for f in floods], "ms")
        row("flood: other tabs' click p95", [pct(f.observers.click_ms, 95) for f in floods], "ms")
        row("flood: new tab's first status, max", [max(f.first_status_ms, default=float("nan")) for f in floods], "ms")
        row("flood: flooder drained after", [f.drained_s * 1000 for f in floods], "ms")
    if args.churn:
        row("churn: RSS after the first round", [o["churn"][0] for o in outs], "MiB")
        row("churn: RSS after the last round", [o["churn"][-1] for o in outs], "MiB")
        row("churn: growth first -> last round", [o["churn"][-1] - o["churn"][0] for o in outs], "MiB")
    row("server log tracebacks", [o["tracebacks"] for o in outs], "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=10)
    ap.add_argument("--rate", type=float, default=5.0, help="actions per second per tab")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--baseline-seconds", type=float, default=10.0, help="the 1-tab baseline (0: none)")
    ap.add_argument("--data", type=Path, default=None, help="scan, folder or dataset (default: the 2-frame demo)")
    ap.add_argument("--points", type=int, default=0,
                    help="serve instead a synthetic unorganised scan of this many points made from the data's first frame")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds an answer may take before it is an error")
    ap.add_argument("--rounds", type=int, default=1,
                    help="load phases one after another, new tabs each (memory must not grow round on round)")
    ap.add_argument("--flood", action="store_true", help="the flood phase (one tab clicks without waiting)")
    ap.add_argument("--flood-clicks", type=int, default=300)
    ap.add_argument("--flood-seconds", type=float, default=40.0, help="how long the other tabs measure meanwhile")
    ap.add_argument("--observers", type=int, default=3, help="tabs that click at the usual pace during the flood")
    ap.add_argument("--churn", action="store_true", help="the churn phase (tabs connect and leave)")
    ap.add_argument("--churn-rounds", type=int, default=6)
    ap.add_argument("--churn-tabs", type=int, default=10)
    ap.add_argument("--repo", type=Path, action="append", default=[],
                    help="a checkout to serve (repeat: every phase runs against each, ratios to the first)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="load-bench-"))
    data = args.data
    if data is None:
        data = Path(tempfile.gettempdir()) / "load_demo_2"
        if not (data / "sequences" / "00" / "velodyne" / "000001.bin").exists():
            subprocess.run([sys.executable, "-m", "annotator", "demo-data", str(data), "--frames", "2"], check=True,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL)
    if args.points:
        data = big_scan(data, args.points, tmp / f"big{args.points}.bin")
    targets = click_targets(data)
    repos = [r.resolve() for r in args.repo] or [REPO]
    warm_up(repos[0], data, tmp)
    outs = [bench_checkout(repo, data, args, tmp, targets) for repo in repos]
    if len(repos) > 1 and all("phases" in o for o in outs):
        compare(repos, outs, args)
    if all(o["ok"] for o in outs):
        shutil.rmtree(tmp, ignore_errors=True)
        return 0
    print(f"errors: server logs and labels kept in {tmp}")
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
