"""Scenario clocks.

All delays of the faulty link are in SCENARIO seconds.  A clock is anything with
``now() -> float``.  Two implementations:

* :class:`ManualClock` -- time moves only when told (``advance(dt)`` / ``set(t)``).  Used for
  lockstep runs and unit tests.  Listeners (every :class:`~bridge.link.FaultyLink` built on it)
  are called after each move, so moving the clock delivers everything that became due::

      clock = ManualClock()
      link = FaultyLink("air", "up", spec, clock, rng_seed=1, transport=tr)
      link.send(key, msg)       # scheduled at clock.now() + delay
      clock.advance(0.1)        # delivers every message due by now (in due order)

  ``advance_to(t, step=None)`` moves in exact event order: with ``step=None`` it visits every
  pending due time of the attached links up to ``t``, so each message leaves exactly at its
  due time (used by the statistical tests); a lockstep driver normally just calls
  ``clock.set(t_step)`` once per step.

* :class:`RealtimeClock` -- ``now()`` is ``start + time_scale * (wall seconds since creation)``;
  links on it run a delivery thread that sleeps in wall time until the next due message.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Current scenario time, seconds."""
        ...


class ManualClock:
    """A clock that moves only when told; notifies listeners after each move."""

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)
        self._lock = threading.RLock()
        self._listeners: list[Callable[[], object]] = []
        self._sources: list[Callable[[], float | None]] = []

    def now(self) -> float:
        return self._t

    def add_listener(self, callback: Callable[[], object], next_due: Callable[[], float | None] | None = None) -> None:
        """Call ``callback()`` after each move; ``next_due()`` tells ``advance_to`` the next event."""
        with self._lock:
            self._listeners.append(callback)
            if next_due is not None:
                self._sources.append(next_due)

    def remove_listener(self, callback: Callable[[], object], next_due: Callable[[], float | None] | None = None) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)
            if next_due is not None and next_due in self._sources:
                self._sources.remove(next_due)

    def _notify(self) -> None:
        for cb in list(self._listeners):
            cb()

    def set(self, t: float) -> None:
        """Move to scenario time ``t`` (never backwards) and deliver what is due."""
        with self._lock:
            t = float(t)
            if t < self._t:
                raise ValueError(f"ManualClock cannot go back from {self._t} to {t}")
            self._t = t
            self._notify()

    def advance(self, dt: float) -> None:
        """Move forward by ``dt`` scenario seconds and deliver what is due."""
        if dt < 0:
            raise ValueError("dt must be >= 0")
        self.set(self._t + dt)

    def next_due(self) -> float | None:
        """Earliest pending due time over attached links, or None."""
        dues = [d for d in (src() for src in list(self._sources)) if d is not None]
        return min(dues) if dues else None

    def advance_to(self, t: float) -> None:
        """Move to ``t`` visiting each pending due time on the way (exact event order)."""
        t = float(t)
        while True:
            nxt = self.next_due()
            if nxt is None or nxt > t:
                break
            self.set(max(nxt, self._t))
        self.set(max(t, self._t))

    def run_until_idle(self, limit: float = float("inf")) -> None:
        """Visit every pending due time (up to ``limit``) until no message is pending."""
        while True:
            nxt = self.next_due()
            if nxt is None or nxt > limit:
                return
            self.set(max(nxt, self._t))


class RealtimeClock:
    """Scenario time running at ``time_scale`` x wall time from ``start``."""

    def __init__(self, time_scale: float = 1.0, start: float = 0.0) -> None:
        if not time_scale > 0:
            raise ValueError("time_scale must be > 0")
        self.time_scale = float(time_scale)
        self.start = float(start)
        self._m0 = time.monotonic()

    def now(self) -> float:
        return self.start + (time.monotonic() - self._m0) * self.time_scale

    def wall_seconds(self, scenario_seconds: float) -> float:
        """Wall-clock duration of a scenario duration."""
        return scenario_seconds / self.time_scale

    def align(self, t: float) -> None:
        """Move forward so that ``now() == t`` (never backward): how a process follows another
        process's realtime clock (:func:`bridge.lockstep.follow_time`)."""
        ahead = float(t) - self.now()
        if ahead > 0:
            self.start += ahead
