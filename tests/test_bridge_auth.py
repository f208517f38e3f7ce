import dataclasses

import pytest

from bridge.auth import Signer, Verifier, compute_tag, key_file_in, load_key, new_keys, payload_tag_ok
from bridge.clock import ManualClock
from bridge.errors import BadTagError, ConfigError, ReplayError, StaleError
from bridge.faults import LinkSpec
from bridge.link import FaultyLink
from bridge.messages import Actuation, Stamper, Telemetry, encode
from bridge.transport import MemoryBus, MemoryTransport

KEY = b"k" * 32


def act(**kw):
    base = dict(dbs=0, flight=1, step=2, next_node=3, perception_t=4.0)
    base.update(kw)
    return Actuation(**base)


def setup():
    clock = ManualClock(100.0)
    return clock, Stamper("twin", clock), Signer(KEY), Verifier(KEY, clock, max_age=5.0)


def test_good_actuation_accepted_and_raw_tag_checkable():
    clock, stamp, signer, ver = setup()
    msg = signer.sign(stamp(act()))
    assert len(msg.tag) == 32 and ver.check(msg) is msg
    assert payload_tag_ok(KEY, encode(msg)) and not payload_tag_ok(b"x" * 32, encode(msg))
    assert ver.stats() == {"accepted": 1, "bad_tag": 0, "replay": 0, "stale": 0}


def test_reject_paths_each_counted():
    clock, stamp, signer, ver = setup()
    good = signer.sign(stamp(act()))
    ver.check(good)
    with pytest.raises(BadTagError):
        ver.check(dataclasses.replace(good, next_node=9, seq=50))  # tampered after signing
    with pytest.raises(BadTagError):
        ver.check(stamp(act()))  # unsigned
    with pytest.raises(BadTagError):
        ver.check(Signer(b"z" * 32).sign(stamp(act())))  # wrong key
    with pytest.raises(ReplayError):
        ver.check(good)  # replayed as is
    clock.advance(10.0)
    with pytest.raises(StaleError):
        ver.check(signer.sign(stamp(act(), t=clock.now() - 6.0)))
    with pytest.raises(StaleError):
        ver.check(signer.sign(stamp(act(), t=clock.now() + 6.0)))
    fresh = signer.sign(stamp(act()))
    assert ver.accept(fresh)
    assert ver.stats() == {"accepted": 2, "bad_tag": 3, "replay": 1, "stale": 2}
    # a rejected forgery does not advance the replay window
    ok = signer.sign(stamp(act()))
    assert ver.accept(ok)


def test_replay_tracked_per_source_and_dbs():
    clock, stamp, signer, ver = setup()
    other = Stamper("twin2", clock)
    assert ver.accept(signer.sign(stamp(act())))
    assert ver.accept(signer.sign(other(act())))  # same seq, other source
    first = stamp(act(dbs=1))
    assert ver.accept(signer.sign(dataclasses.replace(first, seq=1)))  # same seq, other dbs


def test_value_noise_on_the_link_breaks_the_tag():
    clock, stamp, signer, ver = setup()
    bus = MemoryBus()
    link = FaultyLink("air", "down", LinkSpec(noise={"perception_t": 0.5}), clock, rng_seed=1,
                      transport=MemoryTransport(bus))
    got = []
    link.subscribe("dronetwin/**", ver.guard(lambda k, m: got.append(m)))
    link.send("dronetwin/f/dbs/0/actuation", signer.sign(stamp(act())))
    assert got == [] and ver.stats()["bad_tag"] == 1
    link.set_spec(LinkSpec())
    link.send("dronetwin/f/dbs/0/actuation", signer.sign(stamp(act())))
    assert len(got) == 1
    link.send("dronetwin/f/dbs/0/telemetry", Telemetry(0, 0, 0, 0, 0, 0, 0, 0))
    assert len(got) == 1 and ver.stats()["bad_tag"] == 2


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


def test_new_keys_directory_is_private_and_never_overwritten(tmp_path):
    """``bridge keys new DIR``: a fresh 32-byte key readable by its owner only, refused twice."""
    import os
    import stat

    path = new_keys(tmp_path / "keys")
    assert path == key_file_in(tmp_path / "keys")
    assert stat.S_IMODE(os.stat(tmp_path / "keys").st_mode) == 0o700
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    key = load_key(path=str(path))
    assert len(key) == 32
    with pytest.raises(ConfigError, match="already there"):
        new_keys(tmp_path / "keys")
    assert load_key(path=str(path)) == key
    assert load_key(path=str(new_keys(tmp_path / "keys", overwrite=True))) != key


def test_tag_covers_everything_but_the_tag():
    clock, stamp, signer, ver = setup()
    m = stamp(act())
    t1 = compute_tag(KEY, m)
    for field, value in [("next_node", 4), ("seq", m.seq + 1), ("t", m.t + 1), ("src", "x"), ("dbs", 5),
                         ("perception_t", 1.0), ("step", 9), ("flight", 7)]:
        assert compute_tag(KEY, dataclasses.replace(m, **{field: value})) != t1
