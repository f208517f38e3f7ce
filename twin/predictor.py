"""The twin's predictor of requests: it learns the request pattern from the flights it has
seen over `backhaul`, and forecasts the requests not yet announced (physical/forecast.py).

Per cluster, from each past flight's requests (every one of them has been announced by the
end of the flight): the flight's mean request time and spread.  Over the last ``window``
flights (so that a moved pattern is followed):

* ``mu``: the mean of the flights' mean times (the cluster's typical peak);
* ``spread``: the pooled within-flight standard deviation;
* ``jitter``: the flight-to-flight standard deviation of the mean times, less what the
  spread alone explains (``var(means) - spread^2 / n``, at least 30 s);
* ``users``: the mean number of requests per flight;
* ``lead``: the mean time between a request's announcement (the report that first named
  it) and its time, over every cluster.

It never sees the intent, the worlds' seeds or the scenario's pattern keys: only requests
that crossed the link.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np

from physical.forecast import Pattern

MIN_FLIGHTS = 3
MIN_JITTER_S = 30.0


class PatternLearner:
    """``add_flight(log)`` with a finished flight's ``{cluster: [(t_u, heard_at), ...]}``;
    ``pattern()`` -> :class:`physical.forecast.Pattern`, or None before ``MIN_FLIGHTS``."""

    def __init__(self, n_clusters: int, window: int = 32, report_interval_s: float = 0.0):
        self.C = n_clusters
        self.window = window
        self.report_interval_s = report_interval_s
        self._flights: deque = deque(maxlen=window)
        self._lock = threading.Lock()
        self._cached: Pattern | None = None

    def add_flight(self, log: dict) -> None:
        per = []
        for c in range(self.C):
            rows = log.get(c, [])
            times = np.array([t for t, _ in rows], float)
            leads = np.array([t - h for t, h in rows], float)
            per.append((times, leads))
        with self._lock:
            self._flights.append(per)
            self._cached = None

    def __len__(self) -> int:
        with self._lock:
            return len(self._flights)

    def pattern(self) -> Pattern | None:
        with self._lock:
            if self._cached is not None or len(self._flights) < MIN_FLIGHTS:
                return self._cached
            flights = list(self._flights)
        mu = np.zeros(self.C)
        spread = np.zeros(self.C)
        jitter = np.zeros(self.C)
        users = np.zeros(self.C)
        leads = []
        for c in range(self.C):
            means, within, counts = [], [], []
            for per in flights:
                times, lead = per[c]
                leads.append(lead)
                counts.append(len(times))
                if len(times):
                    means.append(times.mean())
                if len(times) > 1:
                    within.append(times.var(ddof=1))
            users[c] = float(np.mean(counts))
            mu[c] = float(np.mean(means)) if means else 0.0
            spread[c] = float(np.sqrt(np.mean(within))) if within else MIN_JITTER_S
            n = max(users[c], 1.0)
            between = float(np.var(means, ddof=1)) if len(means) > 1 else 0.0
            jitter[c] = float(np.sqrt(max(between - spread[c] ** 2 / n, MIN_JITTER_S ** 2)))
        all_leads = np.concatenate(leads) if leads else np.zeros(0)
        # a request is heard at the first report after its announcement: about half an interval late
        lead = max(float(all_leads.mean()) + 0.5 * self.report_interval_s, 0.0) if len(all_leads) else 0.0
        pat = Pattern(mu=mu, jitter=jitter, spread=spread, users=users, lead=lead)
        with self._lock:
            self._cached = pat
        return pat

    # -- persistence (the twin's checkpoint keeps what it learned: nothing lost when it dies) --
    def state(self) -> dict:
        """The flights it learns from, as plain lists (JSON)."""
        with self._lock:
            return {"clusters": self.C, "window": self.window, "report_interval_s": self.report_interval_s,
                    "flights": [[[t.tolist(), lead.tolist()] for t, lead in per] for per in self._flights]}

    def load_state(self, st: dict) -> None:
        """Take the flights of :meth:`state` (of the same cluster count), replacing its own."""
        if int(st.get("clusters", -1)) != self.C:
            raise ValueError(f"a pattern of {st.get('clusters')} clusters, not {self.C}")
        flights = [[(np.asarray(t, float), np.asarray(lead, float)) for t, lead in per] for per in st["flights"]]
        if any(len(per) != self.C or any(len(t) != len(lead) for t, lead in per) for per in flights):
            raise ValueError("a malformed pattern state")
        with self._lock:
            self._flights = deque(flights, maxlen=self.window)
            self._cached = None


__all__ = ["PatternLearner", "MIN_FLIGHTS"]
