"""The demonstrations store: every authenticated demonstration the twin received, durably.

An append-only file (``demos.bin``): the 8-byte magic ``DTDEMO2\\n``, then records of
``length (4 bytes, big-endian) | CRC32 of the body (4 bytes, big-endian) | body`` (a msgpack
map; the twin's is :func:`twin.learner.demo_record`: ``dbs flight world_seed obs actions masks
times energies served seed``).  Each append is flushed and fsync'd before it counts, so a
``kill -9`` loses nothing that was stored.  docs/protocol.md ("The demonstrations store") is the
format's reference, for a reader written without this code.

A store never loses good data.  On open, every record whose length, CRC and content check
out is reloaded; a damaged stretch (a flipped byte, a torn last record after a crash, bytes of
another file) is skipped by resynchronising at the next position where a whole valid record
starts, so the intact records after it are kept.  The damaged bytes are moved aside, never
deleted (``demos.bin.damaged-<time>``, with a ``.json`` of where each stretch was), the file is
rewritten with the good records (atomically), and one warning line says what happened.  A
file of the earlier format (records without CRCs, no magic) is read the same way, converted,
and kept as ``demos.bin.v1``.

Records are deduplicated by ``(dbs, flight, world_seed)``; only demonstrations that passed the
twin's authentication and validation are ever appended, so a forger cannot take a key first.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
import zlib
from pathlib import Path
from typing import Any, Callable

import msgpack

MAGIC = b"DTDEMO2\n"
_HEAD = struct.Struct(">II")
_LEN = struct.Struct(">I")
#: no record is larger (a demonstration is tens of KB)
MAX_RECORD = 8 << 20


def _accept_any(rec: dict) -> bool:
    return True


class DemoStore:
    """``DemoStore(path, check=None, warn=print)``: ``check(record) -> bool`` tells a sound record
    (e.g. of the scenario's observation width); a record it refuses is treated as damaged.
    ``warn(line)`` gets the one-line report of a repair."""

    def __init__(self, path: str | Path, check: Callable[[dict], bool] | None = None,
                 warn: Callable[[str], None] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._check = check or _accept_any
        self._warn = warn or (lambda line: None)
        self._lock = threading.Lock()
        self.records: list[dict] = []
        self._keys: set = set()
        self.repaired: dict[str, Any] | None = None
        self._load()
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fh = open(self.path, "ab")
        if new:
            self._fh.write(MAGIC)
            self._sync()

    # ------------------------------------------------------------------ reading
    def _record_at(self, data: bytes, i: int, legacy: bool) -> tuple[dict, int] | None:
        """The record starting at ``i`` and the offset after it, if a whole sound one is there."""
        if legacy:
            if i + _LEN.size > len(data):
                return None
            (n,) = _LEN.unpack_from(data, i)
            start, crc = i + _LEN.size, None
        else:
            if i + _HEAD.size > len(data):
                return None
            n, crc = _HEAD.unpack_from(data, i)
            start = i + _HEAD.size
        if n > MAX_RECORD or start + n > len(data):
            return None
        body = data[start:start + n]
        if crc is not None and zlib.crc32(body) != crc:
            return None
        try:
            rec = msgpack.unpackb(body, raw=False)
        except Exception:  # msgpack raises many kinds on garbage
            return None
        if not isinstance(rec, dict) or not self._sound(rec):
            return None
        return rec, start + n

    def _sound(self, rec: dict) -> bool:
        try:
            return bool(self._check(rec))
        except Exception:  # a record the check cannot even read is not sound
            return False

    def _load(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        legacy = not data.startswith(MAGIC)
        i = 0 if legacy else len(MAGIC)
        good: list[dict] = []
        damaged: list[tuple[int, int]] = []
        while i < len(data):
            got = self._record_at(data, i, legacy)
            if got is not None:
                good.append(got[0])
                i = got[1]
                continue
            j = i + 1  # resynchronise: the next offset where a whole sound record starts
            while j < len(data) and self._record_at(data, j, legacy) is None:
                j += 1
            damaged.append((i, j))
            i = j
        for rec in good:
            self._remember(rec)
        converted = legacy and bool(data)
        if converted:  # the earlier format: keep the original, never overwrite a kept one
            aside = self.path.with_name(self.path.name + ".v1")
            if not aside.exists():
                with open(aside, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
        if damaged:
            self._move_aside(data, damaged, len(good), legacy)
        if converted or damaged:
            self._rewrite(self.records)
        if converted:
            self._warn(f"twin: {self.path}: converted to the checksummed format ({len(good)} records; the original "
                       f"kept as {self.path.name}.v1)")

    def _rewrite(self, records: list[dict]) -> None:
        """Write ``records`` as a new file (magic, CRC'd records) and rename it over the store."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as fh:
            fh.write(MAGIC)
            for rec in records:
                fh.write(self._frame(rec))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)

    def _move_aside(self, data: bytes, spans: list[tuple[int, int]], kept: int, legacy: bool) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        aside = self.path.with_name(f"{self.path.name}.damaged-{stamp}")
        n = 0
        while aside.exists():
            n += 1
            aside = self.path.with_name(f"{self.path.name}.damaged-{stamp}-{n}")
        with open(aside, "wb") as fh:
            for a, b in spans:
                fh.write(data[a:b])
            fh.flush()
            os.fsync(fh.fileno())
        index = {"file": self.path.name, "size": len(data), "format": "v1" if legacy else "v2",
                 "spans": [[a, b] for a, b in spans], "records_kept": kept}
        aside.with_name(aside.name + ".json").write_text(json.dumps(index, indent=1))
        total = sum(b - a for a, b in spans)
        self.repaired = {"spans": len(spans), "bytes": total, "kept": kept, "aside": str(aside)}
        self._warn(f"twin: {self.path}: {len(spans)} damaged stretch(es), {total} bytes, moved to {aside} "
                   f"(offsets in {aside.name}.json); {kept} intact records kept")

    # ------------------------------------------------------------------ writing
    @staticmethod
    def _frame(rec: dict) -> bytes:
        body = msgpack.packb(rec, use_bin_type=True)
        return _HEAD.pack(len(body), zlib.crc32(body)) + body

    def _sync(self) -> None:
        self._fh.flush()
        os.fsync(self._fh.fileno())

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
            self._fh.write(self._frame(rec))
            self._sync()
            self._remember(rec)
            return True

    def __len__(self) -> int:
        with self._lock:
            return len(self.records)

    def close(self) -> None:
        with self._lock:
            self._fh.close()
