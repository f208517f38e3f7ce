"""Exceptions raised by the bridge.

Everything the bridge raises on purpose derives from :class:`BridgeError`::

    BridgeError
     +-- ConfigError        a scenario table, CLI option or zenoh config is wrong
     +-- KeyExprError       a key expression chunk is empty or holds a reserved character
     +-- DecodeError        bytes off the wire are not a valid message
     |    +-- ChecksumError     the CRC32 trailer does not match the body
     |    +-- SchemaError       valid msgpack, wrong version / kind / fields / types
     +-- AuthError          an actuation failed verification
     |    +-- BadTagError       HMAC-SHA256 tag mismatch (or missing)
     |    +-- ReplayError       sequence number not newer than the last accepted one
     |    +-- StaleError        scenario timestamp older (or newer) than the allowed age
     +-- TransportError     the zenoh session could not be opened or used

Receive paths never let these escape into zenoh's callback thread: they are
counted (see ``FaultyLink.stats()``) and the message is dropped.
"""

from __future__ import annotations


class BridgeError(Exception):
    """Base class of every error the bridge raises on purpose."""


class ConfigError(BridgeError, ValueError):
    """A configuration value (scenario table, CLI option, zenoh config) is invalid.

    The message names the full key path, e.g. ``links.air.up.los``.
    """


class KeyExprError(BridgeError, ValueError):
    """A key-expression chunk (fleet, link, id, role) is not usable."""


class DecodeError(BridgeError):
    """Bytes received from the wire do not decode to a valid message."""


class ChecksumError(DecodeError):
    """The CRC32 over the encoded body does not match the trailer."""


class SchemaError(DecodeError):
    """The payload is valid msgpack but not a valid message of a known schema."""


class AuthError(BridgeError):
    """An authenticated message was rejected."""

    reason = "auth"


class BadTagError(AuthError):
    """The HMAC tag is missing or does not match."""

    reason = "bad_tag"


class ReplayError(AuthError):
    """The sequence number is not newer than the last accepted one from that source."""

    reason = "replay"


class StaleError(AuthError):
    """The message's scenario timestamp is outside the accepted age window."""

    reason = "stale"


class TransportError(BridgeError):
    """The transport could not be opened or used."""
