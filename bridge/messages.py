"""Message schemas, the msgpack wire codec and the checks every received message passes.

Every message is a frozen dataclass.  On the wire it is ONE msgpack map whose entries
come in this order::

    v      int    schema version (SCHEMA_VERSION)
    kind   str    message kind, e.g. "actuation"
    seq    int    sequence number, per source, increasing
    t      float  scenario timestamp (scenario seconds) of the content
    src    str    sender identity (its role: physical, twin, operator)
    ...           the message's own fields, in declaration order
    kid    str    id of the key that made the tag ("" when unsigned)
    tag    bin    HMAC-SHA256 (32 bytes) of every byte before the tag value (empty when unsigned)
    crc    bin(4) CRC32 (zlib / IEEE) of every byte before the crc value, big-endian

Because ``crc`` is always the last entry and always a 4-byte ``bin 8`` value, the
payload ends with the 10 bytes ``a3 'c' 'r' 'c' c4 04 <crc32>`` and any client in any
language checks it as ``crc32(payload[:-4]) == uint32_be(payload[-4:])``; a signed
payload's tag is the 32 bytes before that, ``payload[-42:-10]``, and covers
``payload[:-42]`` (bridge.auth checks it).  A plain ``msgpack.unpackb(payload)`` yields a
dict of every field.  Floats are float64, integers are msgpack ints, lists are plain
arrays, byte strings are msgpack ``bin``.

Received bytes are hostile until checked: :func:`open_envelope` refuses oversized
payloads before parsing (:data:`MAX_PAYLOAD`, and msgpack's own container limits), then
the CRC, the schema (version, kind, exact field set and types); :meth:`Message.validate`
then checks values (finite numbers, sizes, and with :class:`Limits` the scenario's ranges:
node indices, dimensions, counts).  Each failure is a :class:`~bridge.errors.DecodeError`
subclass naming its cause, so a receiver counts it and drops the message.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
import zlib
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack

from .errors import ChecksumError, DecodeError, InvalidError, OversizeError, SchemaError
from .keys import MAX_FLEET

SCHEMA_VERSION = 2
CRC_TRAILER = b"\xa3crc\xc4\x04"
TAG_LEN = 32
TAG_HEAD = b"\xa3tag\xc4" + bytes([TAG_LEN])
_HEADER = ("v", "kind", "seq", "t", "src")
_ENVELOPE = ("kid", "tag", "crc")
#: no payload may be larger (a demonstration of 11 steps of 736 floats is about 80 KB)
MAX_PAYLOAD = 1 << 20
#: largest absolute integer any field may carry (msgpack allows 64 bits; JSON-safe here)
MAX_INT = 1 << 53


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


@dataclass(frozen=True)
class Limits:
    """The ranges a receiver holds messages to (None: not checked).  Built by the processes
    from their scenario (``physical.process.limits_of``); the bridge knows no scenario."""

    n_clusters: int | None = None
    """C: cluster indices 0..C-1, node and action indices 0..C (0 is the origin)."""
    n_users: int | None = None
    """U: user indices 0..U-1."""
    obs_dim: int | None = None
    """Length of a demonstration's observation vector."""
    n_stations: int | None = None
    """Wind stations 0..n-1."""
    n_dbs: int = MAX_FLEET
    """DBS ids 0..n-1 (default: the largest fleet a scenario may have)."""
    area_m: float | None = None
    """Side of the service area: positions within [-area, 2 area]."""
    max_list: int = 100_000
    """No list longer than this."""
    max_text: int = 256
    """No string longer than this."""
    max_abs_t: float = 1e12
    """Timestamps within +-this."""


def _require(cond: bool, cls: type, name: str, what: str) -> None:
    if not cond:
        raise InvalidError(f"{cls.kind}.{name}: {what}")


def _finite(v: Any) -> bool:
    return math.isfinite(v)


def _in(v: int, lo: int, hi: int | None) -> bool:
    return lo <= v and (hi is None or v < hi)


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

    def validate(self, limits: "Limits | None" = None) -> "Message":
        """Check every value of a decoded message; raise :class:`InvalidError` naming the
        field.  Always: finite numbers, integers within +-2**53, lists, strings and tables
        within their sizes; with ``limits`` also the kind's ranges (:meth:`_check`).
        Returns the message."""
        lim = limits if limits is not None else _NO_LIMITS
        cls = type(self)
        _require(type(self.seq) is int and 0 <= self.seq <= MAX_INT, cls, "seq", "out of range")
        _require(_finite(self.t) and abs(self.t) <= lim.max_abs_t, cls, "t", "not a finite time in range")
        _require(len(self.src) <= lim.max_text, cls, "src", "too long")
        for name, kind in cls._schema().items():
            if name in _HEADER:
                continue
            v = getattr(self, name)
            if kind == "float":
                _require(_finite(v), cls, name, "not finite")
            elif kind == "int":
                _require(-MAX_INT <= v <= MAX_INT, cls, name, "out of range")
            elif kind in ("str", "bytes"):
                _require(len(v) <= max(lim.max_text, 64), cls, name, "too long")
            elif kind == "list_float":
                _require(len(v) <= lim.max_list and all(map(_finite, v)), cls, name, "too long or not finite")
            elif kind == "list_int":
                _require(len(v) <= lim.max_list and all(-MAX_INT <= x <= MAX_INT for x in v), cls, name,
                         "too long or out of range")
            elif kind in ("list2_float", "list2_int"):
                _require(len(v) <= lim.max_list and sum(map(len, v)) <= 16 * lim.max_list, cls, name, "too large")
                if kind == "list2_float":
                    _require(all(all(map(_finite, row)) for row in v), cls, name, "not finite")
            elif kind == "dict":
                _require(_plain_size(v) <= 4096, cls, name, "too large")
        self._check(lim)
        return self

    def _check(self, lim: "Limits") -> None:
        """The kind's own ranges (override); fields are already of their types and finite."""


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

    def _check(self, lim: Limits) -> None:
        c = type(self)
        _require(_in(self.station, 0, lim.n_stations), c, "station", f"not a station index 0..{lim.n_stations}")
        if lim.area_m is not None:
            for name in ("x", "y"):
                _require(-lim.area_m <= getattr(self, name) <= 2 * lim.area_m, c, name, "outside the area")
        _require(abs(self.wind_u) <= 200 and abs(self.wind_v) <= 200, c, "wind", "faster than 200 m/s")
        _require(abs(self.t_local) <= lim.max_abs_t, c, "t_local", "out of range")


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

    def _check(self, lim: Limits) -> None:
        c = type(self)
        _require(_in(self.cluster, 0, lim.n_clusters), c, "cluster", "not a cluster index")
        n = len(self.users)
        _require(len(self.request_times) == n and len(self.sizes_bits) == n, c, "users",
                 "users, request_times and sizes_bits differ in length")
        _require(lim.n_users is None or n <= lim.n_users, c, "users", "more users than the scenario has")
        _require(all(_in(u, 0, lim.n_users) for u in self.users) and len(set(self.users)) == n, c, "users",
                 "not distinct user indices")
        _require(all(abs(x) <= lim.max_abs_t for x in self.request_times), c, "request_times", "out of range")
        _require(all(0 < b <= 1e15 for b in self.sizes_bits), c, "sizes_bits", "not in (0, 1e15]")
        _require(abs(self.t_local) <= lim.max_abs_t, c, "t_local", "out of range")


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

    def _check(self, lim: Limits) -> None:
        c, C = type(self), lim.n_clusters
        _require(_in(self.dbs, 0, lim.n_dbs), c, "dbs", "not a DBS id")
        _require(self.flight >= -(1 << 31), c, "flight", "out of range")
        _require(_in(self.step, 0, None if C is None else C + 2), c, "step", "not a step of a flight")
        _require(_in(self.node, 0, None if C is None else C + 1), c, "node", "not a node index (0 the origin)")
        if lim.area_m is not None:
            for name in ("x", "y"):
                _require(-lim.area_m <= getattr(self, name) <= 2 * lim.area_m, c, name, "outside the area")
        for name in ("energy_used_j", "energy_return_j"):
            _require(0 <= getattr(self, name) <= 1e12, c, name, "not an energy in [0, 1e12] J")
        _require(abs(self.t_decide) <= lim.max_abs_t, c, "t_decide", "out of range")
        if C is not None:
            _require(len(self.visited) == C and all(v in (0, 1) for v in self.visited), c, "visited",
                     f"not {C} flags 0/1")
            _require(len(self.served) == C and all(0 <= v <= (lim.n_users or 1e9) for v in self.served), c,
                     "served", f"not {C} counts in [0, users]")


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
    times: list[float] = field(default_factory=list)
    """Per decision, the flight-local time the DBS decided at."""
    energies: list[float] = field(default_factory=list)
    """Per decision, the energy it had used by then, J."""
    served: list[float] = field(default_factory=list)
    """Per decision, the users served at the visit it led to (0 for home)."""

    def _check(self, lim: Limits) -> None:
        c, C = type(self), lim.n_clusters
        _require(_in(self.dbs, 0, lim.n_dbs), c, "dbs", "not a DBS id")
        n = len(self.actions)
        _require(n >= 1 and len(self.observations) == n and len(self.masks) == n, c, "actions",
                 "observations, actions and masks differ in length (or are empty)")
        _require(all(len(x) in (0, n) for x in (self.times, self.energies, self.served)), c, "times",
                 "times, energies and served must have one entry per decision")
        _require(all(abs(x) <= lim.max_abs_t for x in self.times), c, "times", "out of range")
        _require(all(0 <= x <= 1e12 for x in self.energies), c, "energies", "not energies in [0, 1e12] J")
        _require(all(0 <= x <= (lim.n_users or 1e9) for x in self.served), c, "served", "not counts in [0, users]")
        if C is not None:
            _require(n <= C + 1, c, "actions", f"more than {C + 1} decisions")
            _require(all(_in(a, 0, C + 1) for a in self.actions), c, "actions", "not node indices")
            _require(all(_in(a, 0, C + 1) for a in self.nodes) and len(self.nodes) <= C + 2, c, "nodes",
                     "not node indices")
            _require(all(len(m) == C + 1 and all(x in (0, 1) for x in m) for m in self.masks), c, "masks",
                     f"not rows of {C + 1} flags 0/1")
            _require(all(m[a] == 1 for m, a in zip(self.masks, self.actions)), c, "actions",
                     "an action its mask forbids")
        if lim.obs_dim is not None:
            _require(all(len(o) == lim.obs_dim for o in self.observations), c, "observations",
                     f"not rows of {lim.obs_dim} values")
        _require(all(abs(x) <= 1e6 for o in self.observations for x in o), c, "observations", "out of range")


@register
@dataclass(frozen=True)
class Actuation(Message):
    """Next-hop command from the twin to a DBS (signed with the twin's key, like every message
    the twin sends)."""

    kind: ClassVar[str] = "actuation"
    dbs: int
    flight: int
    step: int
    next_node: int
    perception_t: float
    """Scenario time of the perception the decision was based on."""

    def _check(self, lim: Limits) -> None:
        c, C = type(self), lim.n_clusters
        _require(_in(self.dbs, 0, lim.n_dbs), c, "dbs", "not a DBS id")
        _require(_in(self.step, 0, None if C is None else C + 2), c, "step", "not a step of a flight")
        _require(_in(self.next_node, 0, None if C is None else C + 1), c, "next_node", "not a node index")
        _require(abs(self.perception_t) <= lim.max_abs_t, c, "perception_t", "out of range")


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

    def _check(self, lim: Limits) -> None:
        from .keys import DIRECTIONS, is_link

        c = type(self)
        _require(isinstance(self.link, str) and (is_link(self.link) or self.link == "control"), c, "link",
                 "not a link name")
        _require(self.action in ("set", "clear", "show", "stats"), c, "action", "not an action")
        # an unknown direction is answered by the agent with an error (an ack that says why)
        _require(len(self.spec) <= len(DIRECTIONS) + 2 and all(isinstance(v, dict) and len(v) <= 32
                                                                for v in self.spec.values()), c, "spec",
                 "not {direction: table}")
        _require(len(self.request_id) <= 64, c, "request_id", "too long")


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
    instance: str = ""
    """Random id of the master process; a new one means it restarted (its steps start over)."""

    def _check(self, lim: Limits) -> None:
        _check_counts(self, self.sent)
        _require(self.n >= 0, type(self), "n", "negative")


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

    def _check(self, lim: Limits) -> None:
        _check_counts(self, self.sent)
        _require(self.n >= 1, type(self), "n", "not a step")
        _require(self.next_due == -1.0 or abs(self.next_due) <= lim.max_abs_t, type(self), "next_due",
                 "out of range")


@register
@dataclass(frozen=True)
class Hello(Message):
    """A process announcing itself, signed, about once a wall second: what makes a peer count
    as present (a liveliness token alone can be held by anyone)."""

    kind: ClassVar[str] = "hello"
    role: str
    instance: str
    """Random id of the process (a new one: it restarted)."""
    clock: str
    """``lockstep`` or ``realtime``: a peer on the other clock reports the mismatch."""

    def _check(self, lim: Limits) -> None:
        c = type(self)
        _require(self.role in ("physical", "twin"), c, "role", "not a process role")
        _require(self.clock in ("lockstep", "realtime"), c, "clock", "not lockstep or realtime")
        _require(len(self.instance) <= 64, c, "instance", "too long")


def _check_counts(msg: Message, sent: dict) -> None:
    """A barrier message's per-link counts: at most 16 links, each an integer in [0, 2**40]."""
    _require(len(sent) <= 16 and all(isinstance(k, str) and len(k) <= 64 and type(v) is int and 0 <= v <= 1 << 40
                                     for k, v in sent.items()), type(msg), "sent", "not {link: count}")


def _plain_size(value: Any) -> int:
    """Number of entries in a plain dict/list tree (for the size check)."""
    if isinstance(value, dict):
        return len(value) + sum(_plain_size(v) for v in value.values())
    if isinstance(value, list):
        return len(value) + sum(_plain_size(v) for v in value)
    return 0


_NO_LIMITS = Limits()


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


def _body(msg: Message, kid: str, signed: bool) -> dict:
    names, getter, _ = _wire(type(msg))
    out: dict[str, Any] = {"v": msg.v, "kind": msg.kind}
    out.update(zip(names, getter(msg)))
    out["kid"] = kid
    out["tag"] = _TAG0 if signed else b""
    out["crc"] = _CRC0
    return out


_TAG0 = b"\x00" * TAG_LEN


def encode(msg: Message, key: Any = None) -> bytes:
    """Encode a message to wire bytes (msgpack map, then ``kid``, ``tag``, CRC32 trailer).

    ``key``: anything with ``kid`` (str) and ``tag(data) -> 32 bytes`` (a
    :class:`bridge.auth.SigningKey`): the tag covers every byte before the tag value.
    Without one the message goes unsigned (``kid`` "" and an empty ``tag``)."""
    if not isinstance(msg, Message) or msg.kind not in REGISTRY:
        raise TypeError(f"not a bridge message: {msg!r}")
    packed = bytearray(msgpack.packb(_body(msg, key.kid if key is not None else "", key is not None),
                                     use_bin_type=True))
    if key is not None:
        packed[-42:-10] = key.tag(bytes(packed[:-42]))
    packed[-4:] = zlib.crc32(packed[:-4]).to_bytes(4, "big")
    return bytes(packed)


def verify_checksum(data: bytes) -> None:
    """Raise ChecksumError unless ``data`` ends with a valid CRC32 trailer."""
    if len(data) < 16 or data[-10:-4] != CRC_TRAILER:
        raise ChecksumError("missing crc trailer")
    if zlib.crc32(data[:-4]) != int.from_bytes(data[-4:], "big"):
        raise ChecksumError("crc32 mismatch")


@dataclass(frozen=True)
class Envelope:
    """A decoded payload: the message, the key id and tag it came with, and the bytes the tag
    covers (``signed``; empty when unsigned).  :meth:`bridge.auth.KeyRing.verify` checks it."""

    msg: Message
    kid: str
    tag: bytes
    signed: bytes


# msgpack's own container limits: nothing bigger than the payload limit is even allocated
_UNPACK_LIMITS = dict(max_str_len=1 << 16, max_bin_len=1 << 10, max_array_len=1 << 17, max_map_len=1 << 12,
                      max_ext_len=0)


def open_envelope(data: bytes | bytearray | memoryview, max_size: int = MAX_PAYLOAD) -> Envelope:
    """Size, CRC and schema checks of wire bytes; raises OversizeError / ChecksumError /
    SchemaError (all DecodeError).  Authentication and :meth:`Message.validate` come after."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    if len(data) > max_size:
        raise OversizeError(f"{len(data)} bytes, more than {max_size}")
    data = bytes(data)
    verify_checksum(data)
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, **_UNPACK_LIMITS)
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
    kid, tag = obj.pop("kid", None), obj.pop("tag", None)
    if not isinstance(kid, str) or not isinstance(tag, bytes) or len(tag) not in (0, TAG_LEN):
        raise SchemaError(f"{cls.kind}: missing or malformed kid / tag")
    if tag and data[-48:-42] != TAG_HEAD:  # the tag must be the last entry before the crc
        raise SchemaError(f"{cls.kind}: the tag is not the last entry before the crc")
    del obj["v"], obj["kind"]
    msg = _fast_build(cls, obj)
    if msg is None:
        expected = set(cls._schema())
        if set(obj) != expected:
            missing, extra = sorted(expected - set(obj)), sorted(set(obj) - expected)
            raise SchemaError(f"{cls.kind}: missing fields {missing}, unknown fields {extra}")
        try:
            msg = cls(**obj)
        except (TypeError, ValueError) as exc:
            raise SchemaError(f"{cls.kind}: {exc}") from None
    return Envelope(msg, kid, tag, data[:-42] if tag else b"")


def decode(data: bytes | bytearray | memoryview) -> Message:
    """The message of wire bytes, unauthenticated and unvalidated (for tools that only show
    what passes; a receiver that acts on messages goes through :class:`bridge.auth.Gate`).
    Raises DecodeError."""
    return open_envelope(data).msg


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
        """A copy of ``msg`` with the header filled; its body, checked when ``msg`` was made,
        is taken as it is (what ``dataclasses.replace`` would check again, ten times slower)."""
        seq, self._next = self._next, self._next + 1
        out = object.__new__(type(msg))
        fields = out.__dict__
        fields.update(msg.__dict__)
        fields["seq"], fields["t"], fields["src"] = seq, float(self.clock.now() if t is None else t), self.src
        return out
