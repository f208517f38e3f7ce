"""The vectorized flight core: many episodes at once, in numpy.

This module is the one implementation of a DBS flight.  The exact planner, the greedy and
random baselines, the PettingZoo and Gymnasium environments, the physical process's DBS
and the twin's mirror all step flights through :func:`evaluate_targets` and :func:`step`.

Nodes and actions: node/action ``0`` is the origin O, ``k + 1`` is cluster ``k``.  An
episode starts at O at scenario time 0 with no energy used; choosing O ends it (the DBS
flies home).  A cluster action is allowed (``action_mask``) when it is unvisited and the
DBS could fly there, serve it and still get home within E (constraint 8d) and T.

One visit to cluster k, arriving at ``t_a`` (leg flown at ground speed V, eq. 3 airspeed
from the wind at the leg's midpoint at departure time, eq. 4 energy including the
``2 d_r / V`` crossing):

* pending users: requests known to the view with ``t_u <= t_a + 2 d_r / V`` and
  ``t_u + lifetime >= t_a`` (lifetime 0 is the paper's literal window);
* hover time: eq. (2) over the pending users' transfer times; circular energy eq. (5);
  users whose request appears during the hover are not served (this breaks eq. 2's
  circularity);
* served: every pending user (eq. 6's numerator).

Everything takes a :class:`Batch` (B views of worlds, stacked) and an index ``b`` per
episode, so one call steps episodes of many worlds.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np

from . import model
from .world import Params, View, wind_at

HOME = 0


@dataclass(frozen=True)
class Batch:
    """B views (of one scenario) stacked for vectorized stepping."""

    params: Params
    origin: np.ndarray  # (B, 2)
    centers: np.ndarray  # (B, C, 2)
    req_t: np.ndarray  # (B, C, M)
    transfer_s: np.ndarray  # (B, C, M)
    known: np.ndarray  # (B, C, M)
    requesting: np.ndarray  # (B, C)
    wind_values: np.ndarray  # (B, n_t, g, g, 2)
    wind_t0: np.ndarray  # (B,)
    wind_dt: float
    wind_max: np.ndarray  # (B,) max wind speed, for bounds
    nodes_xy: np.ndarray = field(repr=False, default=None)  # (B, C+1, 2): origin then centres

    @classmethod
    def stack(cls, views: list[View]) -> "Batch":
        p = views[0].params
        M = max(v.req_t.shape[1] for v in views)
        nt = max(v.wind.values.shape[0] for v in views)
        dts = {v.wind.dt for v in views}
        if len(dts) != 1:
            raise ValueError("views of one batch must share the wind time step")

        def pad(a, fill):
            out = np.full((a.shape[0], M), fill, dtype=a.dtype)
            out[:, : a.shape[1]] = a
            return out

        def wind(v):
            w = v.wind.values
            return np.broadcast_to(w, (nt,) + w.shape[1:]) if w.shape[0] == 1 else w

        for v in views:
            if v.wind.values.shape[0] not in (1, nt):
                raise ValueError("views of one batch must share the wind time grid")
        origin = np.stack([v.origin for v in views])
        centers = np.stack([v.centers for v in views])
        return cls(
            params=p,
            origin=origin,
            centers=centers,
            req_t=np.stack([pad(v.req_t, 0.0) for v in views]),
            transfer_s=np.stack([pad(v.transfer_s, 0.0) for v in views]),
            known=np.stack([pad(v.known, False) for v in views]),
            requesting=np.stack([v.requesting for v in views]),
            wind_values=np.stack([wind(v) for v in views]),
            wind_t0=np.array([v.wind.t0 for v in views], dtype=float),
            wind_dt=dts.pop(),
            wind_max=np.array([v.wind.max_speed() for v in views]),
            nodes_xy=np.concatenate([origin[:, None, :], centers], axis=1),
        )

    @property
    def size(self) -> int:
        return len(self.origin)

    @property
    def n_clusters(self) -> int:
        return self.centers.shape[1]

    def wind(self, b, xy, t):
        """Wind at positions ``xy`` (N, 2), times ``t`` (N,) of worlds ``b`` (N,): the same
        numbers as :func:`physical.world.wind_at`, computed with flat gathers (faster)."""
        g = self.wind_values.shape[2]
        if g == 1:
            return wind_at(self.wind_values, self.wind_t0, self.wind_dt, self.params.area_m, b, xy, t)
        n_t = self.wind_values.shape[1]
        ti = np.clip(np.floor((t - self.wind_t0[b]) / self.wind_dt).astype(np.int64), 0, n_t - 1)
        s = np.clip(xy / self.params.area_m * g - 0.5, 0.0, g - 1.0)
        i0 = np.minimum(np.floor(s).astype(np.int64), g - 2)
        f = s - i0
        fx, fy = f[:, 0], f[:, 1]
        w00, w10, w01, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
        base = ((b * n_t + ti) * g + i0[:, 0]) * g + i0[:, 1]
        out = np.empty((len(base), 2))
        for c, v in enumerate(self._wind_flat):
            out[:, c] = w00 * v.take(base) + w10 * v.take(base + g) + w01 * v.take(base + 1) + w11 * v.take(base + g + 1)
        return out

    @cached_property
    def _wind_flat(self) -> tuple:
        flat = self.wind_values.reshape(-1, 2)
        return np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1])


@dataclass
class State:
    """N episodes.  ``served`` counts, per cluster, users served in the world flown."""

    b: np.ndarray  # (N,) batch index of each episode's world
    node: np.ndarray  # (N,) current node
    t: np.ndarray  # (N,) scenario time
    e: np.ndarray  # (N,) energy used, J
    visited: np.ndarray  # (N, C)
    served: np.ndarray  # (N, C)
    done: np.ndarray  # (N,)
    steps: np.ndarray  # (N,)

    @classmethod
    def start(cls, b, n_clusters: int) -> "State":
        b = np.asarray(b, dtype=np.int64)
        n = len(b)
        return cls(b, np.zeros(n, np.int64), np.zeros(n), np.zeros(n), np.zeros((n, n_clusters), bool),
                   np.zeros((n, n_clusters)), np.zeros(n, bool), np.zeros(n, np.int64))

    def copy(self) -> "State":
        return State(self.b.copy(), self.node.copy(), self.t.copy(), self.e.copy(), self.visited.copy(),
                     self.served.copy(), self.done.copy(), self.steps.copy())

    def take(self, idx) -> "State":
        return State(self.b[idx], self.node[idx], self.t[idx], self.e[idx], self.visited[idx], self.served[idx],
                     self.done[idx], self.steps[idx])

    def put(self, idx, other: "State") -> None:
        """Overwrite episodes ``idx`` with ``other``'s (in place; e.g. fresh starts at autoreset)."""
        for f in fields(self):
            getattr(self, f.name)[idx] = getattr(other, f.name)


def leg(batch: Batch, b, src_xy, dst_xy, t, cross_radius):
    """One straight-and-level leg: (flight time, energy) by eqs. (3) and (4)."""
    p = batch.params
    delta = dst_xy - src_xy
    d = np.linalg.norm(delta, axis=-1)
    w = batch.wind(b, 0.5 * (src_xy + dst_xy), t)
    rho, ws = model.wind_angle(delta, w)
    va = model.airspeed(p.ground_speed, ws, rho)
    energy = model.slf_energy(cross_radius, d, p.ground_speed, va, p.c1, p.c2)
    return (d + 2.0 * cross_radius) / p.ground_speed, energy


@dataclass(frozen=True)
class Targets:
    """What flying to each cluster next would give, for N episodes x C clusters."""

    arrive: np.ndarray  # (N, C) arrival time at the cluster edge... centre-line entry
    depart: np.ndarray  # (N, C) time leaving the cluster
    energy: np.ndarray  # (N, C) energy used after serving it
    energy_home: np.ndarray  # (N, C) energy to fly home from it afterwards
    served: np.ndarray  # (N, C) users served there (per the batch's view)
    pending_later: np.ndarray  # (N, C) known requests there not yet appeared at arrival
    expired: np.ndarray  # (N, C) known requests there already expired at arrival
    hover: np.ndarray  # (N, C) eq. (2) hover time
    feasible: np.ndarray  # (N, C) unvisited and home within E and T afterwards

    def take(self, idx) -> "Targets":
        """The rows ``idx`` (episodes) of every field."""
        return Targets(*(getattr(self, f.name)[idx] for f in fields(self)))


def evaluate_targets(batch: Batch, state: State, clusters=None) -> Targets:
    """Evaluate flying from each episode's node to clusters (all, or (N, J) indices)."""
    p = batch.params
    N, C = len(state.b), batch.n_clusters
    if clusters is None:
        clusters = np.broadcast_to(np.arange(C), (N, C))
    J = clusters.shape[1]
    bb = np.repeat(state.b, J)
    kk = clusters.reshape(-1)
    src = batch.nodes_xy[state.b, state.node]  # (N, 2)
    src = np.repeat(src, J, axis=0)
    dst = batch.centers[bb, kk]
    t0 = np.repeat(state.t, J)
    e0 = np.repeat(state.e, J)
    t_leg, e_leg = leg(batch, bb, src, dst, t0, p.cluster_radius)
    t_a = t0 + (t_leg - 2.0 * p.cluster_radius / p.ground_speed)
    t_cross_end = t0 + t_leg
    M = batch.req_t.shape[2]
    flat = bb * batch.n_clusters + kk  # row of (world, cluster) in the (B*C, M) request tables
    rt = batch.req_t.reshape(-1, M).take(flat, axis=0)  # (N*J, M)
    kn = batch.known.reshape(-1, M).take(flat, axis=0)
    rt_end = rt + p.lifetime_s
    pending = kn & (rt <= t_cross_end[:, None]) & (rt_end >= t_a[:, None])
    later = kn & (rt > t_cross_end[:, None]) & (rt <= p.horizon_s)
    expired = kn & (rt_end < t_a[:, None]) & (rt >= 0)
    max_d = np.where(pending, batch.transfer_s.reshape(-1, M).take(flat, axis=0), 0.0).max(axis=1)
    hover = model.hover_time(max_d, p.cluster_radius, p.ground_speed)
    e_cir = model.circular_energy(hover, p.ground_speed, p.circle_radius, p.c1, p.c2)
    depart = t_cross_end + hover
    e_after = e0 + e_leg + e_cir
    home_xy = batch.origin[bb]
    t_home, e_home = leg(batch, bb, dst, home_xy, depart, 0.0)
    visited = np.take_along_axis(state.visited, clusters, axis=1).reshape(-1)
    ok = (~visited & model.energy_feasible(e_after, e_home, p.energy_j) & (depart + t_home <= p.horizon_s)
          & ~np.repeat(state.done, J))
    shape = (N, J)
    return Targets(t_a.reshape(shape), depart.reshape(shape), e_after.reshape(shape), e_home.reshape(shape),
                   np.count_nonzero(pending, axis=1).reshape(shape).astype(float),
                   np.count_nonzero(later, axis=1).reshape(shape).astype(float),
                   np.count_nonzero(expired, axis=1).reshape(shape).astype(float), hover.reshape(shape), ok.reshape(shape))


def home_leg(batch: Batch, state: State):
    """(time, energy) to fly home from each episode's node now."""
    src = batch.nodes_xy[state.b, state.node]
    return leg(batch, state.b, src, batch.origin[state.b], state.t, 0.0)


def action_mask(targets: Targets) -> np.ndarray:
    """(N, C+1) allowed actions: home always, clusters when feasible."""
    return np.concatenate([np.ones((targets.feasible.shape[0], 1), bool), targets.feasible], axis=1)


def step(truth: Batch, state: State, action, targets: Targets | None = None):
    """Fly each live episode's action in the true world; returns (new state, served now, overridden).

    A cluster action that is not feasible in the truth (it may have looked feasible to a
    decision maker with a stale or noisy view) is overridden by the DBS's own energy
    guard: it flies home instead.  ``served now`` is (N,) users served at this step and the
    cluster index they belong to is ``action - 1``.
    """
    action = np.asarray(action, dtype=np.int64)
    if targets is None:
        targets = evaluate_targets(truth, state)
    n = len(action)
    live = ~state.done
    cl = np.clip(action - 1, 0, truth.n_clusters - 1)
    rows = np.arange(n)
    ok = (action > 0) & targets.feasible[rows, cl] & live
    overridden = (action > 0) & ~ok & live
    new = state.copy()
    served_now = np.where(ok, targets.served[rows, cl], 0.0)
    new.served[rows[ok], cl[ok]] = served_now[ok]
    new.visited[rows[ok], cl[ok]] = True
    new.t = np.where(ok, targets.depart[rows, cl], state.t)
    new.e = np.where(ok, targets.energy[rows, cl], state.e)
    new.node = np.where(ok, action, state.node)
    going_home = live & ~ok
    if going_home.any():
        t_h, e_h = home_leg(truth, state)
        new.t = np.where(going_home, state.t + t_h, new.t)
        new.e = np.where(going_home, state.e + e_h, new.e)
        new.node = np.where(going_home, HOME, new.node)
        new.done = state.done | going_home
    new.steps = state.steps + live
    return new, served_now, overridden


def utility_of(truth: Batch, weights: np.ndarray, state: State) -> np.ndarray:
    """Eq. (7) normalised, of each episode's flight so far, in the true world."""
    return model.normalised_utility(weights, state.served, truth.requesting[state.b])


def fly_sequences(truth: Batch, sequences, b=None):
    """Fly fixed cluster sequences (lists of cluster indices, 0-based) in the truth.

    An infeasible planned cluster is skipped (the DBS goes on to the next planned one it
    can still serve and get home from); the flight ends home.  Returns the final State and
    the flown node sequences.
    """
    n = len(sequences)
    b = np.zeros(n, np.int64) if b is None else np.asarray(b, np.int64)
    state = State.start(b, truth.n_clusters)
    flown = [[] for _ in range(n)]
    queues = [list(s) for s in sequences]
    while not state.done.all():
        tg = evaluate_targets(truth, state)
        act = np.zeros(n, np.int64)
        for i in np.flatnonzero(~state.done):
            q = queues[i]
            while q and not tg.feasible[i, q[0]]:
                q.pop(0)
            if q:
                act[i] = q.pop(0) + 1
        state, _, _ = step(truth, state, act, tg)
        for i in np.flatnonzero(act > 0):
            flown[i].append(int(act[i] - 1))
    return state, flown
