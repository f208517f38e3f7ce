import zlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bridge import keys
from bridge.errors import ChecksumError, DecodeError, InvalidError, KeyExprError, SchemaError
from bridge.messages import (REGISTRY, Actuation, ClockAck, ClockTick, Demonstration, Hello, LinkAck, LinkControl,
                             Limits, LinkStats, RequestReport, Telemetry, WindReport, decode, encode, open_envelope,
                             to_dict, Stamper)
from bridge.clock import ManualClock
from tests.hostile_fixtures import hostile_maps

SAMPLES = [
    WindReport(3, 1.5, -2.0, 4.0, 0.5, seq=1, t=2.0, src="physical"),
    RequestReport(cluster=2, users=[1, 2, 3], request_times=[0.0, 1.5, 2.5], sizes_bits=[1e6, 2e6, 3e6], seq=2),
    Telemetry(dbs=0, flight=4, step=2, node=3, x=10.0, y=-5.0, energy_used_j=1234.5, energy_return_j=99.0),
    Demonstration(dbs=0, flight=1, world_seed=42, nodes=[0, 2, 1, 0], observations=[[0.1, 0.2], [0.3, 0.4]],
                  actions=[2, 1], masks=[[1, 1, 1], [1, 0, 1]]),
    Actuation(dbs=1, flight=2, step=3, next_node=4, perception_t=5.5, seq=9, t=6.0, src="twin"),
    LinkControl(link="air", spec={"up": {"loss": 0.3}}, action="set"),
    LinkAck(link="air", endpoint="twin/air/down", spec_hash="abc", spec={"loss": 0.3}),
    LinkStats(link="air", endpoint="e", counters={"sent": 3, "dropped": {"loss": 1}, "delay_p50": None}),
    ClockTick(n=3, sent={"air/up": 5}, t=1.0, src="physical"),
    ClockAck(n=3, endpoint="twin", sent={"air/down": 2}, next_due=4.5),
    Hello(role="twin", instance="abc", clock="lockstep", seq=4, t=2.0, src="twin"),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.kind)
def test_roundtrip_every_kind(msg):
    data = encode(msg)
    assert decode(data) == msg
    raw = msgpack.unpackb(data)
    assert raw["v"] == 2 and raw["kind"] == msg.kind and list(raw)[-3:] == ["kid", "tag", "crc"]
    assert raw["kid"] == "" and raw["tag"] == b""  # unsigned
    assert zlib.crc32(data[:-4]) == int.from_bytes(data[-4:], "big")


def test_every_registered_kind_is_sampled():
    assert {m.kind for m in SAMPLES} == set(REGISTRY)


def test_numbers_coerced_to_plain_floats_and_lists():
    m = Telemetry(dbs=np.int64(0), flight=1, step=2, node=3, x=np.float32(1.5), y=2, energy_used_j=3,
                  energy_return_j=4)
    assert type(m.x) is float and type(m.y) is float and type(m.dbs) is int
    d = Demonstration(0, 1, 2, np.array([1, 2]), np.ones((2, 3)), (1,), np.ones((2, 3), dtype=np.int64))
    assert d.observations == [[1.0] * 3] * 2 and type(d.nodes) is list and type(d.masks[0][0]) is int
    with pytest.raises(TypeError):
        Telemetry(dbs="a", flight=1, step=2, node=3, x=1, y=2, energy_used_j=3, energy_return_j=4)
    with pytest.raises(TypeError):
        WindReport(1, True, 0, 0, 0)


def test_checksum_catches_every_single_byte_flip():
    data = encode(SAMPLES[4])
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x5A
        with pytest.raises(DecodeError):
            decode(bytes(bad))


def test_schema_errors():
    def reencode(obj):
        body = msgpack.packb(obj)
        body = body[:-4]
        return body + zlib.crc32(body).to_bytes(4, "big")

    good = msgpack.unpackb(encode(SAMPLES[0]))
    for mutate, text in [(lambda d: d.update(v=1), "version"), (lambda d: d.update(kind="nope"), "kind"),
                         (lambda d: d.pop("x"), "missing"), (lambda d: d.update(extra=1), "unknown"),
                         (lambda d: d.update(x="str"), "number")]:
        d = dict(good)
        tail = {k: d.pop(k) for k in ("kid", "tag", "crc")}
        mutate(d)
        d.update(tail)
        with pytest.raises(SchemaError, match=text):
            decode(reencode(d))
    with pytest.raises(ChecksumError):
        decode(b"\x00" * 20)
    with pytest.raises(DecodeError):
        decode("not bytes")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_decode_error(data):
    with pytest.raises(DecodeError):
        decode(data)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**31), st.floats(allow_nan=False), st.lists(st.floats(allow_nan=False, width=64), max_size=20),
       st.text(max_size=10))
def test_roundtrip_property(seq, t, values, src):
    msg = RequestReport(cluster=1, users=list(range(len(values))), request_times=values, sizes_bits=values, seq=seq,
                        t=t, src=src)
    assert decode(encode(msg)) == msg


def test_stamper_and_to_dict():
    clock = ManualClock(3.0)
    stamp = Stamper("twin", clock)
    a = stamp(SAMPLES[4])
    b = stamp(SAMPLES[4])
    assert (a.seq, b.seq, a.t, a.src) == (1, 2, 3.0, "twin")
    d = to_dict(a)
    assert d["kind"] == "actuation" and d["next_node"] == 4 and "tag" not in d


def test_keys():
    assert keys.telemetry("f1", 3) == "dronetwin/f1/dbs/3/telemetry"
    assert keys.actuation("*", "*") == "dronetwin/*/dbs/*/actuation"
    assert keys.sensing("f", "wind") == "dronetwin/f/sensing/wind"
    assert keys.backhaul("f", "requests") == "dronetwin/f/backhaul/requests"
    assert keys.link_control("f", "air") == "dronetwin/f/link/air/control"
    assert keys.link_ack("f", "air").endswith("/link/air/ack")
    assert keys.link_stats("f", "air").endswith("/link/air/stats")
    assert keys.liveliness("f", "twin") == "dronetwin/f/alive/twin"
    assert keys.hello("f", "twin") == "dronetwin/f/hello/twin"
    assert keys.parse("dronetwin/f/hello/twin") == {"fleet": "f", "role": "twin"}
    assert keys.demo("f", 0) == "dronetwin/f/dbs/0/demo"
    assert keys.parse("dronetwin/f/dbs/3/actuation") == {"fleet": "f", "dbs": "3", "topic": "actuation"}
    for bad in ["", "a/b", "x*", "a b", "$x"]:
        with pytest.raises(KeyExprError):
            keys.telemetry(bad, 0)
    with pytest.raises(KeyExprError):
        keys.parse("other/x")
    assert keys.matches("dronetwin/**", "dronetwin/f/dbs/0/telemetry")
    assert keys.matches("dronetwin/*/dbs/*/actuation", "dronetwin/f/dbs/0/actuation")
    assert not keys.matches("dronetwin/*/actuation", "dronetwin/f/dbs/0/actuation")
    assert keys.matches("dronetwin/**/actuation", "dronetwin/f/dbs/0/actuation")
    assert keys.matches("a/**/b", "a/b") and not keys.matches("a/*", "a")


LIMITS = Limits(n_clusters=5, n_users=52, obs_dim=4, n_stations=16, area_m=20000.0, n_dbs=1)  # a fleet of one


@pytest.mark.parametrize("msg, field", [
    (WindReport(99, 1.0, 1.0, 1.0, 1.0), "station"),
    (WindReport(1, 1.0, 1.0, float("nan"), 1.0), "wind_u"),
    (WindReport(1, 1e9, 1.0, 1.0, 1.0), "x"),
    (RequestReport(cluster=7, users=[1], request_times=[1.0], sizes_bits=[1.0]), "cluster"),
    (RequestReport(cluster=1, users=[1, 1], request_times=[1.0, 2.0], sizes_bits=[1.0, 1.0]), "users"),
    (RequestReport(cluster=1, users=[1, 2], request_times=[1.0], sizes_bits=[1.0, 1.0]), "users"),
    (RequestReport(cluster=1, users=[60], request_times=[1.0], sizes_bits=[1.0]), "users"),
    (Telemetry(0, 0, 0, 6, 0.0, 0.0, 0.0, 0.0, visited=[0] * 5, served=[0.0] * 5), "node"),
    (Telemetry(0, 0, 0, 1, 0.0, 0.0, 0.0, 0.0, visited=[1] * 4, served=[0.0] * 5), "visited"),
    (Telemetry(0, 0, 0, 1, 0.0, 0.0, -1.0, 0.0, visited=[0] * 5, served=[0.0] * 5), "energy_used_j"),
    (Telemetry(3, 0, 0, 1, 0.0, 0.0, 0.0, 0.0, visited=[0] * 5, served=[0.0] * 5), "dbs"),
    (Demonstration(0, 1, 2, [0, 1, 0], [[0.0] * 3], [1], [[1] * 6]), "observations"),
    (Demonstration(0, 1, 2, [0, 1, 0], [[0.0] * 4], [7], [[1] * 6]), "actions"),
    (Demonstration(0, 1, 2, [0, 1, 0], [[0.0] * 4], [1], [[1, 0, 1, 1, 1, 1]]), "actions"),
    (Demonstration(0, 1, 2, [0, 1, 0], [[0.0] * 4], [1], [[1] * 5]), "masks"),
    (Actuation(dbs=0, flight=0, step=0, next_node=6, perception_t=0.0), "next_node"),
    (LinkControl(link="airr", spec={}, action="set"), "link"),
    (LinkControl(link="air", spec={"up": 3}, action="set"), "spec"),
    (ClockTick(n=1, sent={"air/up": -3}), "sent"),
    (ClockTick(n=1, sent={"air/up": 1 << 50}), "sent"),
    (ClockAck(n=0, endpoint="twin", sent={}), "n"),
    (Hello(role="intruder", instance="x", clock="lockstep"), "role"),
    (Telemetry(0, 0, 0, 1, 0.0, 0.0, 0.0, 0.0, t=float("inf"), visited=[0] * 5, served=[0.0] * 5), "t"),
])
def test_validate_names_the_field_out_of_range(msg, field):
    with pytest.raises(InvalidError, match=f"{msg.kind}.{field}"):
        decode(encode(msg)).validate(LIMITS)


def test_without_a_scenario_a_dbs_id_is_held_to_the_largest_fleet():
    """A tool that knows no scenario (``bridge record``'s derived channels) takes every DBS of any
    fleet a scenario may have, and no more."""
    tel = lambda d: Telemetry(d, 0, 0, 1, 0.0, 0.0, 0.0, 0.0, visited=[0] * 5, served=[0.0] * 5)  # noqa: E731
    assert decode(encode(tel(7))).validate(None).dbs == 7
    with pytest.raises(InvalidError, match="telemetry.dbs"):
        decode(encode(tel(8))).validate(None)


def test_valid_samples_pass_validation():
    ok = [WindReport(3, 1.5, 2.0, 4.0, 0.5), RequestReport(2, [1, 2], [0.0, 1.0], [1e6, 1e6]),
          Telemetry(0, 4, 2, 3, 10.0, 5.0, 1.0, 2.0, visited=[0, 1, 0, 0, 1], served=[0.0, 3.0, 0, 0, 2.0]),
          Demonstration(0, 1, 2, [0, 2, 0], [[0.1] * 4, [0.2] * 4], [2, 0], [[1] * 6, [1, 0, 1, 1, 1, 1]]),
          Actuation(0, 2, 3, 4, 5.5), ClockTick(n=3, sent={"air/up": 5}), Hello(role="twin", instance="a", clock="realtime")]
    for m in ok:
        assert decode(encode(m)).validate(LIMITS) == m


@settings(max_examples=400, deadline=None)
@given(hostile_maps())
def test_hostile_maps_are_refused_with_a_decode_error_only(payload):
    """Whatever the values, decoding and validation either accept the message or raise a
    DecodeError naming its cause (schema or invalid): never another exception."""
    try:
        msg = open_envelope(payload).msg
        msg.validate(LIMITS)
    except DecodeError as exc:
        assert exc.reason in ("schema", "invalid", "checksum", "oversize")
