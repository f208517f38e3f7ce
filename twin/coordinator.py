"""The twin's view of a fleet under way: where each DBS is and was sent, what it has served, and
the fleet's plan on the mirror (docs/learning.md).  Where the DBSs are and where they go is all it
reads: no intent.

Per (flight, DBS) it keeps, from that DBS's telemetry, its state at each decision (``seen``), the
cluster the twin last sent it to (``heading``: cluster, arrival, step; forgotten with its next
telemetry), whether the twin sent it home, and the (cluster, user) requests the twin reckons it
served on each visit (``served``); and per flight its origin on the scenario clock (from the
reports).  Everything of a flight is dropped once the next but one begins.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Sequence

import numpy as np

from physical.core import Batch

from .fleet import Planner
from .learner import Learner
from .mirror import Mirror

PLAN_SHARE = 0.25
"""With the realtime clock, the share of ``live.actuation_timeout_s`` a fleet's plan may take (the
link's delay both ways and the DBS's own wait are the rest)."""
ANSWER_SHARE = 0.75
"""With the realtime clock, the share of ``live.actuation_timeout_s`` by which an answer must be
sent (the rest is the link's delay both ways and a margin): a decision whose own search would
end later is answered from the plan it starts from (:meth:`twin.fleet.Planner.next_hop`)."""


class Coordinator:
    """``learners``: the twin's, one per DBS; ``lockstep``: the clock waits for a plan (no
    deadline); ``clock``: the process's (a realtime one turns the deadline into wall time)."""

    def __init__(self, sc, mirror: Mirror, learners: Sequence[Learner], clock: Any, lockstep: bool):
        self.sc, self.mirror, self.learners, self.clock, self.lockstep = sc, mirror, learners, clock, lockstep
        self.planner = Planner(mirror.members, mirror.n_clusters)
        self.heading: dict[tuple[int, int], tuple[int, float, int]] = {}
        self.seen: dict[tuple[int, int], dict] = {}
        self.served: dict[tuple[int, int], dict] = {}
        self.home: set = set()  # (flight, dbs) the twin sent home
        self.origin: dict[int, float] = {}  # flight -> its flight-local 0 on the clock (from its reports)
        self._forgot_before = -math.inf
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ what comes in
    def saw_report(self, msg: Any) -> None:
        """A backhaul report: its scenario time less its flight-local time places the flight."""
        with self._lock:
            self.origin[msg.flight] = float(msg.t) - float(msg.t_local)

    def saw_telemetry(self, d: int, msg: Any, state) -> None:
        """DBS d's telemetry, its predicted decision state ``state``: where it is, at which
        decision (kept by step: a late, older telemetry is put in its place); it has reached its
        last heading or decided otherwise: the heading is forgotten."""
        with self._lock:
            self.seen.setdefault((msg.flight, d), {})[msg.step] = state
            head = self.heading.get((msg.flight, d))
            if head is not None and msg.step > head[2]:
                del self.heading[(msg.flight, d)]

    def sent(self, flight: int, d: int, step: int, a: int, arrive: float) -> None:
        """The twin answered DBS d's decision at ``step`` with action ``a`` (its arrival there at
        ``arrive``); a later telemetry already here makes the answer too late to count."""
        with self._lock:
            later = any(s > step for s in self.seen.get((flight, d), {}))
            if a > 0:
                if not later:
                    self.heading[(flight, d)] = (a - 1, arrive, step)
                self.home.discard((flight, d))  # a home answer that never arrived
            elif not later:
                self.heading.pop((flight, d), None)
                self.home.add((flight, d))

    def forget_before(self, flight: int) -> None:
        """Drop where the DBSs were and went in flights before ``flight``, and which of their
        decisions were answered (once per new flight: it is called at every telemetry and
        decision)."""
        with self._lock:
            if flight <= self._forgot_before:
                return
            self._forgot_before = flight
            for table in (self.heading, self.seen, self.served):
                for key in [k for k in table if k[0] < flight]:
                    del table[key]
            self.home = {k for k in self.home if k[0] >= flight}
            self.origin = {f: t for f, t in self.origin.items() if f >= flight}
        for L in self.learners:
            L.forget_before(flight)

    # ------------------------------------------------------------------ the mirrored fleet
    def claimed(self, flight: int, d: int, arrive: np.ndarray, now: float = -math.inf) -> np.ndarray:
        """(C,) the clusters DBS d should leave to the others in ``flight``: the one the twin last
        sent another DBS to, if that DBS reaches it before d would (``arrive``: d's arrival time
        at each cluster) and after ``now`` (d's decision time: an arrival already past without
        its telemetry is not believed; the actuation may never have reached that DBS).  A
        heading is forgotten with the DBS's next telemetry.  What the others have already
        served is not claimed: it is taken out of d's state (:meth:`taken`)."""
        out = np.zeros(self.mirror.n_clusters, bool)
        with self._lock:
            for o in range(len(self.learners)):
                head = self.heading.get((flight, o)) if o != d else None
                if head is not None and now <= head[1] < arrive[head[0]]:
                    out[head[0]] = True
        return out

    def taken(self, flight: int, d: int) -> set:
        """The (cluster, user) requests the fleet's DBSs other than d have served in ``flight``, as
        the twin reckons: each visit another DBS's telemetry reported (its arrival at a cluster)
        flown in the mirror from the decision its previous telemetry asked for
        (:meth:`twin.mirror.Mirror.visit`), without what the others had served (as far as
        reckoned).  A visit whose previous telemetry was lost is not counted (until it comes)."""
        out: set = set()
        for o in range(len(self.learners)):
            if o != d:
                out |= self._served_by(flight, o)
        return out

    def _served_by(self, flight: int, o: int) -> set:
        with self._lock:
            seen = dict(self.seen.get((flight, o), {}))
            done = self.served.setdefault((flight, o), {})
            others = set().union(*(v for (f, q), per in self.served.items() if f == flight and q != o
                                   for v in per.values()))
        for s in sorted(seen):
            node = int(seen[s].node[0])
            if s in done or (node > 0 and s - 1 not in seen):
                continue
            got = self.mirror.visit(flight, o, seen[s - 1], node - 1, others) if node > 0 else set()
            with self._lock:
                done[s] = got
        with self._lock:
            return set().union(*done.values())

    def flown(self, flight: int, o: int, upto: int | None = None) -> tuple:
        """The clusters (0-based) DBS o has visited in ``flight``, in order, as its telemetry says
        (the telemetry of step s reports its s-th visit; a visit whose telemetry was lost takes its
        place from a later telemetry's visited set), then the one the twin sent it to at its last
        telemetry, if no later one came.  ``upto``: as its telemetry up to that step says."""
        with self._lock:
            seen = {s: st for s, st in self.seen.get((flight, o), {}).items() if upto is None or s <= upto}
            head = self.heading.get((flight, o))
        if not seen:
            return ()
        last = max(seen)
        slots: list = [None] * last
        for s, st in seen.items():
            if s >= 1 and int(st.node[0]) >= 1:
                slots[s - 1] = int(st.node[0]) - 1
        missing = [int(k) for k in np.flatnonzero(seen[last].visited[0]) if int(k) not in slots]
        order: list[int] = []
        for k in slots:
            k = missing.pop(0) if k is None and missing else k
            if k is not None and k not in order:
                order.append(k)
        order += [k for k in missing if k not in order]
        if head is not None and head[2] == last and head[0] not in order:
            order.append(head[0])
        return tuple(order)

    # ------------------------------------------------------------------ the plan
    def planned(self, flight: int, L: Learner, tel) -> int:
        """DBS L's next action in the fleet's plan on the mirror's view of the flight
        (:class:`twin.fleet.Planner`), from what each DBS has flown (:meth:`flown`, L's up to
        this telemetry); -1 before every DBS's learner has a demonstration to infer weights from
        (those it trains on: stored, or restored with its checkpoint).  Another DBS is done (its
        plan ends with what it has flown) if the twin sent it home, if no telemetry of this
        flight came from it (its link may be cut), or if the arrival the twin last sent it to and
        the wait for an answer there (``live.actuation_timeout_s``) are past with no telemetry
        since (it decided on its own, or its link is cut)."""
        weights = self.fit_weights()
        if weights is None:
            return -1
        if len(self.learners) == 1:  # one DBS: its exact plan from the state it will decide in
            return self.planner.solo_hop(self.mirror.view(flight, dbs=L.index), weights[0],
                                         self.mirror.predicted_state(tel))
        view = Batch.stack([self.mirror.perception.view(flight, forecast=self.mirror.pattern)])
        now, grace = float(tel.t_decide), float(self.sc.live.actuation_timeout_s)
        with self._lock:
            done = []
            for M in self.learners:
                key = (flight, M.index)
                head = self.heading.get(key)
                done.append(M is not L and (key in self.home or not self.seen.get(key)
                                            or (head is not None and head[1] + grace < now)))
        flown = [self.flown(flight, M.index, upto=int(tel.step) if M is L else None) for M in self.learners]
        return self.planner.next_hop(view, flight, L.index, weights, flown, done,
                                     deadline=self.plan_deadline(flight, now), t=now,
                                     late=self.plan_deadline(flight, now, ANSWER_SHARE))

    def fit_weights(self) -> list | None:
        """Each DBS's inferred weights (:meth:`twin.fleet.Planner.weights`: fitted again only when
        its rule says so), or None before every learner has a demonstration.  With the realtime
        clock also called as demonstrations come in and when serving starts, so that a decision
        finds them fitted (lockstep fits at the decision only, as it always did)."""
        if not all(len(M.trainer.demos) for M in self.learners):
            return None
        return [self.planner.weights(M.index, M.trainer.training_demos(), len(M.trainer.demos))
                for M in self.learners]

    def next_decision(self) -> float | None:
        """The earliest a DBS may next decide, as a ``time.monotonic()`` instant: the soonest
        arrival the twin has sent a DBS to (each decides at its cluster, after serving there);
        now while a DBS of the newest flight is heard from but neither headed anywhere nor sent
        home (it may be deciding, or deciding on its own); None with the lockstep clock, or when
        no DBS is headed anywhere on a flight the reports have placed on the clock."""
        if self.lockstep or not hasattr(self.clock, "wall_seconds"):
            return None
        with self._lock:
            newest = max((f for f, _ in self.seen), default=None)
            if any(k[0] == newest and k not in self.heading and k not in self.home for k in self.seen):
                return time.monotonic()
            due = [self.origin[f] + head[1] for (f, _), head in self.heading.items() if f in self.origin]
        if not due:
            return None
        return time.monotonic() + self.clock.wall_seconds(max(min(due) - self.clock.now(), 0.0))

    def plan_deadline(self, flight: int, t_decide: float, share: float = PLAN_SHARE) -> float | None:
        """When the plan of a decision the DBS begins waiting for at flight-local time ``t_decide``
        must be done (a ``time.monotonic()`` instant): never with the lockstep clock (it waits);
        with the realtime one, once :data:`PLAN_SHARE` of the actuation timeout has passed since
        then (the rest is the link's and the margin), so that a fleet's plan does not make the DBS
        give up on the twin; when that is past already (several DBSs decided at once) only the
        DBS's own best response is made.  The flight's origin on the clock comes from its reports
        (scenario time less flight-local time); before one has come, the share counts from now.
        Another ``share`` of the timeout (:data:`ANSWER_SHARE`): by when the answer must be sent."""
        if self.lockstep or not hasattr(self.clock, "wall_seconds"):
            return None
        share = share * float(self.sc.live.actuation_timeout_s)
        with self._lock:
            origin = self.origin.get(flight)
        left = share if origin is None else origin + t_decide + share - self.clock.now()
        return time.monotonic() + self.clock.wall_seconds(min(max(left, 0.0), share))
