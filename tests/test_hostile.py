"""One bad message from anyone on the network must never crash, hang or steer the system.

* Property-based fuzzing through real zenoh sessions of every key each process subscribes to
  (the twin's and the physical process's objects, in this test process, on their own sessions):
  random bytes, schema-shaped maps with hostile values, tampered real messages, well-formed
  messages signed with the wrong key or with another role's; nothing escapes into zenoh, every
  payload is counted once by exactly one gate, nothing forged is believed or stored, and a
  genuine message still passes afterwards.
* A live run with a forger (a third zenoh session with no key, plain zenoh and msgpack) sending
  one of each forgery the system was once fooled by, compared with a clean run: the same
  flights (nothing steered, nothing lost), the run finishes (nothing hangs), each forgery
  counted.
* ``kill -9`` of the physical process: a new one on the same port flies with the twin still up.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from bridge import keys
from bridge.auth import KeyRing, SigningKey
from bridge.clock import ManualClock
from bridge.messages import (Actuation, ClockAck, ClockTick, Demonstration, Hello, LinkControl, RequestReport, Stamper,
                             Telemetry, WindReport, encode)
from bridge.transport import ZenohTransport, zenoh_config
from tests.bridge_fixtures import free_port, wait_for
from tests.hostile_fixtures import payloads
from tests.live_fixtures import ROOT, Proc, env, flights, physical, trajectory, twin, write_scenario

SECRET = b"hostile-test-secret-32-bytes-ok!"
RING = KeyRing.from_secret(SECRET)
WRONG = SigningKey("physical", b"not-the-key-not-the-key-not-the!")
FLEET = "hostile"


def _pair():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohTransport(zenoh_config(listen=[ep], mode="router"), name="attacker")
    proc = ZenohTransport(zenoh_config(connect=[ep], mode="client", defaults={"connect/timeout_ms": 5000}),
                          name="victim")
    return router, proc


def _samples(sc):
    C = sc.clusters.count
    from physical.observation import obs_dim

    return [
        WindReport(1, 100.0, 100.0, 3.0, 1.0, flight=0, t_local=5.0),
        RequestReport(cluster=1, users=[3, 4], request_times=[100.0, 200.0], sizes_bits=[1e6, 1e6], flight=0),
        Telemetry(0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0, visited=[1] * C, served=[0.0] * C),  # "every cluster visited"
        Demonstration(0, 99, 7, [0, 1, 0], [[0.0] * obs_dim(C)] * 2, [1, 0], [[1] * (C + 1)] * 2),
        Demonstration(0, 98, 8, [0, 1, 0], [[0.0] * 3] * 2, [1, 0], [[1] * (C + 1)] * 2),  # the wrong width
        LinkControl(link="air", spec={"up": {"partition": True}, "down": {"partition": True}}, action="set"),
        ClockTick(n=5, sent={"air/up": 1 << 39}, t=1e9),  # far in the future, huge counts
        ClockAck(n=10**9, endpoint="twin", sent={"air/down": 1 << 39}),
        Hello(role="twin", instance="impostor", clock="lockstep"),
        Hello(role="physical", instance="impostor", clock="lockstep"),
        Actuation(dbs=0, flight=0, step=0, next_node=0, perception_t=0.0),
    ]


def _stamped(samples, src):
    stamp = Stamper(src, ManualClock(), start=10**12)
    return [stamp(m) for m in samples]


# --------------------------------------------------------------------------- the twin, fuzzed
@pytest.fixture(scope="module")
def twin_under_fire(tmp_path_factory):
    from learning.gail import GAILConfig
    from physical.scenario import load
    from twin.process import TwinProcess

    tmp = tmp_path_factory.mktemp("twin")
    sc = load(write_scenario(tmp, fleet=FLEET), role="twin")
    attacker, victim = _pair()
    cfg = GAILConfig()
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, steps_per_epoch=200, train_worlds=16))
    tw = TwinProcess(sc, victim, ManualClock(), tmp / "state", lockstep=True, config=cfg, echo=lambda s: None,
                     keys_=RING)
    watched = [keys.backhaul(FLEET, "wind"), keys.backhaul(FLEET, "requests"), keys.telemetry(FLEET, 0),
               keys.demo(FLEET, 0), keys.link_control(FLEET, "air"), keys.clock(FLEET, "tick"),
               keys.hello(FLEET, "physical")]
    for k in watched:
        assert wait_for(lambda: attacker.has_subscribers(k), 10), k
    yield sc, attacker, victim, tw, watched
    tw.close()
    victim.close()
    attacker.close()


def _gates(tw):
    return [tw.back.gate, tw.air_up.gate, tw.control.gate, tw.follower.gate, tw.presence.gate]


def _received(gates):
    return sum(int(g.counters.get("received", 0)) for g in gates)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=st.data())
def test_the_twin_counts_every_hostile_payload_and_believes_none(twin_under_fire, data):
    sc, attacker, victim, tw, watched = twin_under_fire
    forged = _stamped(_samples(sc), "physical")
    batch = data.draw(st.lists(st.one_of(payloads(forged, WRONG), payloads(forged, RING.signer("twin")),
                                         st.sampled_from([encode(m) for m in forged]),
                                         st.sampled_from([encode(m, WRONG) for m in forged])),
                               min_size=1, max_size=4))
    gates = _gates(tw)
    before, stored, clock = _received(gates), len(tw.store), tw.clock.now()
    specs = [l.spec for l in tw.links]
    for payload in batch:
        for k in watched:
            attacker.publish(k, payload)
    assert wait_for(lambda: _received(gates) == before + len(batch) * len(watched), timeout=20), \
        (_received(gates) - before, len(batch) * len(watched))
    assert len(tw.store) == stored and not tw.learners[0].pending and tw.clock.now() == clock  # nothing believed
    assert [l.spec for l in tw.links] == specs and not tw.presence.present()
    assert victim.callback_errors == 0 and all(l.count("callback_errors") == 0 for l in tw.links)


def test_the_twin_still_hears_the_genuine_after_the_attack(twin_under_fire):
    sc, attacker, victim, tw, watched = twin_under_fire
    C = sc.clusters.count
    # an attack of its own (the fuzzing test may run on another worker): every sample, unsigned
    forged, gates = _stamped(_samples(sc), "physical"), _gates(tw)
    before = _received(gates)
    for m in forged:
        for k in watched:
            attacker.publish(k, encode(m))
    assert wait_for(lambda: _received(gates) == before + len(forged) * len(watched), timeout=20)
    tel = Stamper("physical", ManualClock(), start=10**13)(
        Telemetry(0, 3, 0, 0, 0.0, 0.0, 0.0, 0.0, visited=[0] * C, served=[0.0] * C))
    attacker.publish(keys.telemetry(FLEET, 0), encode(tel, RING.signer("physical")))
    assert wait_for(lambda: (3, 0) in tw.learners[0].pending, timeout=10)
    refused = tw.refusals()
    assert sum(refused["air/up"].values()) > 0 and sum(refused["clock"].values()) > 0
    assert refused["hello"]["bad_tag"] + refused["hello"]["unsigned"] > 0


# --------------------------------------------------------------------------- the physical process, fuzzed
@pytest.fixture(scope="module")
def physical_under_fire(tmp_path_factory):
    from physical.process import PhysicalProcess
    from physical.scenario import load

    tmp = tmp_path_factory.mktemp("phys")
    sc = load(write_scenario(tmp, fleet=FLEET))
    attacker, victim = _pair()
    ph = PhysicalProcess(sc, victim, ManualClock(), tmp / "out", lockstep=True, echo=lambda s: None, keys_=RING)
    watched = [keys.sensing(FLEET, "wind"), keys.sensing(FLEET, "requests"), keys.actuation(FLEET, 0),
               keys.link_control(FLEET, "air"), keys.clock(FLEET, "ack"), keys.hello(FLEET, "twin")]
    for k in watched:
        assert wait_for(lambda: attacker.has_subscribers(k), 10), k
    yield sc, attacker, victim, ph, watched
    ph.close()
    victim.close()
    attacker.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=st.data())
def test_the_physical_process_counts_every_hostile_payload_and_believes_none(physical_under_fire, data):
    sc, attacker, victim, ph, watched = physical_under_fire
    forged = _stamped(_samples(sc), "twin") + _stamped(_samples(sc), "physical")
    batch = data.draw(st.lists(st.one_of(payloads(forged, WRONG), payloads(forged, RING.signer("physical")),
                                         st.sampled_from([encode(m) for m in forged]),
                                         st.sampled_from([encode(m, SigningKey("twin", b"x" * 32))
                                                          for m in forged])),
                               min_size=1, max_size=4))
    gates = [ph.sense.gate, ph.air_down.gate, ph.control.gate, ph.lockstep.gate, ph.presence.gate]
    before = _received(gates)
    specs = [l.spec for l in ph.links]
    for payload in batch:
        for k in watched:
            attacker.publish(k, payload)
    assert wait_for(lambda: _received(gates) == before + len(batch) * len(watched), timeout=20)
    assert not ph._inbox and not ph.perception._flights  # no actuation taken, no report believed
    assert [l.spec for l in ph.links] == specs and not ph.presence.present() and not ph.lockstep._acks
    assert victim.callback_errors == 0 and all(l.count("callback_errors") == 0 for l in ph.links)


# --------------------------------------------------------------------------- a live run under attack
FORGER = r"""
import sys, time, zlib, msgpack, os
sys.path.insert(0, {root!r})
import zenoh
from bridge.transport import ZenohTransport, zenoh_config
from bridge import keys
F = {fleet!r}
C = 5
def crc(d):
    d = dict(d); d["kid"] = ""; d["tag"] = b""; d["crc"] = b"\0" * 4
    b = msgpack.packb(d)
    return b[:-4] + zlib.crc32(b[:-4]).to_bytes(4, "big")
def fake(d):  # a well-formed message with a made-up tag
    d = dict(d); d["kid"] = d["src"]; d["tag"] = os.urandom(32); d["crc"] = b"\0" * 4
    b = msgpack.packb(d)
    return b[:-4] + zlib.crc32(b[:-4]).to_bytes(4, "big")
seq = [10**15]
def m(kind, src, **f):
    seq[0] += 1
    return {{"v": 2, "kind": kind, "seq": seq[0], "t": 0.0, "src": src, **f}}
tel = dict(dbs=0, flight=0, step=1, node=0, x=0.0, y=0.0, energy_used_j=0.0, energy_return_j=0.0, t_decide=0.0,
           visited=[1] * C, served=[0.0] * C)
attacks = {{
    keys.telemetry(F, 0): lambda: [crc(m("telemetry", "physical", **tel)), fake(m("telemetry", "physical", **tel)),
                                   crc(m("telemetry", "physical", **{{**tel, "node": 99}})), os.urandom(64)],
    keys.clock(F, "tick"): lambda: [crc(m("clock_tick", "physical", n=3, sent={{"air/up": "x"}}, instance="")),
                                    fake(m("clock_tick", "physical", n=10**6, sent={{"air/up": 1 << 39}}, instance="z")),
                                    fake({{**m("clock_tick", "physical", n=7, sent={{}}, instance="z"), "t": 1e9}}),
                                    os.urandom(48)],
    keys.clock(F, "ack"): lambda: [crc(m("clock_ack", "twin", n=1, endpoint="twin", sent={{"air/down": "bad"}},
                                         next_due=-1.0, instance="")),
                                   fake(m("clock_ack", "twin", n=2, endpoint="twin", sent={{"air/down": 1 << 39}},
                                          next_due=-1.0, instance="z"))],
    keys.demo(F, 0): lambda: [fake(m("demo", "physical", dbs=0, flight=i, world_seed=3000000 + i, nodes=[0, 1, 0],
                                     observations=[[0.0] * 221] * 2, actions=[1, 0], masks=[[1] * 6] * 2))
                              for i in range(10)] + [crc(m("demo", "physical", dbs=0, flight=500, world_seed=1,
                                                           nodes=[0], observations=[[0.0] * 7], actions=[0],
                                                           masks=[[1] * 6]))],
    keys.link_control(F, "air"): lambda: [crc(m("link_control", "operator", link="air", spec={{"up": {{"partition": True}},
                                                "down": {{"partition": True}}}}, action="set", request_id="x"))],
    keys.actuation(F, 0): lambda: [fake(m("actuation", "twin", dbs=0, flight=f, step=s, next_node=0, perception_t=0.0))
                                   for f in range(3) for s in range(6)],
    keys.hello(F, "twin"): lambda: [fake(m("hello", "twin", role="twin", instance="impostor", clock="lockstep"))],
    keys.hello(F, "physical"): lambda: [fake(m("hello", "physical", role="physical", instance="impostor",
                                              clock="realtime"))],
}}
conf = zenoh_config(connect=["tcp/127.0.0.1:{port}"], mode="client",
                    defaults={{"connect/timeout_ms": 20000, "connect/exit_on_failure": True}})
with ZenohTransport(conf, name="forger") as t:
    t.declare_token(keys.liveliness(F, "twin"))       # an impostor's presence
    t.declare_token(keys.liveliness(F, "physical"))
    print("forger up", flush=True)
    n = 0
    deadline = time.time() + {duration}
    while time.time() < deadline:
        for key, make in attacks.items():
            for p in make():
                t.publish(key, p)
                n += 1
        time.sleep(0.05)
    print("forged", n, flush=True)
"""


def _run(tmp, name, port_attack=None, n_flights=3):
    sc = write_scenario(tmp, fleet=FLEET, name=f"{name}.toml")
    port = free_port()
    e = env()
    tw = twin(sc, tmp / name / "twin", port, e)
    ph = physical(sc, tmp / name / "phys", port, e, n_flights)
    forger = None
    try:
        if port_attack:
            ph.wait_for("listening on", timeout=60)
            forger = subprocess.Popen([sys.executable, "-c", FORGER.format(root=str(ROOT), fleet=FLEET, port=port,
                                                                          duration=port_attack)],
                                      cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        t0 = time.monotonic()
        assert ph.wait(400) == 0, "\n".join(ph.lines[-30:])
        took = time.monotonic() - t0
    finally:
        ph.stop()
        tw.stop()
        if forger is not None and forger.poll() is None:
            forger.kill()
    out = forger.communicate(timeout=30)[0] if forger is not None else ""
    return tmp / name, tw, out, took


def test_a_forger_steers_nothing_loses_nothing_stalls_nothing(tmp_path):
    clean, tw_clean, _, took_clean = _run(tmp_path, "clean")
    attacked, tw_att, out, took = _run(tmp_path, "attacked", port_attack=120)
    assert "forger up" in out, out
    assert trajectory(attacked / "phys") == trajectory(clean / "phys")  # nothing steered
    assert took < took_clean + 120, (took, took_clean)  # progress within a bound: no stall
    # nothing lost: the twin stored every genuine demonstration and no forged one
    from twin.store import DemoStore

    genuine = [r["flight"] for r in DemoStore(clean / "twin" / "demos.bin").records]
    assert [r["flight"] for r in DemoStore(attacked / "twin" / "demos.bin").records] == genuine
    last = flights(attacked / "phys")[-1]
    rej_air = last["links"]["air/down"]["rejected"]
    assert rej_air["bad_tag"] > 0 and last["auth"]["bad_tag"] > 0  # forged actuations
    assert sum(last["plane"]["clock"]["rejected"].values()) > 0  # forged acks
    assert sum(last["plane"]["control"]["rejected"].values()) > 0  # the unsigned partition
    assert last["plane"]["hello"]["rejected"]["bad_tag"] > 0  # an impostor twin's hellos
    stopped = next(l for l in tw_att.lines if "twin: stopped" in l)
    import json

    refused = json.loads(stopped.split("refused ", 1)[1])
    assert refused["air/up"]["unsigned"] > 0 and refused["air/up"]["bad_tag"] > 0  # telemetry, demos
    assert sum(refused["clock"].values()) > 0 and refused["hello"]["bad_tag"] > 0  # ticks, an impostor physical


def test_an_impostors_twin_token_makes_nobody_wait(tmp_path):
    """No twin, but a third session holding `alive/twin` (and sending made-up hellos): the DBS
    does not wait for actuations nobody will send; it decides on board at once, every flight."""
    sc = write_scenario(tmp_path, fleet=FLEET)
    port = free_port()
    e = env()
    ph = physical(sc, tmp_path / "phys", port, e, 3, "--wait-twin", "15", "--historical", "0")
    forger = None
    try:
        ph.wait_for("listening on", timeout=60)
        forger = subprocess.Popen([sys.executable, "-c", FORGER.format(root=str(ROOT), fleet=FLEET, port=port,
                                                                      duration=60)],
                                  cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert forger.stdout.readline().strip() == "forger up"  # its token is there while the DBS waits
        assert ph.wait(120) == 0
        assert ph.count("no twin appeared") == 1 and ph.count("twin appeared") == 1  # only the 'no twin' line
    finally:
        ph.stop()
        if forger is not None:
            forger.kill()
            forger.communicate(timeout=30)
    fl = flights(tmp_path / "phys")
    assert len(fl) == 3 and all(f["twin"] == 0 for f in fl)
    assert max(d["waited"] for f in fl for d in f["decisions"]) == 0.0


def test_a_new_physical_process_on_the_same_port_flies_with_the_twin_still_up(tmp_path):
    sc = write_scenario(tmp_path, fleet="rejoin")
    port = free_port()
    e = env()
    tw = twin(sc, tmp_path / "twin", port, e)
    ph = physical(sc, tmp_path / "p1", port, e, 100_000)
    ph2 = None
    try:
        line = ph.wait_for("physical: flight   1 ", timeout=400)
        assert " twin 0 " not in line, line
        ph.p.send_signal(signal.SIGKILL)
        ph.wait(30)
        tw.wait_for("physical disappeared", timeout=60)
        ph2 = physical(sc, tmp_path / "p2", port, e, 5)
        assert ph2.wait(400) == 0, "\n".join(ph2.lines[-20:]) + "\n--- twin:\n" + "\n".join(tw.lines[-20:])
        assert tw.p.poll() is None
    finally:
        for p in (ph, ph2, tw):
            if p is not None:
                p.stop()
    fl = flights(tmp_path / "p2")
    assert len(fl) == 5 and sum(f["twin"] for f in fl) > 0, [(f["twin"], f["onboard"]) for f in fl]
