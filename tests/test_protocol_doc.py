"""docs/protocol.md is enough to build a client: its tables and the code say the same.

Every message kind's table lists exactly the fields the codec puts on the wire, in its order and
with its types; a payload built from the doc alone (msgpack, hmac and zlib, nothing of the
bridge) passes the gate; the gate's causes, the `auth` counters of flights.jsonl and the
demonstrations store's format are the code's.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import struct
import zlib
from pathlib import Path

import msgpack
import pytest

from bridge import messages
from bridge.auth import ActuationRules, Gate, KeyRing
from bridge.messages import REGISTRY, Limits

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "protocol.md"

#: the doc's type words -> the codec's field kinds (bridge.messages._kind_of)
DOC_TYPES = {"int": "int", "float": "float", "str": "str", "bin": "bytes", "map": "dict", "list of int": "list_int",
             "list of float": "list_float", "list of lists of float": "list2_float",
             "list of lists of int": "list2_int"}
_HEADING = re.compile(r"^(#{2,3}) (.+?)\s*$")
_NAME = re.compile(r"^`([a-z_0-9]+)`$")


# --------------------------------------------------------------------------- reading the doc
def sections(text: str) -> dict[str, str]:
    """Heading text -> the text under it, up to the next heading of level 2 or 3."""
    out: dict[str, str] = {}
    head, body = None, []
    for line in text.splitlines():
        m = _HEADING.match(line)
        if m:
            if head is not None:
                out[head] = "\n".join(body)
            head, body = m.group(2), []
        elif head is not None:
            body.append(line)
    if head is not None:
        out[head] = "\n".join(body)
    return out


def tables(section: str) -> list[list[list[str]]]:
    """The tables of a section, each a list of rows (cells stripped), header and separator dropped."""
    found, rows = [], None
    for line in section.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if rows is None:
                rows = []  # the header
            elif not all(set(c) <= {"-", ":"} for c in cells):
                rows.append(cells)
        elif rows is not None:
            found.append(rows)
            rows = None
    return found


def named_rows(table: list[list[str]]) -> list[list[str]]:
    """Rows whose first cell is one backticked name, the name unquoted."""
    return [[_NAME.match(r[0]).group(1), *r[1:]] for r in table if _NAME.match(r[0])]


def kind_tables(text: str) -> dict[str, tuple[str, list[list[str]]]]:
    """kind -> (class name in the heading, rows of its field table) for every `### `kind` (Class)`."""
    out = {}
    for head, body in sections(text).items():
        m = re.fullmatch(r"`([a-z_]+)` \((\w+)\)", head)
        if m:
            tabs = tables(body)
            assert len(tabs) == 1, f"docs/protocol.md: ### {head}: {len(tabs)} tables, expected one"
            out[m.group(1)] = (m.group(2), named_rows(tabs[0]))
    return out


def mismatches(text: str) -> list[str]:
    """Where the doc's message tables and the codec differ (empty: in step)."""
    problems = []
    doc = kind_tables(text)
    if set(doc) != set(REGISTRY):
        problems.append(f"kinds: doc has {sorted(doc)}, code has {sorted(REGISTRY)}")
    for kind, cls in REGISTRY.items():
        if kind not in doc:
            continue
        name, rows = doc[kind]
        wire = messages._wire(cls)  # what encode() writes after v and kind: seq t src, then the body
        body = list(wire[0][3:])
        assert body == cls.body_fields()
        kinds = dict(wire[2])
        if name != cls.__name__:
            problems.append(f"{kind}: heading names {name}, the class is {cls.__name__}")
        names = [r[0] for r in rows]
        if set(names) != set(body):
            problems.append(f"{kind}: missing from the doc {sorted(set(body) - set(names))}, "
                            f"not in the code {sorted(set(names) - set(body))}")
            continue
        if names != body:
            problems.append(f"{kind}: doc order {names}, wire order {body}")
        for r in rows:
            if DOC_TYPES.get(r[1]) != kinds[r[0]]:
                word = next(w for w, k in DOC_TYPES.items() if k == kinds[r[0]])
                problems.append(f"{kind}.{r[0]}: doc type {r[1]!r}, the code's is {word!r}")
            if len(r) < 3 or not r[2]:
                problems.append(f"{kind}.{r[0]}: no meaning given")
    return problems


TEXT = DOC.read_text()


# --------------------------------------------------------------------------- the message tables
def test_every_message_kind_table_matches_the_codec():
    assert mismatches(TEXT) == []


def test_the_check_fails_when_a_field_is_missing_from_the_doc():
    """The check above can fail: the doc without the `served` row of `demo` (or any row) does."""
    demo = sections(TEXT)["`demo` (Demonstration)"]
    row = next(line for line in demo.splitlines() if line.startswith("| `served` |"))
    broken = TEXT.replace(demo, demo.replace(row + "\n", ""), 1)
    assert broken != TEXT
    assert any("demo: missing from the doc ['served']" in p for p in mismatches(broken)), mismatches(broken)
    assert any("hello" in p for p in mismatches(TEXT.replace("| `clock` | str |", "| `klock` | str |")))
    assert any("float" in p for p in mismatches(TEXT.replace("| `next_due` | float |", "| `next_due` | int |")))


def test_the_encoding_table_is_the_header_and_trailer_on_the_wire():
    enc = named_rows(tables(sections(TEXT)["Encoding"])[0])
    names = [r[0] for r in enc]
    assert names == [*messages._HEADER, *messages._ENVELOPE], names
    assert f"currently `{messages.SCHEMA_VERSION}`" in enc[0][2]
    # and the map encode() writes has that order, the kind's table in the middle
    for kind, cls in REGISTRY.items():
        msg = cls(**{n: _value(k) for n, k in cls._schema().items() if n not in messages._HEADER})
        keys = list(msgpack.unpackb(messages.encode(msg), raw=False))
        body = [r[0] for r in kind_tables(TEXT)[kind][1]]
        assert keys == [*messages._HEADER, *body, *messages._ENVELOPE], (kind, keys)


def _value(kind: str):
    """A value of a codec field kind (the range checks are not what this is about)."""
    return {"int": 1, "float": 1.0, "str": "", "bytes": b"", "dict": {}, "list_int": [0], "list_float": [1.0],
            "list2_float": [[1.0]], "list2_int": [[1]]}[kind]


# --------------------------------------------------------------------------- a client from the doc
DOC_VALUES = {"int": 1, "float": 1.0, "str": "", "bin": b"", "map": {}, "list of int": [0],
              "list of float": [1.0], "list of lists of float": [[1.0]], "list of lists of int": [[1]]}
SECRET = b"a secret of at least sixteen bytes"


def doc_key(kid: str) -> bytes:
    """A role's key from a single secret, as docs/protocol.md derives it."""
    return hmac.new(SECRET, b"dronetwin-key:" + kid.encode(), hashlib.sha256).digest()


def doc_payload(kind: str, fields: dict, kid: str = "physical", seq: int = 1) -> bytes:
    """A signed payload made as the doc says: the map in order, the tag over every byte before
    the tag value, the CRC over every byte before the CRC value."""
    entries = {"v": 2, "kind": kind, "seq": seq, "t": 0.0, "src": "physical", **fields,
               "kid": kid, "tag": b"\x00" * 32, "crc": b"\x00" * 4}
    data = bytearray(msgpack.packb(entries, use_bin_type=True))
    assert data[-48:-42] == b"\xa3tag\xc4\x20" and data[-10:-4] == b"\xa3crc\xc4\x04"
    data[-42:-10] = hmac.new(doc_key(kid), bytes(data[:-42]), hashlib.sha256).digest()
    data[-4:] = zlib.crc32(bytes(data[:-4])).to_bytes(4, "big")
    return bytes(data)


@pytest.mark.parametrize("kind", sorted(REGISTRY))
def test_a_payload_built_from_the_doc_alone_is_decoded_and_authenticated(kind):
    """From its table only: the gate takes its schema and its tag (whatever the kind's own ranges
    say of these placeholder values: they are the next table column's business)."""
    rows = kind_tables(TEXT)[kind][1]
    payload = doc_payload(kind, {r[0]: DOC_VALUES[r[1]] for r in rows})
    env = messages.open_envelope(payload)
    assert env.msg.kind == kind
    KeyRing.from_secret(SECRET).verify(env, ("physical",))


def test_a_demonstration_built_from_the_doc_passes_the_gate():
    """A whole demonstration, as an outside client reads the `demo` table: accepted, nothing refused."""
    C, dim = 2, 3
    fields = {"dbs": 0, "flight": 4, "world_seed": 17, "nodes": [1, 0], "observations": [[0.5] * dim, [0.25] * dim],
              "actions": [1, 0], "masks": [[1, 1, 1], [1, 0, 0]], "times": [0.0, 120.0], "energies": [0.0, 5e4],
              "served": [3.0, 0.0]}
    assert set(fields) == {r[0] for r in kind_tables(TEXT)["demo"][1]}
    gate = Gate(KeyRing.from_secret(SECRET), Limits(n_clusters=C, n_users=5, obs_dim=dim, n_dbs=1))
    msg = gate.open(doc_payload("demo", fields), ("physical",))
    assert msg is not None and msg.served == [3.0, 0.0], gate.rejected()
    assert gate.rejected() == {c: 0 for c in Gate.CAUSES}
    without = {k: v for k, v in fields.items() if k not in ("times", "energies", "served")}
    assert gate.open(doc_payload("demo", without, seq=2), ("physical",)) is None
    assert gate.rejected()["schema"] == 1  # every field of the table is required


# --------------------------------------------------------------------------- the gate and its counters
def test_the_gate_table_lists_its_causes_in_order():
    cause_rows = named_rows(tables(sections(TEXT)["What a receiver checks, and counts"])[0])
    assert [r[0] for r in cause_rows] == list(Gate.CAUSES)


def test_the_auth_counters_are_as_documented():
    """flights.jsonl's `auth`: its keys are ActuationRules.stats()'s; each refused actuation counts
    once there, and the gate's part also in the link's own counters, as the doc says."""
    from bridge import keys
    from bridge.clock import ManualClock
    from bridge.link import FaultyLink
    from bridge.messages import Actuation, encode
    from bridge.transport import MemoryBus, MemoryTransport

    counters = sections(TEXT)["Counters in `flights.jsonl`"]
    auth_table = next(t for t in tables(counters) if named_rows(t) and named_rows(t)[0][0] == "accepted")
    ring, other = KeyRing.from_secret(SECRET), KeyRing.from_secret(b"another run's secret, 16+")
    bus, clock = MemoryBus(), ManualClock()
    clock.set(10.0)
    down = FaultyLink("air", "down", None, clock, transport=MemoryTransport(bus), endpoint="physical", keys=ring)
    rules = ActuationRules(clock, max_age=5.0, gate=down.gate)
    assert [r[0] for r in named_rows(auth_table)] == list(rules.stats())
    down.subscribe(keys.actuation("doc", 0), rules.guard(lambda k, m: None), accept=("twin",))
    pub, key = MemoryTransport(bus), keys.actuation("doc", 0)

    def act(seq, t=10.0):
        return Actuation(dbs=0, flight=0, step=1, next_node=1, perception_t=0.0, seq=seq, t=t, src="twin")

    first = encode(act(5), ring.signer("twin"))
    for payload in (first, first,                                     # accepted; the gate's replay
                    encode(act(4), ring.signer("twin")),              # the rule's replay (not newer)
                    encode(act(6), other.signer("twin")),             # bad_tag
                    encode(act(7)),                                   # unsigned
                    encode(act(9), ring.signer("physical")),          # unknown_key (not accepted here)
                    encode(act(8, t=100.0), ring.signer("twin")),     # stale
                    b"\x00 not a payload"):                           # checksum: in links only
        pub.publish(key, payload)
    assert rules.stats() == {"accepted": 1, "replay": 2, "stale": 1, "bad_tag": 3}
    link = down.stats()
    assert link["rejected"]["replay"] == link["duplicates"] == 1  # the gate's replay, here as well
    assert link["auth_errors"] == 3 and link["rejected"]["checksum"] == 1
    assert link["delivered"] == 3  # what the rules then refused counts delivered on the link


# --------------------------------------------------------------------------- the demonstrations store
def test_the_store_is_read_as_the_doc_says(tmp_path):
    """A store the twin writes, read back with the doc's layout only; its record map's entries
    are the doc's table, and the twin's record is what the table lists."""
    from twin.learner import demo_record
    from twin.store import MAGIC, DemoStore

    sec = sections(TEXT)["The demonstrations store"]
    magic = re.search(r'magic  = "(.+?)"\s+8 bytes: ([0-9a-f ]+)', sec)
    assert magic and bytes.fromhex(magic.group(2)) == MAGIC == magic.group(1).encode().replace(b"\\n", b"\n")
    entries = [r[0] for r in named_rows(tables(sec)[0])]
    demo = messages.Demonstration(dbs=0, flight=3, world_seed=11, nodes=[1, 0], observations=[[0.0], [1.0]],
                                  actions=[1, 0], masks=[[1, 1], [1, 0]], times=[0.0, 9.0], energies=[0.0, 2.0],
                                  served=[2.0, 0.0])
    rec = demo_record(demo)
    assert set(rec) == set(entries), (sorted(rec), entries)
    store = DemoStore(tmp_path / "demos.bin")
    assert store.append(rec) and store.append(dict(rec, flight=4))
    store.close()
    data = (tmp_path / "demos.bin").read_bytes()
    assert data[:8] == MAGIC
    i, read = 8, []
    while i < len(data):
        length, crc = struct.unpack_from(">II", data, i)
        body = data[i + 8:i + 8 + length]
        assert zlib.crc32(body) == crc
        read.append(msgpack.unpackb(body, raw=False))
        i += 8 + length
    assert [r["flight"] for r in read] == [3, 4] and all(set(r) == set(entries) for r in read)
