"""Robustness and interoperability through real zenoh sessions."""

import hashlib
import hmac
import threading
import zlib

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings, strategies as st

from bridge import keys
from bridge.auth import KeyRing, derive
from bridge.clock import ManualClock
from bridge.control import ControlAgent
from bridge.faults import LinkSpec
from bridge.link import FaultyLink
from bridge.errors import DecodeError
from bridge.messages import Actuation, Demonstration, Stamper, Telemetry, WindReport, decode, encode

from bridge_fixtures import wait_for, wait_routed, zenoh_pair

FLEET = "fz"
EVERY_KEY = [keys.sensing(FLEET, "wind"), keys.backhaul(FLEET, "requests"), keys.telemetry(FLEET, 0),
             keys.demo(FLEET, 0), keys.actuation(FLEET, 0), keys.link_control(FLEET, "air"),
             keys.link_ack(FLEET, "air"), keys.link_stats(FLEET, "air"), keys.liveliness(FLEET, "x")]
VALID = [encode(WindReport(1, 0.0, 1.0, 2.0, 3.0, seq=1)),
         encode(Demonstration(dbs=0, flight=1, world_seed=2, nodes=[0, 1], observations=[[0.5, 0.5]], actions=[1],
                              seq=2)),
         encode(Actuation(dbs=0, flight=1, step=2, next_node=3, perception_t=1.0, seq=3))]


@st.composite
def garbage(draw):
    if draw(st.booleans()):
        return draw(st.binary(min_size=0, max_size=200))
    data = bytearray(draw(st.sampled_from(VALID)))
    op = draw(st.sampled_from(["flip", "truncate", "insert", "trailer"]))
    if op == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
    elif op == "truncate":
        data = data[:draw(st.integers(0, len(data) - 1))]
    elif op == "insert":
        i = draw(st.integers(0, len(data)))
        data[i:i] = draw(st.binary(min_size=1, max_size=8))
    else:  # a mutated body with a recomputed (valid) CRC: must fail on schema instead
        i = draw(st.integers(0, len(data) - 11))
        data[i] ^= draw(st.integers(1, 255))
        data[-4:] = zlib.crc32(bytes(data[:-4])).to_bytes(4, "big")
    return bytes(data)


@pytest.fixture(scope="module")
def served():
    with zenoh_pair() as (a, b, endpoint):
        clock = ManualClock()
        link = FaultyLink("air", "up", None, clock, transport=b, endpoint="twin")
        agent = ControlAgent(b, FLEET, [link], endpoint="twin")
        got = []
        cond = threading.Condition()

        def on_msg(key, msg):
            with cond:
                got.append(msg)
                cond.notify_all()

        link.subscribe(keys.all_keys(FLEET), on_msg)
        for key in EVERY_KEY:
            wait_routed(a, key)
        yield a, b, link, agent, got
        agent.close()
        link.close()


SEQ = iter(range(1000, 10**9))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payloads=st.lists(garbage(), min_size=1, max_size=3))
def test_random_and_mutated_bytes_on_every_key_are_counted_and_service_continues(served, payloads):
    """Every payload off the wire is accounted for (delivered, or refused by a counted cause),
    nothing raises into zenoh, and the service goes on: a fresh valid message still passes."""
    a, b, link, agent, got = served
    before = link.stats()
    agent_before = agent.counters["received"]
    for payload in payloads:
        for key in EVERY_KEY:
            a.publish(key, payload)
    a.publish(keys.telemetry(FLEET, 0), encode(Telemetry(0, 0, 0, 0, 1.0, 2.0, 3.0, 4.0, seq=next(SEQ))))
    n = len(EVERY_KEY)
    sent = len(payloads) * n + 1  # the link hears the whole fleet (a put on the liveliness key too)
    assert wait_for(lambda: link.stats()["received"] == before["received"] + sent, timeout=10)
    after = link.stats()
    refused = sum(after["rejected"].values()) - sum(before["rejected"].values())
    assert after["delivered"] - before["delivered"] + refused == sent
    assert after["delivered"] > before["delivered"]  # the fresh telemetry
    assert wait_for(lambda: agent.counters["received"] == agent_before + len(payloads), timeout=10)
    assert b.callback_errors == 0 and after["callback_errors"] == 0


def test_actuation_decodes_with_raw_zenoh_and_plain_msgpack():
    key = b"0123456789abcdef0123456789abcdef"
    with zenoh_pair() as (a, b, endpoint):
        raw = zenoh.open(_raw_config(endpoint))
        try:
            box, ev = [], threading.Event()
            sub = raw.declare_subscriber(keys.actuation("*", "*"), lambda s: (box.append(s.payload.to_bytes()),
                                                                               ev.set()))
            try:
                wait_routed(a, keys.actuation(FLEET, 7))
                clock = ManualClock(12.5)
                link = FaultyLink("air", "down", LinkSpec(), clock, transport=a, endpoint="twin",
                                  keys=KeyRing.from_secret(key), sign="twin")
                msg = Stamper("twin", clock)(Actuation(dbs=7, flight=3, step=4, next_node=2, perception_t=12.0))
                link.send(keys.actuation(FLEET, 7), msg)
                assert ev.wait(5)
            finally:
                sub.undeclare()
        finally:
            raw.close()
    payload = box[0]
    d = msgpack.unpackb(payload)  # no bridge decoder involved
    assert d["v"] == 2 and d["kind"] == "actuation" and d["dbs"] == 7 and d["next_node"] == 2
    assert d["seq"] == 1 and d["t"] == 12.5 and d["src"] == "twin" and d["perception_t"] == 12.0
    # checks documented in docs/protocol.md, done with the standard library only
    assert zlib.crc32(payload[:-4]).to_bytes(4, "big") == d["crc"] == payload[-4:]
    assert d["kid"] == "twin"
    role_key = hmac.new(key, b"dronetwin-key:twin", hashlib.sha256).digest()  # the twin's key from the secret
    assert role_key == derive(key, "twin")
    assert hmac.new(role_key, payload[:-42], hashlib.sha256).digest() == d["tag"] == payload[-42:-10]


def _raw_config(endpoint):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    return conf
