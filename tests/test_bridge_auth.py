"""Per-role keys, the one receive gate (authentication, validation, replay), actuation rules."""

import dataclasses
import hashlib
import hmac
import zlib

import msgpack
import pytest

from bridge.auth import (KIDS, ActuationRules, Gate, KeyRing, SigningKey, derive, key_file_in, load_key, new_keys)
from bridge.clock import ManualClock
from bridge.errors import ConfigError, ReplayError, StaleError
from bridge.faults import LinkSpec
from bridge.link import FaultyLink
from bridge.messages import Actuation, Limits, Stamper, Telemetry, encode, open_envelope
from bridge.transport import MemoryBus, MemoryTransport

SECRET = b"k" * 32
RING = KeyRing.from_secret(SECRET)


def act(**kw):
    base = dict(dbs=0, flight=1, step=2, next_node=3, perception_t=4.0)
    base.update(kw)
    return Actuation(**base)


def _with_crc(data: bytes) -> bytes:
    return data[:-4] + zlib.crc32(data[:-4]).to_bytes(4, "big")


def setup():
    clock = ManualClock(100.0)
    return clock, Stamper("twin", clock), RING.signer("twin"), ActuationRules(clock, max_age=5.0)


def test_tag_is_checkable_from_the_bytes_alone():
    clock, stamp, key, _ = setup()
    data = encode(stamp(act()), key)
    assert data[-48:-42] == b"\xa3tag\xc4\x20"
    assert hmac.new(derive(SECRET, "twin"), data[:-42], hashlib.sha256).digest() == data[-42:-10]
    env = open_envelope(data)
    assert env.kid == "twin" and env.tag == data[-42:-10] and env.signed == data[:-42]
    unsigned = encode(stamp(act()))
    assert open_envelope(unsigned).tag == b"" and open_envelope(unsigned).kid == ""


def test_gate_refuses_each_cause_and_counts_it():
    clock, stamp, key, _ = setup()
    gate = Gate(RING, Limits(n_clusters=5))
    good = stamp(act())
    assert gate.open(encode(good, key), ("twin",)) == good
    cases = {
        "replay": encode(good, key),  # the same message again
        "unsigned": encode(stamp(act())),
        "unknown_key": encode(stamp(act()), RING.signer("operator")),  # a key not accepted here
        "bad_tag": encode(stamp(act()), SigningKey("twin", b"z" * 32)),
        "wrong_source": encode(Stamper("physical", clock)(act()), key),  # twin's key, physical's name
        "invalid": encode(stamp(act(next_node=9)), key),  # node 9 of a 5-cluster scenario
        "checksum": encode(stamp(act()), key)[:-1] + b"\x00",
        "schema": _with_crc(msgpack.packb({"v": 99, "kind": "actuation", "crc": b"\0" * 4})),
        "oversize": b"\x00" * (1 << 21),
    }
    for cause, payload in cases.items():
        assert gate.open(payload, ("twin",)) is None, cause
    assert gate.rejected() == {c: 1 for c in Gate.CAUSES}
    assert gate.counters["accepted"] == 1 and gate.counters["received"] == 1 + len(cases)
    # a refused forgery does not spoil the window: the next genuine message passes
    assert gate.open(encode(stamp(act()), key), ("twin",)) is not None


def test_replay_window_allows_reordering_and_refuses_the_old():
    clock, stamp, key, _ = setup()
    gate = Gate(RING)
    msgs = [encode(stamp(act()), key) for _ in range(6)]
    for i in (0, 2, 1, 5, 4, 3):  # out of order, each once: all pass
        assert gate.open(msgs[i]) is not None
    assert all(gate.open(m) is None for m in msgs)  # every one again: replays
    far = Stamper("twin", clock, start=200_000)
    assert gate.open(encode(far(act()), key)) is not None
    old = Stamper("twin", clock, start=100)  # never seen, but older than the window: refused
    assert gate.open(encode(old(act()), key)) is None and gate.rejected()["replay"] == 7


def test_actuation_rules_after_the_gate():
    clock, stamp, key, rules = setup()
    good = stamp(act())
    rules.check(good)
    with pytest.raises(ReplayError):
        rules.check(dataclasses.replace(good))  # not newer than the last from (src, dbs)
    clock.advance(10.0)
    with pytest.raises(StaleError):
        rules.check(stamp(act(), t=clock.now() - 6.0))
    with pytest.raises(StaleError):
        rules.check(stamp(act(), t=clock.now() + 6.0))
    assert rules.accept(stamp(act()))
    assert rules.accept(Stamper("twin2", clock)(act()))  # another source: its own numbers
    assert rules.accept(stamp(act(dbs=1)))  # another DBS: its own numbers
    assert rules.stats() == {"accepted": 4, "replay": 1, "stale": 2, "bad_tag": 0}


def test_link_signs_after_noise_and_its_gate_refuses_the_rest():
    """A link signs what it sends with its role's key after the value noise (a noisy reading
    is still the sender's): the receiver accepts it; a message from anyone without the key is
    refused and counted; the counters say which."""
    clock = ManualClock(0.0)
    bus = MemoryBus()
    tx = FaultyLink("air", "down", LinkSpec(noise={"perception_t": 0.5}), clock, rng_seed=1,
                    transport=MemoryTransport(bus), keys=RING, sign="twin")
    rx = FaultyLink("air", "down", None, clock, transport=MemoryTransport(bus), keys=RING, limits=Limits(n_clusters=5))
    got = []
    rx.subscribe("dronetwin/**", lambda k, m: got.append(m), accept=("twin",))
    stamp = Stamper("twin", clock)
    tx.send("dronetwin/f/dbs/0/actuation", stamp(act()))
    assert len(got) == 1 and got[0].perception_t != 4.0  # noised, yet authentic
    forger = FaultyLink("air", "down", None, clock, transport=MemoryTransport(bus))
    forger.send("dronetwin/f/dbs/0/actuation", stamp(act()))  # unsigned
    forger.send("dronetwin/f/dbs/0/telemetry", Stamper("physical", clock)(Telemetry(0, 0, 0, 0, 0, 0, 0, 0)))
    st = rx.stats()
    assert len(got) == 1 and st["rejected"]["unsigned"] == 2 and st["auth_errors"] == 2 and st["delivered"] == 1
    assert rx.received_from("twin") == 1  # refused payloads never count for the barrier


def test_key_loading(tmp_path, monkeypatch):
    f = tmp_path / "key"
    f.write_bytes(b"0123456789abcdef0123\n")
    assert load_key(path=str(f)) == b"0123456789abcdef0123"
    monkeypatch.setenv("DT_KEY", "hex:" + "ab" * 16)
    assert load_key(env="DT_KEY") == b"\xab" * 16
    for kwargs, text in [({"env": "NOPE_NOT_SET"}, "not set"), ({"path": str(tmp_path / "x")}, "cannot read"),
                         ({}, "exactly one")]:
        with pytest.raises(ConfigError, match=text):
            load_key(**kwargs)
    monkeypatch.setenv("DT_SHORT", "short")
    with pytest.raises(ConfigError, match="at least 16"):
        load_key(env="DT_SHORT")


def test_new_keys_directory_is_private_per_role_and_never_overwritten(tmp_path):
    """``bridge keys new DIR``: one fresh 32-byte key per role, readable by its owner only,
    refused twice; a process given only some files says which one it lacks."""
    import os
    import stat

    d = new_keys(tmp_path / "keys")
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700
    secrets_ = {}
    for kid in KIDS:
        path = key_file_in(d, kid)
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        secrets_[kid] = load_key(path=str(path))
        assert len(secrets_[kid]) == 32
    assert len(set(secrets_.values())) == len(KIDS)  # independent keys, not one shared
    with pytest.raises(ConfigError, match="already there"):
        new_keys(d)
    ring = KeyRing.from_dir(d)
    assert set(ring.kids()) == set(KIDS)
    os.remove(key_file_in(d, "sensing"))
    with pytest.raises(ConfigError, match="no sensing.key"):
        KeyRing.from_dir(d).require(("physical", "sensing"))
    assert KeyRing.from_dir(d).require(("twin", "physical", "operator"))  # the twin's set is complete
    new_keys(d, overwrite=True)
    assert load_key(path=str(key_file_in(d, "twin"))) != secrets_["twin"]


def test_tag_covers_everything_but_the_tag():
    clock, stamp, key, _ = setup()
    m = stamp(act())
    t1 = encode(m, key)[-42:-10]
    for field, value in [("next_node", 4), ("seq", m.seq + 1), ("t", m.t + 1), ("src", "x"), ("dbs", 5),
                         ("perception_t", 1.0), ("step", 9), ("flight", 7)]:
        assert encode(dataclasses.replace(m, **{field: value}), key)[-42:-10] != t1
    assert encode(m, RING.signer("physical"))[-42:-10] != t1  # the key id is covered too
