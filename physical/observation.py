"""The observation encoding s_k: the one vector every policy, demonstration and onboard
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

The two lookahead blocks are computed with the same flight model on the same view: the
flights to ``k`` and then ``j`` are flown hypothetically (:func:`physical.core.hop`) and the
clusters evaluated again from there.  They let a learned policy trade a cluster now against
what it leaves reachable.  Behaviour cloning on 4000 planner flights (docs/learning.md)
measures what each adds: 0.347 without them, 0.389 with the two-hop block, 0.396 with both,
against the planner's 0.414.

``M`` is the largest number of users in a cluster, ``L`` the area side.  Request sizes
enter through the transfer times (hover) and the served counts; request times through
the served / to-come / expired counts at the arrival time.  The intent weights are never
part of it.

Cost.  Only feasible hops are flown: the first hops, then the second clusters after each
feasible first one, then the third after each feasible pair, all episodes at once (flat
arrays, no loop over episodes or clusters).  :func:`observe` computes every leg it needs;
an :class:`Encoder` kept for a view that is observed again and again (a training pool) takes
the legs and the wind at the clusters from tables filled as they are first needed
(:class:`physical.core.LegTable`) and remembers the observations of the states that recur in
every flight of a world: the launch and the state after each first hop.  Both give the
same numbers, to the bit (tests/test_observation_speed_equivalence.py).
"""

from __future__ import annotations

import numpy as np

from .core import Batch, LazyRows, State, Targets, evaluate_targets, home_leg, hop

PER_CLUSTER = 12
GLOBAL = 5
PER_PAIR = 3  # two-hop block
PER_PAIR_NEXT = 3  # third-hop summary


def obs_dim(n_clusters: int) -> int:
    """Length of the observation vector for a scenario with ``n_clusters`` clusters."""
    return (GLOBAL + (n_clusters + 1) + PER_CLUSTER * n_clusters
            + (PER_PAIR + PER_PAIR_NEXT) * n_clusters * n_clusters)


def served_ahead(obs: np.ndarray, n_clusters: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From observations (N, obs_dim): ``(now, then, pair)``: the requests each cluster k would
    serve now (N, C), those each second cluster j would serve after k (N, C, C), and which pairs
    (k, j) are feasible (N, C, C) (scaled by M, as encoded)."""
    C = n_clusters
    o = GLOBAL + C + 1
    per = obs[:, o:o + PER_CLUSTER * C].reshape(-1, C, PER_CLUSTER)
    o += PER_CLUSTER * C
    two = obs[:, o:o + PER_PAIR * C * C].reshape(-1, C, PER_PAIR, C)
    return per[..., 6], two[:, :, 1, :], two[:, :, 0, :] > 0


def observe(view: Batch, state: State, targets: Targets | None = None) -> np.ndarray:
    """Encode N episodes' observations on a perceived view -> (N, obs_dim) float32."""
    return Encoder(view, tables=False).observe(state, targets)


class Encoder:
    """The encoding of episodes on one view, for a view observed many times.

    ``tables=True``: legs from the view's :class:`~physical.core.LegTable`, the wind at the
    clusters from a table of the same kind, the clusters' offsets from every node and the
    requesting counts per world precomputed, and the observations of the launch state and of
    the states after one hop remembered per (world, node) (a remembered observation is used
    only for a state equal to the one it was computed for).  ``tables=False`` computes
    everything it needs afresh (:func:`observe`; cheaper for a view seen once).  Not
    thread-safe: one encoder per thread."""

    def __init__(self, view: Batch, tables: bool = True):
        self.view = view
        p = view.params
        B, C = view.size, view.n_clusters
        self.C, self.D = C, obs_dim(C)
        self.M = max(view.req_t.shape[2], 1)
        self.tables = tables
        self.legs = view.legs if tables else None
        self._requesting = view.requesting.sum(axis=1)  # (B,)
        if tables:
            self._rel = ((view.centers[:, None, :, :] - view.nodes_xy[:, :, None, :]) / p.area_m).reshape(-1, C, 2)
            self._wind = LazyRows(B * view.wind_values.shape[1], 2 * C)  # row (world, step): wind at each cluster
            self._slot = np.full(B * (C + 1), -1, np.int64)  # (world, node) -> remembered observation
            self._memo = np.empty((64, self.D), np.float32)
            self._memo_key = np.empty((64, 3))  # t, e, served at the node
            self._memo_used = 0

    def targets(self, state: State) -> Targets:
        """:func:`physical.core.evaluate_targets` of every cluster (the same numbers)."""
        return evaluate_targets(self.view, state, legs=self.legs)

    def observe(self, state: State, targets: Targets | None = None) -> np.ndarray:
        """Encode N episodes' observations -> (N, obs_dim) float32 (``targets``: this view's)."""
        if targets is None:
            targets = self.targets(state)
        if not self.tables:
            return self._encode(state, targets)
        slot, key, memo_ok = self._recall(state)
        hit = memo_ok & (slot >= 0)
        if hit.any():
            s = slot[hit]
            hit[hit] = (self._memo_key[s] == key[hit]).all(axis=1)
        if not hit.any():
            out = self._encode(state, targets)
            miss = np.arange(len(state.b))
        else:
            out = np.empty((len(state.b), self.D), np.float32)
            out[hit] = self._memo[slot[hit]]
            miss = np.flatnonzero(~hit)
            if len(miss):
                out[miss] = self._encode(state.take(miss), targets.take(miss))
        new = miss[memo_ok[miss] & (slot[miss] < 0)]
        if len(new):
            self._remember(state, new, out[new], key[new])
        return out

    def _perceived_requesting(self, state: State) -> np.ndarray:
        """Requests a perceiver whose knowledge moves counts so far, per episode: those
        announced by its information time (within [0, T]); with a forecast, each cluster's
        expected users when more than that."""
        v = self.view
        C, B = self.C, v.size
        s = v.info(state.b, state.t)
        rt = v._requests[0].reshape(B, C, -1)[state.b]  # (N, C, M), +inf where unknown
        heard = np.isfinite(rt) & (rt >= 0) & (rt <= v.params.horizon_s)
        if v._announced is not None:
            heard &= v._announced.reshape(B, C, -1)[state.b] <= s[:, None, None]
        n = np.count_nonzero(heard, axis=2).astype(float)
        if v.forecast is not None:
            n = np.maximum(n, v.forecast.users.reshape(B, C)[state.b])
        return n.sum(axis=1)

    # -- the remembered states ------------------------------------------------------------------
    def _recall(self, state: State):
        """Per episode: its (world, node) memo slot, the key a remembered state must match
        (t, e, served at the node) and whether it is a state that recurs in every flight of
        its world (the launch, or the state after one hop)."""
        C = self.C
        n = len(state.b)
        node = state.node
        at = np.clip(node - 1, 0, C - 1)
        rows = np.arange(n)
        served_here = np.where(node > 0, state.served[rows, at], 0.0)
        others = np.count_nonzero(state.served, axis=1) - (served_here != 0)  # served anywhere else
        n_vis = state.visited.sum(axis=1)
        first = (node > 0) & (state.steps == 1) & (n_vis == 1) & state.visited[rows, at]
        launch = (node == 0) & (state.steps == 0) & (n_vis == 0) & (state.t == 0) & (state.e == 0)
        ok = (first | launch) & ~state.done & (others == 0)
        key = np.stack([state.t, state.e, served_here], axis=1)
        slot = self._slot.take(state.b * (C + 1) + node)
        return slot, key, ok

    def _remember(self, state: State, rows, obs, key):
        C = self.C
        cell = state.b[rows] * (C + 1) + state.node[rows]
        cell, first = np.unique(cell, return_index=True)
        n = len(cell)
        if self._memo_used + n > len(self._memo):
            size = max(2 * len(self._memo), self._memo_used + n)
            memo, mkey = np.empty((size, self.D), np.float32), np.empty((size, 3))
            memo[: self._memo_used], mkey[: self._memo_used] = self._memo[: self._memo_used], self._memo_key[: self._memo_used]
            self._memo, self._memo_key = memo, mkey
        sl = slice(self._memo_used, self._memo_used + n)
        self._memo[sl], self._memo_key[sl] = obs[first], key[first]
        self._slot[cell] = np.arange(self._memo_used, self._memo_used + n)
        self._memo_used += n

    # -- the encoding ---------------------------------------------------------------------------
    def _fill_wind(self, rows):
        v = self.view
        C = self.C
        b, step = np.divmod(rows, v.wind_values.shape[1])
        w = v.wind_in_step(np.repeat(b, C), v.centers[b].reshape(-1, 2), np.repeat(step, C))
        return w.reshape(-1, 2 * C)

    def _encode(self, state: State, targets: Targets) -> np.ndarray:
        v, p, C, M = self.view, self.view.params, self.C, self.M
        N = len(state.b)
        b, node, t = state.b, state.node, state.t
        out = np.zeros((N, self.D), np.float32)
        _, e_home = home_leg(v, state, self.legs)
        req = self._requesting[b] if v.schedule is None and v.forecast is None else self._perceived_requesting(state)
        out[:, 0] = t / p.horizon_s
        out[:, 1] = state.e / p.energy_j
        out[:, 2] = e_home / p.energy_j
        out[:, 3] = np.divide(state.served.sum(axis=1), req, out=np.zeros(N), where=req > 0)
        out[:, 4] = state.steps / C
        out[np.arange(N), GLOBAL + node] = 1.0
        o = GLOBAL + C + 1
        per = out[:, o:o + PER_CLUSTER * C].reshape(N, C, PER_CLUSTER)
        t_w = t if v.schedule is None else np.minimum(t, v.info(b, t))  # the wind as the perceiver holds it
        if self.tables:
            rel = self._rel[b * (C + 1) + node]
            wind = self._wind.rows(b * v.wind_values.shape[1] + v.time_index(b, t_w), self._fill_wind).reshape(N, C, 2)
        else:
            rel = (v.centers[b] - v.nodes_xy[b, node][:, None, :]) / p.area_m
            wind = v.wind(np.repeat(b, C), v.centers[b].reshape(-1, 2), np.repeat(t_w, C)).reshape(N, C, 2)
        per[..., 0] = state.visited
        per[..., 1] = targets.feasible
        per[..., 2] = rel[..., 0]
        per[..., 3] = rel[..., 1]
        per[..., 4] = (targets.energy + targets.energy_home) / p.energy_j
        per[..., 5] = (targets.arrive - t[:, None]) / p.horizon_s
        per[..., 6] = targets.served / M
        per[..., 7] = targets.pending_later / M
        per[..., 8] = targets.expired / M
        per[..., 9] = targets.hover / 60.0
        per[..., 10] = wind[..., 0] / 10.0
        per[..., 11] = wind[..., 1] / 10.0
        o += PER_CLUSTER * C
        two = out[:, o:o + PER_PAIR * C * C].reshape(N, C, PER_PAIR, C)
        nxt = out[:, o + PER_PAIR * C * C:].reshape(N, C, C, PER_PAIR_NEXT)
        self._lookahead(state, targets, two, nxt)
        return out

    def _lookahead(self, state: State, targets: Targets, two, nxt) -> None:
        """Fill the two-hop block ``two`` (N, C, PER_PAIR, C) and the third-hop summary ``nxt``
        (N, C, C, PER_PAIR_NEXT), both zero on entry: every feasible first cluster k is flown,
        every unvisited second j evaluated from there; every feasible pair (k, j) is flown on
        and every unvisited third l evaluated."""
        v, C, M, E = self.view, self.C, self.M, self.view.params.energy_j
        i, k = np.divmod(np.flatnonzero(targets.feasible.reshape(-1)), C)  # feasible first hops
        if not len(i):
            return
        # later hops are imagined with the information of the decision now
        s = None if v.schedule is None and v.forecast is None else v.info(state.b, state.t)[i]
        b1 = state.b[i]
        vis = state.visited[i]
        vis[np.arange(len(i)), k] = True
        r, j = np.nonzero(~vis)  # second clusters after (i, k)
        h2 = hop(v, b1[r], k[r] + 1, j, targets.depart[i, k][r], targets.energy[i, k][r], self.legs, counts=False,
                 info=None if s is None else s[r], taken=None if state.taken is None else state.taken[i[r], j])
        ok = np.flatnonzero(h2.fits)
        r, j = r[ok], j[ok]  # feasible pairs: episode i[r], first k[r], second j
        ii, kk = i[r], k[r]
        two[ii, kk, 0, j] = 1.0
        two[ii, kk, 1, j] = h2.served[ok] / M
        two[ii, kk, 2, j] = (h2.energy[ok] + h2.energy_home[ok]) / E
        if not len(r):
            return
        vis = vis[r]
        vis[np.arange(len(r)), j] = True
        q, l3 = np.nonzero(~vis)  # third clusters after pair q
        h3 = hop(v, b1[r][q], j[q] + 1, l3, h2.depart[ok][q], h2.energy[ok][q], self.legs, counts=False,
                 info=None if s is None else s[r][q], taken=None if state.taken is None else state.taken[ii[q], l3])
        served = np.where(h3.fits, h3.served, 0.0)
        n_ok = np.bincount(q, weights=h3.fits, minlength=len(r))
        total = np.bincount(q, weights=served, minlength=len(r))
        most = np.zeros(len(r))
        np.maximum.at(most, q, served)
        nxt[ii, kk, j] = np.stack([n_ok / C, most / M, total / M], axis=1)
