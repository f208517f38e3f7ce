"""Authentication of every message, per sender role, and the one receive path that checks it.

Keys.  Each sender role has its own 32-byte HMAC-SHA256 key, named by its key id (``kid``):

==========  ====================================================  ===============================
kid         signs (sender)                                        checked by
==========  ====================================================  ===============================
physical    telemetry, demonstrations, backhaul reports, clock     the twin
            ticks, hello, its link acks and stats (physical)
sensing     sensor reports on the `sensing` link (physical)        the physical process (onboard)
twin        actuations, clock acks, hello, its acks and stats      the physical process
operator    link control (``bridge fault ...``)                    both processes
==========  ====================================================  ===============================

A message's header ``src`` must be the role owning the key (``sensing`` belongs to
``physical``).  A receiver holds the keys of the roles it hears from: HMAC keys are
symmetric, so a host holding a key could make that role's messages (the twin's host could
make physical's messages to itself, not the `sensing` reports nor the operator's commands
unless it holds those keys); the keys directory (:func:`new_keys`, ``bridge keys new DIR``)
lets each host get only the files it needs (docs/protocol.md).  A single secret (the
scenario's ``live.auth_key_env`` / ``live.auth_key_file``) derives every role's key from it:
simpler, and every holder then holds every role.

On the wire (bridge.messages): ``kid`` and ``tag`` are the last entries before ``crc``, and
``tag = HMAC-SHA256(key[kid], payload[:-42]) == payload[-42:-10]``: any client checks it
without re-encoding.

:class:`Gate` is the one decode-authenticate-validate-count path every receiver uses (the
faulty link, the control plane, the lockstep barrier, presence): size, CRC and schema
(:func:`bridge.messages.open_envelope`), the tag of an accepted key id, ``src`` against the
key, :meth:`~bridge.messages.Message.validate` with the receiver's :class:`Limits`, and a
replay window per source (a sequence number seen before, or older than the window, is
refused).  Every refusal is counted by cause and never raised into the transport.

:class:`ActuationRules` adds the actuation's freshness rules on top (a sequence number newer
than the last accepted one from the same ``(src, dbs)``, a timestamp within ``max_age``).
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import os
import secrets
import threading
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from .errors import (AuthError, ConfigError, DecodeError, InvalidError, ReplayError, StaleError, UnknownKeyError,
                     UnsignedError, WrongSourceError, BadTagError)
from .messages import TAG_LEN, Actuation, Envelope, Limits, Message, open_envelope

MIN_KEY_LEN = 16
#: key id -> the role (header ``src``) it belongs to
KEY_ROLES = {"physical": "physical", "sensing": "physical", "twin": "twin", "operator": "operator"}
KIDS = tuple(KEY_ROLES)
#: the legacy name of a single-secret key file in a keys directory
KEY_FILE = "fleet.key"
#: a receiver's window of sequence numbers per source (replays and network duplicates)
REPLAY_WINDOW = 1 << 16


# --------------------------------------------------------------------------- key material
def _parse_secret(raw: bytes, where: str) -> bytes:
    raw = raw.strip()
    if raw.startswith(b"hex:"):
        try:
            raw = bytes.fromhex(raw[4:].decode())
        except ValueError:
            raise ConfigError(f"{where}: invalid hex key") from None
    if len(raw) < MIN_KEY_LEN:
        raise ConfigError(f"{where}: key must be at least {MIN_KEY_LEN} bytes, got {len(raw)}")
    return raw


def load_key(path: str | None = None, env: str | None = None) -> bytes:
    """Read a key from a file (whitespace stripped) or an environment variable.

    A value starting with ``hex:`` is hex-decoded. At least 16 bytes are required.
    """
    if bool(path) == bool(env):
        raise ConfigError("auth: give exactly one of key_file or key_env")
    if path:
        try:
            with open(path, "rb") as fh:
                raw = fh.read()
        except OSError as exc:
            raise ConfigError(f"auth.key_file: cannot read {path!r}: {exc.strerror}") from None
        return _parse_secret(raw, "auth.key_file")
    value = os.environ.get(env)
    if value is None:
        raise ConfigError(f"auth.key_env: environment variable {env!r} is not set")
    return _parse_secret(value.encode(), "auth.key_env")


def derive(secret: bytes, kid: str) -> bytes:
    """A role's key derived from a single secret (HMAC-SHA256 of the key id)."""
    return hmac.new(secret, b"dronetwin-key:" + kid.encode(), hashlib.sha256).digest()


class SigningKey:
    """One role's key: ``kid`` and ``tag(data)`` (what :func:`bridge.messages.encode` needs)."""

    __slots__ = ("kid", "_secret")

    def __init__(self, kid: str, secret: bytes) -> None:
        if kid not in KEY_ROLES:
            raise ConfigError(f"unknown key id {kid!r} (one of {', '.join(KIDS)})")
        if len(secret) < MIN_KEY_LEN:
            raise ConfigError(f"auth: key must be at least {MIN_KEY_LEN} bytes")
        self.kid, self._secret = kid, bytes(secret)

    def tag(self, data: bytes) -> bytes:
        return hmac.new(self._secret, data, hashlib.sha256).digest()

    def __repr__(self) -> str:  # never the secret
        return f"SigningKey({self.kid!r})"


class KeyRing:
    """The keys a process holds, by key id."""

    def __init__(self, keys: Mapping[str, bytes], source: str = "keys") -> None:
        self._keys = {kid: SigningKey(kid, secret) for kid, secret in keys.items()}
        self.source = source

    @classmethod
    def from_secret(cls, secret: bytes, source: str = "a single secret") -> "KeyRing":
        """Every role's key derived from one secret."""
        return cls({kid: derive(secret, kid) for kid in KIDS}, source)

    @classmethod
    def from_dir(cls, keys_dir: str | os.PathLike) -> "KeyRing":
        """The ``<kid>.key`` files of a keys directory (or its legacy single ``fleet.key``)."""
        d = Path(keys_dir)
        if not d.is_dir():
            raise ConfigError(f"{d}: not a keys directory (make one with `bridge keys new {d}`)")
        found = {kid: load_key(path=str(d / f"{kid}.key")) for kid in KIDS if (d / f"{kid}.key").is_file()}
        if found:
            return cls(found, str(d))
        if (d / KEY_FILE).is_file():
            return cls.from_secret(load_key(path=str(d / KEY_FILE)), str(d / KEY_FILE))
        raise ConfigError(f"{d}: no key files ({', '.join(k + '.key' for k in KIDS)}); make them with "
                          f"`bridge keys new {d}`")

    def __contains__(self, kid: str) -> bool:
        return kid in self._keys

    def kids(self) -> tuple[str, ...]:
        return tuple(self._keys)

    def require(self, kids: Iterable[str]) -> "KeyRing":
        """Raise ConfigError naming the first missing key file; returns self."""
        for kid in kids:
            if kid not in self._keys:
                raise ConfigError(f"{self.source}: no {kid}.key (this process needs "
                                  f"{', '.join(k + '.key' for k in kids)})")
        return self

    def signer(self, kid: str) -> SigningKey:
        key = self._keys.get(kid)
        if key is None:
            raise ConfigError(f"{self.source}: no {kid}.key to sign with")
        return key

    def verify(self, env: Envelope, accept: Iterable[str]) -> None:
        """Raise the AuthError that refuses ``env``: unsigned, a key id outside ``accept`` or not
        held, a tag that does not match, a ``src`` that is not the key's role."""
        if not env.tag:
            raise UnsignedError(f"{env.msg.kind}: unsigned")
        if env.kid not in accept or env.kid not in self._keys:
            raise UnknownKeyError(f"{env.msg.kind}: key id {env.kid!r} not accepted here")
        if not hmac.compare_digest(self._keys[env.kid].tag(env.signed), env.tag):
            raise BadTagError(f"{env.msg.kind}: bad tag")
        if env.msg.src != KEY_ROLES[env.kid]:
            raise WrongSourceError(f"{env.msg.kind}: src {env.msg.src!r} signed with the {env.kid} key")


def key_file_in(keys_dir: str | os.PathLike, kid: str = "physical") -> Path:
    """One role's key file in a keys directory made by :func:`new_keys`."""
    return Path(keys_dir) / f"{kid}.key"


def new_keys(keys_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Create a keys directory (mode 0700) with a fresh random 32-byte key per role
    (``<kid>.key``, ``hex:...``, mode 0600, never readable by others, even for a moment).
    Refuses to replace existing keys unless ``overwrite``.  Returns the directory."""
    d = Path(keys_dir)
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    there = [kid for kid in KIDS if key_file_in(d, kid).exists()] + ([KEY_FILE] if (d / KEY_FILE).exists() else [])
    if there and not overwrite:
        raise ConfigError(f"{d}: keys are already there ({', '.join(there)}; remove them, or pass --force)")
    for kid in KIDS:
        path = key_file_in(d, kid)
        tmp = d / (path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, ("hex:" + secrets.token_hex(32) + "\n").encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    if (d / KEY_FILE).exists():
        (d / KEY_FILE).unlink()
    return d


# --------------------------------------------------------------------------- the receive path
class _Window:
    """Sequence numbers seen from one source: the highest, and the last REPLAY_WINDOW."""

    __slots__ = ("high", "seen", "order")

    def __init__(self) -> None:
        self.high = -1
        self.seen: set[int] = set()
        self.order: collections.deque = collections.deque()

    def admit(self, seq: int) -> bool:
        """Record ``seq``; False if it was seen, or is too old to tell (a replay)."""
        if seq in self.seen or seq <= self.high - REPLAY_WINDOW:
            return False
        self.seen.add(seq)
        self.order.append(seq)
        if len(self.order) > REPLAY_WINDOW:
            self.seen.discard(self.order.popleft())
        self.high = max(self.high, seq)
        return True


class Gate:
    """Checks received payloads and counts every refusal by cause.

    ``keys``: the receiver's KeyRing (None: authentication off, for unit tests and tools that
    only look); ``limits``: the ranges :meth:`Message.validate` holds messages to; ``replay``:
    refuse a sequence number seen before from the same source.  ``counters`` (a Counter, shared
    with the owner's other counts if given) gets ``received``, ``rejected_<cause>`` for each
    cause (``oversize``, ``checksum``, ``schema``, ``unsigned``, ``unknown_key``, ``bad_tag``,
    ``wrong_source``, ``invalid``, ``replay``) and ``accepted``."""

    CAUSES = ("oversize", "checksum", "schema", "unsigned", "unknown_key", "bad_tag", "wrong_source", "invalid",
              "replay")

    def __init__(self, keys: KeyRing | None = None, limits: Limits | None = None, replay: bool = True,
                 counters: collections.Counter | None = None, lock: Any = None) -> None:
        self.keys, self.limits, self.replay = keys, limits, replay
        self.counters = counters if counters is not None else collections.Counter()
        self._lock = lock if lock is not None else threading.Lock()
        self._windows: dict[str, _Window] = {}

    def open(self, payload: bytes, accept: Iterable[str] | None = None,
             unsigned_ok: Callable[[Message], bool] | None = None,
             rule: Callable[[Message], bool] | None = None) -> Message | None:
        """The message, if ``payload`` passes every check for key ids ``accept``; else None
        (counted).  ``accept`` None: any key this gate's ring holds.  ``unsigned_ok(msg)``: an
        unsigned message for which it is true passes without a tag (a tag, if there, must
        still be right).  ``rule(msg)``: the key expression's own rule (e.g. a fleet's DBS id
        must be its key's); false is refused as ``invalid``."""
        try:
            env = open_envelope(payload)
            if self.keys is not None and not (not env.tag and unsigned_ok is not None and unsigned_ok(env.msg)):
                self.keys.verify(env, self.keys.kids() if accept is None else accept)
            msg = env.msg.validate(self.limits)
            if rule is not None and not rule(msg):
                raise InvalidError(f"{msg.kind}: not allowed on this key")
        except (DecodeError, AuthError) as exc:
            self.count_refusal(exc.reason)
            return None
        if self.replay:
            with self._lock:
                window = self._windows.get(msg.src)
                if window is None:
                    window = self._windows[msg.src] = _Window()
                fresh = window.admit(msg.seq)
            if not fresh:
                self.count_refusal("replay")
                return None
        with self._lock:
            self.counters["received"] += 1
            self.counters["accepted"] += 1
        return msg

    def count_refusal(self, cause: str) -> None:
        with self._lock:
            self.counters["received"] += 1
            self.counters["rejected_" + cause] += 1

    def rejected(self) -> dict[str, int]:
        """Refusals by cause (zeros included)."""
        with self._lock:
            return {c: int(self.counters.get("rejected_" + c, 0)) for c in self.CAUSES}

    def reset(self, src: str | None = None) -> None:
        """Forget the replay window of ``src`` (or all): a restarted sender's numbers start over."""
        with self._lock:
            if src is None:
                self._windows.clear()
            else:
                self._windows.pop(src, None)


class ActuationRules:
    """The actuation's freshness rules after the gate: a sequence number newer than the last
    accepted one from the same ``(src, dbs)`` (``replay``), a timestamp within ``max_age``
    scenario seconds of the receiver's clock (``stale``).  Counts ``accepted``, ``replay``,
    ``stale``; :meth:`stats` adds the gate's authentication refusals on the actuation key."""

    def __init__(self, clock: Any, max_age: float = 5.0, gate: Gate | None = None) -> None:
        self.clock = clock
        self.max_age = float(max_age)
        self.gate = gate
        self._last: dict[tuple[str, int], int] = {}
        self._lock = threading.Lock()
        self.counters: collections.Counter = collections.Counter()

    def check(self, msg: Actuation) -> Actuation:
        try:
            age = self.clock.now() - msg.t
            if not -self.max_age <= age <= self.max_age:
                raise StaleError(f"timestamp {msg.t} is {age:.3f} s from now (max {self.max_age})")
            ident = (msg.src, msg.dbs)
            with self._lock:
                last = self._last.get(ident)
                if last is not None and msg.seq <= last:
                    raise ReplayError(f"seq {msg.seq} not newer than {last} from {msg.src!r}")
                self._last[ident] = msg.seq
                self.counters["accepted"] += 1
        except AuthError as exc:
            with self._lock:
                self.counters[exc.reason] += 1
            raise
        return msg

    def accept(self, msg: Actuation) -> bool:
        try:
            self.check(msg)
        except AuthError:
            return False
        return True

    def guard(self, callback: Callable[[str, Actuation], object]) -> Callable[[str, Message], None]:
        """Wrap a link callback so only fresh, new actuations reach it."""

        def guarded(key: str, msg: Message) -> None:
            if isinstance(msg, Actuation) and self.accept(msg):
                callback(key, msg)

        return guarded

    def stats(self) -> dict[str, int]:
        with self._lock:
            out = {k: int(self.counters.get(k, 0)) for k in ("accepted", "replay", "stale")}
        if self.gate is not None:
            rej = self.gate.rejected()
            out["bad_tag"] = rej["bad_tag"] + rej["unsigned"] + rej["unknown_key"] + rej["wrong_source"]
            out["replay"] += rej["replay"]
        else:
            out["bad_tag"] = 0
        return out


__all__ = ["KeyRing", "SigningKey", "Gate", "ActuationRules", "load_key", "derive", "new_keys", "key_file_in",
           "KEY_ROLES", "KIDS", "MIN_KEY_LEN", "TAG_LEN"]
