"""``bridge replay``: a recording's raw channels published back on zenoh.

Payloads go out unchanged, on their recorded keys, in recorded order (derived channels, topics
starting with ``/``, are never published).  Two pacings:

* timed (``speed``): each payload leaves at its recorded receive time, measured from the
  first one, divided by ``speed``;
* ``lockstep``: as fast as a follower allows.  The replayer plays the lockstep master: it
  waits for a follower's ``hello`` before the first payload, and after publishing
  each recorded clock tick ``n`` waits for a live follower's ``clock_ack`` of step ``n`` (only
  for the steps the recorded follower acknowledged).  Recorded acks are not published.  Since the
  master published each step's payloads before its tick, on one zenoh session, everything the
  follower waits for in step ``n`` is published before tick ``n``.

While payloads of a role's ``hello`` are replayed, the replayer holds that role's liveliness
token, as the role's process did.  A damaged part of the file ends the replay there (the
result says where); a payload that does not decode is published all the same, unless
``srcs`` restricts the replay to some senders, which an undecodable payload cannot be
attributed to (it is skipped and counted).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from . import keys
from .errors import DecodeError
from .record import Reading, kind_of_key, read


@dataclass
class ReplayResult:
    file: str
    published: int = 0
    skipped: int = 0
    undecodable_skipped: int = 0
    steps: int = 0
    wall_s: float = 0.0
    complete: bool = True
    damage: str = ""
    error: str = ""
    per_kind: dict = field(default_factory=dict)

    def summary(self) -> str:
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(self.per_kind.items()))
        text = (f"bridge: replayed {self.published} payloads of {self.file} in {self.wall_s:.1f} s ({kinds or '-'}); "
                f"skipped {self.skipped} (not selected), {self.undecodable_skipped} undecodable")
        if self.steps:
            text += f"; {self.steps} lockstep steps acknowledged"
        if not self.complete and not self.damage:
            text += "; the file was not closed by its recorder: replayed up to its last chunk"
        return text


def _wanted_acks(path: str) -> set[int]:
    """The steps the recorded follower acknowledged."""
    from .messages import ClockAck, decode

    acks: set[int] = set()
    for e in read(path):
        if e.raw and kind_of_key(e.key) == "clock_ack":
            try:
                m = decode(e.data)
            except DecodeError:
                continue
            if isinstance(m, ClockAck):
                acks.add(m.n)
    return acks


class _Acks:
    """The highest step a live follower acknowledged, and whether a follower said hello."""

    def __init__(self, transport: Any, fleet: str) -> None:
        self.cond = threading.Condition()
        self.n = 0
        self.hello = False
        self._subs = [transport.subscribe(keys.clock(fleet, "ack"), self._on_ack),
                      transport.subscribe(keys.hello(fleet, "*"), self._on_hello)]
        self.sent_hellos: set[bytes] = set()

    def _on_ack(self, key: str, payload: bytes) -> None:
        from .messages import ClockAck, decode

        try:
            m = decode(payload)
        except DecodeError:
            return
        if isinstance(m, ClockAck):
            with self.cond:
                self.n = max(self.n, m.n)
                self.cond.notify_all()

    def _on_hello(self, key: str, payload: bytes) -> None:
        if payload in self.sent_hellos:  # our own replayed hellos
            return
        with self.cond:
            self.hello = True
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout)

    def close(self) -> None:
        for s in self._subs:
            s.close()


def replay(path: str, transport: Any, keyexprs: list | tuple = (), speed: float = 1.0, lockstep: bool = False,
           srcs: tuple = (), wait_s: float = 60.0, fleet: str | None = None,
           echo: Callable[[str], None] = lambda s: None) -> ReplayResult:
    from .messages import ClockTick, decode

    res = ReplayResult(path)
    reading = Reading(path)
    acks = None
    tokens: set[str] = set()
    t_first = None
    start = time.monotonic()
    try:
        if lockstep:
            wanted = _wanted_acks(path)
            probe = Reading(path)
            for e in read(path, probe):  # the fleet: the recording's, unless given
                if e.raw and kind_of_key(e.key):
                    fleet = fleet or e.key.split("/")[1]
                    break
            if fleet is None:
                fleet = probe.metadata.get("fleet") or keys.DEFAULT_FLEET
            acks = _Acks(transport, fleet)
            echo(f"bridge: replay: waiting up to {wait_s:g} s for a follower of fleet {fleet!r} (its hello)")
            if not acks.wait(lambda: acks.hello, wait_s):
                res.error = f"no follower of fleet {fleet!r} said hello within {wait_s:g} s (start the twin with " \
                            f"--connect to this replay's endpoint)"
                return res
            start = time.monotonic()
        for e in read(path, reading):
            if not e.raw:
                continue
            if keyexprs and not any(keys.matches(x, e.key) for x in keyexprs):
                res.skipped += 1
                continue
            kind = kind_of_key(e.key)
            msg = None
            try:
                msg = decode(e.data)
            except DecodeError:
                pass
            if srcs:
                if msg is None:
                    res.undecodable_skipped += 1
                    continue
                if msg.src not in srcs:
                    res.skipped += 1
                    continue
            if lockstep and kind == "clock_ack":
                res.skipped += 1
                continue
            if not lockstep:
                t_first = e.log_time if t_first is None else t_first
                due = start + (e.log_time - t_first) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if kind == "hello" and msg is not None:
                role = e.key.split("/")[-1]
                if role not in tokens and hasattr(transport, "declare_token"):
                    transport.declare_token(keys.liveliness(e.key.split("/")[1], role))
                    tokens.add(role)
                if acks is not None:
                    acks.sent_hellos.add(e.data)
            transport.publish(e.key, e.data)
            res.published += 1
            res.per_kind[kind or "other"] = res.per_kind.get(kind or "other", 0) + 1
            if lockstep and isinstance(msg, ClockTick) and msg.n in wanted and acks is not None:
                n = msg.n
                wanted.discard(n)
                if not acks.wait(lambda: acks.n >= n, wait_s):
                    res.error = f"the follower did not acknowledge step {n} within {wait_s:g} s"
                    return res
                res.steps += 1
    finally:
        if acks is not None:
            acks.close()
        res.wall_s = time.monotonic() - start
        res.complete = reading.complete
        res.damage = reading.damage
    return res
