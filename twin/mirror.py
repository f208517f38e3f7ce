"""The mirror and predictor: the twin's picture of the world and of the DBS.

The world comes only from sensor reports that crossed the `backhaul` link (a
:class:`~physical.perception.Perception` with an Ornstein-Uhlenbeck wind forecast: each
station's last report relaxes toward its running mean with the field's correlation time
``wind.ou_tau_s``, a scenario parameter the twin may know; the intent it may not).  The DBS
comes only from its telemetry on `air`/up.

Prediction: telemetry arrives before the decision it asks for (on arrival at a cluster, for
the departure; or before launch), so the twin predicts the DBS's state at the decision time
(the telemetry carries the time and the energy the DBS will have then) and the world at that
time (wind forecast to the decision time; requests as announced by now), so the actuation is
computed for where the DBS will be when it lands.
"""

from __future__ import annotations

import numpy as np

from physical.core import Batch, State, action_mask, evaluate_targets
from physical.observation import observe
from physical.perception import Perception


class Mirror:
    def __init__(self, sc):
        if sc.intent is not None:
            raise ValueError("the mirror is built from the twin-role scenario")
        self.sc = sc
        self.perception = Perception(sc, predict_wind=True)
        self.n_clusters = sc.clusters.count

    def on_wind(self, msg) -> None:
        self.perception.add_wind(msg.flight, msg.station, msg.t_local, msg.wind_u, msg.wind_v)

    def on_requests(self, msg) -> None:
        self.perception.add_requests(msg.flight, msg.t_local, msg.cluster, msg.users, msg.request_times,
                                     msg.sizes_bits)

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

    def decision_input(self, tel):
        """(observation (1, D), mask (1, C+1), perception time) for a telemetry's decision."""
        view = Batch.stack([self.perception.view(tel.flight)])
        st = self.predicted_state(tel)
        tg = evaluate_targets(view, st)
        return observe(view, st, tg), action_mask(tg), self.perception.newest(tel.flight)
