"""A fleet: several DBSs flying one world over the same users.

Each DBS has its own origin, battery and intent (the weights its own flights are scored with).
They share the users: a request one DBS serves is gone for the others
(:attr:`physical.core.State.taken`).  Arrival order decides.  A fleet's flight is a discrete-
event run of :mod:`physical.core`'s one visit: in each episode the earliest event happens
first, whichever DBS it belongs to:

- a DBS at a decision point decides, on its own view, where to fly next.  A cluster that is
  not feasible in the truth is overridden by its energy guard (it flies home, as in
  :func:`physical.core.step`);
- a DBS on its way arrives and serves what is left there when it arrives.  Its visit is
  evaluated by :func:`physical.core.hop` at that moment, with the requests the others have
  served by then taken out, and the requests it serves are taken out for the others.

Ties are broken by DBS index (the lower first).  One DBS with a deterministic policy is exactly
the single flight of :func:`physical.policies.rollout` (``tests/test_fleet.py``; a random policy
draws its numbers in another order, since it is asked only for the episodes deciding).  The
leg of a decision does not depend on what is taken (the ground speed is held), and taking users
only shortens a hover (eq. 2 is over fewer transfers), so a cluster feasible at its decision is
almost always still feasible at its arrival.  Not always: an earlier departure can put the way
home in another wind step that costs more.  Then the energy guard of :func:`physical.core.step`
sends the DBS home from where it decided, and the visit does not happen (not seen in the
tests' random fleets).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from .core import HOME, Batch, State, action_mask, evaluate_targets, hop, step, utility_of


def seen_by(batch: Batch, origin=None, battery_j: float | None = None) -> Batch:
    """``batch`` as one DBS of a fleet flies it: its origin ((2,) m, the same in every world) as
    node 0, its battery as the budget E (None: the batch's own)."""
    if origin is not None:
        o = np.broadcast_to(np.asarray(origin, dtype=float), batch.origin.shape).copy()
        batch = replace(batch, origin=o, nodes_xy=np.concatenate([o[:, None, :], batch.centers], axis=1))
    if battery_j is not None:
        batch = replace(batch, params=replace(batch.params, energy_j=float(battery_j)))
    return batch


def member(sc, d: int) -> tuple:
    """DBS ``d`` of the scenario's fleet: ``(origin or None, battery in J or None, intent weights
    or None)`` (None: the scenario's own; the intent only in the physical role)."""
    f = sc.fleet
    if not 0 <= d < f.size:
        raise ValueError(f"DBS {d}: the scenario's fleet has {f.size}")
    w = None if sc.intent is None else ([sc.intent.weights, *sc.intent.fleet_weights][d])
    return (f.origins_m[d] if f.origins_m else None, f.batteries_wh[d] * 3600.0 if f.batteries_wh else None, w)


def acting(act) -> Policy:
    """A fleet policy from a learned one (``act(obs, mask) -> actions``, e.g.
    ``PPOTrainer.policy_act``): it decides on the encoding of its DBS's view
    (:func:`physical.observation.observe`, with what the others served taken out)."""
    from .observation import observe

    def policy(view, state, targets, mask):
        return act(observe(view, state, targets), mask)

    return policy


@dataclass(frozen=True)
class Fleet:
    """D DBSs over the worlds of one truth: ``truths[d]`` is that truth seen from DBS d (its
    origin is node 0, its battery the budget E), ``weights[d]`` its intent."""

    truths: tuple
    weights: np.ndarray  # (D, C)

    @classmethod
    def of(cls, truth: Batch, weights, origins: Sequence | None = None, batteries_j: Sequence | None = None) -> "Fleet":
        """A fleet of ``len(weights)`` DBSs in ``truth``'s worlds; ``origins[d]`` ((2,) m, the
        same in every world; default: the truth's origin) and ``batteries_j[d]`` (default: the
        scenario's)."""
        w = np.atleast_2d(np.asarray(weights, dtype=float))
        if w.shape[1] != truth.n_clusters:
            raise ValueError(f"weights: {w.shape[1]} per DBS for {truth.n_clusters} clusters")
        return cls(tuple(seen_by(truth, None if origins is None else origins[d],
                                 None if batteries_j is None else batteries_j[d]) for d in range(len(w))), w)

    @classmethod
    def from_scenario(cls, sc, truth: Batch) -> "Fleet":
        """The scenario's fleet (``[fleet]``: each DBS's origin and battery; its intents,
        ``[physical.intent]`` ``weights`` and ``fleet_weights``, are the physical role's) in
        ``truth``'s worlds."""
        if sc.intent is None:
            raise ValueError("a fleet's intents are the physical role's: the twin role has none")
        ms = [member(sc, d) for d in range(sc.fleet.size)]
        return cls.of(truth, [m[2] for m in ms], [m[0] for m in ms] if sc.fleet.origins_m else None,
                      [m[1] for m in ms] if sc.fleet.batteries_wh else None)

    @property
    def size(self) -> int:
        return len(self.truths)

    @property
    def n_clusters(self) -> int:
        return self.truths[0].n_clusters


@dataclass
class Flight:
    """A fleet's flown episodes: one final :class:`State` per DBS, the requests each served
    (``served_by[d]``: (N, C, M) bool), and each episode's visits in the order they happened
    (``(dbs, cluster, arrival time, users served)``)."""

    states: list
    served_by: list
    visits: list

    def utilities(self, fleet: Fleet) -> np.ndarray:
        """(D, N) each DBS's normalised utility (eq. 7) under its own intent."""
        return np.stack([utility_of(fleet.truths[d], fleet.weights[d], s) for d, s in enumerate(self.states)])

    def twice(self) -> np.ndarray:
        """(N,) visits to a cluster that another DBS of the fleet had visited before in that
        episode (it arrived to what was left, possibly nothing)."""
        out = np.zeros(len(self.visits), np.int64)
        for i, vs in enumerate(self.visits):
            seen: set = set()
            for d, k, _, _ in vs:
                out[i] += any((k, o) in seen for o in range(len(self.states)) if o != d)
                seen.add((k, d))
        return out


Policy = Callable[[Batch, State, object, np.ndarray], np.ndarray]


class Plans:
    """Fixed cluster sequences (0-based), one per episode, flown in place of a policy; a planned
    cluster that is no longer feasible is skipped (as :func:`physical.core.fly_sequences`), and
    the DBS flies home once none is left."""

    def __init__(self, sequences: Sequence[Sequence[int]]):
        self.queues = [list(s) for s in sequences]

    def act(self, episodes, mask: np.ndarray) -> np.ndarray:
        out = np.zeros(len(episodes), np.int64)
        for i, j in enumerate(episodes):
            q = self.queues[j]
            while q and not mask[i, q[0] + 1]:
                q.pop(0)
            if q:
                out[i] = q.pop(0) + 1
        return out


class Sim:
    """A fleet's flight of N episodes, event by event: the one implementation :func:`fly` and the
    PettingZoo view (:class:`learning.env.DBSParallelEnv`) step.

    :meth:`pending` happens every arrival that comes before any decision and says, per episode,
    which DBS decides next; :meth:`decide` takes that DBS's actions.  :meth:`state` is a DBS's
    state as it decides, with what the others have served by then taken out (``State.taken``)."""

    def __init__(self, fleet: Fleet, b=None):
        self.fleet = fleet
        D, C = fleet.size, fleet.n_clusters
        n = fleet.truths[0].size if b is None else len(b)
        b = np.arange(n) if b is None else np.asarray(b, np.int64)
        M = fleet.truths[0].req_t.shape[2]
        self.n = n
        self.served_by = [np.zeros((n, C, M), bool) for _ in range(D)]
        self.served_any = np.zeros((n, C, M), bool)  # their union
        self.states = [State.start(b, C) for _ in range(D)]
        self.action = np.zeros((D, n), np.int64)
        self.going = np.zeros((D, n), bool)  # committed to a cluster, not there yet
        self.arrive = np.full((D, n), np.inf)
        self.visits: list[list] = [[] for _ in range(n)]
        self.reward_w = np.zeros((D, n))  # each DBS's share of its normalised utility served at the last pending()

    def taken(self, d: int, idx) -> np.ndarray:
        """(len(idx), C, M) what the DBSs other than d served so far, in episodes idx: what any
        served less d's own (a request is served once, so the DBSs' services are disjoint)."""
        return self.served_any[idx] & ~self.served_by[d][idx]

    def state(self, d: int, idx) -> State:
        st = self.states[d].take(idx)
        st.taken = self.taken(d, idx)
        return st

    def _events(self) -> np.ndarray:
        return np.stack([np.where(s.done, np.inf, np.where(g, a, s.t))
                         for s, g, a in zip(self.states, self.going, self.arrive)])

    def pending(self) -> tuple[np.ndarray, np.ndarray]:
        """Happen every arrival that is the earliest event of its episode, until each episode's
        earliest event is a decision (ties: the lower DBS index first); returns ``(who, live)``:
        the DBS that decides next per episode, and which episodes are not over.  ``reward_w``
        holds each DBS's share of its own utility served meanwhile."""
        self.reward_w[:] = 0.0
        while True:
            ev = self._events()
            live = np.isfinite(ev.min(axis=0))
            who = ev.argmin(axis=0)
            arriving = live & self.going[who, np.arange(self.n)]
            if not arriving.any():
                return who, live
            for d in range(self.fleet.size):
                j = np.flatnonzero(arriving & (who == d))
                if len(j):
                    self.reach(d, j)

    def reach(self, d: int, j) -> None:
        """DBS d arrives, in episodes ``j`` (each on its way, its arrival due): it serves what the
        others have left there (evaluated now, :func:`physical.core.hop` with their service taken
        out), which is then taken out for them, and reaches its next decision point.  ``reward_w``
        gains its share of its own utility.  :meth:`pending` calls it in event order; a live
        flight (:class:`physical.dbs.Flight`) when its clock reaches the arrival."""
        truths, C = self.fleet.truths, self.fleet.n_clusters
        j = np.asarray(j, np.int64)
        sa = self.state(d, j)
        k = self.action[d, j] - 1
        legs = truths[d].legs  # every flight of this truth takes its legs from one table (the same numbers)
        h = hop(truths[d], sa.b, sa.node, k, sa.t, sa.e, legs, counts=False,
                taken=sa.taken[np.arange(len(k)), k], users=True)
        new, served, over = step(truths[d], sa, self.action[d, j], legs=legs)
        ok = ~over
        self.served_by[d][j[ok], k[ok]] = h.users[ok]
        self.served_any[j[ok], k[ok]] |= h.users[ok]
        for i, kk, ta, u in zip(j[ok], k[ok], h.arrive[ok], h.users[ok].sum(axis=1)):
            self.visits[i].append((d, int(kk), float(ta), int(u)))
        w = self.fleet.weights[d]
        den = np.maximum((w[None, :] * truths[d].requesting[sa.b]).sum(axis=1), 1e-12)
        self.reward_w[d, j] += np.where(ok, w[np.clip(k, 0, C - 1)] * served / den, 0.0)
        new.taken = None
        self.states[d].put(j, new)
        self.going[d, j] = False

    def decide(self, d: int, idx, actions, targets=None) -> np.ndarray:
        """DBS d's actions in episodes ``idx`` (at their decision points): a cluster feasible in
        the truth is flown to (its arrival happens in a later :meth:`pending`); home, or a
        cluster the energy guard overrides, ends its flight now.  ``targets``: the truth's
        targets of :meth:`state` (computed when not given).  Returns which went home."""
        truth, C = self.fleet.truths[d], self.fleet.n_clusters
        idx = np.asarray(idx, np.int64)
        a = np.asarray(actions, np.int64)
        st = self.state(d, idx)
        tg = evaluate_targets(truth, st, legs=truth.legs) if targets is None else targets
        rows = np.arange(len(idx))
        cl = np.clip(a - 1, 0, C - 1)
        fly_to = (a > HOME) & tg.feasible[rows, cl]
        self.action[d, idx] = np.where(fly_to, a, HOME)
        self.going[d, idx[fly_to]] = True
        self.arrive[d, idx[fly_to]] = tg.arrive[rows[fly_to], cl[fly_to]]
        home = ~fly_to
        if home.any():  # home (chosen, or the energy guard's): no visit, no one else affected
            new, _, _ = step(truth, st.take(home), np.zeros(int(home.sum()), np.int64), legs=truth.legs)
            new.taken = None
            self.states[d].put(idx[home], new)
        return home

    def flight(self) -> "Flight":
        return Flight(self.states, self.served_by, self.visits)

    def under_way(self, d: int, i: int = 0) -> tuple[list, list]:
        """What a twin that watches the whole fleet knows of episode ``i`` as DBS d decides: the
        clusters each DBS has visited and is on its way to, in order (``flown``), and which of the
        others are home (``done``)."""
        flown = [tuple([k for (o, k, _, _) in self.visits[i] if o == m]
                       + ([int(self.action[m, i]) - 1] if self.going[m, i] else [])) for m in range(self.fleet.size)]
        return flown, [bool(self.states[m].done[i]) and m != d for m in range(self.fleet.size)]

    def claimed(self, d: int, idx, arrive: np.ndarray) -> np.ndarray:
        """(len(idx), C) the clusters another DBS is on its way to and will reach before DBS d
        would (``arrive``: d's arrival time at each cluster from its decision point)."""
        C = self.fleet.n_clusters
        first = np.full((len(idx), C), np.inf)
        for o in range(self.fleet.size):
            if o == d:
                continue
            g = self.going[o, idx]
            rows = np.flatnonzero(g)
            k = self.action[o, idx[rows]] - 1
            np.minimum.at(first, (rows, k), self.arrive[o, idx[rows]])
        return first < arrive

    def deconflict(self, d: int, idx, targets) -> np.ndarray:
        """DBS d's action mask in episodes ``idx`` without the clusters :meth:`claimed` by another
        DBS: a coordination that needs no intent (only where the others are going, and when),
        as a twin that sees the whole fleet could apply it."""
        mask = action_mask(targets)
        mask[:, 1:] &= ~self.claimed(d, np.asarray(idx), targets.arrive)
        return mask


def fly(fleet: Fleet, policies: Sequence, b=None, views: Sequence | None = None, deconflict: bool = False) -> Flight:
    """Fly N episodes (worlds ``b`` of the truth, default all; several episodes may fly one
    world) of the fleet, DBS d deciding with ``policies[d]`` (a
    :data:`physical.policies.Policy`, or :class:`Plans`) on ``views[d]`` (a Batch, or a function
    of its state returning one; default its truth, which knows what the others have served).
    ``deconflict``: each decision's mask leaves out the clusters another DBS will reach first
    (:meth:`Sim.deconflict`)."""
    sim = Sim(fleet, b)
    while True:
        who, live = sim.pending()
        if not live.any():
            return sim.flight()
        for d in range(fleet.size):
            j = np.flatnonzero(live & (who == d))
            if not len(j):
                continue
            sd = sim.state(d, j)
            truth = fleet.truths[d]
            v = truth if views is None else (views[d](sd) if callable(views[d]) else views[d])
            tg = evaluate_targets(v, sd, legs=v.legs)
            pol = policies[d]
            mask = sim.deconflict(d, j, tg) if deconflict else action_mask(tg)
            a = pol.act(j, mask) if isinstance(pol, Plans) else pol(v, sd, tg, mask)
            sim.decide(d, j, a, tg if v is truth else None)


# ---------------------------------------------------------------------------- planners
@dataclass(frozen=True)
class JointPlan:
    """A cluster sequence per DBS (0-based), each DBS's utility under its own intent when the
    fleet flies them, and their sum (the fleet's objective)."""

    sequences: tuple
    utilities: tuple
    total: float
    evaluated: int = 0


def sequences_of(n_clusters: int) -> list[tuple]:
    """Every ordered sequence of distinct clusters, the empty one (stay home) included."""
    return [s for r in range(n_clusters + 1) for s in itertools.permutations(range(n_clusters), r)]


def evaluate_joint(fleet: Fleet, joint: list[tuple], b: int = 0) -> np.ndarray:
    """(len(joint), D) the utilities of joint plans (a sequence per DBS each) flown by the fleet
    in world ``b``, all at once (one episode per plan)."""
    plans = [Plans([p[d] for p in joint]) for d in range(fleet.size)]
    return fly(fleet, plans, b=np.full(len(joint), b)).utilities(fleet).T


CHUNK = 4096


def solve_joint(fleet: Fleet, b: int = 0, candidates: Sequence[Sequence[tuple]] | None = None) -> JointPlan:
    """The exact joint plan of a small fleet in world ``b``: every combination of one sequence per
    DBS (``candidates[d]``, default every sequence) flown by the fleet, the best sum of the DBSs'
    utilities kept (ties: the first found).  The world is deterministic and fully known, so no
    policy that reacts during the flight does better than the best fixed plan.  Exponential: 2
    DBSs up to 6 clusters (3.8 million plans) is its range."""
    cands = [list(c) for c in candidates] if candidates is not None else [sequences_of(fleet.n_clusters)] * fleet.size
    best, best_u, count = None, None, 0
    combos = itertools.product(*cands)
    while True:
        chunk = list(itertools.islice(combos, CHUNK))
        if not chunk:
            break
        u = evaluate_joint(fleet, chunk, b)
        tot = u.sum(axis=1)
        i = int(np.argmax(tot))
        count += len(chunk)
        if best is None or tot[i] > best_u.sum() + 1e-12:
            best, best_u = chunk[i], u[i]
    return JointPlan(tuple(tuple(s) for s in best), tuple(float(x) for x in best_u), float(best_u.sum()), count)


def solve_independent(fleet: Fleet, b: int = 0) -> JointPlan:
    """Each DBS's own optimal plan (:func:`physical.planner.solve` on its truth, with its own
    intent, as if it were alone), then flown together by the fleet: what DBSs that do not
    coordinate plan."""
    from .planner import solve

    seqs = tuple(tuple(solve(t, w, b=b).sequence) for t, w in zip(fleet.truths, fleet.weights))
    u = evaluate_joint(fleet, [seqs], b)[0]
    return JointPlan(seqs, tuple(float(x) for x in u), float(u.sum()), 1)


def solve_best_response(fleet: Fleet, b: int = 0, rounds: int = 4, flown: Sequence[Sequence[int]] | None = None,
                        done: Sequence[bool] | None = None, start: Sequence[Sequence[int]] | None = None,
                        first: int | None = None, deadline: float | None = None,
                        wide: bool = False) -> JointPlan:
    """A scalable joint planner: coordinate-wise best response, from several starts.  In a round
    each DBS in turn takes the sequence that maximises the fleet's total with the others' plans
    held (each of its candidate sequences flown with them: every sequence up to 6 clusters, else
    the local moves of :func:`_neighbours`), until a round changes nothing (a coordinate-wise
    optimum) or ``rounds`` pass.  The starts: the independent plans, and for each DBS d a start
    where d flies its solo optimum and the others stay home (d leads, the others fit around it).
    The best result is kept, so it is never below the independent plans.

    Mid-flight (``flown``: the clusters each DBS has visited or is on its way to, in order;
    ``done[d]``: DBS d has gone home): every candidate of DBS d begins with ``flown[d]`` (a DBS
    that is done keeps it alone).  It starts from ``start`` (e.g. the last plan) if that begins
    with them, with the local moves only (a plan that still holds costs a few dozen flights per
    DBS), else from each DBS going home after what it has flown, with every sequence (up to 6
    clusters; else the local moves).

    Anytime: ``first`` (a DBS) takes its best response first in every round; past ``deadline``
    (a ``time.monotonic()`` instant) the search stops after ``first``'s first best response and
    keeps the best plan found so far (every plan it holds is a whole one, never below its start).
    ``wide``: from ``start`` too, every sequence is a candidate (up to 6 clusters), not only the
    local moves."""
    if flown is None:
        ind = solve_independent(fleet, b)
        starts = [list(ind.sequences)] + [[s if e == d else () for e, s in enumerate(ind.sequences)]
                                          for d in range(fleet.size)]
        best, count = None, 1
    else:
        flown = [tuple(int(k) for k in f) for f in flown]
        done = [False] * fleet.size if done is None else [bool(x) for x in done]
        local = holds(start, flown, done)
        starts = [[tuple(int(k) for k in s) for s in start]] if local else [list(flown)]
        best, count = None, 0
    for i, seqs in enumerate(starts):
        if i and _past(deadline):
            break
        seqs, total, n = _best_response(fleet, b, seqs, rounds, flown, done,
                                        local=flown is not None and local and not wide,
                                        first=first, deadline=deadline)
        count += n
        if best is None or total > best[1] + 1e-12:
            best = (seqs, total)
    u = evaluate_joint(fleet, [tuple(best[0])], b)[0]
    return JointPlan(tuple(best[0]), tuple(float(x) for x in u), float(u.sum()), count)


def holds(plan, flown: Sequence[tuple], done: Sequence[bool]) -> bool:
    """``plan`` (a sequence per DBS) still holds mid-flight: each DBS's part begins with what it
    has ``flown``, and ends there for a DBS ``done``."""
    return plan is not None and all(tuple(s[:len(f)]) == tuple(f) and (not o or len(s) == len(f))
                                    for s, f, o in zip(plan, flown, done))


def _past(deadline: float | None) -> bool:
    return deadline is not None and time.monotonic() > deadline


def _best_response(fleet: Fleet, b: int, seqs: list, rounds: int, flown: Sequence[tuple] | None = None,
                   done: Sequence[bool] | None = None, local: bool = False, first: int | None = None,
                   deadline: float | None = None) -> tuple[list, float, int]:
    """Coordinate-wise best response from ``seqs``: (plans, total, plans evaluated); each DBS's
    candidates begin with ``flown[d]`` (those of a DBS ``done`` are that alone); ``local``: its
    candidates are the local moves of :func:`_neighbours` however few the clusters; ``first``
    responds first in each round, and past ``deadline`` only its first response is finished."""
    C = fleet.n_clusters
    seqs = list(seqs)
    total = float(evaluate_joint(fleet, [tuple(seqs)], b)[0].sum())
    count = 1
    every = sequences_of(C) if C <= 6 and not local else None
    order = list(range(fleet.size))
    if first is not None:
        order = order[first:] + order[:first]
    for r in range(rounds):
        changed = False
        for d in order:
            if (r or d != order[0]) and _past(deadline):
                return seqs, total, count
            cands = every if every is not None else _neighbours(seqs[d], C)
            if flown is not None:
                if done[d]:
                    continue
                cands = [c for c in cands if c[:len(flown[d])] == flown[d]] or [flown[d]]
            joint = [tuple(seqs[:d]) + (c,) + tuple(seqs[d + 1:]) for c in cands]
            for s0 in range(0, len(joint), CHUNK):
                part = joint[s0:s0 + CHUNK]
                tot = evaluate_joint(fleet, part, b).sum(axis=1)
                count += len(part)
                i = int(np.argmax(tot))
                if tot[i] > total + 1e-12:
                    total, seqs[d], changed = float(tot[i]), part[i][d], True
        if not changed:
            break
    return seqs, total, count


def _neighbours(seq: tuple, n_clusters: int) -> list[tuple]:
    """A sequence, the empty one, each with one cluster dropped, swapped with its neighbour, or
    one unvisited cluster inserted anywhere: the moves of a local search."""
    out = {tuple(seq), ()}
    for i in range(len(seq)):
        out.add(seq[:i] + seq[i + 1:])
        if i + 1 < len(seq):
            out.add(seq[:i] + (seq[i + 1], seq[i]) + seq[i + 2:])
    for k in set(range(n_clusters)) - set(seq):
        for i in range(len(seq) + 1):
            out.add(seq[:i] + (k,) + seq[i:])
    return sorted(out)
