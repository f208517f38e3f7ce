"""The transport seam: ``publish(key, payload)``, ``subscribe(keyexpr, callback)``, ``close()``.

* :class:`ZenohTransport` -- one zenoh session (peer mode by default, explicit endpoints,
  multicast scouting off).  Build its config with :func:`zenoh_config`.
* :class:`MemoryTransport` -- an in-process bus (a :class:`MemoryBus` shared by several
  transports) with zenoh's ``*`` / ``**`` matching, delivering synchronously; for unit tests.

A subscriber callback is ``callback(key: str, payload: bytes)``.  The transport never lets
an exception raised by a callback escape into its delivery thread: it is counted in
``transport.callback_errors`` (receivers built by the link count decode failures themselves
before the transport ever sees an exception).
"""

from __future__ import annotations

import json
import logging
import os
import threading
from typing import Any, Callable, Iterable, Mapping, Protocol

from .errors import ConfigError, TransportError
from .keys import matches

log = logging.getLogger(__name__)

Callback = Callable[[str, bytes], object]


class Subscription(Protocol):
    def close(self) -> None: ...


class Transport(Protocol):
    """What the link and the control plane need from a pub/sub transport."""

    name: str
    callback_errors: int

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, keyexpr: str, callback: Callback) -> Subscription: ...

    def close(self) -> None: ...


class _Guard:
    """Wraps a callback so that no exception escapes; counts them on the transport."""

    def __init__(self, owner: Any, callback: Callback) -> None:
        self.owner = owner
        self.callback = callback

    def __call__(self, key: str, payload: bytes) -> None:
        try:
            self.callback(key, payload)
        except Exception:  # a callback must never kill the delivery thread
            with self.owner._count_lock:
                self.owner.callback_errors += 1
            log.debug("subscriber callback failed on %s", key, exc_info=True)


# --------------------------------------------------------------------------- memory
class MemoryBus:
    """In-process broker shared by several MemoryTransports."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: list[tuple[str, "_MemorySub"]] = []

    def _deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = [s for expr, s in self._subs if s.active and matches(expr, key)]
        for sub in targets:
            sub.guard(key, payload)


class _MemorySub:
    def __init__(self, bus: MemoryBus, keyexpr: str, guard: _Guard) -> None:
        self.bus, self.keyexpr, self.guard, self.active = bus, keyexpr, guard, True

    def close(self) -> None:
        self.active = False
        with self.bus._lock:
            self.bus._subs = [(e, s) for e, s in self.bus._subs if s is not self]

    undeclare = close


class MemoryTransport:
    """Synchronous in-process transport (delivery happens inside ``publish``)."""

    def __init__(self, bus: MemoryBus | None = None, name: str = "memory") -> None:
        self.bus = bus if bus is not None else MemoryBus()
        self.name = name
        self.callback_errors = 0
        self.published = 0
        self._count_lock = threading.Lock()
        self._subs: list[_MemorySub] = []
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            raise TransportError("transport is closed")
        if "*" in key:
            raise TransportError(f"publish needs a concrete key, got {key!r}")
        self.published += 1
        self.bus._deliver(key, bytes(payload))

    def subscribe(self, keyexpr: str, callback: Callback) -> _MemorySub:
        if self.closed:
            raise TransportError("transport is closed")
        sub = _MemorySub(self.bus, keyexpr, _Guard(self, callback))
        with self.bus._lock:
            self.bus._subs.append((keyexpr, sub))
        self._subs.append(sub)
        return sub

    def declare_token(self, key: str) -> None:
        return None

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        self.closed = True

    def __enter__(self) -> "MemoryTransport":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- zenoh
#: where a run's router listens and everyone else connects unless told otherwise
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENDPOINT_ENV = "DRONETWIN_ENDPOINT"


def default_endpoint() -> str:
    """``$DRONETWIN_ENDPOINT`` if set (one setting for every process and tool on a machine
    shared with another run), else ``tcp/127.0.0.1:7447``."""
    return os.environ.get(ENDPOINT_ENV, "").strip() or DEFAULT_ENDPOINT


def _silent(conf: Any, path: str, default_value: str | None = None) -> bool:
    """True if ``conf`` (a zenoh.Config read from a user's file) does not set ``path``."""
    value = conf.get_json(path)
    return value == "null" or (default_value is not None and value == default_value)


def zenoh_config(listen: Iterable[str] = (), connect: Iterable[str] = (), mode: str | None = None,
                 overrides: Mapping[str, Any] | None = None, file: str | None = None, default_mode: str = "peer",
                 defaults: Mapping[str, Any] | None = None) -> Any:
    """A ``zenoh.Config`` from, in order of precedence: explicit arguments (``mode``, a
    non-empty ``listen`` / ``connect``, ``overrides``), the user's config ``file``, and the
    project's defaults (``default_mode``, multicast scouting off, no listen endpoint unless a
    router, then ``defaults``), each default applied only where the file is silent.

    ``overrides`` and ``defaults`` map a zenoh config path to a JSON value, inserted with
    ``insert_json5`` (as zenoh's own examples do with ``--cfg``), e.g.
    ``{"transport/auth/usrpwd/user": "twin"}``.
    """
    import zenoh

    for m in (mode, default_mode):
        if m is not None and m not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh mode must be peer, client or router, got {m!r}")
    try:
        if file:
            conf = zenoh.Config.from_file(file)
        else:
            conf = zenoh.Config()
        pristine = zenoh.Config()
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        elif _silent(conf, "mode"):
            conf.insert_json5("mode", json.dumps(default_mode))
        eff_mode = json.loads(conf.get_json("mode"))
        if _silent(conf, "scouting/multicast/enabled"):
            conf.insert_json5("scouting/multicast/enabled", "false")
        listen, connect = list(listen), list(connect)
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        elif _silent(conf, "listen/endpoints", pristine.get_json("listen/endpoints")) and eff_mode != "router":
            conf.insert_json5("listen/endpoints", "[]")
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        for path, value in (defaults or {}).items():
            if _silent(conf, path, pristine.get_json(path) if pristine.get_json(path) != "null" else None):
                conf.insert_json5(path, _json_text(value))
        for path, value in (overrides or {}).items():
            conf.insert_json5(path, _json_text(value))
    except ConfigError:
        raise
    except Exception as exc:  # zenoh reports config problems as ZError / ValueError
        where = f"{file}: " if file else ""
        raise ConfigError(f"zenoh config: {where}{short_error(exc)}") from None
    return conf


def _json_text(value: Any) -> str:
    return value if isinstance(value, str) and _is_json5(value) else json.dumps(value)


def parse_cfg(items: Iterable[str]) -> dict[str, str]:
    """``--cfg PATH:JSON`` items (zenoh's own convention) -> {path: json text}; ConfigError if malformed."""
    out: dict[str, str] = {}
    for item in items:
        path, sep, value = item.partition(":")
        if not sep or not path:
            raise ConfigError(f"--cfg expects PATH:JSON, got {item!r}")
        if not _is_json5(value):
            raise ConfigError(f"--cfg {path}: value is not JSON: {value!r}")
        out[path] = value
    return out


def effective(conf: Any, path: str) -> Any:
    """A value of a built config (decoded JSON; None where unset)."""
    return json.loads(conf.get_json(path))


def short_error(exc: BaseException) -> str:
    """zenoh's error text without the Rust source locations."""
    import re

    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", str(exc))
    match = re.search(r'msg: "(.*?)"', text)
    return match.group(1) if match else text


def _is_json5(text: str) -> bool:
    try:
        json.loads(text)
        return True
    except ValueError:
        return False


class _ZenohSub:
    def __init__(self, sub: Any) -> None:
        self._sub = sub
        self._closed = False
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._sub.undeclare()
        except Exception as exc:  # session may already be closed
            log.debug("undeclare failed: %s", exc)

    undeclare = close


class ZenohTransport:
    """A zenoh session behind the transport seam. Use as a context manager or call close()."""

    def __init__(self, config: Any = None, name: str = "zenoh", block: bool = True) -> None:
        """``block``: publishers wait when zenoh's queue is full instead of dropping, so that
        the only losses are the ones the faulty link makes."""
        import zenoh

        self._zenoh = zenoh
        self.name = name
        self.callback_errors = 0
        self.published = 0
        self._count_lock = threading.Lock()
        self._lock = threading.Lock()
        self._publishers: dict[str, Any] = {}
        self._subs: list[_ZenohSub] = []
        self._tokens: list[Any] = []
        self._pub_options = ({"congestion_control": zenoh.CongestionControl.BLOCK,
                              "reliability": zenoh.Reliability.RELIABLE} if block else {})
        conf = config if config is not None else zenoh_config()
        if isinstance(conf, Mapping):
            conf = zenoh.Config.from_json5(json.dumps(conf))
        try:
            self.session = zenoh.open(conf)
        except Exception as exc:  # zenoh.ZError
            raise TransportError(f"cannot open zenoh session: {short_error(exc)}") from None
        self.closed = False

    def zid(self) -> str:
        return str(self.session.zid())

    def publisher(self, key: str) -> Any:
        """The cached zenoh publisher of ``key`` (declared on first use)."""
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self.session.declare_publisher(key, **self._pub_options)
                    self._publishers[key] = pub
        return pub

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            raise TransportError("transport is closed")
        try:
            self.publisher(key).put(payload)
        except Exception as exc:  # zenoh.ZError
            raise TransportError(f"publish on {key!r} failed: {exc}") from None
        self.published += 1

    def has_subscribers(self, key: str) -> bool:
        """True once some subscriber matching ``key`` is known to this session."""
        return bool(self.publisher(key).matching_status.matching)

    def subscribe(self, keyexpr: str, callback: Callback) -> _ZenohSub:
        if self.closed:
            raise TransportError("transport is closed")
        guard = _Guard(self, callback)

        def on_sample(sample: Any) -> None:
            try:
                key, payload = str(sample.key_expr), sample.payload.to_bytes()
            except Exception:  # never escape into zenoh's thread
                with self._count_lock:
                    self.callback_errors += 1
                return
            guard(key, payload)

        try:
            sub = _ZenohSub(self.session.declare_subscriber(keyexpr, on_sample))
        except Exception as exc:  # zenoh.ZError
            raise TransportError(f"subscribe to {keyexpr!r} failed: {exc}") from None
        self._subs.append(sub)
        return sub

    def declare_token(self, key: str) -> Any:
        """Declare a liveliness token (released on close)."""
        token = self.session.liveliness().declare_token(key)
        self._tokens.append(token)
        return token

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        for token in self._tokens:
            try:
                token.undeclare()
            except Exception as exc:  # already gone
                log.debug("token undeclare failed: %s", exc)
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception as exc:
                log.debug("publisher undeclare failed: %s", exc)
        self._publishers.clear()
        self.session.close()

    def __enter__(self) -> "ZenohTransport":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
