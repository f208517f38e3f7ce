"""Reference copy of the observation encoding as it was before the fast encoder
(physical/observation.py at 3bf7fd8, the per-call lookahead through the core), kept only so
that tests/test_observation_speed_equivalence.py can compare the fast encoding with it.

Its original docstring follows.

The observation encoding s_k: the one vector every policy, demonstration and onboard
controller sees.

The paper's state ``s_k = [a_{k-1}, mu_k, b, t, e_k, v_w]`` (location, hit rate so far,
request sizes and times, energy used and needed to return, wind) is encoded per cluster so
that the vector has a fixed size for a scenario, whatever the number of requests:

=========  =====================================================================
block      features (all scaled to about [-1, 1])
=========  =====================================================================
global     t / T, e / E, energy to fly home now / E, hit rate so far (unweighted,
           served / requesting as perceived), steps / C
location   one-hot of the current node a_{k-1} (O, cluster 1..C)
per k      visited, feasible, dx / L, dy / L (cluster minus current position),
           (energy after serving k + energy home from k) / E, flight time to k / T,
           requests k would serve now / M, known requests at k still to come / M,
           known requests at k already expired at arrival / M, transfer-limited
           hover time / 60 s, wind (east, north) at k now / 10 m/s
two-hop    for every first cluster k and second cluster j (C x C each): j feasible
           after flying k, requests j would serve then / M, (energy after serving k
           then j + energy home from j) / E; all 0 where k or j is infeasible
third hop  for every feasible pair (k, j) (C x C each): third clusters l still
           feasible after k then j / C, the most and the total requests one of
           them would serve then / M; all 0 where the pair is infeasible
=========  =====================================================================

The two lookahead blocks are computed with the same core on the same view: the flights
to ``k`` and then ``j`` are stepped hypothetically and the targets evaluated again from
there.  They let a learned policy trade a cluster now against what it leaves reachable.
Behaviour cloning on 4000 planner flights (docs/learning.md) measures what each adds:
0.347 without them, 0.389 with the two-hop block, 0.396 with both, against the planner's
0.414.  Their cost grows as C^3 (:func:`lookahead` bounds memory by chunks of episodes).

``M`` is the largest number of users in a cluster, ``L`` the area side.  Request sizes
enter through the transfer times (hover) and the served counts; request times through
the served / to-come / expired counts at the arrival time.  The intent weights are never
part of it.
"""

from __future__ import annotations

import numpy as np

from physical.core import Batch, State, Targets, evaluate_targets, home_leg, step

PER_CLUSTER = 12
GLOBAL = 5
PER_PAIR = 3  # two-hop block
PER_PAIR_NEXT = 3  # third-hop summary
CHUNK = 4096  # episodes per lookahead chunk


def obs_dim(n_clusters: int) -> int:
    """Length of the observation vector for a scenario with ``n_clusters`` clusters."""
    return (GLOBAL + (n_clusters + 1) + PER_CLUSTER * n_clusters
            + (PER_PAIR + PER_PAIR_NEXT) * n_clusters * n_clusters)


def _unvisited(view: Batch, state: State):
    """Every (episode, cluster) pair whose cluster ``state`` has not visited, evaluated:
    -> (episode rows, clusters, Targets with one column)."""
    r, j = np.nonzero(~state.visited)
    return r, j, evaluate_targets(view, state.take(r), j[:, None])


def lookahead(view: Batch, state: State, targets: Targets) -> np.ndarray:
    """The two-hop block and the third-hop summary -> (N, (PER_PAIR + PER_PAIR_NEXT) C^2).

    For each feasible first cluster k the flight to k is stepped on ``view`` and every
    second cluster j evaluated from there; for each feasible pair the flight on to j is
    stepped too and every third cluster l evaluated (visited clusters are infeasible: 0)."""
    N, C = len(state.b), view.n_clusters
    if N > CHUNK:
        return np.concatenate([lookahead(view, state.take(sl), targets.take(sl))
                               for sl in (slice(a, a + CHUNK) for a in range(0, N, CHUNK))])
    p = view.params
    M = max(view.req_t.shape[2], 1)
    two = np.zeros((N, C, PER_PAIR, C))
    nxt = np.zeros((N, C, C, PER_PAIR_NEXT))
    i, k = np.divmod(np.flatnonzero(targets.feasible.reshape(-1)), C)
    if len(i):
        after_k, _, _ = step(view, state.take(i), k + 1, targets.take(i))
        t2 = evaluate_targets(view, after_k)
        ok = t2.feasible
        two[i, k, 0] = ok
        two[i, k, 1] = np.where(ok, t2.served / M, 0.0)
        two[i, k, 2] = np.where(ok, (t2.energy + t2.energy_home) / p.energy_j, 0.0)
        r, j = np.divmod(np.flatnonzero(ok.reshape(-1)), C)  # feasible pairs (k, j)
        if len(r):
            after_j, _, _ = step(view, after_k.take(r), j + 1, t2.take(r))
            q, _, t3 = _unvisited(view, after_j)
            served = np.where(t3.feasible[:, 0], t3.served[:, 0], 0.0)
            n_ok = np.bincount(q, weights=t3.feasible[:, 0], minlength=len(r))
            total = np.bincount(q, weights=served, minlength=len(r))
            most = np.zeros(len(r))
            np.maximum.at(most, q, served)
            nxt[i[r], k[r], j] = np.stack([n_ok / C, most / M, total / M], axis=1)
    return np.concatenate([two.reshape(N, -1), nxt.reshape(N, -1)], axis=1)


def observe(view: Batch, state: State, targets: Targets | None = None) -> np.ndarray:
    """Encode N episodes' observations on a perceived view -> (N, obs_dim) float32."""
    p = view.params
    if targets is None:
        targets = evaluate_targets(view, state)
    N, C = len(state.b), view.n_clusters
    M = max(view.req_t.shape[2], 1)
    _, e_home = home_leg(view, state)
    req = view.requesting[state.b].sum(axis=1)
    hit = np.divide(state.served.sum(axis=1), req, out=np.zeros(N), where=req > 0)
    glob = np.stack([state.t / p.horizon_s, state.e / p.energy_j, e_home / p.energy_j, hit, state.steps / C], axis=1)
    loc = np.zeros((N, C + 1))
    loc[np.arange(N), state.node] = 1.0
    here = view.nodes_xy[state.b, state.node]  # (N, 2)
    rel = (view.centers[state.b] - here[:, None, :]) / p.area_m  # (N, C, 2)
    bb = np.repeat(state.b, C)
    wind = view.wind(bb, view.centers[state.b].reshape(-1, 2), np.repeat(state.t, C)).reshape(N, C, 2) / 10.0
    per = np.stack([
        state.visited.astype(float),
        targets.feasible.astype(float),
        rel[..., 0],
        rel[..., 1],
        (targets.energy + targets.energy_home) / p.energy_j,
        (targets.arrive - state.t[:, None]) / p.horizon_s,
        targets.served / M,
        targets.pending_later / M,
        targets.expired / M,
        targets.hover / 60.0,
        wind[..., 0],
        wind[..., 1],
    ], axis=2)  # (N, C, PER_CLUSTER)
    out = np.concatenate([glob, loc, per.reshape(N, -1), lookahead(view, state, targets)], axis=1)
    return out.astype(np.float32)
