"""The mirror and predictor: the twin's picture of the world and of the DBS.

The world comes only from sensor reports that crossed the `backhaul` link (a
:class:`~physical.perception.Reports`), the DBS only from its telemetry on `air`/up.  The
predictor (:class:`twin.predictor.PatternLearner`) learns the request pattern from the flights
the twin has seen, and the mirror's view of a flight forecasts the requests not yet announced
(:mod:`physical.forecast`) on top of those heard.  The wind is each station's latest report,
held (persistence), as in the views the twin's policy is trained on; the twin never sees the
intent.

Prediction of the DBS: telemetry arrives before the decision it asks for (on arrival at a
cluster, for the departure; or before launch), so the twin predicts the DBS's state at the
decision time (the telemetry carries the time and the energy the DBS will have then) and
decides on the world as it knows it then.

Demonstrations: the DBS sends its expert flights as the states it decided in (time, energy,
visits); the mirror encodes each decision in its own view of that flight as it would have been
at that decision (the reports heard by the backhaul's information time, and the forecast), so
the demonstrations and the twin's own flights are seen alike (trained as it flies).
"""

from __future__ import annotations

import numpy as np

from physical.core import Batch, State, action_mask, evaluate_targets
from physical.endpoint import link_spec
from physical.observation import observe
from physical.perception import Perception, Reports, Schedule

from .predictor import PatternLearner


class Mirror:
    def __init__(self, sc, pattern_window: int = 32):
        if sc.intent is not None:
            raise ValueError("the mirror is built from the twin-role scenario")
        self.sc = sc
        self.perception = Reports(sc)
        self.n_clusters = sc.clusters.count
        self.schedule = Schedule.of_link(sc, "backhaul")
        self.learner = PatternLearner(self.n_clusters, window=pattern_window,
                                      report_interval_s=sc.live.report_interval_s)
        self.learned: set[int] = set()
        from physical.fleet import member

        #: where each DBS of the fleet flies from (origin, battery): the mirror sees a flight as it does
        self.members = [member(sc, d)[:2] for d in range(sc.fleet.size)]

    def on_wind(self, msg) -> None:
        self.perception.add_wind(msg.flight, msg.station, msg.t_local, msg.wind_u, msg.wind_v)

    def on_requests(self, msg) -> None:
        self.perception.add_requests(msg.flight, msg.t_local, msg.cluster, msg.users, msg.request_times,
                                     msg.sizes_bits)

    @property
    def pattern(self):
        """The learned request pattern (None until enough flights were seen)."""
        return self.learner.pattern()

    def learn_flight(self, flight: int) -> None:
        """Give the predictor a finished flight's requests (once)."""
        if flight in self.learned:
            return
        log = self.perception.flight_log(flight)
        if log:
            self.learned.add(flight)
            self.learner.add_flight(log)

    def forget_before(self, flight: int) -> None:
        """Drop the flights before ``flight`` (their requests learnt first)."""
        for f in self.perception.flights():
            if f < flight:
                self.learn_flight(f)
        self.perception.forget_before(flight)

    def predicted_state(self, tel) -> State:
        """The DBS's state at the decision its telemetry asks for."""
        C = self.n_clusters
        st = State.start([0], C)
        st.node[0] = int(tel.node)
        st.t[0] = float(tel.t_decide)
        st.e[0] = float(tel.energy_used_j)
        if len(tel.visited) == C:
            st.visited[0] = np.asarray(tel.visited, dtype=bool)
        if len(tel.served) == C:
            st.served[0] = np.asarray(tel.served, dtype=float)
        st.steps[0] = int(tel.step)
        return st

    def view(self, flight: int, at: float | None = None, dbs: int = 0) -> Batch:
        """The mirror's view of a flight (``at``: as it was at that information time), as DBS
        ``dbs`` of the fleet flies it."""
        return self._view(flight, at, dbs)[0]

    def _view(self, flight: int, at: float | None, dbs: int):
        """(:meth:`view`, (C, M) the user of each of its request entries, -1: none)."""
        from physical.fleet import seen_by

        v = self.perception.view(flight, at=at, forecast=self.pattern)
        return seen_by(Batch.stack([v]), *self.members[dbs]), v.user_ids

    def decision(self, tel, taken: set | None = None):
        """(observation (1, D), mask (1, C+1), perception time, targets) for a telemetry's
        decision; ``taken``: the (cluster, user) requests the fleet's other DBSs have served, as
        the twin reckons (:meth:`visit`), left out of the DBS's state (``State.taken``)."""
        view, ids = self._view(tel.flight, None, int(tel.dbs))
        st = self.predicted_state(tel)
        if taken:
            st.taken = taken_mask(ids, taken)[None]
        tg = evaluate_targets(view, st)
        return observe(view, st, tg), action_mask(tg), self.perception.newest(tel.flight), tg

    def visit(self, flight: int, dbs: int, before: State, k: int, taken: set | None = None) -> set:
        """The (cluster, user) requests DBS ``dbs`` served on its visit to cluster ``k`` (0-based),
        flown from ``before`` (its state at the decision that sent it there), as the mirror sees
        the flight now: the one visit of the flight model (:func:`physical.core.hop`) on the
        requests heard, without those in ``taken`` (the others' service)."""
        from physical.core import hop

        view, ids = self._view(flight, None, dbs)
        h = hop(view, before.b, before.node, np.array([k]), before.t, before.e, counts=False,
                taken=taken_mask(ids, taken or set())[k][None], users=True)
        return {(k, int(ids[k, j])) for j in np.flatnonzero(h.users[0]) if ids[k, j] >= 0}

    def decision_input(self, tel):
        """(observation (1, D), mask (1, C+1), perception time) for a telemetry's decision."""
        return self.decision(tel)[:3]

    def encode_demo(self, flight: int, actions, times, energies, served, dbs: int = 0):
        """A demonstration flight's decisions in the mirror's view -> (obs (T, D), masks (T, C+1)).
        Each decision is encoded on the flight as the twin would have seen it then; the expert's
        action is allowed in its mask (the expert knew it was feasible)."""
        C = self.n_clusters
        st = State.start([0], C)
        obs, masks = [], []
        for i, a in enumerate(actions):
            st.t[0], st.e[0], st.steps[0] = float(times[i]), float(energies[i]), i
            view = self.view(flight, at=float(self.schedule.info(np.array([times[i]]))[0]), dbs=dbs)
            tg = evaluate_targets(view, st)
            mask = action_mask(tg)[0]
            mask[int(a)] = True
            obs.append(observe(view, st, tg)[0])
            masks.append(mask)
            if a > 0:
                st.node[0] = int(a)
                st.visited[0, int(a) - 1] = True
                st.served[0, int(a) - 1] = float(served[i])
        return np.asarray(obs, np.float32), np.asarray(masks, bool)

    def world_model(self):
        """The twin's model of the world (:func:`world_model` of the learned pattern); None until
        a pattern is learned."""
        return world_model(self.sc, self.pattern)


def taken_mask(ids: np.ndarray, taken: set) -> np.ndarray:
    """(C, M) which entries of a view (``ids``: the user of each, -1: none) are in ``taken``
    ((cluster, user) pairs)."""
    out = np.zeros(ids.shape, dtype=bool)
    for c, u in taken:
        if 0 <= c < ids.shape[0]:
            out[c] |= ids[c] == u
    return out


PATTERN_VARIATION_S = 600.0
"""The least a cluster's peak varies from one synthetic world to the next, in all (s): enough
that a policy cannot do well by memorising one pattern, so it reads the forecast."""


def pattern_spread(jitter: float) -> float:
    """``users.pattern_spread_s`` of the twin's synthetic worlds: each world's typical peaks are
    drawn around the learned ones so that a cluster's peak varies from world to world by
    :data:`PATTERN_VARIATION_S` in all (the spread and the learned flight-to-flight jitter
    together, ``sqrt(spread^2 + jitter^2)``), or by the jitter alone where the flights varied more
    than that: the synthetic worlds never vary more than the flights did beyond that floor (a
    per-flight peak, learned with a jitter of about 12.5 minutes, gets no spread)."""
    return float(np.sqrt(max(PATTERN_VARIATION_S ** 2 - jitter ** 2, 0.0)))


def world_model(sc, pat):
    """The twin's model of the world for its synthetic training flights: scenario ``sc`` (its
    map, users, radio, DBS, wind; twin role) with the learned request pattern ``pat`` in place of
    the scenario file's, each synthetic world's pattern drawn around it
    (``users.pattern_spread_s``, :func:`pattern_spread`), so that a policy trained there follows
    the forecast rather than one pattern (its views forecast with each world's own pattern; live,
    with the learned one).  None if ``pat`` is None."""
    if pat is None:
        return None
    T = sc.dbs.horizon_s
    jitter = float(np.mean(pat.jitter))
    users = {"peak_pattern": "recurring", "peak_times_s": [float(np.clip(m, 0.0, T)) for m in pat.mu],
             "peak_jitter_s": jitter, "peak_spread_s": float(np.mean(pat.spread)),
             "announce_lead_s": float(pat.lead), "pattern_spread_s": pattern_spread(jitter)}
    return sc.with_overrides(users=users)


def training_world(sc, pat):
    """Where the twin trains: ``(world model, perception)``, the synthetic worlds of
    :func:`world_model` seen through the backhaul, each forecast with its own pattern; None if
    ``pat`` is None."""
    model = world_model(sc, pat)
    if model is None:
        return None
    return model, Perception.through(model, link_spec(model, "backhaul", "up"), forecast="world")
