"""The exact planner (the paper's brute force): the utility-optimal trajectory on a view.

:func:`solve` is a layered branch and bound over partial trajectories, all stepped with the
vectorized core (:mod:`physical.core`), so it optimises exactly the flight model everything
else flies.  A partial trajectory is dropped when

* it is infeasible (it could not get home within E and T afterwards), or
* an upper bound on what it can still reach is no better than the best complete trajectory
  found so far (the incumbent starts as the greedy flight).  The bound adds, for every
  unvisited cluster that an energy lower bound says is still reachable, the weight of its
  known requests that have not yet expired.

The energy lower bound flies the straight path (via the cluster, then home; the triangle
inequality makes any detour longer) at the least propulsion power any airspeed in
``[V - w_max, V + w_max]`` can need.  Both prunings are exact: :func:`enumerate_all` (plain
enumeration of every sequence) finds the same optimum (tests check it on 200 worlds).

It plans from any state, so it serves both the expert (perfect knowledge, at launch) and
receding-horizon replanning from a perceived view mid-flight.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from . import model
from .core import Batch, State, evaluate_targets, fly_sequences, utility_of

CHUNK = 20_000


@dataclass(frozen=True)
class Plan:
    """An optimal trajectory: clusters in visit order (0-based), its value on the view it was
    planned on (normalised eq. 7), energy used (J) and duration (s) when flown on that view."""

    sequence: tuple
    utility: float
    energy_j: float
    duration_s: float
    expanded: int = 0


def _min_power(batch: Batch, b: int) -> float:
    p = batch.params
    lo = max(p.ground_speed - float(batch.wind_max[b]), 1e-3)
    hi = p.ground_speed + float(batch.wind_max[b])
    grid = np.linspace(lo, hi, 257)
    va_opt = (p.c2 / (3.0 * p.c1)) ** 0.25 if p.c1 > 0 else hi
    cands = np.concatenate([grid, [min(max(va_opt, lo), hi)]])
    return float(model.propulsion_power(cands, p.c1, p.c2).min()) * (1 - 1e-9)


def _children(batch, state, val, seqs, w, den, clusters):
    tg = evaluate_targets(batch, state, clusters)
    gain = w[clusters] * tg.served / den
    return tg, val[:, None] + gain


def _expand(batch: Batch, state: State, tg, k_idx, parent, seqs):
    rows = parent
    k = k_idx
    new = state.take(rows)
    new.node = k + 1
    new.t = tg.depart[rows, k]
    new.e = tg.energy[rows, k]
    new.visited = new.visited.copy()
    new.visited[np.arange(len(rows)), k] = True
    new.served = new.served.copy()
    new.served[np.arange(len(rows)), k] = tg.served[rows, k]
    new.steps = new.steps + 1
    new_seqs = np.concatenate([seqs[rows], k[:, None]], axis=1)
    return new, new_seqs


def _value(batch, w, den, state):
    return (w[None, :] * state.served).sum(axis=1) / den


def _upper_bound(p, st: State, tg, cval, par, kk, w, den: float, dist, home_d, exp_sorted, pmin: float):
    """For each child (parent ``par``, cluster ``kk``): its value plus every request still alive
    at a cluster it could yet reach (straight via that cluster then home, at the least possible
    power ``pmin``), weighted: no completion of it can do better (the bound that prunes it)."""
    dep = tg.depart[par, kk]
    e_after = tg.energy[par, kk]
    vis = st.visited[par].copy()
    vis[np.arange(len(par)), kk] = True
    ub = cval[par, kk].copy()
    for j in range(len(exp_sorted)):
        path = dist[kk + 1, j + 1] + 2.0 * p.cluster_radius + home_d[j]
        t_need = path / p.ground_speed
        reach = (~vis[:, j]) & (e_after + t_need * pmin <= p.energy_j * (1 + 1e-12)) & (
            dep + t_need <= p.horizon_s + 1e-9)
        if not reach.any() or len(exp_sorted[j]) == 0:
            continue
        alive = len(exp_sorted[j]) - np.searchsorted(exp_sorted[j], dep + dist[kk + 1, j + 1] / p.ground_speed,
                                                       side="left")
        ub += np.where(reach, w[j] * alive / den, 0.0)
    return ub


def solve(batch: Batch, weights, b: int = 0, start: State | None = None, prune: bool = True,
          incumbent: tuple | None = None) -> Plan:
    """Optimal plan on world ``b`` of ``batch`` from ``start`` (default: launch).

    ``prune=False`` keeps every feasible partial trajectory (for the benchmark).
    """
    w = np.asarray(weights, dtype=float)
    C = batch.n_clusters
    den = float((w * batch.requesting[b]).sum()) or 1.0
    state = start.copy() if start is not None else State.start([b], C)
    if len(state.b) != 1 or state.done[0]:
        raise ValueError("solve plans one live episode")
    base_seq = np.zeros((1, 0), np.int64)
    val = _value(batch, w, den, state)
    # incumbent: greedy from the start state, flown on this same view
    from .policies import greedy_sequence

    inc = incumbent if incumbent is not None else greedy_sequence(batch, state)
    inc_state, inc_flown = fly_sequences(batch, [list(inc)], b=[b]) if start is None else _fly_from(batch, state, inc)
    best_val = float(_value(batch, w, den, inc_state)[0])
    best_seq = tuple(inc_flown[0])
    pmin = _min_power(batch, b)
    p = batch.params
    xy = batch.nodes_xy[b]  # (C+1, 2)
    dist = np.linalg.norm(xy[:, None] - xy[None, :], axis=-1)  # node x node
    home_d = dist[1:, 0]  # cluster -> origin
    # per-cluster sorted expiry times of known requests in [0, T]
    inside = batch.known[b] & (batch.req_t[b] >= 0) & (batch.req_t[b] <= p.horizon_s)
    exp_sorted = [np.sort(batch.req_t[b, j][inside[j]] + p.lifetime_s) for j in range(C)]
    expanded = 0
    frontier, fseqs, fval = state, base_seq, val
    while len(frontier.b):
        nxt_states, nxt_seqs, nxt_vals = [], [], []
        for s0 in range(0, len(frontier.b), CHUNK):
            sl = slice(s0, s0 + CHUNK)
            st = frontier.take(sl)
            sq, vv = fseqs[sl], fval[sl]
            clusters = np.broadcast_to(np.arange(C), (len(st.b), C))
            tg, cval = _children(batch, st, vv, sq, w, den, clusters)
            expanded += int(tg.feasible.sum())
            feas = tg.feasible
            if feas.any():
                cand = np.where(feas, cval, -np.inf)
                i, k = np.unravel_index(np.argmax(cand), cand.shape)
                if cand[i, k] > best_val + 1e-12:
                    best_val = float(cand[i, k])
                    best_seq = tuple(int(x) for x in sq[i]) + (int(k),)
            keep = feas.copy()
            if prune and keep.any():
                par, kk = np.nonzero(keep)
                ub = _upper_bound(p, st, tg, cval, par, kk, w, den, dist, home_d, exp_sorted, pmin)
                good = ub > best_val + 1e-12
                par, kk = par[good], kk[good]
            else:
                par, kk = np.nonzero(keep)
            if len(par):
                ns, nq = _expand(batch, st, tg, kk, par, sq)
                nxt_states.append(ns)
                nxt_seqs.append(nq)
                nxt_vals.append(cval[par, kk])
        if not nxt_states:
            break
        frontier = _concat_states(nxt_states)
        fseqs = np.concatenate(nxt_seqs)
        fval = np.concatenate(nxt_vals)
    final, flown = _fly_from(batch, state, best_seq)
    return Plan(tuple(flown[0]), float(_value(batch, w, den, final)[0]), float(final.e[0]), float(final.t[0]), expanded)


def _fly_from(batch: Batch, state: State, seq):
    """Fly a sequence from a (single-episode) state on the batch, skipping infeasible hops."""
    from .core import step

    st = state.copy()
    flown = []
    q = list(seq)
    while not st.done[0]:
        tg = evaluate_targets(batch, st)
        while q and not tg.feasible[0, q[0]]:
            q.pop(0)
        a = q.pop(0) + 1 if q else 0
        st, _, _ = step(batch, st, np.array([a]), tg)
        if a:
            flown.append(a - 1)
    return st, [flown]


def _concat_states(states: list[State]) -> State:
    from dataclasses import fields

    return State(*(None if getattr(states[0], f.name) is None else np.concatenate([getattr(s, f.name) for s in states])
                   for f in fields(State)))


def enumerate_all(batch: Batch, weights, b: int = 0) -> Plan:
    """Plain enumeration: every ordered sequence of distinct clusters, each flown on the view;
    a sequence with an infeasible hop is invalid.  Exponential: for tests and the benchmark."""
    w = np.asarray(weights, dtype=float)
    C = batch.n_clusters
    den = float((w * batch.requesting[b]).sum()) or 1.0
    best_val, best_seq = 0.0, ()
    frontier = State.start([b], C)
    fseqs = np.zeros((1, 0), np.int64)
    fval = np.zeros(1)
    fvalid = np.ones(1, bool)
    for _depth in range(C):
        nxt = []
        for s0 in range(0, len(frontier.b), CHUNK):
            sl = slice(s0, s0 + CHUNK)
            st, sq, vv, ok = frontier.take(sl), fseqs[sl], fval[sl], fvalid[sl]
            clusters = np.broadcast_to(np.arange(C), (len(st.b), C))
            tg = evaluate_targets(batch, st, clusters)
            unvis = ~st.visited
            cval = vv[:, None] + w[None, :] * tg.served / den
            valid = ok[:, None] & tg.feasible
            cand = np.where(valid, cval, -np.inf)
            if valid.any():
                i, k = np.unravel_index(np.argmax(cand), cand.shape)
                if cand[i, k] > best_val + 1e-12:
                    best_val, best_seq = float(cand[i, k]), tuple(int(x) for x in sq[i]) + (int(k),)
            par, kk = np.nonzero(unvis)
            if len(par):
                ns, nq = _expand(batch, st, tg, kk, par, sq)
                nxt.append((ns, nq, cval[par, kk], valid[par, kk]))
        if not nxt:
            break
        frontier = _concat_states([x[0] for x in nxt])
        fseqs = np.concatenate([x[1] for x in nxt])
        fval = np.concatenate([x[2] for x in nxt])
        fvalid = np.concatenate([x[3] for x in nxt])
    final, flown = fly_sequences(batch, [list(best_seq)], b=[b])
    return Plan(tuple(flown[0]), float(utility_of(batch, w, final)[0]), float(final.e[0]), float(final.t[0]))


def count_sequences(n_clusters: int) -> int:
    """Number of ordered sequences of distinct clusters (lengths 1..C): 9,864,100 for C = 10."""
    return sum(len(list(itertools.permutations(range(n_clusters), k))) if n_clusters <= 7 else
               int(np.prod(range(n_clusters - k + 1, n_clusters + 1))) for k in range(1, n_clusters + 1))
