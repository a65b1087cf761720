"""Embedding cache: a bounded in-memory LRU plus an optional, size-capped on-disk store.

Keys are strings the caller builds with :func:`make_key` from whatever decides the embedding:
image content hash, view geometry, model id. The cache never guesses.
"""

from __future__ import annotations

import hashlib
import io
import os
import threading
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Callable

import numpy as np

from annotator.core.atomic import atomic_write_bytes

from ._backend import Embedding

_FORMAT = 1
DEFAULT_DISK_MAX_BYTES = 2 << 30  # 2 GiB: ~500 SAM embeddings (~125 scans of four views)


def make_key(*parts: object) -> str:
    """A hex sha256 over ``parts``, each tagged by type and length so parts never run together.

    Parts may be ``bytes``, ``str``, ``int``, ``float``, ``bool``, ``None``, numpy arrays (dtype,
    shape and bytes are hashed) or tuples/lists of those.
    """
    digest = hashlib.sha256()

    def feed(part: object) -> None:
        if isinstance(part, (bytes, bytearray, memoryview)):
            tag, data = b"b", bytes(part)
        elif isinstance(part, str):
            tag, data = b"s", part.encode("utf-8")
        elif isinstance(part, (bool, int, float)) or part is None:
            tag, data = b"n", repr(part).encode()
        elif isinstance(part, np.ndarray):
            head = f"{part.dtype.str}{part.shape}".encode()
            digest.update(b"a" + len(head).to_bytes(8, "little") + head)
            tag, data = b"d", np.ascontiguousarray(part).tobytes()
        elif isinstance(part, (tuple, list)):
            digest.update(b"t" + len(part).to_bytes(8, "little"))
            for item in part:
                feed(item)
            return
        else:
            raise TypeError(f"make_key: cannot hash a {type(part).__name__}; pass bytes or str")
        digest.update(tag + len(data).to_bytes(8, "little") + data)

    for part in parts:
        feed(part)
    return digest.hexdigest()


class EmbeddingCache:
    """Thread-safe LRU of :class:`Embedding` objects, optionally backed by ``.npz`` files.

    Args:
        memory_items: how many embeddings to keep in memory (about 4 MiB each for SAM).
        disk_dir: folder for the persistent store; one ``<sha256(key)>.npz`` per entry (numpy
            ``.npy`` members: features and geometry), written atomically (temp + rename), so
            a crash never leaves a half entry. ``None`` keeps everything in memory only.
        disk_max_bytes: size cap of the folder's entries; beyond it the least recently used
            files go (down to 90 % of the cap). Reading an entry counts as a use.

    ``get_or_compute`` runs ``compute`` at most once per key even when several threads ask for
    the same key at the same time (the others wait for the result).
    """

    def __init__(self, memory_items: int = 8, *, disk_dir: str | Path | None = None,
                 disk_max_bytes: int = DEFAULT_DISK_MAX_BYTES) -> None:
        if memory_items < 0:
            raise ValueError(f"memory_items must be >= 0, got {memory_items}")
        if disk_max_bytes <= 0:
            raise ValueError(f"disk_max_bytes must be > 0, got {disk_max_bytes}")
        self.memory_items = memory_items
        self.disk_dir = Path(disk_dir).expanduser() if disk_dir is not None else None
        self.disk_max_bytes = int(disk_max_bytes)
        self._disk_bytes: int | None = None  # running total, counted from the folder on first write
        self._items: OrderedDict[str, Embedding] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[str, tuple[threading.Lock, int]] = {}
        self.hits = self.disk_hits = self.misses = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def __contains__(self, key: str) -> bool:
        with self._lock:
            if key in self._items:
                return True
        path = self._disk_path(key)
        return path is not None and path.exists()

    def get(self, key: str) -> Embedding | None:
        """The embedding for ``key`` from memory, else from disk (then kept in memory), else None."""
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return item
        item = self._load(key)
        with self._lock:
            if item is None:
                self.misses += 1
                return None
            self.disk_hits += 1
            self._remember(key, item)
        return item

    def put(self, key: str, embedding: Embedding) -> None:
        """Store ``embedding`` in memory and, with a ``disk_dir``, on disk."""
        with self._lock:
            self._remember(key, embedding)
        self._save(key, embedding)

    def get_or_compute(self, key: str, compute: Callable[[], Embedding]) -> Embedding:
        """``get(key)``, else ``compute()`` once, ``put`` it, and return it."""
        item = self.get(key)
        if item is not None:
            return item
        lock = self._acquire_key_lock(key)
        try:
            with lock:
                item = self.get(key)
                if item is None:
                    item = compute()
                    self.put(key, item)
                return item
        finally:
            self._release_key_lock(key)

    def discard(self, key: str) -> None:
        """Forget ``key`` in memory and on disk."""
        with self._lock:
            self._items.pop(key, None)
        path = self._disk_path(key)
        if path is not None:
            path.unlink(missing_ok=True)

    def clear(self, *, disk: bool = False) -> None:
        """Empty the memory LRU; with ``disk=True`` also delete the ``.npz`` files."""
        with self._lock:
            self._items.clear()
        if disk and self.disk_dir is not None and self.disk_dir.is_dir():
            for path in self.disk_dir.glob("*.npz"):
                path.unlink(missing_ok=True)

    # ------------------------------------------------------------------ internals
    def _remember(self, key: str, embedding: Embedding) -> None:
        if self.memory_items == 0:
            return
        self._items[key] = embedding
        self._items.move_to_end(key)
        while len(self._items) > self.memory_items:
            self._items.popitem(last=False)

    def _acquire_key_lock(self, key: str) -> threading.Lock:
        with self._lock:
            lock, users = self._key_locks.get(key, (threading.Lock(), 0))
            self._key_locks[key] = (lock, users + 1)
            return lock

    def _release_key_lock(self, key: str) -> None:
        with self._lock:
            lock, users = self._key_locks[key]
            if users <= 1:
                del self._key_locks[key]
            else:
                self._key_locks[key] = (lock, users - 1)

    def _disk_path(self, key: str) -> Path | None:
        if self.disk_dir is None:
            return None
        return self.disk_dir / f"{hashlib.sha256(key.encode('utf-8')).hexdigest()[:40]}.npz"

    def _save(self, key: str, embedding: Embedding) -> None:
        path = self._disk_path(key)
        if path is None:
            return
        buffer = io.BytesIO()
        np.savez(
            buffer,
            format=np.array(_FORMAT),
            key=np.array(key),
            features=np.ascontiguousarray(embedding.features, dtype=np.float32),
            original_size=np.array(embedding.original_size, np.int64),
            input_size=np.array(embedding.input_size, np.int64),
            model_id=np.array(embedding.model_id),
        )
        data = buffer.getvalue()
        atomic_write_bytes(path, data)
        with self._lock:
            if self._disk_bytes is None:
                self._disk_bytes = self._count_disk()
            else:
                self._disk_bytes += len(data)
            over = self._disk_bytes > self.disk_max_bytes
        if over:
            self._evict_disk(keep=path)

    def _entries(self) -> list[tuple[float, int, Path]]:
        """(last use, size, path) of the folder's entries, oldest first."""
        out = []
        for path in self.disk_dir.glob("*.npz"):  # type: ignore[union-attr]
            try:
                st = path.stat()
            except OSError:
                continue  # removed meanwhile (another process)
            out.append((st.st_mtime, st.st_size, path))
        return sorted(out)

    def _count_disk(self) -> int:
        return sum(size for _, size, _ in self._entries())

    def _evict_disk(self, *, keep: Path) -> None:
        """Delete least recently used entries until the folder is at 90 % of its cap."""
        entries = self._entries()  # listed afresh: other processes may share the folder
        total = sum(size for _, size, _ in entries)
        target = int(0.9 * self.disk_max_bytes)
        for _, size, path in entries:
            if total <= target:
                break
            if path == keep:
                continue
            path.unlink(missing_ok=True)
            total -= size
        with self._lock:
            self._disk_bytes = total

    def _load(self, key: str) -> Embedding | None:
        path = self._disk_path(key)
        if path is None or not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                if int(data["format"]) != _FORMAT or str(data["key"]) != key:
                    return None
                features = np.array(data["features"], dtype=np.float32)
                features.flags.writeable = False
                _touch(path)
                return Embedding(
                    features=features,
                    original_size=tuple(int(v) for v in data["original_size"]),
                    input_size=tuple(int(v) for v in data["input_size"]),
                    model_id=str(data["model_id"]),
                )
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            path.unlink(missing_ok=True)  # unreadable entry: drop it, it will be recomputed
            return None


def _touch(path: Path) -> None:
    """Mark an entry as just used (its mtime orders the disk eviction)."""
    try:
        os.utime(path)
    except OSError:
        pass
