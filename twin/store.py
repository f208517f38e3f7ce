"""The demonstrations store: every demonstration the twin received, durably.

An append-only file of length-prefixed msgpack records (``demos.bin``); each append is
flushed and fsync'd before it counts, so a ``kill -9`` loses nothing that was stored.  On
open, every complete record is reloaded; a torn last record (a crash mid-write) is cut off.
Records are deduplicated by ``(dbs, flight, world_seed)``.
"""

from __future__ import annotations

import os
import struct
import threading
from pathlib import Path

import msgpack

_LEN = struct.Struct(">I")


class DemoStore:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.records: list[dict] = []
        self._keys: set = set()
        self._load()
        self._fh = open(self.path, "ab")

    def _load(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        i, good = 0, 0
        while i + _LEN.size <= len(data):
            (n,) = _LEN.unpack_from(data, i)
            if i + _LEN.size + n > len(data):
                break
            try:
                rec = msgpack.unpackb(data[i + _LEN.size: i + _LEN.size + n], raw=False)
            except (msgpack.ExtraData, msgpack.FormatError, ValueError):
                break
            self._remember(rec)
            i += _LEN.size + n
            good = i
        if good < len(data):  # a torn tail from a crash: cut it so appends stay parseable
            with open(self.path, "r+b") as fh:
                fh.truncate(good)

    @staticmethod
    def key(rec: dict) -> tuple:
        return (rec.get("dbs"), rec.get("flight"), rec.get("world_seed"))

    def _remember(self, rec: dict) -> bool:
        k = self.key(rec)
        if k in self._keys:
            return False
        self._keys.add(k)
        self.records.append(rec)
        return True

    def append(self, rec: dict) -> bool:
        """Store one demonstration record; False if it was already stored."""
        with self._lock:
            if self.key(rec) in self._keys:
                return False
            body = msgpack.packb(rec, use_bin_type=True)
            self._fh.write(_LEN.pack(len(body)) + body)
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._remember(rec)
            return True

    def __len__(self) -> int:
        with self._lock:
            return len(self.records)

    def close(self) -> None:
        with self._lock:
            self._fh.close()
