"""Hostile payloads, shared by the fuzzing tests: random bytes, schema-shaped maps with hostile
values (a real kind's field names, any values, a valid CRC), and real messages tampered with."""

from __future__ import annotations

import zlib

import msgpack
from hypothesis import strategies as st

from bridge.messages import REGISTRY, encode

VALUE = st.one_of(st.integers(-(1 << 63), (1 << 64) - 1), st.floats(), st.text(max_size=8), st.binary(max_size=8),
                  st.none(), st.booleans(), st.lists(st.integers(-5, 70), max_size=8),
                  st.lists(st.floats(), max_size=8), st.lists(st.lists(st.integers(-2, 9), max_size=8), max_size=4),
                  st.dictionaries(st.text(max_size=6), st.integers(-(1 << 50), 1 << 50), max_size=4))


def with_crc(body: bytes) -> bytes:
    return body[:-4] + zlib.crc32(body[:-4]).to_bytes(4, "big")


@st.composite
def hostile_maps(draw, kinds=None):
    """A map shaped like a message of a real kind (some fields dropped now and then), hostile
    values, any key id and a tag of any shape, and a valid CRC."""
    classes = sorted((REGISTRY[k] for k in kinds) if kinds else REGISTRY.values(), key=lambda c: c.kind)
    cls = draw(st.sampled_from(classes))
    d = {"v": 2, "kind": cls.kind}
    for name in ("seq", "t", "src", *cls.body_fields()):
        if draw(st.integers(0, 20)):
            d[name] = draw(VALUE)
    d["kid"] = draw(st.sampled_from(["", "twin", "physical", "sensing", "operator", 7]))
    d["tag"] = draw(st.sampled_from([b"", b"\x00" * 32, b"x"]))
    d["crc"] = b"\0" * 4
    return with_crc(msgpack.packb(d))


@st.composite
def tampered(draw, samples, key=None):
    """A real message (one of ``samples``), unsigned or signed with ``key``, then one byte
    flipped (its CRC fixed or not), or a field changed under the original tag."""
    msg = draw(st.sampled_from(samples))
    data = bytearray(encode(msg, key))
    i = draw(st.integers(0, len(data) - 11))
    data[i] ^= draw(st.integers(1, 255))
    if draw(st.booleans()):
        data = bytearray(with_crc(bytes(data)))
    return bytes(data)


def payloads(samples=(), key=None, kinds=None):
    """Any hostile payload."""
    parts = [st.binary(max_size=300), hostile_maps(kinds)]
    if samples:
        parts.append(tampered(samples, key))
    return st.one_of(*parts)
