"""Authenticated actuation: HMAC-SHA256 tags, replay and staleness checks.

The tag covers the encoded actuation minus the tag: an actuation is encoded with a 32-byte
``tag`` (always the last body field, right before ``crc``), so the wire payload ends with::

    ... a3 't' 'a' 'g' c4 20 <32-byte tag> a3 'c' 'r' 'c' c4 04 <crc32>

and ``tag == HMAC-SHA256(key, payload[:-42])`` -- every byte before the tag value.  Any
client checks it without re-encoding.  The key comes from a keys directory made by
:func:`new_keys` (``bridge keys new DIR``), a file, or an environment variable (the scenario's
``live.auth_key_file`` / ``live.auth_key_env``).

A :class:`Verifier` rejects, and counts: a bad or missing tag (``bad_tag``), a sequence number
not newer than the last accepted one from the same ``(src, dbs)`` (``replay``), a timestamp
older than ``max_age`` scenario seconds or more than ``max_age`` in the future (``stale``).
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import hmac
import os
import secrets
import threading
from pathlib import Path
from typing import Any, Callable

from .errors import AuthError, BadTagError, ConfigError, ReplayError, StaleError
from .messages import Actuation, Message, encode

TAG_LEN = 32
_TAIL = TAG_LEN + 10  # tag value + the crc entry
MIN_KEY_LEN = 16


def load_key(path: str | None = None, env: str | None = None) -> bytes:
    """Read the HMAC key from a file (whitespace stripped) or an environment variable.

    A value starting with ``hex:`` is hex-decoded. At least 16 bytes are required.
    """
    if bool(path) == bool(env):
        raise ConfigError("auth: give exactly one of key_file or key_env")
    if path:
        try:
            with open(path, "rb") as fh:
                raw = fh.read().strip()
        except OSError as exc:
            raise ConfigError(f"auth.key_file: cannot read {path!r}: {exc.strerror}") from None
        where = "auth.key_file"
    else:
        value = os.environ.get(env)
        if value is None:
            raise ConfigError(f"auth.key_env: environment variable {env!r} is not set")
        raw = value.strip().encode()
        where = "auth.key_env"
    if raw.startswith(b"hex:"):
        try:
            raw = bytes.fromhex(raw[4:].decode())
        except ValueError:
            raise ConfigError(f"{where}: invalid hex key") from None
    if len(raw) < MIN_KEY_LEN:
        raise ConfigError(f"{where}: key must be at least {MIN_KEY_LEN} bytes, got {len(raw)}")
    return raw


KEY_FILE = "fleet.key"


def key_file_in(keys_dir: str | os.PathLike) -> Path:
    """The key file of a keys directory made by :func:`new_keys`."""
    return Path(keys_dir) / KEY_FILE


def new_keys(keys_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Create a keys directory (mode 0700) holding a fresh random 32-byte key (``fleet.key``,
    ``hex:...``, mode 0600, written so it is never readable by others, even for a moment).
    Refuses to replace an existing key unless ``overwrite``.  Returns the key file."""
    d = Path(keys_dir)
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    path = key_file_in(d)
    if path.exists() and not overwrite:
        raise ConfigError(f"{path}: a key is already there (remove it, or pass --force)")
    tmp = d / (KEY_FILE + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, ("hex:" + secrets.token_hex(32) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return path


def compute_tag(key: bytes, msg: Actuation) -> bytes:
    """HMAC-SHA256 over the encoded actuation up to (not including) the tag value."""
    payload = encode(dataclasses.replace(msg, tag=b"\x00" * TAG_LEN))
    return hmac.new(key, payload[:-_TAIL], hashlib.sha256).digest()


def payload_tag_ok(key: bytes, payload: bytes) -> bool:
    """Check the tag of a raw actuation payload without decoding it."""
    if len(payload) < _TAIL + 8 or payload[-_TAIL - 6:-_TAIL] != b"\xa3tag\xc4\x20":
        return False
    expect = hmac.new(key, payload[:-_TAIL], hashlib.sha256).digest()
    return hmac.compare_digest(expect, payload[-_TAIL:-10])


class Signer:
    """Adds the HMAC tag to actuations: ``signed = Signer(key).sign(stamped_actuation)``."""

    def __init__(self, key: bytes) -> None:
        if len(key) < MIN_KEY_LEN:
            raise ConfigError(f"auth: key must be at least {MIN_KEY_LEN} bytes")
        self._key = bytes(key)

    def sign(self, msg: Actuation) -> Actuation:
        if not isinstance(msg, Actuation):
            raise TypeError("only actuations are signed")
        return dataclasses.replace(msg, tag=compute_tag(self._key, msg))


class Verifier:
    """Checks actuations; counts ``accepted``, ``bad_tag``, ``replay``, ``stale``."""

    def __init__(self, key: bytes, clock: Any, max_age: float = 5.0) -> None:
        if len(key) < MIN_KEY_LEN:
            raise ConfigError(f"auth: key must be at least {MIN_KEY_LEN} bytes")
        self._key = bytes(key)
        self.clock = clock
        self.max_age = float(max_age)
        self._last: dict[tuple[str, int], int] = {}
        self._lock = threading.Lock()
        self.counters: collections.Counter = collections.Counter()

    def check(self, msg: Message) -> Actuation:
        """Return the actuation if it is authentic, fresh and new; raise an AuthError otherwise."""
        try:
            self._check(msg)
        except AuthError as exc:
            with self._lock:
                self.counters[exc.reason] += 1
            raise
        return msg  # type: ignore[return-value]

    def _check(self, msg: Message) -> None:
        if not isinstance(msg, Actuation):
            raise BadTagError(f"not an actuation: {msg.kind}")
        if len(msg.tag) != TAG_LEN or not hmac.compare_digest(compute_tag(self._key, msg), msg.tag):
            raise BadTagError("bad HMAC tag")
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

    def accept(self, msg: Message) -> bool:
        """``check`` without raising: True if accepted (rejections are counted)."""
        try:
            self.check(msg)
        except AuthError:
            return False
        return True

    def guard(self, callback: Callable[[str, Actuation], object]) -> Callable[[str, Message], None]:
        """Wrap a link callback so only accepted actuations reach it."""

        def guarded(key: str, msg: Message) -> None:
            if self.accept(msg):
                callback(key, msg)  # type: ignore[arg-type]

        return guarded

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {k: int(self.counters.get(k, 0)) for k in ("accepted", "bad_tag", "replay", "stale")}
