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
