"""Lockstep: a barrier between two processes so a run is deterministic and as fast as the CPU
allows, while every message still crosses the transport and the faulty links.

One process is the *master* (it owns the scenario clock), the other the *follower*.  Each
step, on ``dronetwin/<fleet>/clock/tick`` and ``.../clock/ack``::

    master                                         follower
    clock.set(t)  (its links publish what is due)
    handles its own events at t, sends
    Tick(n, t, sent={link/dir: transmitted})  ---> waits until it has received that many
                                                   payloads on each of those links,
                                                   clock.set(t) (its links publish what is due),
                                                   handles its inbox at t, sends
    waits for the Ack, then until it has       <--- Ack(n, sent={...}, next_due)
    received that many payloads per link
    next t = min(own next event, links' next due, follower's next due, t + max_step)

Counting payloads *transmitted intact* (after loss, not corrupted: the receiver can attribute
them) against payloads *accepted from that sender* (:meth:`~bridge.link.FaultyLink.received_from`:
authenticated, valid, not a replay; a third party's payloads never count) makes the message
set of every step exact, so the same seeds give the same run.  Ticks and acks themselves pass
a :class:`~bridge.auth.Gate` (signed with the master's / follower's role key when a KeyRing is
given; a forged tick or ack is refused and counted, never waited for).

While it waits, the master resends the tick every half second (a follower ignores a tick it
has handled, repeating its ack), so a follower that joins or restarts mid-wait picks it up.
A follower that joins mid-run (or restarts) takes what was sent before its first tick as never
coming (its first step waits ``join_wait_s``, 2 s, for the payloads announced, then re-bases);
the master re-bases its counts when an ack carries a new follower ``instance``, and a
follower re-joins when a tick carries a new master ``instance`` (a restarted physical
process: its steps start again at 1).  A tick older than the last one of the same master, or
an ack for a step not yet announced, is refused as invalid.
Realtime mode has no barrier: the master announces its clock on the same tick key
(:func:`publish_time`, ``n = 0``) and a follower aligns its RealtimeClock to it
(:func:`follow_time`), so both stamp messages in one scenario time.
The master waits only while the follower is present (a caller's ``present`` function: the
authenticated presence of :mod:`bridge.presence`); a follower that dies mid-run stops the
waiting, and one that comes back joins at the next tick.  Waits have a wall-time limit (the
master's ``wait_s``, 10 min by default: a follower may train inside a step), after which the
master logs and goes on (no deadlock on a lost payload).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
import uuid
from typing import Any, Callable, Mapping

from . import keys
from .auth import Gate, KeyRing
from .messages import ClockAck, ClockTick, Limits, encode

log = logging.getLogger(__name__)


def link_id(link: Any) -> str:
    return f"{link.name}/{link.direction}"


def transmitted(links: Mapping[str, Any]) -> dict:
    """What a barrier message announces per link: the payloads sent intact so far."""
    return {k: l.count("transmitted_intact") for k, l in links.items()}


def _wait_received(links: Mapping[str, Any], sent: Mapping[str, int], src: str, deadline: float,
                   quiet: bool = False) -> bool:
    """Wait until each link has accepted ``sent[link]`` payloads from ``src`` (payloads of
    other sources, e.g. a forger's, do not count).  ``quiet``: a shortfall is expected (a
    join's first step): not logged."""
    while True:
        short = [k for k, n in sent.items() if k in links and links[k].received_from(src) < n]
        if not short:
            return True
        if time.monotonic() > deadline:
            if not quiet:
                log.warning("lockstep: still missing payloads on %s after the wait limit", short)
            return False
        time.sleep(0.0002)


def _signer(keyring: KeyRing | None, role: str) -> Any:
    return keyring.signer(role) if keyring is not None else None


class LockstepMaster:
    """The clock owner's side of the barrier.  ``keyring``: sign ticks with ``role``'s key and
    accept acks signed with ``peer``'s only."""

    def __init__(self, transport: Any, fleet: str, clock: Any, out_links: Mapping[str, Any],
                 in_links: Mapping[str, Any], present: Callable[[], bool], wait_s: float = 600.0,
                 endpoint: str = "master", on_slow: Callable[[str], None] | None = None, slow_s: float = 20.0,
                 keyring: KeyRing | None = None, role: str = "physical", peer: str = "twin") -> None:
        self.transport, self.fleet, self.clock = transport, fleet, clock
        self.out_links, self.in_links = dict(out_links), dict(in_links)
        self.present = present
        self.wait_s = wait_s
        self.endpoint = endpoint
        self.resend_s = 0.5
        self.on_slow, self.slow_s = on_slow, slow_s
        self.n = 0
        self.instance = uuid.uuid4().hex[:12]
        self.follower_next_due: float | None = None
        self.missed = 0
        self._signer = _signer(keyring, role)
        self._peer = (peer,)
        self.gate = Gate(keyring, Limits())
        self._seq = time.time_ns() // 1000  # above any earlier master's
        self._acks: dict[int, ClockAck] = {}
        self._follower = ""
        self._base: dict[str, int] = {}
        self._cond = threading.Condition()
        self._sub = transport.subscribe(keys.clock(fleet, "ack"), self._on_ack)

    def _on_ack(self, key: str, payload: bytes) -> None:
        msg = self.gate.open(payload, self._peer)
        if not isinstance(msg, ClockAck):
            return
        with self._cond:
            if msg.n > self.n:  # an ack of a step not announced yet: nobody honest sends it
                self.gate.count_refusal("invalid")
                return
            self._acks[msg.n] = msg
            self._cond.notify_all()

    def sync(self) -> bool:
        """Publish this step's tick and wait for the follower (if present). True if it acked."""
        with self._cond:
            self.n += 1
            n = self.n
        tick = ClockTick(n=n, sent=transmitted(self.out_links), instance=self.instance, t=self.clock.now(),
                         src=self.endpoint)
        self._publish(tick)
        if not self.present():
            self.follower_next_due = None
            return False
        deadline = time.monotonic() + self.wait_s
        resend = time.monotonic() + self.resend_s
        slow = time.monotonic() + self.slow_s
        with self._cond:
            while n not in self._acks:
                now = time.monotonic()
                if self.on_slow is not None and now >= slow:
                    self.on_slow(f"step {n}: no clock acknowledgement from the follower for {self.slow_s:g} s (it "
                                 f"may be training)")
                    slow = float("inf")
                left = deadline - now
                if left <= 0 or not self.present():
                    self.missed += 1
                    if left <= 0:
                        log.warning("lockstep: no ack for step %d within %.0f s", n, self.wait_s)
                    self.follower_next_due = None
                    return False
                if now >= resend:  # a follower that (re)joined after the tick missed it
                    self._publish(tick)
                    resend = now + self.resend_s
                self._cond.wait(min(left, 0.05))
            ack = self._acks.pop(n)
            for old in [k for k in self._acks if k < n]:
                del self._acks[old]
        if ack.instance != self._follower:  # a (re)started follower: its counts start at 0
            self._follower = ack.instance
            self._base = {k: self.in_links[k].received_from(ack.src) - int(v) for k, v in ack.sent.items()
                          if k in self.in_links}
        want = {k: int(v) + self._base.get(k, 0) for k, v in ack.sent.items()}
        _wait_received(self.in_links, want, ack.src, time.monotonic() + self.wait_s)
        self.follower_next_due = ack.next_due if ack.next_due >= 0 else None
        return True

    def _publish(self, tick: ClockTick) -> None:
        """Every copy is a new message (its own seq): a receiver refuses a replayed one."""
        self._seq += 1
        self.transport.publish(keys.clock(self.fleet, "tick"),
                               encode(dataclasses.replace(tick, seq=self._seq), self._signer))

    def close(self) -> None:
        self._sub.close()


class LockstepFollower:
    """The follower's side: ``on_step(t)`` runs for each tick, after the clock moved to ``t``
    and every payload the master sent before the tick has arrived.  ``keyring``: sign acks
    with ``role``'s key and accept ticks signed with ``peer``'s only."""

    def __init__(self, transport: Any, fleet: str, clock: Any, out_links: Mapping[str, Any],
                 in_links: Mapping[str, Any], on_step: Callable[[float], None], wait_s: float = 30.0,
                 endpoint: str = "follower", keyring: KeyRing | None = None, role: str = "twin",
                 peer: str = "physical", on_rejoin: Callable[[str], None] | None = None,
                 join_wait_s: float = 2.0) -> None:
        """``join_wait_s``: after joining a run under way, the first step's wait for the
        payloads its tick announces ends this soon (wall seconds; then ``wait_s``): the counts
        taken at the join may include payloads sent before it that never come, and a re-base
        need not wait the full limit to find that out."""
        self.transport, self.fleet, self.clock = transport, fleet, clock
        self.join_wait_s = join_wait_s
        self._settling = False
        self.out_links, self.in_links = dict(out_links), dict(in_links)
        self.on_step = on_step
        self.wait_s = wait_s
        self.endpoint = endpoint
        self.on_rejoin = on_rejoin
        self.steps = 0
        self.last_n = 0
        self.last_t = -math.inf
        self.master = ""
        self._last_ack: ClockAck | None = None
        self._base: dict[str, int] | None = None
        self._joined_mid_run = False
        self.instance = uuid.uuid4().hex[:12]
        self.last_tick_wall = None
        self._signer = _signer(keyring, role)
        self._peer = (peer,)
        self.gate = Gate(keyring, Limits())
        self._seq = time.time_ns() // 1000
        self._ticks: list[ClockTick] = []
        self._cond = threading.Condition()
        self._closed = False
        self._sub = transport.subscribe(keys.clock(fleet, "tick"), self._on_tick)

    def _on_tick(self, key: str, payload: bytes) -> None:
        msg = self.gate.open(payload, self._peer)
        if not isinstance(msg, ClockTick) or msg.n == 0:  # n = 0: a realtime master's time announcement
            return
        with self._cond:
            if msg.instance == self.master and msg.t < self.last_t - 1e-9:
                self.gate.count_refusal("invalid")  # the same master never goes back in time
                return
            self._ticks.append(msg)
            self._cond.notify_all()

    def run_once(self, timeout: float = 0.1) -> bool:
        """Handle the next tick if one comes within ``timeout`` wall seconds."""
        with self._cond:
            if not self._ticks:
                self._cond.wait(timeout)
            if not self._ticks:
                return False
            newest = self._ticks[-1]
            if newest.instance != self.master:
                # a master we have not followed yet (the first, or a restarted one): only its
                # newest tick matters (it may have flown on before waiting for us)
                if self.master and self.on_rejoin is not None:
                    self.on_rejoin(newest.instance)
                self.master, self.last_n, self._last_ack, self._base = newest.instance, 0, None, None
                tick = newest
                self._ticks.clear()
            else:
                tick = self._ticks.pop(0)
        if tick.n <= self.last_n:  # a resent tick: repeat the ack if it was the last one
            if tick.n == self.last_n and self._last_ack is not None:
                self._publish(self._last_ack)
            return True
        if self._base is None:  # joined mid-run: what was sent before we listened never comes
            self._rebase(tick)
            self._joined_mid_run = self._settling = tick.n > 1
        want = {k: int(v) - self._base.get(k, 0) for k, v in tick.sent.items()}
        limit = min(self.join_wait_s, self.wait_s) if self._settling else self.wait_s
        got = _wait_received(self.in_links, want, tick.src, time.monotonic() + limit, quiet=self._settling)
        self._settling = False
        if not got and self._joined_mid_run:
            # the base was taken while the master was not yet waiting for us, so payloads of
            # later steps were counted as if sent before the tick: wanting them again would
            # stall every step.  Take the base again, now that the master waits.
            self._rebase(tick)
            log.warning("lockstep: receive counts re-based at step %d (joined a run under way)", tick.n)
        if tick.t > self.clock.now():
            self.clock.set(tick.t)
        self.last_t = max(self.last_t, tick.t)
        self.on_step(tick.t)
        nd = self.clock.next_due() if hasattr(self.clock, "next_due") else None
        ack = ClockAck(n=tick.n, endpoint=self.endpoint, sent=transmitted(self.out_links),
                       next_due=-1.0 if nd is None or not math.isfinite(nd) else float(nd),
                       instance=self.instance, t=self.clock.now(), src=self.endpoint)
        self._publish(ack)
        self.last_n, self._last_ack = tick.n, ack
        self.steps += 1
        self.last_tick_wall = time.monotonic()
        return True

    def _publish(self, ack: ClockAck) -> None:
        self._seq += 1
        self.transport.publish(keys.clock(self.fleet, "ack"), encode(dataclasses.replace(ack, seq=self._seq),
                                                                      self._signer))

    def _rebase(self, tick: ClockTick) -> None:
        self._base = {k: max(0, int(v) - self.in_links[k].received_from(tick.src)) for k, v in tick.sent.items()
                      if k in self.in_links}

    def close(self) -> None:
        self._sub.close()


class TimeAnnouncer:
    """Realtime mode: the master announces its clock (a tick ``n = 0`` nobody acks, signed)."""

    def __init__(self, transport: Any, fleet: str, clock: Any, src: str, keyring: KeyRing | None = None) -> None:
        self.transport, self.fleet, self.clock, self.src = transport, fleet, clock, src
        self._signer = _signer(keyring, src)
        self._seq = time.time_ns() // 1000

    def publish(self) -> None:
        self._seq += 1
        self.transport.publish(keys.clock(self.fleet, "tick"),
                               encode(ClockTick(n=0, sent={}, t=self.clock.now(), src=self.src, seq=self._seq),
                                      self._signer))


def follow_time(transport: Any, fleet: str, clock: Any, keyring: KeyRing | None = None,
                peer: str = "physical", on_lockstep: Callable[[], None] | None = None) -> Gate:
    """Realtime mode: align ``clock`` (a RealtimeClock) to the master's announced time (ticks
    ``n = 0`` signed with ``peer``'s key).  A signed tick with ``n > 0`` is a lockstep master's
    step: ``on_lockstep()`` is called (the peer runs the other clock; its hellos, once a wall
    second, may never reach a process that joins after it flew).  Returns the gate (its counts)."""
    gate = Gate(keyring, Limits())

    def on_tick(key: str, payload: bytes) -> None:
        msg = gate.open(payload, (peer,))
        if isinstance(msg, ClockTick):
            if msg.n == 0:
                clock.align(msg.t)
            elif on_lockstep is not None:
                on_lockstep()

    transport.subscribe(keys.clock(fleet, "tick"), on_tick)
    return gate


def watch_liveliness(transport: Any, keyexpr: str, on_change: Callable[[str, bool], None]) -> Any:
    """Call ``on_change(key, alive)`` as liveliness tokens matching ``keyexpr`` appear and go.

    Needs a zenoh transport (``transport.session``); returns the subscriber (undeclare it, or
    close the transport, before exit).  A token is only a hint: anyone may hold one (the
    authenticated presence is :mod:`bridge.presence`)."""
    import zenoh

    def cb(sample: Any) -> None:
        try:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # never escape into zenoh's thread
            log.exception("liveliness callback failed")

    sub = transport.session.liveliness().declare_subscriber(keyexpr, cb, history=True)
    if hasattr(transport, "_subs"):
        class _Handle:
            def close(self_inner) -> None:
                try:
                    sub.undeclare()
                except Exception as exc:  # session already closed
                    log.debug("liveliness undeclare: %s", exc)
        transport._subs.append(_Handle())
    return sub


def alive_roles(transport: Any, fleet: str = "*", timeout: float = 0.5) -> dict[str, set[str]]:
    """The liveliness tokens present now: {fleet: {role, ...}} (a zenoh liveliness query)."""
    out: dict[str, set[str]] = {}
    try:
        replies = transport.session.liveliness().get(keys.liveliness(fleet, "*"), timeout=timeout)
        for reply in replies:
            try:
                parts = keys.parse(str(reply.ok.key_expr))
            except Exception:  # an error reply or a key of another shape
                continue
            if "role" in parts:
                out.setdefault(parts["fleet"], set()).add(parts["role"])
    except Exception as exc:  # no session (memory transport) or the query failed
        log.debug("liveliness query failed: %s", exc)
    return out


__all__ = ["ClockTick", "ClockAck", "LockstepMaster", "LockstepFollower", "TimeAnnouncer", "follow_time",
           "watch_liveliness", "alive_roles", "link_id", "transmitted"]
