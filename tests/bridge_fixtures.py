"""Shared helpers for the bridge tests (imported explicitly, not a conftest)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from typing import Callable, Iterator

from bridge.transport import ZenohTransport, zenoh_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate: Callable[[], bool], timeout: float = 5.0, poll: float = 0.005) -> bool:
    """Wait on an Event with a short timeout until ``predicate()`` holds."""
    ev = threading.Event()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        ev.wait(poll)
    return predicate()


@contextlib.contextmanager
def zenoh_pair(**overrides) -> Iterator[tuple[ZenohTransport, ZenohTransport, str]]:
    """Two real zenoh peer sessions on loopback: (listener, connector, endpoint)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    a = ZenohTransport(zenoh_config(listen=[endpoint]), name="a")
    try:
        b = ZenohTransport(zenoh_config(connect=[endpoint]), name="b")
        try:
            yield a, b, endpoint
        finally:
            b.close()
    finally:
        a.close()


def wait_routed(pub: ZenohTransport, key: str, timeout: float = 5.0) -> None:
    """Wait until the publisher session knows a subscriber matching ``key``."""
    assert wait_for(lambda: pub.has_subscribers(key), timeout), f"no subscriber routed for {key}"


class ZenohHarness:
    """A sender FaultyLink on one real zenoh session, a receiver FaultyLink on another.

    Both share one ManualClock.  ``settle()`` waits (on a Condition) until the receiver has
    seen every payload the sender transmitted, so a receiver's ``clock.now()`` is exact.
    """

    def __init__(self, spec, seed: int = 1, key: str = "dronetwin/ev/dbs/0/telemetry"):
        from bridge.clock import ManualClock
        from bridge.link import FaultyLink

        self._pair = zenoh_pair()
        self.a, self.b, self.endpoint = self._pair.__enter__()
        self.key = key
        self.clock = ManualClock()
        self.cond = threading.Condition()
        self.got = []
        self.send = FaultyLink("air", "up", spec, self.clock, rng_seed=seed, transport=self.a, endpoint="phys")
        self.recv = FaultyLink("air", "up", None, self.clock, rng_seed=0, transport=self.b, endpoint="twin")
        self.recv.subscribe("dronetwin/ev/**", self._on)
        wait_routed(self.a, key)

    def _on(self, key, msg):
        with self.cond:
            self.got.append(msg)
            self.cond.notify_all()

    def received(self) -> int:
        return self.recv._c["received"]

    def settle(self, timeout: float = 10.0) -> None:
        target = self.send._c["transmitted"]
        deadline = time.monotonic() + timeout
        with self.cond:  # a refused copy (a duplicate) notifies nobody: poll as well
            while not (ok := self.received() >= target) and time.monotonic() < deadline:
                self.cond.wait(0.005)
        assert ok, f"receiver saw {self.received()} of {target}"

    def drain(self) -> None:
        """Visit every pending due time in order, settling after each."""
        while (nxt := self.clock.next_due()) is not None:
            self.clock.set(max(nxt, self.clock.now()))
            self.settle()

    def stream(self, n: int, dt: float, make_msg) -> None:
        """Send ``n`` messages every ``dt`` scenario s, delivering due ones in exact order."""
        from bridge.messages import Stamper

        stamp = Stamper("phys", self.clock)
        for i in range(n):
            t_send = i * dt
            while (nxt := self.clock.next_due()) is not None and nxt <= t_send:
                self.clock.set(max(nxt, self.clock.now()))
                self.settle()
            self.clock.set(max(t_send, self.clock.now()))
            self.send.send(self.key, stamp(make_msg(i)))
            self.settle()
        self.drain()

    def close(self) -> None:
        self.send.close()
        self.recv.close()
        self._pair.__exit__(None, None, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
