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


class Planner:
    """The twin's live coordination, ``planned`` (``twin --coordinate planned``): at each decision
    of a DBS, the fleet's plan on the mirror's view of the flight (the requests heard and the
    forecast), with each DBS's weights inferred from the demonstrations its learner imitates
    (:func:`fit_intent`, never its intent), by coordinate-wise best response
    (:func:`physical.fleet.solve_best_response`) from what each DBS has flown so far; the
    deciding DBS is sent to its plan's next cluster.  The last plan of the flight is the next
    decision's start (if the same DBSs are done), so a plan that still holds costs one round of
    local moves."""

    def __init__(self, members: Sequence[tuple], n_clusters: int):
        self.members, self.n_clusters = list(members), n_clusters
        self._weights: dict[int, tuple] = {}  # dbs -> (demonstrations seen, the first fitted on, weights)
        self._last: tuple = (None, None, None)  # the last plan: its flight, the plan, which DBSs were done
        self.cut = 0  # plans cut at their deadline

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

    def next_hop(self, view, flight: int, d: int, weights: Sequence[np.ndarray], flown: Sequence[Sequence[int]],
                 done: Sequence[bool], deadline: float | None = None) -> int:
        """DBS d's next action (0: home, k + 1: cluster k) in the fleet's plan on ``view`` (one
        world, as the mirror sees the flight from the scenario's origin) with ``weights`` per DBS,
        every DBS's plan beginning with what it has ``flown``.  ``deadline`` (a
        ``time.monotonic()`` instant): the plan is cut there, d's own best response first
        (:func:`physical.fleet.solve_best_response`); ``self.cut`` counts the plans cut."""
        from physical.fleet import Fleet, solve_best_response

        fleet = Fleet.of(view, np.stack(weights), [m[0] for m in self.members], [m[1] for m in self.members])
        done = tuple(bool(x) for x in done)
        last_flight, last, was_done = self._last  # a DBS done then, heard from now: plan afresh
        start = last if last_flight == flight and was_done == done else None
        plan = solve_best_response(fleet, flown=flown, done=done, start=start,
                                   first=d if deadline is not None else None, deadline=deadline).sequences
        if deadline is not None and time.monotonic() > deadline:
            self.cut += 1
        self._last = (flight, plan, done)
        rest = plan[d][len(flown[d]):]
        return int(rest[0]) + 1 if rest else 0
