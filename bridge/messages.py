"""Message schemas and the msgpack wire codec.

Every message is a frozen dataclass.  On the wire it is ONE msgpack map whose entries
come in this order::

    v      int    schema version (SCHEMA_VERSION)
    kind   str    message kind, e.g. "actuation"
    seq    int    sequence number, per source, increasing
    t      float  scenario timestamp (scenario seconds) of the content
    src    str    sender identity (endpoint name)
    ...           the message's own fields, in declaration order
    crc    bin(4) CRC32 (zlib / IEEE) of every byte before the crc value, big-endian

Because ``crc`` is always the last entry and always a 4-byte ``bin 8`` value, the
payload ends with the 10 bytes ``a3 'c' 'r' 'c' c4 04 <crc32>`` and any client in any
language checks it as ``crc32(payload[:-4]) == uint32_be(payload[-4:])``.  A plain
``msgpack.unpackb(payload)`` yields a dict of every field.  Floats are float64, integers
are msgpack ints, lists are plain arrays, byte strings are msgpack ``bin``.
"""

from __future__ import annotations

import dataclasses
import numbers
import typing
import zlib
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack

from .errors import ChecksumError, DecodeError, SchemaError

SCHEMA_VERSION = 1
CRC_TRAILER = b"\xa3crc\xc4\x04"
_HEADER = ("v", "kind", "seq", "t", "src")


# --------------------------------------------------------------------------- coercion
def _as_float(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"field {name!r} must be a number, got {type(value).__name__}")
    return float(value)


def _as_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"field {name!r} must be an integer, got {type(value).__name__}")
    return int(value)


def _as_list(value: Any, name: str) -> list:
    if isinstance(value, (str, bytes, bytearray, dict)) or not hasattr(value, "__iter__"):
        raise TypeError(f"field {name!r} must be a list, got {type(value).__name__}")
    return list(value)


def _check_plain(value: Any, name: str, depth: int = 0) -> Any:
    """Check a dict/list tree holds only msgpack-plain values; returns a plain copy."""
    if depth > 8:
        raise TypeError(f"field {name!r} is nested too deeply")
    if value is None or isinstance(value, (bool, str, bytes)):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"field {name!r} has a non-string key {k!r}")
            out[k] = _check_plain(v, f"{name}.{k}", depth + 1)
        return out
    if isinstance(value, (list, tuple)):
        return [_check_plain(v, name, depth + 1) for v in value]
    raise TypeError(f"field {name!r} holds an unsupported {type(value).__name__}")


def _coerce(kind: str, value: Any, name: str) -> Any:
    tp = type(value)
    if kind == "float":
        if tp is float:
            return value
        if tp is int:
            return float(value)
        return _as_float(value, name)
    if kind == "int":
        if tp is int:
            return value
        return _as_int(value, name)
    if kind == "str":
        if not isinstance(value, str):
            raise TypeError(f"field {name!r} must be a string, got {type(value).__name__}")
        return value
    if kind == "bytes":
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise TypeError(f"field {name!r} must be bytes, got {type(value).__name__}")
        return bytes(value)
    if kind == "dict":
        if not isinstance(value, dict):
            raise TypeError(f"field {name!r} must be a mapping, got {type(value).__name__}")
        return _check_plain(value, name)
    if kind == "list_int":
        if tp is list and all(type(v) is int for v in value):
            return list(value)
        return [_as_int(v, name) for v in _as_list(value, name)]
    if kind == "list_float":
        if tp is list and all(type(v) is float for v in value):
            return list(value)
        return [_as_float(v, name) for v in _as_list(value, name)]
    if kind == "list2_float":
        return [[_as_float(v, name) for v in _as_list(row, name)] for row in _as_list(value, name)]
    if kind == "list2_int":
        return [[_as_int(v, name) for v in _as_list(row, name)] for row in _as_list(value, name)]
    raise AssertionError(kind)


def _kind_of(tp: Any) -> str:
    simple = {float: "float", int: "int", str: "str", bytes: "bytes", dict: "dict"}
    if tp in simple:
        return simple[tp]
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is dict:
        return "dict"
    if origin is list and args == (int,):
        return "list_int"
    if origin is list and args == (float,):
        return "list_float"
    if origin is list and typing.get_origin(args[0]) is list and typing.get_args(args[0]) == (float,):
        return "list2_float"
    if origin is list and typing.get_origin(args[0]) is list and typing.get_args(args[0]) == (int,):
        return "list2_int"
    raise TypeError(f"unsupported field type {tp!r}")


# --------------------------------------------------------------------------- schemas
REGISTRY: dict[str, type["Message"]] = {}


@dataclass(frozen=True, kw_only=True)
class Message:
    """Common header. ``v`` and ``kind`` are class constants written on the wire."""

    seq: int = 0
    """Sequence number, increasing per source (see :class:`Stamper`)."""
    t: float = 0.0
    """Scenario timestamp of the content, scenario seconds."""
    src: str = ""
    """Sender identity, e.g. ``physical`` or ``twin``."""

    kind: ClassVar[str] = ""
    v: ClassVar[int] = SCHEMA_VERSION
    _fields: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        setter = object.__setattr__
        for name, kind in self._schema().items():
            setter(self, name, _coerce(kind, getattr(self, name), name))

    @classmethod
    def _schema(cls) -> dict[str, str]:
        cached = cls.__dict__.get("_schema_cache")
        if cached is None:
            hints = typing.get_type_hints(cls)
            cached = {f.name: _kind_of(hints[f.name]) for f in dataclasses.fields(cls)}
            cls._schema_cache = cached
        return cached

    @classmethod
    def body_fields(cls) -> list[str]:
        """The message's own fields (no header), in wire order."""
        return [n for n in cls._schema() if n not in _HEADER]

    @classmethod
    def float_fields(cls) -> list[str]:
        """Fields value noise can apply to (float, list of floats, list of lists of floats)."""
        return [n for n, k in cls._schema().items() if k in ("float", "list_float", "list2_float") and n != "t"]


def register(cls: type[Message]) -> type[Message]:
    if not cls.kind or cls.kind in REGISTRY:
        raise AssertionError(f"bad or duplicate message kind {cls.kind!r}")
    REGISTRY[cls.kind] = cls
    return cls


@register
@dataclass(frozen=True)
class WindReport(Message):
    """A wind station's measurement at scenario time ``t``."""

    kind: ClassVar[str] = "wind"
    station: int
    x: float
    y: float
    wind_u: float
    """East component, m/s."""
    wind_v: float
    """North component, m/s."""
    flight: int = 0
    """The flight (world realisation) the report belongs to."""
    t_local: float = 0.0
    """Measurement time in the flight's local scenario time (0 at launch)."""


@register
@dataclass(frozen=True)
class RequestReport(Message):
    """Announcement of user requests in a cluster (parallel lists, one entry per user)."""

    kind: ClassVar[str] = "requests"
    cluster: int
    users: list[int]
    request_times: list[float]
    """Flight-local scenario seconds at which each user's request starts."""
    sizes_bits: list[float]
    flight: int = 0
    """The flight (world realisation) the announcement belongs to."""
    t_local: float = 0.0
    """Announcement time in the flight's local scenario time (0 at launch)."""


@register
@dataclass(frozen=True)
class Telemetry(Message):
    """DBS state after a step."""

    kind: ClassVar[str] = "telemetry"
    dbs: int
    flight: int
    step: int
    node: int
    """Current node (cluster index; 0 is the origin by convention of the physical model)."""
    x: float
    y: float
    energy_used_j: float
    energy_return_j: float
    """Energy the DBS needs to fly home from here, J."""
    t_decide: float = 0.0
    """Flight-local time of the decision this telemetry asks for (launch: 0; else the
    departure from the current cluster); energy_used_j is the energy at that time."""
    visited: list[int] = field(default_factory=list)
    """Per cluster, 1 if already visited."""
    served: list[float] = field(default_factory=list)
    """Per cluster, users served there so far."""


@register
@dataclass(frozen=True)
class Demonstration(Message):
    """One completed flight, used as an expert demonstration."""

    kind: ClassVar[str] = "demo"
    dbs: int
    flight: int
    world_seed: int
    nodes: list[int]
    observations: list[list[float]]
    actions: list[int]
    masks: list[list[int]] = field(default_factory=list)
    """Per decision, the action mask (1 allowed) over (home, cluster 1..C)."""


@register
@dataclass(frozen=True)
class Actuation(Message):
    """Next-hop command from the twin to a DBS; ``tag`` is HMAC-SHA256 (see bridge.auth)."""

    kind: ClassVar[str] = "actuation"
    dbs: int
    flight: int
    step: int
    next_node: int
    perception_t: float
    """Scenario time of the perception the decision was based on."""
    tag: bytes = b""
    """32-byte HMAC-SHA256 tag; empty when unsigned. Always the last body field."""


@register
@dataclass(frozen=True)
class LinkControl(Message):
    """A control-plane request for link ``link``.

    ``action``: ``set`` (spec = {direction: LinkSpec mapping}), ``clear`` (restore each
    endpoint's baseline; spec = {direction: {}} selects directions), ``show`` (ack with
    the current spec), ``stats`` (publish counters on the stats key).
    """

    kind: ClassVar[str] = "link_control"
    link: str
    spec: dict
    action: str = "set"
    request_id: str = ""


@register
@dataclass(frozen=True)
class LinkAck(Message):
    """An endpoint's acknowledgement of a control message, with the spec now in force."""

    kind: ClassVar[str] = "link_ack"
    link: str
    endpoint: str
    spec_hash: str
    spec: dict = field(default_factory=dict)
    direction: str = ""
    request_id: str = ""
    error: str = ""
    """Non-empty when the endpoint rejected the control message (the old spec stays)."""


@register
@dataclass(frozen=True)
class LinkStats(Message):
    """An endpoint's link counters (see FaultyLink.stats)."""

    kind: ClassVar[str] = "link_stats"
    link: str
    endpoint: str
    counters: dict
    request_id: str = ""


# --------------------------------------------------------------------------- codec
_WIRE: dict[type, tuple[tuple[str, ...], Any, tuple[tuple[str, str], ...]]] = {}
_CRC0 = b"\x00\x00\x00\x00"


# the lockstep barrier's messages (bridge.lockstep)
@register
@dataclass(frozen=True)
class ClockTick(Message):
    """Master -> follower: step ``n`` is at scenario time ``t``; ``sent`` counts payloads the
    master has transmitted so far per ``link/direction``."""

    kind: ClassVar[str] = "clock_tick"
    n: int
    sent: dict


@register
@dataclass(frozen=True)
class ClockAck(Message):
    """Follower -> master: step ``n`` handled; ``sent`` as in the tick; ``next_due`` the
    follower's next scheduled delivery (-1: none)."""

    kind: ClassVar[str] = "clock_ack"
    n: int
    endpoint: str
    sent: dict
    next_due: float = -1.0
    instance: str = ""
    """Random id of the follower process; a new one means it restarted (counts start over)."""


def _wire(cls: type) -> tuple[tuple[str, ...], Any, tuple[tuple[str, str], ...]]:
    """(wire field names after v/kind, getter of their values, (name, kind) pairs) of a class."""
    entry = _WIRE.get(cls)
    if entry is None:
        import operator

        names = ("seq", "t", "src", *cls.body_fields())
        schema = cls._schema()
        entry = (names, operator.attrgetter(*names), tuple((n, schema[n]) for n in names))
        _WIRE[cls] = entry
    return entry


def _body(msg: Message) -> dict:
    names, getter, _ = _wire(type(msg))
    out: dict[str, Any] = {"v": msg.v, "kind": msg.kind}
    out.update(zip(names, getter(msg)))
    out["crc"] = _CRC0
    return out


def encode(msg: Message) -> bytes:
    """Encode a message to wire bytes (msgpack map + CRC32 trailer)."""
    if not isinstance(msg, Message) or msg.kind not in REGISTRY:
        raise TypeError(f"not a bridge message: {msg!r}")
    packed = bytearray(msgpack.packb(_body(msg), use_bin_type=True))
    packed[-4:] = zlib.crc32(packed[:-4]).to_bytes(4, "big")
    return bytes(packed)


def verify_checksum(data: bytes) -> None:
    """Raise ChecksumError unless ``data`` ends with a valid CRC32 trailer."""
    if len(data) < 16 or data[-10:-4] != CRC_TRAILER:
        raise ChecksumError("missing crc trailer")
    if zlib.crc32(data[:-4]) != int.from_bytes(data[-4:], "big"):
        raise ChecksumError("crc32 mismatch")


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Decode wire bytes; raises ChecksumError / SchemaError (both DecodeError)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    verify_checksum(data)
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises many types (ValueError, FormatError, ExtraData, ...)
        raise SchemaError(f"invalid msgpack: {exc}") from None
    if not isinstance(obj, dict):
        raise SchemaError("payload is not a map")
    obj.pop("crc", None)
    if obj.get("v") != SCHEMA_VERSION:
        raise SchemaError(f"unsupported schema version {obj.get('v')!r}")
    cls = REGISTRY.get(obj.get("kind")) if isinstance(obj.get("kind"), str) else None
    if cls is None:
        raise SchemaError(f"unknown message kind {obj.get('kind')!r}")
    del obj["v"], obj["kind"]
    fast = _fast_build(cls, obj)
    if fast is not None:
        return fast
    expected = set(cls._schema())
    if set(obj) != expected:
        missing, extra = sorted(expected - set(obj)), sorted(set(obj) - expected)
        raise SchemaError(f"{cls.kind}: missing fields {missing}, unknown fields {extra}")
    try:
        return cls(**obj)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"{cls.kind}: {exc}") from None


def _fast_build(cls: type, obj: dict) -> Message | None:
    """Build without the dataclass __init__ when every field is present with its exact type."""
    names, _, kinds = _wire(cls)
    if len(obj) != len(names):
        return None
    for name, kind in kinds:
        if name not in obj:
            return None
        v = obj[name]
        tp = type(v)
        if kind == "float":
            if tp is int:
                obj[name] = float(v)
            elif tp is not float:
                return None
        elif kind == "int":
            if tp is not int:
                return None
        elif kind == "str":
            if tp is not str:
                return None
        elif kind == "bytes":
            if tp is not bytes:
                return None
        elif kind == "list_int":
            if tp is not list or not all(type(x) is int for x in v):
                return None
        elif kind == "list_float":
            if tp is not list or not all(type(x) is float for x in v):
                return None
        else:  # dict and nested lists: the full path validates them
            return None
    msg = object.__new__(cls)
    msg.__dict__.update(obj)
    return msg


def to_dict(msg: Message) -> dict:
    """Plain dict of a message (header first, bytes as hex) for printing / JSON."""
    out: dict[str, Any] = {"v": msg.v, "kind": msg.kind, "seq": msg.seq, "t": msg.t, "src": msg.src}
    for name in msg.body_fields():
        value = getattr(msg, name)
        out[name] = value.hex() if isinstance(value, bytes) else value
    return out


class Stamper:
    """Fills the header (``seq``, ``t``, ``src``) of outgoing messages for one source.

    >>> stamp = Stamper("twin", clock)      # doctest: +SKIP
    >>> msg = stamp(Actuation(dbs=0, flight=1, step=2, next_node=3, perception_t=4.0))  # doctest: +SKIP
    """

    def __init__(self, src: str, clock: Any, start: int = 1) -> None:
        self.src = src
        self.clock = clock
        self._next = start

    def __call__(self, msg: Message, t: float | None = None) -> Message:
        seq, self._next = self._next, self._next + 1
        return dataclasses.replace(msg, seq=seq, t=self.clock.now() if t is None else float(t), src=self.src)
