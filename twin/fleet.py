"""The twin's side of a fleet: who goes where, without reading any intent.

The twin never sees a DBS's weights.  What it has of each DBS is its demonstrations: its
decisions (observations, actions, masks), and so the clusters each of its flights visited.  Two
estimates of what a DBS cares for, from them alone:

- :func:`fit_intent` (live, :class:`Planner`): inverse reinforcement learning, the weights under
  which the demonstrated decisions are most likely for a Boltzmann-rational decider that
  looks two hops ahead;
- :func:`inferred_weights` (offline, :func:`coordinate`): how often its demonstrated flights
  visited each cluster (with one pseudo-visit and one pseudo-skip per cluster).

The twin then plans the fleet jointly (:func:`physical.fleet.solve_best_response`) with those
weights in place of the intents, and each DBS flies the plan the twin gives it.

Nothing here can leak an intent: the estimates are functions of the demonstrated decisions only,
the same information GAIL imitates, and the plans it makes are actuations, which the DBS's
own intent then scores.
"""

from __future__ import annotations

import math
import time
from typing import Sequence

import numpy as np

#: how the twin coordinates a fleet (``twin --coordinate``; :class:`twin.process.TwinProcess`)
COORDINATION = ("mirrored", "planned", "none")
#: how the twin decides (``twin --policy``): ``gail``, the paper's (its imitated policy), or
#: ``planned`` (the intent inferred from the demonstrations, the plan on the mirror's view; a
#: fleet's ``planned`` coordination is this policy)
POLICIES = ("gail", "planned")


def inferred_weights(sequences: Sequence[Sequence[int]], n_clusters: int) -> np.ndarray:
    """(C,) a DBS's weight per cluster as its demonstrations show it: the smoothed fraction of its
    demonstrated flights that visited the cluster, ``(visits + 1) / (flights + 2)``."""
    counts = np.zeros(n_clusters)
    for seq in sequences:
        for k in set(int(x) for x in seq):
            if not 0 <= k < n_clusters:
                raise ValueError(f"cluster {k} outside 0..{n_clusters - 1}")
            counts[k] += 1
    return (counts + 1.0) / (len(sequences) + 2.0)


def fit_intent(demos: Sequence, n_clusters: int, steps: int = 400) -> np.ndarray:
    """(C,) a DBS's weight per cluster (the largest 1) by inverse reinforcement learning on its
    demonstrations (:class:`learning.experts.Demo`: observations, actions, masks): the weights
    under which its decisions are most likely for a Boltzmann-rational decider that values a
    cluster k, from each decision's observation, as ``w_k * (requests k serves now) + max_j
    w_j * (requests j serves after k)`` (the encoding's two-hop lookahead,
    :func:`physical.observation.served_ahead`) and going home as a constant; maximum likelihood
    over every decision (softmax over the mask), by Adam from equal weights (deterministic).
    Only the demonstrated decisions enter, the same information GAIL imitates."""
    import torch

    from physical.observation import served_ahead

    if not demos:
        return np.ones(n_clusters)
    obs = np.concatenate([np.asarray(d.obs, np.float32) for d in demos])
    mask = torch.as_tensor(np.concatenate([np.asarray(d.masks, bool) for d in demos]))
    act = torch.as_tensor(np.concatenate([np.asarray(d.actions, np.int64) for d in demos]))
    keep = mask[torch.arange(len(act)), act]  # a decision its own mask forbids says nothing
    obs, mask, act = obs[keep.numpy()], mask[keep], act[keep]
    if not len(act):
        return np.ones(n_clusters)
    now, then, pair = (torch.as_tensor(np.ascontiguousarray(a)) for a in served_ahead(obs, n_clusters))
    u = torch.zeros(n_clusters, requires_grad=True)  # weights: softplus(u), scaled to a largest of 1
    log_beta, home = torch.zeros(1, requires_grad=True), torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam([u, log_beta, home], lr=0.05)

    def weights():
        w = torch.nn.functional.softplus(u)
        return w / w.max()

    for _ in range(steps):
        w = weights()
        q = w * now + torch.where(pair, w * then, torch.zeros(())).amax(dim=2)
        q = torch.cat([home.expand(len(q), 1), q], dim=1) * log_beta.exp()
        loss = torch.nn.functional.cross_entropy(q.masked_fill(~mask, -torch.inf), act)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return weights().detach().numpy().astype(float)


def coordinate(fleet, demos: Sequence[Sequence[Sequence[int]]], b: int = 0):
    """The twin's joint plan for world ``b`` of a fleet's truth (``fleet.weights`` are not read):
    each DBS's weights inferred from its demonstrated sequences (``demos[d]``), then coordinate-
    wise best response on them.  Returns the plans (a sequence per DBS)."""
    from physical.fleet import Fleet, solve_best_response

    guess = np.stack([inferred_weights(d, fleet.n_clusters) for d in demos])
    return solve_best_response(Fleet(fleet.truths, guess), b).sequences


def demonstrated_sequences(demos: Sequence) -> list[list[int]]:
    """The clusters (0-based) each demonstration (:class:`learning.experts.Demo`) visited, in
    order: its actions without the home action."""
    return [[int(a) - 1 for a in d.actions if int(a) > 0] for d in demos]


def fly_planned(fleet, planner: "Planner", weights: Sequence[np.ndarray], view_at=None, deadline: float | None = None,
                ahead: bool = False):
    """One flight of ``fleet`` (world 0 of its truth, flown event by event:
    :class:`physical.fleet.Sim`) with every decision the twin's planned coordination, the
    ``planner``'s answer (:meth:`Planner.next_hop`; with one DBS :meth:`Planner.solo_hop`, as
    :meth:`twin.coordinator.Coordinator.planned` calls them) on ``view_at(t)`` (a Batch of one
    world: what the twin holds for a decision at flight-local time ``t``; default the truth)
    with ``weights`` per DBS (inferred, or the true ones for comparison), each hop flown in the
    truth.  ``deadline``: None plans in full (the lockstep twin), ``-math.inf`` cuts every plan
    at once (a realtime twin with no time); ``ahead``: after each decision the plan is made
    ahead to its end (:meth:`Planner.step_ahead`).  -> the :class:`physical.fleet.Flight`."""
    from physical.core import evaluate_targets
    from physical.fleet import Sim

    sim = Sim(fleet, [0])
    while True:
        who, live = sim.pending()
        if not live[0]:
            return sim.flight()
        d = int(who[0])
        st = sim.state(d, [0])
        t = float(st.t[0])
        view = fleet.truths[d] if view_at is None else view_at(t)
        if fleet.size == 1:
            a = planner.solo_hop(view, weights[0], st)
        else:
            flown, done = sim.under_way(d)
            a = planner.next_hop(view, 0, d, weights, flown, done, deadline=deadline, t=t)
            while ahead and planner.step_ahead():
                pass
        sim.decide(d, [0], [a], evaluate_targets(fleet.truths[d], st))


class Planner:
    """The twin's live coordination, ``planned`` (``twin --coordinate planned``): at each decision
    of a DBS, the fleet's plan on the mirror's view of the flight (the requests heard and the
    forecast), with each DBS's weights inferred from the demonstrations its learner imitates
    (:func:`fit_intent`, never its intent), by coordinate-wise best response
    (:func:`physical.fleet.solve_best_response`) from what each DBS has flown so far; the
    deciding DBS is sent to its plan's next cluster.  The last plan of the flight is the next
    decision's start (if the same DBSs are done), so a plan that still holds costs one round of
    local moves.

    With a deadline (the realtime clock) the plan is shared and made ahead: the decisions of one
    instant (a launch: every DBS decides at once, and the twin answers them in turn) are answered
    from the plan the first of them made, while it holds (``shared`` counts them); and between
    decisions :meth:`step_ahead` goes on improving the flight's last plan, one DBS's best
    response at a time, while the DBSs fly, so that the next decision starts from a plan that
    has had whole rounds (``ahead`` counts the responses made so; a decision the finished plan
    still holds for is answered from it at once, ``ready``).  The twin's serving loop calls
    it when nothing waits for an answer and no DBS is due to decide before a step would be done:
    the same thread, so a search never shares the interpreter with a decision (every call to the
    planner's plans comes from that thread; no lock)."""

    def __init__(self, members: Sequence[tuple], n_clusters: int):
        self.members, self.n_clusters = list(members), n_clusters
        self._weights: dict[int, tuple] = {}  # dbs -> (demonstrations seen, the first fitted on, weights)
        # the last plan: its flight, the plan, which DBSs were done, the decision time it was made for
        self._last: tuple = (None, None, None, None)
        self.cut = 0  # plans cut at their deadline
        self.shared = 0  # decisions answered from the plan made for another decision of the same instant
        self.ahead = 0  # best responses made ahead, between decisions
        self._job: list | None = None  # the plan being improved ahead: inputs, next DBS, rounds, changed
        self._step_s = 0.0  # how long the last step ahead took (s)
        self._settled = None  # the last plan, once made ahead to its end (a round changed nothing)
        self.ready = 0  # decisions answered at once from a plan made ahead to its end
        self._respond_s: float | None = None  # how long the last decision's search with a deadline took (s)
        self.unsearched = 0  # decisions answered from their whole start: no time for their own response

    def weights(self, d: int, demos: Sequence, seen: int | None = None) -> np.ndarray:
        """(C,) DBS d's weights inferred from the demonstrations its learner trains on
        (:func:`fit_intent`); fitted again once a tenth more have come (``seen``: how many came in
        all, default ``len(demos)``), or when they begin elsewhere (a new regime, a window)."""
        seen = len(demos) if seen is None else seen
        kept = self._weights.get(d)
        if kept is None or seen < kept[0] or seen >= max(kept[0] + 1, 1.1 * kept[0]) or \
                (demos[0] if len(demos) else None) is not kept[1]:
            kept = (seen, demos[0] if len(demos) else None, fit_intent(demos, self.n_clusters))
            self._weights[d] = kept
        return kept[2]

    def solo_hop(self, view, weights: np.ndarray, state) -> int:
        """One DBS's next action (0: home, k + 1: cluster k): the exact plan
        (:func:`physical.planner.solve`) on ``view`` (one world, as the DBS flies it) with the
        inferred ``weights``, from its predicted ``state`` at the decision (replanned at every
        decision: inverse RL, then the plan)."""
        from physical.planner import solve

        plan = solve(view, np.asarray(weights, float), b=0, start=state)
        return int(plan.sequence[0]) + 1 if plan.sequence else 0

    def fleet(self, view, weights: Sequence[np.ndarray]):
        from physical.fleet import Fleet

        return Fleet.of(view, np.stack(weights), [m[0] for m in self.members], [m[1] for m in self.members])

    def next_hop(self, view, flight: int, d: int, weights: Sequence[np.ndarray], flown: Sequence[Sequence[int]],
                 done: Sequence[bool], deadline: float | None = None, t: float | None = None,
                 late: float | None = None) -> int:
        """DBS d's next action (0: home, k + 1: cluster k) in the fleet's plan on ``view`` (one
        world, as the mirror sees the flight from the scenario's origin) with ``weights`` per DBS,
        every DBS's plan beginning with what it has ``flown``.  ``deadline`` (a
        ``time.monotonic()`` instant): the plan is cut there, d's own best response first
        (:func:`physical.fleet.solve_best_response`), from a whole plan (:meth:`whole_start`);
        ``self.cut`` counts the plans cut; when d's response would not be done by ``late`` (the
        instant its answer must be sent; as long as the last response took, halved at each such
        answer so that a slow one is tried again, or the last step ahead before any, and never in
        time before either: a first launch is answered from its start) the whole start is the plan
        (``unsearched``).  With a deadline, a decision the last plan still holds for is answered
        from it at once when that plan was made for a decision at the same flight-local time ``t``
        (``shared``), or has been made ahead to its end since (:meth:`step_ahead`: a round of every
        DBS changed nothing; ``ready``); and the plan is then improved ahead until the next
        decision."""
        from physical.fleet import holds, solve_best_response

        done = tuple(bool(x) for x in done)
        flown = [tuple(int(k) for k in f) for f in flown]
        last_flight, last, was_done, last_t = self._last
        if deadline is not None and last_flight == flight and holds(last, flown, done) and \
                ((t is not None and last_t == t) or self._settled is last):
            if self._settled is last:  # made ahead to its end since the last decision
                self.ready += 1
            else:
                self.shared += 1
            plan = last
        else:
            fleet = self.fleet(view, weights)
            if deadline is None:  # a DBS done then, heard from now: plan afresh
                start = last if last_flight == flight and was_done == done else None
            else:
                start = self.whole_start(fleet, flight, flown, done)
            took = self._respond_s if self._respond_s is not None else (self._step_s or math.inf)
            if late is not None and start is not None and time.monotonic() + took > late:
                plan = start  # d's response would not be done in time (as long as the last one took): the start
                self.unsearched += 1
                if self._respond_s is not None:  # a slow response (training beside it) is not the rule: try again soon
                    self._respond_s *= 0.5
            else:
                t0 = time.monotonic()
                plan = solve_best_response(fleet, flown=flown, done=done, start=start,
                                           first=d if deadline is not None else None, deadline=deadline).sequences
                if deadline is not None:
                    self._respond_s = time.monotonic() - t0
            if deadline is not None and time.monotonic() > deadline:
                self.cut += 1
            self._last = (flight, plan, done, t)
        rest = plan[d][len(flown[d]):]
        if deadline is not None:  # improved ahead from the DBS after d, until a round changes nothing,
            nxt = (d + 1) % len(flown)  # d's part beginning with the cluster it is sent to (or ending: home)
            flown_now = [f + tuple(rest[:1]) if e == d else f for e, f in enumerate(flown)]
            done_now = tuple(o or (e == d and not rest) for e, o in enumerate(done))
            self._job = [view, [np.asarray(w) for w in weights], flight, flown_now, done_now, nxt, nxt, 0, False]
        return int(rest[0]) + 1 if rest else 0

    def whole_start(self, fleet, flight: int, flown: Sequence[tuple], done: Sequence[bool]) -> tuple | None:
        """Where a plan with a deadline starts: a whole plan of the fleet that begins with what each
        DBS has ``flown``, so that the search is local moves from it and what it holds when cut
        is a plan for every DBS, not the deciding DBS's alone.  The flight's last plan, each DBS's
        part kept where it still begins with what that DBS has flown (cut there if it is
        ``done``), else what it has flown; at the launch (nothing flown, no plan yet) each DBS's
        own optimal plan (:func:`physical.fleet.solve_independent`, one exact plan per DBS on its
        inferred weights); else None (afresh, from what each has flown)."""
        from physical.fleet import solve_independent

        last_flight, last = self._last[:2]
        if last_flight == flight and last is not None:
            return tuple(f if o or tuple(s[:len(f)]) != f else tuple(s) for s, f, o in zip(last, flown, done))
        if not any(flown):
            return tuple(() if o else tuple(s) for s, o in zip(solve_independent(fleet).sequences, done))
        return None

    def step_ahead(self, until: float | None = None, rounds: int = 4) -> bool:
        """One step of the plan made ahead: the next DBS's best response to the others in the
        flight's last plan (every sequence a candidate, on the view and weights of the last
        decision), which becomes the last plan if it is better; the job ends once a round of every
        DBS changed nothing, or after ``rounds`` rounds.  ``until`` (a ``time.monotonic()``
        instant): when the next decision may come; a step that would likely not be done by then
        (twice the last step's time) is not begun, so that it does not hold up that decision.
        -> whether a step was made."""
        from physical.fleet import holds, solve_best_response

        job = self._job
        if job is None or (until is not None and time.monotonic() + 2.0 * self._step_s > until):
            return False
        view, weights, flight, flown, done, begin, m, r, changed = job
        last_flight, plan, was_done, t = self._last
        if last_flight != flight or not holds(plan, flown, done):  # a decision has planned since
            self._job = None
            return False
        if not done[m]:
            t0 = time.monotonic()
            got = solve_best_response(self.fleet(view, weights), flown=flown, done=done, start=plan, first=m,
                                      deadline=-math.inf, wide=True).sequences
            self._step_s = time.monotonic() - t0
            self.ahead += 1
            if got != plan:
                changed = True
                self._last = (flight, got, was_done, t)
        m = (m + 1) % len(flown)
        if m == begin:  # a round of every DBS is over
            if not changed or r + 1 >= rounds:
                self._job = None
                if not changed:
                    self._settled = self._last[1]
                return True
            r, changed = r + 1, False
        self._job = [view, weights, flight, flown, done, begin, m, r, changed]
        return True
