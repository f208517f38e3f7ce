"""Exceptions raised by the bridge.

Everything the bridge raises on purpose derives from :class:`BridgeError`::

    BridgeError
     +-- ConfigError        a scenario table, CLI option or zenoh config is wrong
     +-- KeyExprError       a key expression chunk is empty or holds a reserved character
     +-- DecodeError        bytes off the wire are not a valid message
     |    +-- OversizeError     larger than the payload limit (refused before parsing)
     |    +-- ChecksumError     the CRC32 trailer does not match the body
     |    +-- SchemaError       valid msgpack, wrong version / kind / fields / types
     |    +-- InvalidError      a value out of range (non-finite, wrong size, index out of the scenario)
     +-- AuthError          a message failed authentication or a freshness rule
     |    +-- UnsignedError     no tag where one is required
     |    +-- UnknownKeyError   a key id this receiver does not accept for this key expression
     |    +-- BadTagError       HMAC-SHA256 tag mismatch
     |    +-- WrongSourceError  a header ``src`` that is not the role owning the key
     |    +-- ReplayError       a sequence number seen before (or too old to tell)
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

    reason = "decode"


class ChecksumError(DecodeError):
    """The CRC32 over the encoded body does not match the trailer."""

    reason = "checksum"


class SchemaError(DecodeError):
    """The payload is valid msgpack but not a valid message of a known schema."""

    reason = "schema"


class OversizeError(DecodeError):
    """The payload is larger than the limit (nothing was parsed)."""

    reason = "oversize"


class InvalidError(DecodeError):
    """A decoded message holds a value out of range; the message names the field."""

    reason = "invalid"


class AuthError(BridgeError):
    """An authenticated message was rejected."""

    reason = "auth"


class UnsignedError(AuthError):
    """The message carries no tag where one is required."""

    reason = "unsigned"


class UnknownKeyError(AuthError):
    """The message's key id is not one the receiver accepts here."""

    reason = "unknown_key"


class BadTagError(AuthError):
    """The HMAC tag does not match."""

    reason = "bad_tag"


class WrongSourceError(AuthError):
    """The header's ``src`` is not the role that owns the key that signed it."""

    reason = "wrong_source"


class ReplayError(AuthError):
    """The sequence number was seen before from that source, or is too old to tell."""

    reason = "replay"


class StaleError(AuthError):
    """The message's scenario timestamp is outside the accepted age window."""

    reason = "stale"


class TransportError(BridgeError):
    """The transport could not be opened or used."""
