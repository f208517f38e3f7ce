"""The faulty link over the in-memory transport (fast, exact)."""

import numpy as np
import pytest

from bridge.clock import ManualClock, RealtimeClock
from bridge.faults import LinkSpec
from bridge.link import FaultyLink
from bridge.messages import Telemetry, WindReport, Stamper
from bridge.transport import MemoryBus, MemoryTransport

from bridge_fixtures import wait_for

KEY = "dronetwin/t/dbs/0/telemetry"


def make(spec, seed=1, clock=None):
    clock = clock or ManualClock()
    bus = MemoryBus()
    tx, rx = MemoryTransport(bus), MemoryTransport(bus)
    send = FaultyLink("air", "up", spec, clock, rng_seed=seed, transport=tx, endpoint="phys")
    recv = FaultyLink("air", "up", None, clock, rng_seed=0, transport=rx, endpoint="twin")
    got = []
    recv.subscribe("dronetwin/t/**", lambda k, m: got.append(m))
    return clock, send, recv, got


def tele(i):
    return Telemetry(dbs=0, flight=0, step=i, node=1, x=float(i), y=0.0, energy_used_j=1.0, energy_return_j=2.0)


def run(spec, n=2000, seed=1, dt=0.01):
    clock, send, recv, got = make(spec, seed)
    stamp = Stamper("phys", clock)
    for i in range(n):
        send.send(KEY, stamp(tele(i)))
        clock.advance(dt)
    clock.run_until_idle()
    return send, recv, got


def test_clean_link_is_inline_and_exact():
    send, recv, got = run(LinkSpec(), n=100)
    assert [m.step for m in got] == list(range(100))
    s = send.stats()
    assert s["sent"] == s["transmitted"] == 100 and recv.stats()["delivered"] == 100


def test_loss_is_seeded():
    a = [m.seq for m in run(LinkSpec(loss=0.3), seed=5)[2]]
    b = [m.seq for m in run(LinkSpec(loss=0.3), seed=5)[2]]
    c = [m.seq for m in run(LinkSpec(loss=0.3), seed=6)[2]]
    assert a == b and a != c
    # switching on another fault does not change the loss pattern
    d = [m.seq for m in run(LinkSpec(loss=0.3, duplicate=0.2), seed=5)[2]]
    assert sorted(set(d)) == a


def test_constant_delay_delivers_at_due_time():
    clock, send, recv, got = make(LinkSpec(delay=1.0))
    stamp = Stamper("phys", clock)
    send.send(KEY, stamp(tele(0)))
    clock.advance(0.999)
    assert got == [] and send.pending() == 1
    clock.advance(0.001)
    assert len(got) == 1 and recv.age_samples()[0] == pytest.approx(1.0)


def test_order_keeping_jitter_never_reorders_and_reorder_does():
    _, recv, got = run(LinkSpec(delay=1.0, jitter=0.5), n=1000, dt=0.01)
    steps = [m.step for m in got]
    assert steps == sorted(steps) and recv.stats()["reordered"] == 0
    _, recv, got = run(LinkSpec(delay=1.0, jitter=0.5, reorder=True), n=1000, dt=0.01)
    assert recv.stats()["reordered"] > 100 and len(got) == 1000


def test_partition_drops_everything_and_clear_heals():
    clock, send, recv, got = make(LinkSpec())
    stamp = Stamper("phys", clock)
    send.set_spec(LinkSpec(partition=True))
    for i in range(50):
        assert send.send(KEY, stamp(tele(i))) is False
    assert got == [] and send.stats()["dropped"]["partition"] == 50
    send.clear()
    send.send(KEY, stamp(tele(99)))
    assert [m.step for m in got] == [99]


def test_value_noise_on_named_fields_only():
    clock, send, recv, got = make(LinkSpec(noise={"x": 2.0, "wind_u": 1.0}), seed=3)
    stamp = Stamper("phys", clock)
    for i in range(3000):
        send.send(KEY, stamp(tele(0)))
        send.send("dronetwin/t/sensing/wind", stamp(WindReport(1, 0.0, 0.0, 5.0, 7.0)))
    tel = [m for m in got if isinstance(m, Telemetry)]
    wind = [m for m in got if isinstance(m, WindReport)]
    xs = np.array([m.x for m in tel])
    assert abs(xs.mean()) < 0.15 and abs(xs.std() - 2.0) < 0.1
    assert all(m.y == 0.0 and m.energy_used_j == 1.0 for m in tel)
    u = np.array([m.wind_u for m in wind])
    assert abs(u.mean() - 5.0) < 0.1 and abs(u.std() - 1.0) < 0.05 and all(m.wind_v == 7.0 for m in wind)


def test_corruption_is_caught_by_checksum_and_counted():
    send, recv, got = run(LinkSpec(corrupt=0.2), n=2000)
    s, r = send.stats(), recv.stats()
    assert 300 < s["corrupted"] < 500
    assert r["checksum_errors"] == r["decode_errors"] == s["corrupted"]
    assert r["delivered"] == 2000 - s["corrupted"]


def test_duplication_counted_both_sides():
    send, recv, got = run(LinkSpec(duplicate=0.1), n=2000)
    s, r = send.stats(), recv.stats()
    # each copy is counted and dropped: the application sees every message once
    assert 150 < s["duplicated"] < 250 and r["duplicates"] == s["duplicated"] and len(got) == 2000
    # the lockstep barrier's one-counter read agrees with the full stats, duplicates not counted
    assert send.count("transmitted_distinct") == s["transmitted_distinct"] == 2000 < s["transmitted"]
    assert all(send.count(k) == s[k] for k in FaultyLink.COUNTERS) and recv.count("duplicates") == r["duplicates"]
    with pytest.raises(KeyError):
        send.count("transmitted_distnct")  # a misspelt counter is an error, not a silent 0


def test_rate_limit_spaces_messages_and_queue_limit_overflows():
    clock, send, recv, got = make(LinkSpec(rate_msgs=10.0, queue_limit=5))
    stamp = Stamper("phys", clock)
    for i in range(20):
        send.send(KEY, stamp(tele(i)))
    s = send.stats()
    assert s["dropped"]["queue"] == 15 and s["queued"] == 5
    clock.advance(0.25)
    assert len(got) == 2
    clock.advance(10.0)
    assert [m.step for m in got] == [0, 1, 2, 3, 4]
    assert np.allclose(send.delay_samples(), [0.1, 0.2, 0.3, 0.4, 0.5])


def test_callback_exception_is_counted_not_raised():
    clock = ManualClock()
    bus = MemoryBus()
    link = FaultyLink("air", "up", None, clock, transport=MemoryTransport(bus))
    link.subscribe("dronetwin/**", lambda k, m: 1 / 0)
    MemoryTransport(bus).publish(KEY, b"garbage")
    link.send(KEY, tele(0))
    st = link.stats()
    assert st["callback_errors"] == 1 and st["decode_errors"] == 1 and st["delivered"] == 1


def test_realtime_clock_delivery_thread():
    clock = RealtimeClock(time_scale=10.0)
    _, send, recv, got = make(LinkSpec(delay=1.0), clock=clock)  # 1 scenario s = 0.1 wall s
    try:
        stamp = Stamper("phys", clock)
        for i in range(5):
            send.send(KEY, stamp(tele(i)))
        assert got == []
        assert wait_for(lambda: len(got) == 5, timeout=3.0)
        ages = recv.age_samples()
        assert np.all(ages >= 1.0) and np.all(ages < 2.5)
    finally:
        send.close()
        recv.close()


def test_ge_chain_matches_theory_in_memory():
    p, r = 0.05, 0.25
    send, recv, got = run(LinkSpec(ge_p=p, ge_r=r), n=20000, dt=0.0)
    lost = send.stats()["dropped"]["burst"]
    # stationary bad fraction p / (p + r); losses are correlated (lag-1 factor 1 - p - r),
    # which inflates the variance of the count by (1 + lam) / (1 - lam)
    n, expect, lam = 20000, p / (p + r), 1 - p - r
    sd = np.sqrt(n * expect * (1 - expect) * (1 + lam) / (1 - lam))
    assert abs(lost - n * expect) < 4 * sd
