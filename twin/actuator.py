"""The twin's decisions: each pending telemetry answered with a signed actuation on its DBS's
`air`/down link, for the state the DBS will decide in (:meth:`twin.mirror.Mirror.decision`),
once that DBS's learner has a policy (until then the telemetry waits: the DBS may still be holding
for an answer).  In a fleet the decision is made on the joint mirrored state (what the others
served out of it, the cluster another reaches first out of the mask) or taken from the fleet's
plan (:class:`twin.coordinator.Coordinator`)."""

from __future__ import annotations

import math
from collections import Counter
from typing import Sequence

from bridge import keys
from bridge.messages import Actuation, Stamper

from .coordinator import Coordinator
from .learner import Learner, SeqFile
from .mirror import Mirror


class Actuator:
    """``coordination``: one of :data:`twin.fleet.COORDINATION`; ``seq``: where each sequence
    number sent is kept (a restarted twin starts above it)."""

    def __init__(self, fleet: str, learners: Sequence[Learner], mirror: Mirror, coordinator: Coordinator,
                 coordination: str, min_epochs: int, stamp: Stamper, seq: SeqFile, counters: Counter):
        self.fleet, self.learners, self.mirror, self.coord = fleet, learners, mirror, coordinator
        self.coordination, self.min_epochs, self.stamp, self.seq = coordination, min_epochs, stamp, seq
        self.counters = counters

    @property
    def ready(self) -> bool:
        """Every DBS's learner has a policy to actuate with."""
        return all(L.trainer.epoch >= self.min_epochs for L in self.learners)

    def actuate(self) -> int:
        """Answer every pending telemetry of a learner with a policy; -> how many were sent."""
        sent = 0
        for L in self.learners:
            if L.trainer.epoch < self.min_epochs:
                continue
            for (flight, step), tel in L.take_pending():
                if (flight, step) not in L.answered:
                    self._answer(L, flight, step, tel)
                    sent += 1
        self.counters["actuations"] += sent
        return sent

    def decide(self, L: Learner, flight: int, tel) -> tuple[int, float, object]:
        """DBS L's next action at its telemetry ``tel``: (action, perception time, targets)."""
        fleet = self.coordination != "none" and len(self.learners) > 1
        obs, mask, perceived_t, tg = self.mirror.decision(tel, self.coord.taken(flight, L.index) if fleet else None)
        if fleet and self.coordination == "mirrored":
            mask[0, 1:] &= ~self.coord.claimed(flight, L.index, tg.arrive[0], float(tel.t_decide))
        a = self.coord.planned(flight, L, tel) if self.coordination == "planned" else -1
        if not 0 <= a < mask.shape[1] or not mask[0, a]:
            a = int(L.trainer.policy_act(obs, mask)[0])
            self.counters["policy_decisions"] += 1
        else:
            self.counters["planned_decisions"] += 1
        return a, perceived_t, tg

    def _answer(self, L: Learner, flight: int, step: int, tel) -> None:
        self.mirror.forget_before(flight - 1)  # the last flight's demonstration may still be queued
        self.coord.forget_before(flight - 1)
        a, perceived_t, tg = self.decide(L, flight, tel)
        self.coord.sent(flight, L.index, step, a, float(tg.arrive[0, a - 1]) if a > 0 else math.nan)
        msg = self.stamp(Actuation(dbs=tel.dbs, flight=flight, step=step, next_node=a,
                                   perception_t=float(perceived_t) if math.isfinite(perceived_t) else 0.0))
        self.seq.write(msg.seq)
        L.down.send(keys.actuation(self.fleet, tel.dbs), msg)
        L.answered.add((flight, step))
