"""The demonstrations the twin receives, into its learners: queued until their flight's reports
have had ``settle_s`` to arrive, then encoded in the mirror's view (:meth:`Mirror.encode_demo`),
stored (:class:`twin.store.DemoStore`) and trained on; the synthetic training worlds follow the
pattern the predictor learns from their flights."""

from __future__ import annotations

import math
import threading
from collections import Counter
from typing import Callable, Sequence

from bridge.messages import Demonstration

from .learner import Learner, demo_record, record_demo
from .mirror import Mirror, training_world


class Intake:
    """``on_added()``: demonstrations were added (the realtime planning twin fits its weights
    there, off a decision's path)."""

    def __init__(self, sc, mirror: Mirror, learners: Sequence[Learner], counters: Counter, world_every: int,
                 on_added: Callable[[], None] | None = None):
        self.sc, self.mirror, self.learners, self.counters = sc, mirror, learners, counters
        self.world_every, self.on_added = world_every, on_added
        self.settle_s = 10.0  # a demonstration is encoded once its flight's archive has arrived
        self.last_demo_t = -math.inf  # the sender's time of the newest one added (deterministic)
        self._queue: list[tuple[float, Demonstration]] = []
        self._world_at = -1  # flights the predictor had when the training worlds were last made
        self._lock = threading.Lock()

    def queue(self, msg: Demonstration) -> None:
        with self._lock:
            self._queue.append((float(msg.t), msg))

    def encode(self, now: float, force: bool = False) -> int:
        """Encode the queued demonstrations whose flight's reports have had ``settle_s`` to
        arrive (all with ``force``): the predictor first learns every one of their flights, then
        each decision is encoded in the mirror's view, stored and trained on.  Returns how many
        were added."""
        with self._lock:
            ripe = [force or now - t >= self.settle_s for t, _ in self._queue]
            due = [m for (t, m), r in zip(self._queue, ripe) if r]
            self._queue = [q for q, r in zip(self._queue, ripe) if not r]
        if not due:
            return 0
        for msg in due:
            self.mirror.learn_flight(msg.flight)
        self.update_world()
        added = sum(self._add(msg) for msg in due)
        if added and self.on_added is not None:
            self.on_added()
        return added

    def _add(self, msg: Demonstration) -> bool:
        L = self.learners[msg.dbs]
        if len(msg.times) != len(msg.actions):  # a DBS that does not say its states: its own encoding
            obs, masks = None, None
        else:
            obs, masks = self.mirror.encode_demo(msg.flight, msg.actions, msg.times, msg.energies, msg.served,
                                                 dbs=msg.dbs)
        rec = demo_record(msg, obs, masks)
        try:
            demo = record_demo(rec)
        except ValueError:
            self.counters["bad_demos"] += 1
            return False
        if not L.store.append(rec):
            return False
        L.trainer.add_demonstrations([demo])
        self.counters["demos"] += 1
        self.last_demo_t = max(self.last_demo_t, float(msg.t))
        return True

    def update_world(self, again: bool = False) -> None:
        """Make the synthetic training worlds again from the learned pattern, the first time
        there is one and after ``world_every`` more flights (so a moved pattern is followed);
        ``again``: now, whatever the count (a restored pattern)."""
        if again:
            self._world_at = -1
        n = len(self.mirror.learner)
        world = training_world(self.sc, self.mirror.pattern)
        if world is None or (self._world_at >= 0 and n - self._world_at < self.world_every):
            return
        self._world_at = n
        for L in self.learners:
            L.trainer.set_world(*world)
