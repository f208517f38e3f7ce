"""Presence over real zenoh sessions: a peer counts once its signed hellos come and its liveliness
token is there, goes at once with its session, and is found even when its token's arrival was missed."""

from __future__ import annotations

import threading

import pytest

from bridge import lockstep
from bridge.auth import KeyRing
from bridge.clock import ManualClock
from bridge.presence import Presence

from bridge_fixtures import wait_for, zenoh_pair

RING = KeyRing.from_secret(b"presence-test-secret-0123456789abcdef")


class Changes:
    def __init__(self) -> None:
        self.seen: list[bool] = []
        self.cond = threading.Condition()

    def __call__(self, alive: bool, instance: str) -> None:
        with self.cond:
            self.seen.append(alive)
            self.cond.notify_all()


def pair(a, b, changes, period_s=0.2):
    """The twin's presence (watching the physical process) on ``a``, the physical one's on ``b``."""
    clock = ManualClock()
    tw = Presence(a, "pres", "twin", "physical", clock, "lockstep", RING, period_s=period_s, on_change=changes)
    ph = Presence(b, "pres", "physical", "twin", clock, "lockstep", RING, period_s=period_s)
    return tw, ph


def test_a_peer_appears_once_and_goes_with_its_session():
    changes = Changes()
    with zenoh_pair() as (a, b, _):
        tw, ph = pair(a, b, changes)
        try:
            tw.start()
            ph.start()
            assert wait_for(lambda: tw.present(), 10.0)
            ph.close()
            b.close()  # the token goes with the session, long before the hellos' timeout
            assert wait_for(lambda: not tw.present(), 5.0)
            assert wait_for(lambda: changes.seen == [True, False], 5.0), changes.seen
        finally:
            tw.close()
            ph.close()


@pytest.mark.parametrize("late", [False, True])
def test_a_peer_whose_token_arrival_was_missed_is_found_by_asking(monkeypatch, late):
    """The token is there, but the subscriber never hears of it (a history answer lost): the
    hellos alone must not make the peer present, and asking zenoh finds the token."""
    real = lockstep.watch_liveliness

    def deaf_to_the_first_put(transport, keyexpr, on_change):
        heard = []

        def cb(key, alive):
            if alive and not heard:
                heard.append(key)  # the arrival that never reached the presence
                return
            on_change(key, alive)

        return real(transport, keyexpr, cb)

    monkeypatch.setattr(lockstep, "watch_liveliness", deaf_to_the_first_put)
    changes = Changes()
    with zenoh_pair() as (a, b, _):
        clock = ManualClock()
        ph = Presence(b, "pres", "physical", "twin", clock, "lockstep", RING, period_s=0.2)
        if late:  # the token declared before the watcher: it arrives as the subscriber's history
            ph.start()
        tw = Presence(a, "pres", "twin", "physical", clock, "lockstep", RING, period_s=0.2, on_change=changes)
        try:
            tw.start()
            if not late:
                ph.start()
            assert wait_for(lambda: tw.present(), 10.0)
            assert wait_for(lambda: changes.seen == [True], 5.0), changes.seen
            b.close()
            assert wait_for(lambda: changes.seen == [True, False], 5.0), changes.seen
        finally:
            tw.close()
            ph.close()


def test_without_the_fallback_a_missed_arrival_leaves_the_peer_absent(monkeypatch):
    """The case the query is for: with the arrival lost and no asking, the peer never counts."""
    real = lockstep.watch_liveliness
    monkeypatch.setattr(lockstep, "watch_liveliness",
                        lambda t, k, on_change: real(t, k, lambda key, alive: None if alive else on_change(key, alive)))
    monkeypatch.setattr(Presence, "_ask_token", lambda self: None)
    with zenoh_pair() as (a, b, _):
        tw, ph = pair(a, b, Changes())
        try:
            tw.start()
            ph.start()
            assert wait_for(lambda: tw._hello_fresh(), 10.0)
            assert not wait_for(lambda: tw.present(), 1.5)
        finally:
            tw.close()
            ph.close()
