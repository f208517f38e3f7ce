"""The world: a seeded realisation of a scenario, and what a decision maker perceives of it.

A :class:`World` holds the truth of one realisation: cluster sites (a fixed map from
``clusters.site_seed``), users placed uniformly in their cluster, request sizes, request
times around a per-cluster peak, announcement times, per-user excess path losses (hence
transfer times ``D_u = b_u / c_u``), the intent weights (physical role only) and a wind
field.  Scheduled events (wind regime changes, request-pattern shifts) are applied when
the realisation is drawn, so the truth already contains them; a perception taken before
an event does not.

A :class:`View` is what a decision maker knows: which requests it has heard of and at
which times, and a wind field.  ``View.truth(world)`` is perfect knowledge;
``View.snapshot(world, at_s, ...)`` is the persistence view a sensor report at time
``at_s`` gives (announced requests only, wind frozen at ``at_s``), optionally with value
noise, which is how offline experiments model a stale or noisy `sensing` link.  Live runs
build views from the reports that actually crossed the link (:meth:`View.from_reports`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import model
from .scenario import Scenario


@dataclass(frozen=True)
class Params:
    """Scalars of the flight model, resolved from a scenario."""

    n_clusters: int
    ground_speed: float
    cluster_radius: float
    energy_j: float
    horizon_s: float
    circle_radius: float
    c1: float
    c2: float
    lifetime_s: float
    area_m: float
    k_max: int

    @classmethod
    def from_scenario(cls, sc: Scenario) -> "Params":
        return cls(
            n_clusters=sc.clusters.count,
            ground_speed=sc.dbs.ground_speed_mps,
            cluster_radius=sc.clusters.radius_m,
            energy_j=sc.dbs.battery_wh * 3600.0,
            horizon_s=sc.dbs.horizon_s,
            circle_radius=sc.dbs.circle_radius_m,
            c1=sc.dbs.c1,
            c2=sc.dbs.c2,
            lifetime_s=sc.users.lifetime_s,
            area_m=sc.area.size_m,
            k_max=sc.clusters.count,
        )


def wind_at(values, t0, dt, area_m, b, xy, t) -> np.ndarray:
    """Wind of stacked fields: ``values`` (B, n_t, g, g, 2), ``t0`` (B,), world index ``b`` (N,),
    positions ``xy`` (N, 2), times ``t`` (N,) -> (N, 2).  Bilinear between station centres,
    piecewise constant in time, clamped at the field's ends.  The one home of wind lookup."""
    n_t, g = values.shape[1], values.shape[2]
    ti = np.clip(np.floor((t - t0[b]) / dt).astype(np.int64), 0, n_t - 1)
    if g == 1:
        return values[b, ti, 0, 0]
    s = np.clip(xy / area_m * g - 0.5, 0.0, g - 1.0)
    i0 = np.minimum(np.floor(s).astype(np.int64), g - 2)
    f = s - i0
    fx, fy = f[:, 0:1], f[:, 1:2]
    ix, iy = i0[:, 0], i0[:, 1]
    return ((1 - fx) * (1 - fy) * values[b, ti, ix, iy] + fx * (1 - fy) * values[b, ti, ix + 1, iy]
            + (1 - fx) * fy * values[b, ti, ix, iy + 1] + fx * fy * values[b, ti, ix + 1, iy + 1])


@dataclass(frozen=True)
class WindField:
    """Wind on a grid of stations over time; bilinear in space, piecewise-constant in time.

    ``values`` has shape ``(n_t, g, g, 2)`` (east, north components, m/s) at times
    ``t0 + i * dt``; station ``(i, j)`` sits at the centre of grid cell ``(i, j)``.
    """

    t0: float
    dt: float
    area_m: float
    values: np.ndarray

    @property
    def grid(self) -> int:
        return self.values.shape[1]

    def station_xy(self) -> np.ndarray:
        """Station positions, shape ``(g*g, 2)``, ordered like ``values[:, i, j]`` flattened."""
        g = self.grid
        c = (np.arange(g) + 0.5) * self.area_m / g
        xx, yy = np.meshgrid(c, c, indexing="ij")
        return np.stack([xx.ravel(), yy.ravel()], axis=-1)

    def time_index(self, t) -> np.ndarray:
        i = np.floor((np.asarray(t, dtype=float) - self.t0) / self.dt).astype(np.int64)
        return np.clip(i, 0, self.values.shape[0] - 1)

    def at(self, xy, t) -> np.ndarray:
        """Wind vector at positions ``xy`` (..., 2) and times ``t`` (...) -> (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        t = np.asarray(t, dtype=float)
        shape = np.broadcast_shapes(xy.shape[:-1], t.shape)
        xy = np.broadcast_to(xy, shape + (2,)).reshape(-1, 2)
        t = np.broadcast_to(t, shape).reshape(-1)
        b = np.zeros(len(t), dtype=np.int64)
        out = wind_at(self.values[None], np.array([self.t0]), self.dt, self.area_m, b, xy, t)
        return out.reshape(shape + (2,))

    def frozen(self, at_s: float) -> "WindField":
        """The persistence forecast: the field at ``at_s`` held constant for all time."""
        return WindField(self.t0, self.dt, self.area_m, self.values[self.time_index(at_s)][None].copy())

    def max_speed(self) -> float:
        return float(np.linalg.norm(self.values, axis=-1).max())


def cluster_sites(sc: Scenario) -> np.ndarray:
    """The fixed map: cluster centres drawn from ``clusters.site_seed`` with minimum separation."""
    rng = np.random.default_rng(sc.clusters.site_seed)
    size, m, sep = sc.area.size_m, sc.clusters.margin_m, sc.clusters.min_separation_m
    origin = np.asarray(sc.area.origin_m, dtype=float)
    sites: list[np.ndarray] = []
    for _ in range(100_000):
        if len(sites) == sc.clusters.count:
            break
        p = rng.uniform(m, size - m, size=2)
        if np.linalg.norm(p - origin) < sep or any(np.linalg.norm(p - q) < sep for q in sites):
            continue
        sites.append(p)
    else:  # pragma: no cover - depends on scenario geometry
        raise ValueError("cannot place clusters with this separation; lower clusters.min_separation_m")
    if len(sites) < sc.clusters.count:
        raise ValueError("cannot place clusters with this separation; lower clusters.min_separation_m")
    return np.array(sites)


def _wind_field(sc: Scenario, rng: np.random.Generator) -> WindField:
    w = sc.wind
    t0 = -w.history_s
    n_t = int(np.ceil((sc.dbs.horizon_s - t0) / w.dt_s)) + 1
    times = t0 + np.arange(n_t) * w.dt_s
    g = w.grid
    direction = np.radians(w.mean_dir_deg + rng.normal(0.0, w.dir_jitter_deg))
    base = np.full(n_t, w.mean_speed_mps)
    dirs = np.full(n_t, direction)
    for ev in sc.events:
        if ev.kind == "wind_regime":
            after = times >= ev.t_s
            base[after] = ev.mean_speed_mps
            dirs[after] = np.radians(ev.mean_dir_deg)
    mean = np.stack([base * np.cos(dirs), base * np.sin(dirs)], axis=-1)  # (n_t, 2)
    offset = rng.normal(0.0, w.spatial_sigma_mps, size=(g, g, 2))
    # exact OU discretisation, stationary start
    a = np.exp(-w.dt_s / w.ou_tau_s)
    noise_sd = w.ou_sigma_mps * np.sqrt(1.0 - a * a)
    drift = np.empty((n_t, g, g, 2))
    drift[0] = rng.normal(0.0, w.ou_sigma_mps, size=(g, g, 2))
    eps = rng.normal(0.0, 1.0, size=(n_t, g, g, 2))
    for i in range(1, n_t):
        drift[i] = a * drift[i - 1] + noise_sd * eps[i]
    values = mean[:, None, None, :] + offset[None] + drift
    return WindField(t0, w.dt_s, sc.area.size_m, values)


@dataclass(frozen=True)
class World:
    """The truth of one realisation.  ``weights`` is None in the twin role."""

    seed: int
    params: Params
    origin: np.ndarray  # (2,)
    centers: np.ndarray  # (C, 2)
    user_cluster: np.ndarray  # (U,)
    user_xy: np.ndarray  # (U, 2)
    request_bits: np.ndarray  # (U,)
    request_t: np.ndarray  # (U,) true request times t_u
    announce_t: np.ndarray  # (U,) when each request becomes known to sensors
    transfer_s: np.ndarray  # (U,) D_u = b_u / c_u with the DBS over the cluster centre
    wind: WindField
    weights: np.ndarray | None
    peaks: np.ndarray  # (C,) request peak time per cluster (before events)
    typical: np.ndarray = None  # (C,) recurring pattern: this realisation's typical peak times

    @property
    def n_clusters(self) -> int:
        return len(self.centers)

    def requesting(self) -> np.ndarray:
        """``n_k``: users of each cluster with a request in [0, T] (eq. 6's denominator)."""
        inside = (self.request_t >= 0) & (self.request_t <= self.params.horizon_s)
        return np.bincount(self.user_cluster[inside], minlength=self.n_clusters)


def user_rates(sc: Scenario, user_xy, centers_of_user, zeta_los, zeta_nlos) -> np.ndarray:
    """Eq. (1) for every user with the DBS at altitude H over its cluster centre, bit/s."""
    r = sc.radio
    horiz = np.linalg.norm(user_xy - centers_of_user, axis=-1)
    d = np.sqrt(horiz**2 + r.altitude_m**2)
    theta = model.elevation_angle_deg(horiz, r.altitude_m)
    p_los = model.los_probability(theta, r.los_a, r.los_b, shifted=r.los_shifted)
    noise = model.dbm_to_watt(r.noise_psd_dbm_hz)
    p_tx = model.dbm_to_watt(r.tx_power_dbm)
    snr_los = model.snr(p_tx, noise, r.bandwidth_hz, model.path_loss_db(d, r.carrier_hz, zeta_los), r.snr_power_ratio)
    snr_nlos = model.snr(p_tx, noise, r.bandwidth_hz, model.path_loss_db(d, r.carrier_hz, zeta_nlos), r.snr_power_ratio)
    return model.achievable_rate(p_los, snr_los, snr_nlos, r.bandwidth_hz)


def typical_peaks(sc: Scenario) -> np.ndarray:
    """A recurring pattern's typical peak time per cluster (``users.peak_times_s``, or drawn
    from ``users.pattern_seed`` uniformly in [0.1 T, 0.9 T]: a fixed property of the map, like
    the cluster sites; the first n of a draw are those of the first n clusters)."""
    if sc.users.peak_times_s:
        return np.asarray(sc.users.peak_times_s, dtype=float)
    T = sc.dbs.horizon_s
    return np.random.default_rng(sc.users.pattern_seed).uniform(0.1 * T, 0.9 * T, size=sc.clusters.count)


#: the world's random components, each drawn from its own stream (so that a key naming one,
#: e.g. ``users.announce_lead_s = 0``, which skips its draw, changes nothing else); append
#: new components at the end to keep the earlier streams
WORLD_STREAMS = ("assignment", "placement", "bits", "peaks", "request_times", "leads", "excess_los",
                 "excess_nlos", "wind", "pattern")


def world_streams(seed: int) -> dict[str, np.random.Generator]:
    """One independent generator per world component, all from world seed ``seed``."""
    children = np.random.SeedSequence([int(seed), 0xD20E]).spawn(len(WORLD_STREAMS))
    return {name: np.random.default_rng(ss) for name, ss in zip(WORLD_STREAMS, children)}


def make_world(sc: Scenario, seed: int) -> World:
    """Draw realisation ``seed`` of a scenario (same scenario and seed, same world)."""
    rng = world_streams(seed)
    p = Params.from_scenario(sc)
    centers = cluster_sites(sc)
    C, U, T = p.n_clusters, sc.users.count, p.horizon_s
    user_cluster = np.arange(U) % C
    rng["assignment"].shuffle(user_cluster)
    # uniform in a disc of radius d_r
    rad = p.cluster_radius * np.sqrt(rng["placement"].uniform(size=U))
    ang = rng["placement"].uniform(0, 2 * np.pi, size=U)
    user_xy = centers[user_cluster] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=-1)
    sigma_b = sc.users.request_bits_sigma
    bits = sc.users.request_bits * (np.exp(rng["bits"].normal(-0.5 * sigma_b**2, sigma_b, size=U))
                                    if sigma_b > 0 else np.ones(U))
    if sc.users.peak_pattern == "recurring":  # the cluster's typical time, jittered per flight
        typical = typical_peaks(sc) + (rng["pattern"].normal(0.0, sc.users.pattern_spread_s, size=C)
                                       if sc.users.pattern_spread_s > 0 else 0.0)
        peaks = typical + rng["peaks"].normal(0.0, sc.users.peak_jitter_s, size=C)
    else:
        peaks = rng["peaks"].uniform(0.1 * T, 0.9 * T, size=C)
        typical = np.full(C, 0.5 * T)
    req_t = peaks[user_cluster] + rng["request_times"].normal(0.0, sc.users.peak_spread_s, size=U)
    for ev in sc.events:  # a shift from launch on moves the cluster's whole pattern
        if ev.kind == "request_shift" and ev.t_s <= 0.0:
            typical = np.asarray(typical, float) + np.where(np.isin(np.arange(C), ev.clusters), ev.peak_shift_s, 0.0)
    for ev in sc.events:
        if ev.kind == "request_shift":
            hit = np.isin(user_cluster, ev.clusters) & (req_t >= ev.t_s)
            req_t = np.where(hit, np.maximum(req_t + ev.peak_shift_s, ev.t_s), req_t)
    req_t = np.clip(req_t, 0.0, T)
    lead = rng["leads"].exponential(sc.users.announce_lead_s, size=U) if sc.users.announce_lead_s > 0 else np.zeros(U)
    announce = req_t - lead
    for ev in sc.events:  # a shifted request cannot be announced before its shift happened
        if ev.kind == "request_shift":
            hit = np.isin(user_cluster, ev.clusters) & (req_t >= ev.t_s)
            announce = np.where(hit, np.maximum(announce, ev.t_s), announce)
    mu_l, sd_l = sc.radio.excess_los_db
    mu_n, sd_n = sc.radio.excess_nlos_db
    z_los = rng["excess_los"].normal(mu_l, sd_l, size=U)
    z_nlos = rng["excess_nlos"].normal(mu_n, sd_n, size=U)
    rates = user_rates(sc, user_xy, centers[user_cluster], z_los, z_nlos)
    wind = _wind_field(sc, rng["wind"])
    weights = None if sc.intent is None else np.asarray(sc.intent.weights, dtype=float)
    return World(int(seed), p, np.asarray(sc.area.origin_m, dtype=float), centers, user_cluster, user_xy, bits,
                 req_t, announce, bits / rates, wind, weights, peaks, np.asarray(typical, float))


@dataclass(frozen=True)
class View:
    """What a decision maker knows of one world, in padded per-cluster arrays.

    ``req_t`` and ``transfer_s`` are ``(C, M)`` with ``known`` marking real entries (a
    request the view has heard of).  ``requesting`` is the per-cluster count of known
    requests in [0, T].  The flight model uses only this and the wind field.
    """

    params: Params
    origin: np.ndarray
    centers: np.ndarray
    req_t: np.ndarray
    transfer_s: np.ndarray
    known: np.ndarray
    wind: WindField
    perceived_at: float  # scenario time of the information (inf for perfect knowledge)
    announce_t: np.ndarray | None = None  # (C, M) when each entry was announced (None: known from the start)
    forecast: object = None  # a physical.forecast.Pattern: the requests not yet announced, forecast
    user_ids: np.ndarray | None = None  # (C, M) the user each entry is (-1: none), where the view knows it

    @property
    def requesting(self) -> np.ndarray:
        inside = self.known & (self.req_t >= 0) & (self.req_t <= self.params.horizon_s)
        return inside.sum(axis=1)

    @staticmethod
    def _pad(world: World, mask: np.ndarray, req_t: np.ndarray, *per_user) -> tuple:
        """Per-user arrays laid out (C, M) by cluster: request times, transfer times, the
        known mask, then each of ``per_user``."""
        C = world.n_clusters
        counts = np.bincount(world.user_cluster, minlength=C)
        M = max(int(counts.max()), 1)
        slot = np.zeros(len(world.user_cluster), dtype=np.int64)
        seen = np.zeros(C, dtype=np.int64)
        for u, k in enumerate(world.user_cluster):
            slot[u] = seen[k]
            seen[k] += 1
        out = []
        for values, fill in ((req_t, 0.0), (world.transfer_s, 0.0), (mask, False), *((v, np.inf) for v in per_user)):
            a = np.full((C, M), fill, dtype=np.asarray(values).dtype)
            a[world.user_cluster, slot] = values
            out.append(a)
        return tuple(out)

    @classmethod
    def truth(cls, world: World) -> "View":
        rt, tr, kn, ann = cls._pad(world, np.ones(len(world.user_cluster), dtype=bool), world.request_t,
                                   world.announce_t)
        return cls(world.params, world.origin, world.centers, rt, tr, kn, world.wind, np.inf, ann)

    @classmethod
    def noisy(cls, world: World, wind_noise: float, time_noise: float, rng: np.random.Generator) -> "View":
        """The truth with Gaussian value noise on every request time (s) and on the wind of
        every station and time step (m/s): what an erroneous perceiver would hear, to be seen
        through a schedule (:meth:`physical.core.Batch.perceived`).  The announcement times
        are the true ones (noise changes what a report says, not when it comes)."""
        time_rng, wind_rng = rng.spawn(2)
        t = world.request_t + (time_rng.normal(0.0, time_noise, size=len(world.request_t)) if time_noise > 0 else 0.0)
        rt, tr, kn, ann = cls._pad(world, np.ones(len(world.user_cluster), dtype=bool), t, world.announce_t)
        wind = world.wind
        if wind_noise > 0:
            wind = replace(wind, values=wind.values + wind_rng.normal(0.0, wind_noise, size=wind.values.shape))
        return cls(world.params, world.origin, world.centers, rt, tr, kn, wind, np.inf, ann)

    @classmethod
    def snapshot(cls, world: World, at_s: float, wind_noise: float = 0.0, time_noise: float = 0.0,
                 rng: np.random.Generator | None = None) -> "View":
        """Perception from sensor reports made at ``at_s``: announced requests, wind frozen then.

        ``wind_noise`` (m/s, per station component) and ``time_noise`` (s, per request
        time) are Gaussian value noise, the erroneous perception of the paper.
        """
        rng = rng if rng is not None else np.random.default_rng(0)
        time_rng, wind_rng = rng.spawn(2)  # one stream per noise: setting one leaves the other's draws
        mask = world.announce_t <= at_s
        t = world.request_t + (time_rng.normal(0.0, time_noise, size=len(mask)) if time_noise > 0 else 0.0)
        rt, tr, kn = cls._pad(world, mask, t)
        wind = world.wind.frozen(at_s)
        if wind_noise > 0:
            wind = replace(wind, values=wind.values + wind_rng.normal(0.0, wind_noise, size=wind.values.shape))
        return cls(world.params, world.origin, world.centers, rt, tr, kn, wind, float(at_s))
