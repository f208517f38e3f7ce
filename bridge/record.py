"""Sessions recorded as MCAP files: the recorder, the reader, and what ``bridge inspect`` reports.

A recording holds every payload as zenoh delivered it, unchanged, one MCAP channel per key:

* channel ``topic``: the zenoh key (``dronetwin/<fleet>/dbs/0/telemetry``), ``message_encoding``
  ``msgpack`` (:data:`RAW_ENCODING`), metadata ``{"key": KEY, "kind": KIND}``;
* its schema: name ``dronetwin.v2.<kind>`` (:func:`schema_name`, the message kind the key
  carries, docs/protocol.md), encoding ``jsonschema``, data a JSON Schema of the msgpack map
  made from :data:`bridge.messages.REGISTRY` (:func:`message_schema`); a key outside the scheme
  has no schema (id 0);
* each message: ``log_time`` and ``publish_time`` the wall time the recorder received it (ns
  since the epoch), ``sequence`` its number on that channel (from 1), ``data`` the payload.
  Its scenario time is the payload's own ``t`` (the fourth header entry).

Derived channels in Foxglove's schemas (:mod:`bridge.derive`) sit beside them, with topics
that start with ``/``.  The file's metadata record ``dronetwin`` names the fleet, the key
expressions and the recorder.

Memory stays bounded: the writer holds at most one chunk (``chunk_size`` bytes, default
256 KiB) and the recorder flushes it to the file at least every ``flush_s`` wall seconds, so a
recorder killed with SIGKILL leaves a file that :func:`read` reads up to its last flushed
chunk.  Nothing a payload holds can make the recorder raise: a payload it cannot decode is
recorded raw all the same (``bridge inspect`` counts it as a decode error).
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field
from typing import IO, Any, Callable, Iterator

from . import keys
from .errors import BridgeError, ConfigError, DecodeError

RAW_ENCODING = "msgpack"
SCHEMA_PREFIX = "dronetwin.v2."
PROFILE = ""  # MCAP's profile field: none of the well-known ones (ros1, ros2) applies
METADATA = "dronetwin"

_JSON_TYPES = {
    "int": {"type": "integer"},
    "float": {"type": "number"},
    "str": {"type": "string"},
    "bytes": {"type": "string", "contentEncoding": "msgpack bin"},
    "dict": {"type": "object"},
    "list_int": {"type": "array", "items": {"type": "integer"}},
    "list_float": {"type": "array", "items": {"type": "number"}},
    "list2_int": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
    "list2_float": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
}


class RecordingError(ConfigError):
    """A recording that is missing or not an MCAP file (bad input); ``str()`` names the file."""

    reason = "recording"


def unwritable(path: str) -> str:
    """Why a recording cannot be made at ``path`` ("" if it can): the one check of ``bridge
    record --out`` and the processes' ``--record``."""
    import os

    d = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        return "is a directory"
    if not os.path.isdir(d):
        return f"no such directory {d}"
    if not os.access(d, os.W_OK):
        return f"directory {d} is not writable"
    return ""


def kind_of_key(key: str) -> str | None:
    """The message kind a key carries (``telemetry``, ``clock_tick`` ...), None outside the scheme."""
    try:
        part = keys.parse(key)
    except BridgeError:
        return None
    if "kind" in part:  # sensing/<kind>, backhaul/<kind>
        return part["kind"] if part["kind"] in keys.SENSOR_KINDS else None
    topic = part.get("topic")
    if "dbs" in part:
        return topic if topic in ("telemetry", "demo", "actuation") else None
    if "link" in part:
        return {"control": "link_control", "ack": "link_ack", "stats": "link_stats"}.get(topic)
    if "role" in part:
        return "hello" if key.split("/")[2] == "hello" else None
    return {"tick": "clock_tick", "ack": "clock_ack"}.get(topic or "")


def schema_name(kind: str) -> str:
    return SCHEMA_PREFIX + kind


def message_schema(kind: str) -> dict:
    """A JSON Schema of one kind's msgpack map: header, the kind's fields, trailer (in wire order)."""
    from .messages import REGISTRY, SCHEMA_VERSION

    cls = REGISTRY[kind]
    props: dict[str, Any] = {"v": {"const": SCHEMA_VERSION}, "kind": {"const": kind}}
    for name, k in cls._schema().items():
        props[name] = dict(_JSON_TYPES[k])
    props["kid"] = {"type": "string", "description": "id of the key that made tag; empty when unsigned"}
    props["tag"] = {"type": "string", "contentEncoding": "msgpack bin",
                    "description": "HMAC-SHA256 of every payload byte before the tag value (32 bytes, or empty)"}
    props["crc"] = {"type": "string", "contentEncoding": "msgpack bin",
                    "description": "CRC32 of every payload byte before the crc value, 4 bytes big-endian"}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": schema_name(kind),
            "description": (cls.__doc__ or "").strip().split("\n")[0] + " One msgpack map (docs/protocol.md).",
            "type": "object", "properties": props, "required": list(props), "additionalProperties": False}


def scenario_time(payload: bytes) -> float | None:
    """The payload's ``t`` if it decodes (CRC and schema), else None."""
    try:
        from .messages import decode

        return float(decode(payload).t)
    except (DecodeError, ValueError, TypeError):
        return None


# --------------------------------------------------------------------------- writing
class Recorder:
    """Writes payloads to an MCAP file as they come (thread-safe; ``add`` never raises on content).

    ``derive``: a :class:`bridge.derive.Deriver` whose Foxglove messages are written to the same
    file (None: raw channels only).  ``sink`` receives nothing else: the file is the only output.
    """

    def __init__(self, path: str, fleet: str = "*", keyexprs: tuple = (), chunk_size: int = 256 * 1024,
                 flush_s: float = 1.0, derive: Any = None, source: str = "bridge record") -> None:
        from mcap.writer import CompressionType, Writer

        self.path = path
        self._fh: IO[bytes] = open(path, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="dronetwin bridge.record (mcap-python)")
        self._w.add_metadata(METADATA, {"fleet": fleet, "keyexprs": " ".join(keyexprs), "source": source,
                                        "started_ns": str(time.time_ns()), "schema_version": "2"})
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.messages = 0
        self.derived = 0
        self.derive_errors = 0
        self._dirty = False
        self._closed = False
        self.derive = derive
        if derive is not None:
            derive.add_sink(self._write_derived)
        self._flush_s = flush_s
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="record-flush", daemon=True)
        self._flusher.start()

    # -- channels
    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._w.register_schema(name=name, encoding=encoding, data=data)
            self._schemas[name] = sid
        return sid

    def _raw_channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            kind = kind_of_key(key)
            sid = 0
            if kind is not None:
                sid = self._schema_id(schema_name(kind), "jsonschema",
                                      json.dumps(message_schema(kind), indent=1).encode())
            cid = self._w.register_channel(topic=key, message_encoding=RAW_ENCODING, schema_id=sid,
                                           metadata={"key": key, "kind": kind or ""})
            self._channels[key] = cid
        return cid

    def _write(self, cid: int, data: bytes, t_ns: int) -> None:
        seq = self._seq.get(cid, 0) + 1
        self._seq[cid] = seq
        self._w.add_message(channel_id=cid, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        self._dirty = True

    # -- input
    def add(self, key: str, payload: bytes, t_ns: int | None = None) -> None:
        """Record one payload received on ``key`` (now, or at ``t_ns``), then derive from it."""
        t_ns = time.time_ns() if t_ns is None else t_ns
        with self._lock:
            if self._closed:
                return
            self._write(self._raw_channel(key), bytes(payload), t_ns)
            self.counts[key] = self.counts.get(key, 0) + 1
            self.messages += 1
        if self.derive is not None:
            try:
                self.derive.feed(key, payload, t_ns)
            except Exception:  # a derivation bug must not lose the raw recording
                self.derive_errors += 1

    __call__ = add

    def _write_derived(self, topic: str, schema: Any, encoding: str, data: bytes, t_ns: int) -> None:
        with self._lock:
            if self._closed:
                return
            cid = self._channels.get(topic)
            if cid is None:
                sid = self._schema_id(schema.name, schema.encoding, bytes(schema.data))
                cid = self._w.register_channel(topic=topic, message_encoding=encoding, schema_id=sid)
                self._channels[topic] = cid
            self._write(cid, data, t_ns)
            self.derived += 1

    # -- flushing
    def flush(self) -> None:
        with self._lock:
            if not self._closed and self._dirty:
                self._w.flush()
                self._dirty = False

    def _flush_loop(self) -> None:
        while not self._stop.wait(self._flush_s):
            try:
                self.flush()
            except OSError:  # a full disk: the next flush or close says so
                pass

    def close(self) -> None:
        self._stop.set()
        self._flusher.join(5)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._w.finish()
            finally:
                self._fh.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Tap:
    """Subscribes a :class:`Recorder` (and/or a derived-channel view) to a fleet's keys on a transport.

    ``close()`` undeclares the subscriptions (before the transport closes) and closes the recorder."""

    def __init__(self, transport: Any, keyexprs: tuple | list, on_payload: Callable[[str, bytes], None]) -> None:
        self._subs = []
        try:
            for expr in keyexprs:
                self._subs.append(transport.subscribe(expr, on_payload))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs.clear()


# --------------------------------------------------------------------------- reading
@dataclass
class Entry:
    """One recorded message: its key (channel topic), receive time, data, channel's encoding."""

    key: str
    log_time: int
    data: bytes
    encoding: str
    sequence: int = 0

    @property
    def raw(self) -> bool:
        return self.encoding == RAW_ENCODING


@dataclass
class Reading:
    """What :func:`read` saw of a file besides its messages."""

    path: str
    messages: int = 0
    complete: bool = False  # the footer was there (the recorder closed the file)
    damage: str = ""  # a record that could not be read, other than the file ending early
    metadata: dict = field(default_factory=dict)


def _open(path: str) -> IO[bytes]:
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror}") from None
    head = fh.read(8)
    if head != b"\x89MCAP0\r\n":
        fh.close()
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    fh.seek(0)
    return fh


def read(path: str, reading: Reading | None = None) -> Iterator[Entry]:
    """Every message of a recording in file order.  A file that ends early (a recorder killed
    mid-write) yields what it holds up to its last whole record; a damaged record (bad CRC,
    garbage) ends the iteration too, with ``reading.damage`` saying where.  Raises
    :class:`RecordingError` only if the file is missing or not an MCAP file."""
    from mcap import records as R
    from mcap.exceptions import EndOfFile, McapError
    from mcap.stream_reader import StreamReader

    r = reading if reading is not None else Reading(path)
    fh = _open(path)
    channels: dict[int, R.Channel] = {}
    try:
        it = StreamReader(fh, validate_crcs=True, record_size_limit=64 << 20).records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except EndOfFile:
                break
            except (McapError, ValueError, KeyError, IndexError, OSError, EOFError, Exception) as exc:  # noqa: B014
                # zstd / lz4 raise their own errors on a damaged chunk
                r.damage = f"unreadable record after {r.messages} messages at byte {fh.tell()}: " \
                           f"{type(exc).__name__}: {str(exc)[:120]}"
                break
            if isinstance(rec, R.Channel):
                channels[rec.id] = rec
            elif isinstance(rec, R.Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    r.damage = f"message {r.messages + 1} on unknown channel {rec.channel_id}"
                    break
                r.messages += 1
                yield Entry(ch.topic, rec.log_time, bytes(rec.data), ch.message_encoding, rec.sequence)
            elif isinstance(rec, R.Metadata) and rec.name == METADATA:
                r.metadata = dict(rec.metadata)
            elif isinstance(rec, R.Footer):
                r.complete = True
    finally:
        fh.close()


def inspect(path: str) -> dict:
    """Per key: count, decode errors, receive-time span and largest gap, scenario-time span;
    and for the file: messages, span, whether it was closed, any damage."""
    from .messages import decode

    reading = Reading(path)
    per: dict[str, dict] = {}
    t0 = t1 = None
    for e in read(path, reading):
        row = per.get(e.key)
        if row is None:
            row = per[e.key] = {"key": e.key, "derived": not e.raw, "count": 0, "decode_errors": 0,
                                "first_ns": e.log_time, "last_ns": e.log_time, "max_gap_s": 0.0,
                                "t_min": None, "t_max": None}
        row["count"] += 1
        row["max_gap_s"] = max(row["max_gap_s"], (e.log_time - row["last_ns"]) / 1e9)
        row["last_ns"] = e.log_time
        t0 = e.log_time if t0 is None else min(t0, e.log_time)
        t1 = e.log_time if t1 is None else max(t1, e.log_time)
        if e.raw:
            try:
                t = float(decode(e.data).t)
            except DecodeError:
                row["decode_errors"] += 1
                continue
            if math.isfinite(t):
                row["t_min"] = t if row["t_min"] is None else min(row["t_min"], t)
                row["t_max"] = t if row["t_max"] is None else max(row["t_max"], t)
    for row in per.values():
        row["first_s"] = round((row.pop("first_ns") - t0) / 1e9, 6)
        row["last_s"] = round((row.pop("last_ns") - t0) / 1e9, 6)
        row["max_gap_s"] = round(row["max_gap_s"], 6)
    rows = sorted(per.values(), key=lambda r: (r["derived"], r["key"]))
    return {"file": path, "messages": reading.messages, "complete": reading.complete, "damage": reading.damage,
            "fleet": reading.metadata.get("fleet", ""), "span_s": 0.0 if t0 is None else round((t1 - t0) / 1e9, 6),
            "decode_errors": sum(r["decode_errors"] for r in rows), "keys": rows}


def format_inspect(report: dict) -> str:
    """The one table of ``bridge inspect``."""
    def f(v: Any) -> str:
        return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)

    head = ("key", "count", "decode_errors", "first_s", "last_s", "max_gap_s", "t_min", "t_max")
    width = max([len(head[0])] + [len(r["key"]) for r in report["keys"]])
    lines = [f"{head[0]:<{width}} " + " ".join(f"{h:>13}" for h in head[1:])]
    for r in report["keys"]:
        lines.append(f"{r['key']:<{width}} " + " ".join(f"{f(r[h]):>13}" for h in head[1:]))
    state = "closed" if report["complete"] else "not closed (recorder stopped): read up to its last chunk"
    lines.append(f"{report['messages']} messages over {report['span_s']:.3f} s, {report['decode_errors']} decode "
                 f"error(s), fleet {report['fleet'] or '-'}; file {state}"
                 + (f"; DAMAGED: {report['damage']}" if report["damage"] else ""))
    lines.append("(times: first_s/last_s/max_gap_s receive time, s from the first message; t_min/t_max scenario "
                 "time; keys starting with / are derived Foxglove channels)")
    return "\n".join(lines)


class SessionTap:
    """What ``twin`` / ``physical`` ``--record FILE`` and ``--view PORT`` run: every payload on the
    fleet's keys that the process's own session sees (its own puts and what reaches it), recorded
    to ``record`` and/or derived (authenticated with the process's ``keyring``) to a Foxglove
    websocket server on ``view`` (a port on 127.0.0.1).  ``close()`` before the transport closes."""

    def __init__(self, transport: Any, fleet: str, record: str | None = None, view: int | None = None,
                 sites: Any = None, keyring: Any = None, limits: Any = None, source: str = "",
                 view_host: str = "127.0.0.1") -> None:
        from .derive import Deriver, View

        self.recorder = self.view = self.tap = None
        derive = Deriver(fleet, sites=sites, keyring=keyring, limits=limits)
        try:
            if view is not None:
                self.view = View(view, host=view_host, name=f"dronetwin {source} {fleet}".strip())
                derive.add_sink(self.view)
            if record is not None:
                self.recorder = Recorder(record, fleet=fleet, keyexprs=(keys.all_keys(fleet),), derive=derive,
                                         source=source)
                sink: Callable[[str, bytes], None] = self.recorder.add
            else:
                sink = lambda key, payload: derive.feed(key, payload, time.time_ns())  # noqa: E731
            self.tap = Tap(transport, [keys.all_keys(fleet)], sink)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self.tap is not None:
            self.tap.close()
        if self.recorder is not None:
            self.recorder.close()
        if self.view is not None:
            self.view.close()
