"""The sensors of the physical world: every wind station and every request announcement, reported
each ``live.report_interval_s`` on the `sensing` link (to the DBSs' own perception) and on the
`backhaul` link (to the twin), and after a flight its archive on the `backhaul` only."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from bridge import keys
from bridge.link import FaultyLink
from bridge.messages import RequestReport, WindReport

from .endpoint import link_spec
from .perception import Schedule, report_time
from .scenario import Scenario


class Sensors:
    """``stamp(msg)``: the process's header on a message (:class:`bridge.messages.Stamper`)."""

    def __init__(self, sc: Scenario, sense: FaultyLink, back: FaultyLink, stamp: Callable[[Any], Any]):
        self.sc, self.sense, self.back, self.stamp = sc, sense, back, stamp
        self.fleet = sc.scenario.fleet

    def report(self, flight: int, world, t_local: float, since: float) -> None:
        """Wind stations now, and requests announced in (since, t_local]."""
        wf = world.wind
        xy = wf.station_xy()
        w = wf.at(xy, np.full(len(xy), t_local))
        for sidx in range(len(xy)):
            msg = WindReport(station=sidx, x=float(xy[sidx, 0]), y=float(xy[sidx, 1]), wind_u=float(w[sidx, 0]),
                             wind_v=float(w[sidx, 1]), flight=flight, t_local=t_local)
            self._both(keys.sensing(self.fleet, "wind"), keys.backhaul(self.fleet, "wind"), msg)
        new = (world.announce_t > since) & (world.announce_t <= t_local)
        for c in np.unique(world.user_cluster[new]):
            idx = np.flatnonzero(new & (world.user_cluster == c))
            msg = RequestReport(cluster=int(c), users=[int(u) for u in idx],
                                request_times=[float(world.request_t[u]) for u in idx],
                                sizes_bits=[float(world.request_bits[u]) for u in idx], flight=flight,
                                t_local=t_local)
            self._both(keys.sensing(self.fleet, "requests"), keys.backhaul(self.fleet, "requests"), msg)

    def _both(self, k_sense: str, k_back: str, msg: Any) -> None:
        self.sense.send(k_sense, self.stamp(msg))
        self.back.send(k_back, self.stamp(msg))

    def archive(self, flight: int, world, since: float, decision_times=None) -> None:
        """The sensors' archive of a flight, on `backhaul` only (the DBS at home needs none of
        it): every request announced after ``since`` (flight-local), each with the report time
        that would have carried it, so a twin learning the pattern sees whole flights; and,
        for a historical flight (``decision_times``), the wind stations at the twin's
        information time of each of the flight's decisions, so it can see the flight as it
        would have seen it live.  None of this reaches the DBS's own perception."""
        interval, history = self.sc.live.report_interval_s, self.sc.wind.history_s
        if decision_times is not None:
            sched = Schedule.of_link(self.sc, "backhaul", link_spec(self.sc, "backhaul", "up"))
            wf = world.wind
            xy = wf.station_xy()
            for r in sorted(set(float(x) for x in sched.info(np.asarray(decision_times, float)))):
                w = wf.at(xy, np.full(len(xy), r))
                for sidx in range(len(xy)):
                    self.back.send(keys.backhaul(self.fleet, "wind"), self.stamp(WindReport(
                        station=sidx, x=float(xy[sidx, 0]), y=float(xy[sidx, 1]), wind_u=float(w[sidx, 0]),
                        wind_v=float(w[sidx, 1]), flight=flight, t_local=r)))
        heard = report_time(world.announce_t, interval, history)
        new = world.announce_t > since
        for r in np.unique(heard[new]):
            for c in np.unique(world.user_cluster[new & (heard == r)]):
                idx = np.flatnonzero(new & (heard == r) & (world.user_cluster == c))
                self.back.send(keys.backhaul(self.fleet, "requests"), self.stamp(RequestReport(
                    cluster=int(c), users=[int(u) for u in idx], request_times=[float(world.request_t[u]) for u in idx],
                    sizes_bits=[float(world.request_bits[u]) for u in idx], flight=flight, t_local=float(r))))
