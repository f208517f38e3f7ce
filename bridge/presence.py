"""Presence that cannot be faked: a process announces itself with a signed ``hello`` about once
a wall second, and counts its peer as there only while the peer's authenticated hellos keep
coming (within ``timeout_s``, 30 wall seconds by default: generous, so that a loaded machine
never makes a live peer flicker out of a lockstep run, which would change the run) and, with
zenoh, while the peer's liveliness token is there (its going is noticed at once).  A
liveliness token alone proves nothing: any session may declare ``alive/twin``; a peer that
dies while someone else holds its token is noticed when its hellos stop.  The token's
arrival is an event that can be missed (a subscriber's history is one answer to one query,
and a loaded peer may answer it late or never): while the peer's hellos come and its token
has not been seen, the token is asked for again, a liveliness query each ``period_s``.

::

    presence = Presence(transport, fleet, "physical", "twin", clock, "lockstep", keyring,
                        on_change=lambda alive, instance: ...)
    presence.start()          # declares this process's token, starts announcing
    presence.present()        # the peer is there (fresh authenticated hello, token present)
    presence.peer_t           # the peer's scenario clock in its last hello
    presence.close()

A hello carries the role, a random ``instance`` id (a new one: the peer restarted) and its
clock mode; a peer on the other clock is reported once through ``on_mismatch`` and never
counts as present.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from typing import Any, Callable

from . import keys
from .auth import Gate, KeyRing
from .messages import Hello, Limits, encode

log = logging.getLogger(__name__)


def mismatch_text(own: str, peer_role: str, peer_clock: str) -> str:
    return (f"the {peer_role} process runs --clock {peer_clock} and this one --clock {own}: restart this one with "
            f"--clock {peer_clock} (both processes need the same --clock)")


class Presence:
    def __init__(self, transport: Any, fleet: str, role: str, peer: str, clock: Any, clock_mode: str,
                 keyring: KeyRing | None = None, period_s: float = 1.0, timeout_s: float = 30.0,
                 on_change: Callable[[bool, str], None] | None = None,
                 on_mismatch: Callable[[str], None] | None = None) -> None:
        self.transport, self.fleet, self.role, self.peer = transport, fleet, role, peer
        self.clock, self.clock_mode = clock, clock_mode
        self.period_s, self.timeout_s = period_s, timeout_s
        self.on_change, self.on_mismatch = on_change, on_mismatch
        self.instance = uuid.uuid4().hex[:12]
        self._signer = keyring.signer(role) if keyring is not None else None
        self.gate = Gate(keyring, Limits())
        self._lock = threading.Lock()
        self._change_lock = threading.Lock()  # one change reported at a time, in order
        self._token_events = 0  # token events seen (a query's answer is stale if one came meanwhile)
        self._last_wall = -float("inf")
        self.peer_instance = ""
        self.peer_t = -float("inf")
        self._token = None  # None: no liveliness here (not zenoh); else whether the peer's token is there
        self._was_present = False
        self._mismatch_said = False
        self.mismatch: str | None = None
        """Set when the peer announced the other clock (it never counts as present)."""
        self._seq = time.time_ns() // 1000
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        transport.subscribe(keys.hello(fleet, peer), self._on_hello)
        if hasattr(transport, "session"):
            from .lockstep import watch_liveliness

            self._token = False
            watch_liveliness(transport, keys.liveliness(fleet, peer), self._on_token)

    # ------------------------------------------------------------------ peer
    def _on_hello(self, key: str, payload: bytes) -> None:
        msg = self.gate.open(payload, (self.peer,))
        if not isinstance(msg, Hello) or msg.role != self.peer:
            return
        if self.saw_clock(msg.clock):
            return
        with self._lock:
            self._last_wall = time.monotonic()
            self.peer_t = max(self.peer_t, msg.t) if msg.instance == self.peer_instance else msg.t
            self.peer_instance = msg.instance
        self._changed()

    def saw_clock(self, peer_clock: str) -> bool:
        """The peer (authenticated by the caller: its hello, or its lockstep ticks) runs
        ``peer_clock``; if that is the other clock, report it once and return True."""
        if peer_clock == self.clock_mode:
            return False
        if not self._mismatch_said:
            self._mismatch_said = True
            self.mismatch = mismatch_text(self.clock_mode, self.peer, peer_clock)
            if self.on_mismatch is not None:
                self.on_mismatch(self.mismatch)
        return True

    def _on_token(self, key: str, alive: bool) -> None:
        with self._lock:
            self._token = alive
            self._token_events += 1
            if not alive:
                self._last_wall = -float("inf")  # gone: wait for a new hello
        self._changed()

    def present(self) -> bool:
        """The peer announced itself, authenticated, within ``timeout_s`` wall seconds (and its
        liveliness token is there)."""
        with self._lock:
            token = self._token
        return self._hello_fresh() and token is not False

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` wall seconds for the peer; True if it is there (False at once
        if it announced the other clock: it will never be)."""
        deadline = time.monotonic() + timeout
        while not self.present():
            if time.monotonic() >= deadline or self.mismatch is not None:
                return False
            time.sleep(0.05)
        return True

    def _hello_fresh(self) -> bool:
        """An authenticated hello came within ``timeout_s`` wall seconds."""
        with self._lock:
            return time.monotonic() - self._last_wall <= self.timeout_s

    def _ask_token(self) -> None:
        """The peer's hellos come but its token was not seen: ask zenoh whether it is there
        (the subscriber's history may have been missed).  An answer overtaken by a token event
        is dropped."""
        from .lockstep import alive_roles

        with self._lock:
            events = self._token_events
        there = self.peer in alive_roles(self.transport, self.fleet, timeout=min(0.5, self.period_s)).get(
            self.fleet, set())
        with self._lock:
            if there and self._token is False and self._token_events == events:
                self._token = True
                log.info("the %s token was there but its arrival was not seen", self.peer)

    def _changed(self) -> None:
        with self._change_lock:  # callers on zenoh's threads and this one's: compare and report as one step
            now = self.present()
            if now == self._was_present:
                return
            self._was_present = now
            if self.on_change is not None:
                try:
                    self.on_change(now, self.peer_instance)
                except Exception:  # the owner's problem; presence keeps going
                    log.exception("presence callback failed")

    # ------------------------------------------------------------------ self
    def announce(self) -> None:
        self._seq += 1
        msg = Hello(role=self.role, instance=self.instance, clock=self.clock_mode, t=self.clock.now(), src=self.role,
                    seq=self._seq)
        self.transport.publish(keys.hello(self.fleet, self.role), encode(msg, self._signer))

    def start(self) -> "Presence":
        """Declare this process's liveliness token and announce every ``period_s``."""
        if hasattr(self.transport, "declare_token"):
            self.transport.declare_token(keys.liveliness(self.fleet, self.role))
        self.announce()
        self._thread = threading.Thread(target=self._run, name=f"presence-{self.role}", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.announce()
            except Exception as exc:  # the transport is closing
                log.debug("hello not sent: %s", exc)
            if self._token is False and self._hello_fresh():
                self._ask_token()
            self._changed()  # a peer whose hellos stopped is gone; one whose token was found is here

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.period_s + 1)


__all__ = ["Presence", "mismatch_text"]
