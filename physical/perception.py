"""A perception built from sensor reports that actually arrived over a link.

Both the DBS's onboard perception (fed by the `sensing` link) and the twin's mirror (fed by
`backhaul`) are a :class:`Perception`: the latest report of each wind station and every
request announcement heard so far, per flight.  :meth:`Perception.view` turns it into a
:class:`~physical.world.View` for the flight core, in the flight's local time (0 at
launch).  Nothing here knows how the reports travelled.

Request times and report times are carried in flight-local scenario seconds; reports name
the flight they belong to.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.faults import LinkSpec, spec_for

from .core import Batch, ForecastTable
from .forecast import Pattern
from .world import Params, View, WindField, cluster_sites, user_rates


def information_time(t, spec, report_interval_s: float, history_s: float):
    """The flight-local time of the newest sensor report an observer holds at flight-local
    times ``t`` (array), when reports are made every ``report_interval_s`` from
    ``-history_s`` and reach it through a link of :class:`bridge.faults.LinkSpec` ``spec``:
    its base delay, and its contact windows counted from launch (up before launch, at the
    base; after it, a report made while the link is down leaves when the next window opens).  None for ``spec``: a perfect link.

    This is what a live perception built from the reports that arrived holds (jitter, loss
    and noise aside): the offline environments use it to give a policy the view it will have
    live (the persistence snapshot at this time)."""
    t = np.asarray(t, dtype=float)
    delay = 0.0 if spec is None else spec.delay
    u = t - delay  # the newest report time that could have arrived
    if spec is not None and spec.contact_period > 0:
        period, window = spec.contact_period, spec.contact_window
        k, into = np.divmod(u, period)
        # before launch (at the base) or in a window: everything up to u has left; in a
        # blackout: what was made before the end of the last window (the rest waits)
        u = np.where((u < 0) | (into < window), u, k * period + window - 1e-9)
    step = np.floor((u + history_s) / report_interval_s)
    return np.maximum(-history_s + step * report_interval_s, -history_s)


def report_time(announce_t, report_interval_s: float, history_s: float):
    """The time of the report that first names a request announced at ``announce_t`` (array):
    the next report at or after it, reports being made every ``report_interval_s`` from
    ``-history_s`` (a request announced earlier is in the first)."""
    a = np.asarray(announce_t, dtype=float)
    return np.maximum(np.ceil((a + history_s) / report_interval_s) * report_interval_s - history_s, -history_s)


@dataclass(frozen=True)
class Schedule:
    """When an observer's information is from, as a function of decision time: the reports of
    a link (``spec``: a :class:`bridge.faults.LinkSpec`, None for a perfect one) made every
    ``report_interval_s`` from ``-history_s``.  ``info(t)`` is :func:`information_time`; a
    :meth:`physical.core.Batch.perceived` view uses it to see a world as that observer does."""

    spec: object
    report_interval_s: float
    history_s: float

    def info(self, t):
        return information_time(t, self.spec, self.report_interval_s, self.history_s)

    @classmethod
    def of_link(cls, sc, name: str, spec=None) -> "Schedule":
        """The schedule of a scenario's link ``name`` (its ``up`` direction), or of ``spec``."""
        if spec is None:
            spec = sc.links.get(name, {}).get("up")
        return cls(spec, sc.live.report_interval_s, sc.wind.history_s)


@dataclass
class _FlightKnowledge:
    wind: dict = field(default_factory=dict)  # station -> (t, u, v)
    wind_hist: dict = field(default_factory=dict)  # station -> [sum_u, sum_v, n]
    wind_log: dict = field(default_factory=dict)  # station -> [(t, u, v), ...] every report
    requests: dict = field(default_factory=dict)  # (cluster, user) -> (t_u, bits)
    heard: dict = field(default_factory=dict)  # (cluster, user) -> report time of its announcement
    newest_t: float = -np.inf


class Reports:
    """What one observer has heard, per flight, and the views it makes (:meth:`view`); thread-safe
    (callbacks add, the loop reads).  How a decision maker perceives, offline: :class:`Perception`."""

    def __init__(self, sc, predict_wind: bool = False):
        self.params = Params.from_scenario(sc)
        self.centers = cluster_sites(sc)
        self.origin = np.asarray(sc.area.origin_m, dtype=float)
        self.grid = sc.wind.grid
        self.dt = sc.wind.dt_s
        self.horizon = sc.dbs.horizon_s
        self.history = sc.wind.history_s
        self.tau = sc.wind.ou_tau_s
        # a perceiver does not know each user's path loss: it assumes the mean excess losses
        # at a typical distance (d_r / sqrt 2 from the centre)
        r0 = sc.clusters.radius_m / np.sqrt(2.0)
        self.nominal_rate = float(user_rates(sc, np.array([[r0, 0.0]]), np.zeros((1, 2)),
                                             sc.radio.excess_los_db[0], sc.radio.excess_nlos_db[0])[0])
        self.predict_wind = predict_wind
        self._flights: dict[int, _FlightKnowledge] = {}
        self._lock = threading.Lock()
        self._sc = sc

    def _k(self, flight: int) -> _FlightKnowledge:
        return self._flights.setdefault(int(flight), _FlightKnowledge())

    def add_wind(self, flight: int, station: int, t: float, u: float, v: float) -> None:
        with self._lock:
            k = self._k(flight)
            old = k.wind.get(station)
            if old is None or t >= old[0]:
                k.wind[station] = (t, u, v)
            h = k.wind_hist.setdefault(station, [0.0, 0.0, 0])
            h[0] += u
            h[1] += v
            h[2] += 1
            k.wind_log.setdefault(station, []).append((t, u, v))
            k.newest_t = max(k.newest_t, t)

    def add_requests(self, flight: int, t: float, cluster: int, users, times, sizes) -> None:
        with self._lock:
            k = self._k(flight)
            for u, tu, b in zip(users, times, sizes):
                key = (int(cluster), int(u))
                k.requests[key] = (float(tu), float(b))
                k.heard.setdefault(key, float(t))
            k.newest_t = max(k.newest_t, t)

    def flight_log(self, flight: int) -> dict[int, list[tuple[float, float]]]:
        """Every request heard of a flight, per cluster: (request time, time it was heard)."""
        with self._lock:
            k = self._flights.get(int(flight))
            if k is None:
                return {}
            out: dict[int, list[tuple[float, float]]] = {}
            for (c, u), (tu, _) in k.requests.items():
                out.setdefault(c, []).append((tu, k.heard.get((c, u), tu)))
            return out

    def flights(self) -> list[int]:
        with self._lock:
            return sorted(self._flights)

    def newest(self, flight: int) -> float:
        """Scenario time (flight-local) of the newest report heard for a flight."""
        with self._lock:
            return self._k(flight).newest_t

    def n_requests(self, flight: int) -> int:
        with self._lock:
            return len(self._k(flight).requests)

    def forget_before(self, flight: int) -> None:
        with self._lock:
            for f in [f for f in self._flights if f < flight]:
                del self._flights[f]

    def view(self, flight: int, transfer_s_of=None, at: float | None = None, forecast=None) -> View:
        """The perceived world of a flight (``at``: as it was perceived from the reports made
        by then; ``forecast``: a :class:`physical.forecast.Pattern` for the requests not yet
        announced).

        Wind: each station's latest report (stations never heard of: 0), held constant; with
        ``predict_wind`` it relaxes from the latest report toward the station's running mean
        with the field's correlation time (an Ornstein-Uhlenbeck forecast).
        Requests: every announcement heard; transfer times from ``transfer_s_of(cluster,
        user, bits)`` when given, else from the request size at a nominal rate.
        """
        with self._lock:
            k = self._k(flight)
            if at is None:
                wind = dict(k.wind)
                hist = {s: tuple(v) for s, v in k.wind_hist.items()}
                reqs = dict(k.requests)
            else:
                wind, hist = {}, {}
                for st, log in k.wind_log.items():
                    rows = [r for r in log if r[0] <= at]
                    if rows:
                        wind[st] = max(rows, key=lambda r: r[0])
                        hist[st] = (sum(r[1] for r in rows), sum(r[2] for r in rows), len(rows))
                reqs = {key: val for key, val in k.requests.items() if k.heard.get(key, -np.inf) <= at}
        g = self.grid
        p = self.params
        latest = np.zeros((g * g, 2))
        mean = np.zeros((g * g, 2))
        t_latest = np.zeros(g * g)
        for s, (t, u, v) in wind.items():
            if 0 <= s < g * g:
                latest[s] = (u, v)
                t_latest[s] = t
                hu, hv, n = hist[s]
                mean[s] = (hu / n, hv / n)
        if self.predict_wind and wind:
            n_t = int(np.ceil((self.horizon + self.history) / self.dt)) + 1
            times = -self.history + np.arange(n_t) * self.dt
            lag = np.maximum(times[:, None] - t_latest[None, :], 0.0)
            decay = np.exp(-lag / self.tau)[..., None]
            vals = mean[None] + (latest[None] - mean[None]) * decay
            wf = WindField(-self.history, self.dt, p.area_m, vals.reshape(n_t, g, g, 2))
        else:
            wf = WindField(-self.history, self.dt, p.area_m, latest.reshape(1, g, g, 2))
        C = p.n_clusters
        per = [[] for _ in range(C)]
        for (c, u), (tu, b) in sorted(reqs.items()):
            if 0 <= c < C:
                per[c].append((tu, b, u))
        M = max([len(x) for x in per] + [1])
        rt = np.zeros((C, M))
        tr = np.zeros((C, M))
        kn = np.zeros((C, M), dtype=bool)
        ids = np.full((C, M), -1, dtype=np.int64)
        for c, lst in enumerate(per):
            for j, (tu, b, u) in enumerate(lst):
                rt[c, j] = tu
                tr[c, j] = transfer_s_of(c, u, b) if transfer_s_of is not None else b / self.nominal_rate
                kn[c, j] = True
                ids[c, j] = u
        newest = float(max([t for t, _, _ in wind.values()] or [-np.inf]))
        return View(p, self.origin, self.centers, rt, tr, kn, wf, newest, None, forecast, ids)


@dataclass(frozen=True)
class Perception:
    """How a decision maker perceives a world.

    ``kind="truth"``: perfect knowledge (every request, the true wind: the planner's view).
    ``kind="link"``: what arrives through a link (:meth:`through`): at each decision, the
    reports made every ``report_interval_s`` from ``-history_s`` that have arrived by then
    (the link's ``delay_s`` and contact windows, :class:`physical.perception.Schedule`), so
    the requests announced by that time and the wind held as last reported, with Gaussian
    value noise ``wind_noise_mps`` / ``time_noise_s`` (``noise_seed`` seeds it per world:
    ``[world seed, noise_seed]``), and with ``forecast`` (a :class:`physical.forecast.Pattern`)
    the requests not yet announced, forecast: the view a policy has live, so it is trained on
    it.  ``kind="snapshot"``: the reports made ``delay_s`` before launch, fixed for the flight.
    """

    kind: str = "truth"
    delay_s: float = 0.0
    wind_noise_mps: float = 0.0
    time_noise_s: float = 0.0
    noise_seed: int = 0
    contact_period_s: float = 0.0
    contact_window_s: float = 0.0
    report_interval_s: float = 60.0
    history_s: float = 1800.0
    forecast: Any = None
    """A :class:`physical.forecast.Pattern`, or ``"world"``: each world's own (synthetic worlds,
    whose generator knows the pattern it drew)."""
    _scenario: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if self.kind not in ("truth", "link", "snapshot"):
            raise ValueError(f"perception kind must be 'truth', 'link' or 'snapshot', not {self.kind!r}")

    @classmethod
    def through(cls, scenario, spec=None, forecast=None, noise_seed: int = 0) -> "Perception":
        """What arrives through a link of :class:`bridge.faults.LinkSpec` ``spec`` (None: a
        perfect one) with the scenario's report interval and history: its delay, contact
        windows and value noise (``wind_u`` / ``wind_v``, ``request_times``)."""
        spec = spec or LinkSpec()
        noise = spec.noise_map
        return cls("link", spec.delay, max(noise.get("wind_u", 0.0), noise.get("wind_v", 0.0)),
                   noise.get("request_times", 0.0), noise_seed, spec.contact_period, spec.contact_window,
                   scenario.live.report_interval_s, scenario.wind.history_s, forecast,
                   scenario if forecast == "world" else None)

    NAMED = ("truth", "live", "delayed", "erroneous")
    """The views :meth:`named` gives, by the onboard method that decides on each."""

    @classmethod
    def named(cls, scenario, kind: str) -> "Perception":
        """The onboard view of a method: ``truth`` everything, ``live`` what a perfect sensing
        link brings (current reports), ``delayed`` the scenario's own sensing link,
        ``erroneous`` current reports with the scenario's value noise."""
        if kind == "truth":
            return cls()
        if kind == "live":
            return cls.through(scenario)
        if kind == "delayed":
            return cls.delayed(scenario)
        if kind == "erroneous":
            return cls.erroneous(scenario)
        raise ValueError(f"unknown perception {kind!r} (one of {', '.join(cls.NAMED)})")

    @classmethod
    def delayed(cls, scenario, noise_seed: int = 0) -> "Perception":
        """The scenario's onboard perception: what its ``sensing`` link delivers."""
        return cls.through(scenario, spec_for(scenario.links, "sensing", "up"), noise_seed=noise_seed)

    @classmethod
    def erroneous(cls, scenario, noise_seed: int = 0) -> "Perception":
        """Current reports with the scenario's value noise (``[perception]``)."""
        p = scenario.perception
        spec = LinkSpec(noise={"wind_u": p.wind_noise_mps, "wind_v": p.wind_noise_mps,
                               "request_times": p.request_time_noise_s})
        return cls.through(scenario, spec, noise_seed=noise_seed)

    def schedule(self):
        spec = LinkSpec(delay=self.delay_s, contact_period=self.contact_period_s,
                        contact_window=self.contact_window_s)
        return Schedule(spec, self.report_interval_s, self.history_s)

    def _rng(self, world):
        return np.random.default_rng([int(world.seed), int(self.noise_seed), 0x9E7])

    def view(self, world) -> View:
        """The view of one world (a fixed snapshot; "link" views are :meth:`batch`)."""
        if self.kind == "truth":
            return View.truth(world)
        if self.kind == "link":
            if self.wind_noise_mps > 0 or self.time_noise_s > 0:
                return View.noisy(world, self.wind_noise_mps, self.time_noise_s, self._rng(world))
            return View.truth(world)
        return View.snapshot(world, -float(self.delay_s), self.wind_noise_mps, self.time_noise_s, self._rng(world))

    def batch(self, worlds, truth=None) -> Batch:
        """The perceived batch of ``worlds`` (``truth``: their truth batch, reused when it is
        the same data)."""
        if self.kind == "truth":
            return truth if truth is not None else Batch.stack([View.truth(w) for w in worlds])
        if self.kind == "snapshot":
            return Batch.stack([self.view(w) for w in worlds])
        noisy = self.wind_noise_mps > 0 or self.time_noise_s > 0
        base = Batch.stack([self.view(w) for w in worlds]) if noisy or truth is None else truth
        if self.forecast is None:
            fc = None
        elif isinstance(self.forecast, str):  # "world": the pattern each world was drawn from
            fc = ForecastTable.stack([Pattern.of_world(self._scenario, w) for w in worlds], worlds[0].n_clusters)
        else:
            fc = ForecastTable.of(self.forecast, len(worlds))
        return base.perceived(self.schedule(), fc)
