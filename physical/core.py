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
episode, so one call steps episodes of many worlds.  :func:`hop` is the one visit (flat
arrays of evaluations); :func:`evaluate_targets` evaluates every cluster with it.  A leg's
time is fixed and its energy depends on the departure time only through the wind's time
step, so a batch flown again and again can take its legs from a :class:`LegTable` (filled
as legs are first asked for): the same numbers, to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np

from . import model
from .world import Params, View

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
    info_t: np.ndarray = field(repr=False, default=None)  # (B,) the views' information time (inf: perfect)
    # -- a perceiver whose knowledge moves with time (see :meth:`perceived`) --------------------------
    announce_t: np.ndarray = field(repr=False, default=None)  # (B, C, M) when each entry became known
    schedule: object = field(repr=False, default=None)  # decision time -> information time (``info(t)``)
    forecast: "ForecastTable | None" = field(repr=False, default=None)  # requests not yet announced

    def perceived(self, schedule=None, forecast=None) -> "Batch":
        """This batch (a truth, or a noisy copy of one) as a perceiver sees it whose
        information at decision time ``t`` is ``schedule.info(t)`` (None: all of it): the
        requests announced by then, the wind held as it was then (persistence), and, with a
        ``forecast`` (:class:`ForecastTable`), the requests not yet announced, forecast."""
        from dataclasses import replace

        return replace(self, schedule=schedule, forecast=forecast)

    def info(self, b, t) -> np.ndarray:
        """The information time of decisions at times ``t`` (n,) in worlds ``b`` (n,)."""
        if self.schedule is not None:
            return self.schedule.info(t)
        return self.info_t[b]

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
        fcs = [v.forecast for v in views]
        forecast = None if all(f is None for f in fcs) else ForecastTable.stack(fcs, centers.shape[1])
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
            info_t=np.array([v.perceived_at for v in views], dtype=float),
            announce_t=np.stack([pad(v.announce_t if v.announce_t is not None
                                     else np.full(v.req_t.shape, -np.inf), np.inf) for v in views]),
            forecast=forecast,
        )

    @property
    def size(self) -> int:
        return len(self.origin)

    @property
    def n_clusters(self) -> int:
        return self.centers.shape[1]

    def time_index(self, b, t) -> np.ndarray:
        """Index of the wind time step that holds at times ``t`` (N,) in worlds ``b`` (N,)
        (clamped to the field's ends; the wind depends on time only through it)."""
        n_t = self.wind_values.shape[1]
        return np.clip(np.floor((t - self.wind_t0[b]) / self.wind_dt).astype(np.int64), 0, n_t - 1)

    def wind(self, b, xy, t):
        """Wind at positions ``xy`` (N, 2), times ``t`` (N,) of worlds ``b`` (N,): the same
        numbers as :func:`physical.world.wind_at`, computed with flat gathers (faster)."""
        return self.wind_in_step(b, xy, self.time_index(b, t))

    def wind_in_step(self, b, xy, step):
        """Wind at positions ``xy`` (N, 2) of worlds ``b`` (N,) in time steps ``step`` (N,)
        (:meth:`time_index`): ``wind(b, xy, t)`` for any ``t`` of that step."""
        g = self.wind_values.shape[2]
        if g == 1:
            return self.wind_values[b, step, 0, 0]
        weights, cell = self._bilinear(xy)
        return self._interpolate(weights, (b * self.wind_values.shape[1] + step) * (g * g) + cell)

    def _bilinear(self, xy):
        """Bilinear weights (w00, w10, w01, w11) and the flat (i, j) cell of the lower-left
        station for positions ``xy`` (N, 2) on a grid of g >= 2 stations a side."""
        g = self.wind_values.shape[2]
        s = np.clip(xy / self.params.area_m * g - 0.5, 0.0, g - 1.0)
        i0 = np.minimum(np.floor(s).astype(np.int64), g - 2)
        f = s - i0
        fx, fy = f[:, 0], f[:, 1]
        return ((1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy), i0[:, 0] * g + i0[:, 1]

    def _interpolate(self, weights, base):
        g = self.wind_values.shape[2]
        w00, w10, w01, w11 = weights
        out = np.empty(base.shape + (2,))
        for c, v in enumerate(self._wind_flat):
            out[..., c] = w00 * v.take(base) + w10 * v.take(base + g) + w01 * v.take(base + 1) + w11 * v.take(base + g + 1)
        return out

    @cached_property
    def _wind_flat(self) -> tuple:
        flat = self.wind_values.reshape(-1, 2)
        return np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1])

    @cached_property
    def _requests(self) -> tuple:
        """Request tables for counting: times with +inf where unknown (so no ``known`` test
        is needed), their expiry, and per (world, cluster) whether any known transfer is long
        enough for eq. (2)'s hover to bind (else the hover is 0 whoever is served)."""
        p = self.params
        M = self.req_t.shape[2]
        rt = np.where(self.known, self.req_t, np.inf).reshape(-1, M)
        binds = (self.known & (self.transfer_s > 2.0 * p.cluster_radius / p.ground_speed)).any(axis=2).reshape(-1)
        return rt, rt + p.lifetime_s, self.transfer_s.reshape(-1, M), binds

    @cached_property
    def _announced(self) -> np.ndarray | None:
        """(B*C, M) announcement times of the entries, for a perceiver whose knowledge moves
        (None when every entry is known whatever the time)."""
        if self.schedule is None or self.announce_t is None:
            return None
        return np.where(self.known, self.announce_t, np.inf).reshape(-1, self.req_t.shape[2])

    @cached_property
    def legs(self) -> "LegTable":
        """The :class:`LegTable` of this batch (filled as legs are asked for; a batch never
        changes)."""
        return LegTable(self)


@dataclass(frozen=True)
class ForecastTable:
    """A predictor's pattern per (world, cluster), flattened like the request tables (row
    ``b * C + k``): typical peak, jitter, spread and users; the mean announcement lead per
    world.  See :mod:`physical.forecast`."""

    mu: np.ndarray
    jitter: np.ndarray
    spread: np.ndarray
    users: np.ndarray
    lead: np.ndarray  # (B,)

    @classmethod
    def stack(cls, patterns: list, n_clusters: int) -> "ForecastTable":
        """One pattern per world (None: nothing forecast there)."""
        zero = np.zeros(n_clusters)
        pick = lambda name: np.concatenate([zero if p is None else np.asarray(getattr(p, name), float)  # noqa: E731
                                            for p in patterns])
        return cls(pick("mu"), pick("jitter"), pick("spread"), pick("users"),
                   np.array([0.0 if p is None else float(p.lead) for p in patterns]))

    @classmethod
    def of(cls, pattern, n_worlds: int) -> "ForecastTable":
        """The same pattern in every world."""
        return cls.stack([pattern] * n_worlds, len(pattern.mu))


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
    taken: np.ndarray | None = None
    """(N, C, M) bool: the request entries of each episode's world that another DBS of its
    fleet has served (physical.fleet), gone for this one; None (no fleet): nothing is."""

    @classmethod
    def start(cls, b, n_clusters: int) -> "State":
        b = np.asarray(b, dtype=np.int64)
        n = len(b)
        return cls(b, np.zeros(n, np.int64), np.zeros(n), np.zeros(n), np.zeros((n, n_clusters), bool),
                   np.zeros((n, n_clusters)), np.zeros(n, bool), np.zeros(n, np.int64))

    def copy(self) -> "State":
        return State(self.b.copy(), self.node.copy(), self.t.copy(), self.e.copy(), self.visited.copy(),
                     self.served.copy(), self.done.copy(), self.steps.copy(),
                     None if self.taken is None else self.taken.copy())

    def take(self, idx) -> "State":
        return State(self.b[idx], self.node[idx], self.t[idx], self.e[idx], self.visited[idx], self.served[idx],
                     self.done[idx], self.steps[idx], None if self.taken is None else self.taken[idx])

    def put(self, idx, other: "State") -> None:
        """Overwrite episodes ``idx`` with ``other``'s (in place; e.g. fresh starts at autoreset)."""
        for f in fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if (mine is None) != (theirs is None):
                raise ValueError(f"State.put: {f.name} is on one side only")
            if mine is not None:
                mine[idx] = theirs


def leg(batch: Batch, b, src_xy, dst_xy, t, cross_radius):
    """One straight-and-level leg: (flight time, energy) by eqs. (3) and (4)."""
    return leg_in_wind(batch.params, dst_xy - src_xy, batch.wind(b, 0.5 * (src_xy + dst_xy), t), cross_radius)


def leg_in_wind(p: Params, delta, w, cross_radius):
    """A leg of displacement ``delta`` (..., 2) flown in wind ``w`` (..., 2) (the wind at its
    midpoint at departure; the two broadcast): (flight time, energy) by eqs. (3) and (4)."""
    d = np.linalg.norm(delta, axis=-1)
    rho, ws = model.wind_angle(delta, w)
    va = model.airspeed(p.ground_speed, ws, rho)
    energy = model.slf_energy(cross_radius, d, p.ground_speed, va, p.c1, p.c2)
    return (d + 2.0 * cross_radius) / p.ground_speed, energy


class LazyRows:
    """A table of ``n_rows`` rows of ``width`` floats, each computed the first time it is read.

    :meth:`get` returns entries, :meth:`rows` whole rows; ``fill(new_rows)`` computes the rows
    not yet there (each once) as ``(len(new_rows), width)``.  Only the rows read take memory."""

    def __init__(self, n_rows: int, width: int):
        self.width = width
        self.slot = np.full(n_rows, -1, np.int64)
        self.store = np.empty((64, width))
        self.used = 0

    def slots(self, rows, fill) -> np.ndarray:
        """The store rows of table rows ``rows``, computing the missing ones with ``fill``."""
        slot = self.slot.take(rows)
        miss = slot < 0
        if miss.any():
            new = np.unique(rows[miss])
            n = len(new)
            if self.used + n > len(self.store):
                grown = np.empty((max(2 * len(self.store), self.used + n), self.width))
                grown[: self.used] = self.store[: self.used]
                self.store = grown
            self.store[self.used:self.used + n] = fill(new)
            self.slot[new] = np.arange(self.used, self.used + n)
            self.used += n
            slot = self.slot.take(rows)
        return slot

    def get(self, rows, cols, fill) -> np.ndarray:
        """Entries ``(rows[i], cols[i])`` -> (n,)."""
        slot = self.slots(rows, fill)  # first: it may grow the store
        return self.store.reshape(-1).take(slot * self.width + cols)

    def rows(self, rows, fill) -> np.ndarray:
        """Whole rows -> (n, width)."""
        slot = self.slots(rows, fill)
        return self.store.take(slot, axis=0)


class LegTable:
    """Every leg between two nodes of each world of a batch, computed once.

    A leg's time is fixed (``(d + 2 d_r) / V``: the DBS holds its ground speed) and its energy
    depends on the departure time only through the wind's time step (:meth:`Batch.time_index`),
    so a (world, node, step) row holds the legs from that node to every cluster (and a
    (world, step) row those from every node home), each computed by :func:`leg_in_wind` the
    first time it is asked for (:class:`LazyRows`).  :meth:`to` and :meth:`home` give the
    numbers :func:`leg` gives, to the bit.  Nodes are ``0`` (origin) and ``k + 1`` (cluster k)."""

    def __init__(self, batch: Batch):
        self.batch = batch
        B, C = batch.size, batch.n_clusters
        self.steps = batch.wind_values.shape[1]
        self._to = LazyRows(B * (C + 1) * self.steps, 2 * C)  # row (b, node, step): times, energies
        self._home = LazyRows(B * self.steps, 2 * (C + 1))  # row (b, step): times, energies

    def _fill_to(self, rows):
        bt = self.batch
        C = bt.n_clusters
        b, rest = np.divmod(rows, (C + 1) * self.steps)
        node, step = np.divmod(rest, self.steps)
        src = np.repeat(bt.nodes_xy[b, node], C, axis=0)
        dst = bt.centers[b].reshape(-1, 2)
        bb = np.repeat(b, C)
        t, e = leg_in_wind(bt.params, dst - src, bt.wind_in_step(bb, 0.5 * (src + dst), np.repeat(step, C)),
                           bt.params.cluster_radius)
        return np.concatenate([t.reshape(-1, C), e.reshape(-1, C)], axis=1)

    def _fill_home(self, rows):
        bt = self.batch
        C1 = bt.n_clusters + 1
        b, step = np.divmod(rows, self.steps)
        src = bt.nodes_xy[b].reshape(-1, 2)
        dst = np.repeat(bt.origin[b], C1, axis=0)
        bb = np.repeat(b, C1)
        t, e = leg_in_wind(bt.params, dst - src, bt.wind_in_step(bb, 0.5 * (src + dst), np.repeat(step, C1)), 0.0)
        return np.concatenate([t.reshape(-1, C1), e.reshape(-1, C1)], axis=1)

    def to(self, b, node, k, t):
        """(time, energy) of the legs from nodes ``node`` to clusters ``k`` of worlds ``b``
        departing at ``t`` (all (n,)), with the cluster crossing: :func:`leg`'s numbers."""
        C = self.batch.n_clusters
        rows = (b * (C + 1) + node) * self.steps + self.batch.time_index(b, t)
        at = self._to.slots(rows, self._fill_to) * (2 * C) + k
        flat = self._to.store.reshape(-1)
        return flat.take(at), flat.take(at + C)

    def home(self, b, node, t):
        """(time, energy) of the legs home from nodes ``node`` of worlds ``b`` departing at ``t``."""
        C1 = self.batch.n_clusters + 1
        rows = b * self.steps + self.batch.time_index(b, t)
        at = self._home.slots(rows, self._fill_home) * (2 * C1) + node
        flat = self._home.store.reshape(-1)
        return flat.take(at), flat.take(at + C1)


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


@dataclass(frozen=True)
class Hop:
    """What flying from a node to a cluster and serving it gives, for n (episode, cluster)
    evaluations (flat arrays); ``later`` and ``expired`` only when asked for, ``users`` (the
    (n, M) request entries served) too."""

    arrive: np.ndarray
    depart: np.ndarray
    energy: np.ndarray
    energy_home: np.ndarray
    served: np.ndarray
    later: np.ndarray | None
    expired: np.ndarray | None
    hover: np.ndarray
    fits: np.ndarray  # home within E and T afterwards (visits and ended episodes not looked at)
    users: np.ndarray | None = None


def hop(batch: Batch, b, node, k, t, e, legs: LegTable | None = None, counts: bool = True, info=None,
        taken: np.ndarray | None = None, users: bool = False) -> Hop:
    """Fly from nodes ``node`` at times ``t`` with energies ``e`` used to clusters ``k`` of
    worlds ``b`` (all (n,)), serve them and look at the way home: the one visit of the flight
    model (see the module docstring).  ``legs``: take the legs from that table (the same
    numbers) instead of computing them.  ``info``: the information time of the decision each
    evaluation is for (default: the batch's at ``t``); a batch whose knowledge moves
    (:meth:`Batch.perceived`) counts only the requests announced by then and holds the wind as
    it was then, and a forecast adds the expected requests not yet announced.  ``taken``
    ((n, M) bool, a fleet's: :attr:`State.taken`) leaves out the requests another DBS has
    served.  ``users``: also say which request entries the visit serves (``Hop.users``)."""
    p = batch.params
    moving = batch.schedule is not None
    if moving or batch.forecast is not None:
        s = batch.info(b, t) if info is None else np.asarray(info, dtype=float)
    t_w = np.minimum(t, s) if moving else t  # the wind a perceiver holds: as it was at s
    if legs is None:
        dst = batch.centers[b, k]
        t_leg, e_leg = leg(batch, b, batch.nodes_xy[b, node], dst, t_w, p.cluster_radius)
    else:
        t_leg, e_leg = legs.to(b, node, k, t_w)
    t_a = t + (t_leg - 2.0 * p.cluster_radius / p.ground_speed)
    t_cross_end = t + t_leg
    rt_all, end_all, transfer, binds = batch._requests
    flat = b * batch.n_clusters + k  # row of (world, cluster) in the (B*C, M) request tables
    rt = rt_all.take(flat, axis=0)  # (n, M), +inf where not known
    announced = batch._announced
    if announced is not None:  # the requests this perceiver has heard of by s
        rt = np.where(announced.take(flat, axis=0) <= s[:, None], rt, np.inf)
    heard = rt  # what the perceiver has heard of (a taken request was announced: the forecast counts it)
    if taken is not None:  # served by another DBS of the fleet: gone
        rt = np.where(taken, np.inf, rt)
    end = rt + p.lifetime_s if announced is not None or taken is not None else end_all.take(flat, axis=0)
    pending = (rt <= t_cross_end[:, None]) & (end >= t_a[:, None])
    served = np.count_nonzero(pending, axis=1).astype(float)
    later = expired = None
    if counts:
        later = np.count_nonzero((rt > t_cross_end[:, None]) & (rt <= p.horizon_s), axis=1).astype(float)
        expired = np.count_nonzero((end < t_a[:, None]) & (rt >= 0), axis=1).astype(float)
    if batch.forecast is not None:
        add = _forecast(batch, b, flat, heard, s, t_a - p.lifetime_s, t_cross_end, counts)
        served = served + add[0]
        if counts:
            later, expired = later + add[1], expired + add[2]
    bind = binds.take(flat)
    max_d = np.zeros(len(flat))
    if bind.any():  # elsewhere no known transfer outlasts the crossing: the hover is 0 anyway
        rows = np.flatnonzero(bind)
        max_d[rows] = np.where(pending[rows], transfer.take(flat[rows], axis=0), 0.0).max(axis=1)
    hover = model.hover_time(max_d, p.cluster_radius, p.ground_speed)
    e_cir = model.circular_energy(hover, p.ground_speed, p.circle_radius, p.c1, p.c2)
    depart = t_cross_end + hover
    e_after = e + e_leg + e_cir
    d_w = np.minimum(depart, s) if moving else depart
    if legs is None:
        t_home, e_home = leg(batch, b, dst, batch.origin[b], d_w, 0.0)
    else:
        t_home, e_home = legs.home(b, k + 1, d_w)
    fits = model.energy_feasible(e_after, e_home, p.energy_j) & (depart + t_home <= p.horizon_s)
    return Hop(t_a, depart, e_after, e_home, served, later, expired, hover, fits, pending if users else None)


def _forecast(batch: Batch, b, flat, rt, s, lo, hi, counts: bool):
    """Expected requests not yet announced at information times ``s`` (n,): pending in the
    visit window ``[lo, hi]``, to come after it, expired before it (physical.forecast)."""
    from .forecast import expected_unannounced, posterior

    fc = batch.forecast
    known = np.isfinite(rt)
    m = np.count_nonzero(known, axis=1)
    sum_x = np.where(known, rt, 0.0).sum(axis=1)
    spread = fc.spread.take(flat)
    mu, var = posterior(fc.mu.take(flat), fc.jitter.take(flat), spread, m, sum_x)
    left = np.maximum(fc.users.take(flat) - m, 0.0)
    lead = fc.lead.take(b)
    ok = np.isfinite(s)
    s_ = np.where(ok, s, 0.0)
    left = np.where(ok, left, 0.0)
    pend = expected_unannounced(left, mu, var, spread, s_, lead, lo, hi)
    if not counts:
        return pend, None, None
    later = expected_unannounced(left, mu, var, spread, s_, lead, hi, batch.params.horizon_s)
    expired = expected_unannounced(left, mu, var, spread, s_, lead, s_, lo)
    return pend, later, expired


def evaluate_targets(batch: Batch, state: State, clusters=None, legs: LegTable | None = None) -> Targets:
    """Evaluate flying from each episode's node to clusters (all, or (N, J) indices);
    ``legs``: a :class:`LegTable` of ``batch`` to take the legs from (the same numbers)."""
    N, C = len(state.b), batch.n_clusters
    if clusters is None:
        clusters = np.broadcast_to(np.arange(C), (N, C))
    J = clusters.shape[1]
    info = None
    if batch.schedule is not None or batch.forecast is not None:  # the decision's information time
        info = np.repeat(batch.info(state.b, state.t), J)
    taken = None
    if state.taken is not None:  # a fleet's: what the other DBSs served, per evaluation
        taken = state.taken[np.repeat(np.arange(N), J), clusters.reshape(-1)]
    h = hop(batch, np.repeat(state.b, J), np.repeat(state.node, J), clusters.reshape(-1), np.repeat(state.t, J),
            np.repeat(state.e, J), legs, info=info, taken=taken)
    visited = np.take_along_axis(state.visited, clusters, axis=1).reshape(-1)
    ok = ~visited & h.fits & ~np.repeat(state.done, J)
    shape = (N, J)
    return Targets(h.arrive.reshape(shape), h.depart.reshape(shape), h.energy.reshape(shape),
                   h.energy_home.reshape(shape), h.served.reshape(shape), h.later.reshape(shape),
                   h.expired.reshape(shape), h.hover.reshape(shape), ok.reshape(shape))


def home_leg(batch: Batch, state: State, legs: LegTable | None = None):
    """(time, energy) to fly home from each episode's node now (``legs``: from that table; a
    perceiver whose knowledge moves holds the wind of its information time)."""
    t = state.t if batch.schedule is None else np.minimum(state.t, batch.info(state.b, state.t))
    if legs is not None:
        return legs.home(state.b, state.node, t)
    src = batch.nodes_xy[state.b, state.node]
    return leg(batch, state.b, src, batch.origin[state.b], t, 0.0)


def action_mask(targets: Targets) -> np.ndarray:
    """(N, C+1) allowed actions: home always, clusters when feasible."""
    return np.concatenate([np.ones((targets.feasible.shape[0], 1), bool), targets.feasible], axis=1)


def step(truth: Batch, state: State, action, targets: Targets | None = None, legs: LegTable | None = None):
    """Fly each live episode's action in the true world; returns (new state, served now, overridden).

    A cluster action that is not feasible in the truth (it may have looked feasible to a
    decision maker with a stale or noisy view) is overridden by the DBS's own energy
    guard: it flies home instead.  ``served now`` is (N,) users served at this step and the
    cluster index they belong to is ``action - 1``.  ``legs``: the truth's :class:`LegTable`
    to take the legs from (the same numbers).
    """
    action = np.asarray(action, dtype=np.int64)
    if targets is None:
        targets = evaluate_targets(truth, state, legs=legs)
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
        t_h, e_h = home_leg(truth, state, legs)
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
