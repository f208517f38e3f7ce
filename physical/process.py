"""The ``physical`` process: the world, its sensors and the DBS, over zenoh and the faulty links.

It owns the scenario clock.  For every flight it draws a fresh world, streams sensor reports
(every wind station, every request announcement) on the `sensing` link (to the DBS's own
onboard perception, through its own zenoh session) and the `backhaul` link (to the twin),
publishes DBS telemetry and demonstrations on `air`/up and takes authenticated actuations
from `air`/down.  Flight i is preceded by ``wind.history_s`` of reports (the DBS charging at
the origin), so perception at launch is as old as the links make it.

Telemetry: at ``launch_lead_s`` before launch (step 0), and at each arrival at a cluster
(for the decision at its departure), carrying the state the DBS will have when it decides;
the twin answers before the DBS needs it when the `air` link allows.

Demonstrations: ``live.historical_flights`` expert flights (planner, perfect knowledge, true
intent) are published first; with ``live.hindsight_demos`` each live flight's world is also
flown expertly afterwards and published.

Persistence: one JSON line per finished flight in ``OUT/flights.jsonl`` (fsync'd).

A fleet (``[fleet] size`` above 1): every DBS flies the same world over the same users (one
:class:`physical.fleet.Sim` per flight, each DBS a :class:`physical.dbs.Flight` of it), with its
own air link ``air.<id>`` (:class:`Member`), keys ``dronetwin/<fleet>/dbs/<id>/...``, onboard
controller and expert demonstrations (its own optimum alone, with its own intent); a DBS without
actuations falls back alone.  The sensor feed is the fleet's.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bridge import keys
from bridge.auth import ActuationRules, KeyRing
from bridge.link import FaultyLink
from bridge.lockstep import link_id
from bridge.messages import Demonstration, RequestReport, Stamper, Telemetry, WindReport

from .core import Batch
from .dbs import Flight, OnboardController, expert_flight
from .endpoint import Endpoint, own_dbs
from .fleet import member, seen_by
from .perception import Reports
from .sensors import Sensors
from .scenario import Scenario
from .world import View, make_world

log = logging.getLogger("physical")


class Member:
    """One DBS of the fleet as a process sees it: its id, its air link (``air``, or ``air.<id>``
    in a fleet: :func:`bridge.keys.air_link`) and where it flies from (origin, battery;
    :func:`physical.fleet.member`)."""

    def __init__(self, sc: Scenario, d: int, up: FaultyLink, down: FaultyLink):
        self.id, self.up, self.down = d, up, down
        self.origin, self.battery_j, self.weights = member(sc, d)

    def seen(self, batch):
        """``batch`` as this DBS flies it (its origin as node 0, its battery)."""
        return seen_by(batch, self.origin, self.battery_j)


def flight_line(s: dict) -> str:
    """The line a finished flight's summary ``s`` is said in (a fleet's: each DBS's utility too)."""
    ages = [d["perception_age"] for d in s["decisions"]]
    age = f"perception age max {max(ages) if ages else 0:.0f} s"
    if isinstance(s.get("dbs"), list):
        return (f"physical: flight {s['flight']:3d} utility {s['utility']:.3f} (" + ", ".join(
            f"DBS {p['dbs']} {p['utility']:.3f}" for p in s["dbs"]) + f") decisions twin {s['twin']} onboard "
            f"{s['onboard']} overridden {s['overridden']} visits to a cluster already served {s['twice']} {age}")
    return (f"physical: flight {s['flight']:3d} utility {s['utility']:.3f} decisions twin {s['twin']} "
            f"onboard {s['onboard']} overridden {s['overridden']} energy {s['energy_wh']:.1f} Wh {age}")


def historical_seeds(sc, n: int) -> list[int]:
    """The worlds of the ``n`` historical expert flights the process publishes first:
    ``scenario.seed + live.world_seed_offset + 500000 + j`` (its live flights fly from
    ``seed + offset``)."""
    base = sc.scenario.seed + sc.live.world_seed_offset + 500_000
    return [base + j for j in range(n)]


class PhysicalProcess:
    """The physical side.  ``run()`` flies every flight and returns their summaries."""

    def __init__(self, sc: Scenario, transport: Any, clock: Any, out_dir: str | Path, onboard=None,
                 lockstep: bool = True, twin_present: Callable[[], bool] | None = None,
                 flights: int | None = None, historical: int | None = None, echo: Callable[[str], None] = print,
                 keys_: KeyRing | None = None, on_twin: Callable[[bool, str], None] | None = None):
        """``keys_``: the process's KeyRing (default: :func:`physical.endpoint.keyring` of the
        scenario; its links, control, presence and clock sync: :class:`physical.endpoint.Endpoint`).  The twin
        counts as present through :attr:`presence` (authenticated hellos), unless a
        ``twin_present`` function is given.  ``on_twin(alive, instance)``: the twin came or went."""
        if sc.intent is None:
            raise ValueError("the physical process needs the physical-role scenario (the intent)")
        self.sc, self.transport, self.clock = sc, transport, clock
        self.fleet = sc.scenario.fleet
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.echo = echo
        self.n_flights = sc.live.flights if flights is None else flights
        self.n_hist = sc.live.historical_flights if historical is None else historical
        self.endpoint = ep = Endpoint(sc, transport, clock, "physical", keys_)
        self.sense, self.back, self.links, self.control = ep.sense, ep.back, ep.links, ep.control
        self.members = [Member(sc, d, up, down) for d, (up, down) in enumerate(ep.air)]
        self.air_up, self.air_down = self.members[0].up, self.members[0].down
        self.stamp = Stamper("physical", clock, start=time.time_ns() // 1000)  # above a previous run's numbers
        self.perception = Reports(sc)
        self.sensors = Sensors(sc, self.sense, self.back, self.stamp)
        # each DBS's onboard controller: ``onboard`` for all, or a list with one per DBS
        per = list(onboard) if isinstance(onboard, (list, tuple)) else [onboard] * len(self.members)
        if len(per) != len(self.members):
            raise ValueError(f"onboard: {len(per)} policies for {len(self.members)} DBSs")
        for m, pol in zip(self.members, per):
            m.onboard = OnboardController(pol, sc.clusters.count)
        self._inbox: dict[tuple[int, int, int], Any] = {}
        self._arrived = threading.Event()  # an actuation came in (realtime: wake the flight's wait)
        self._lock = threading.Lock()
        self.counters = Counter()
        self.sense.subscribe(keys.sensing(self.fleet, "*"), self._on_sensing, accept=("sensing",))
        for m in self.members:  # each DBS takes only its own actuations, on its own link
            m.verifier = ActuationRules(clock, max_age=sc.live.actuation_max_age_s, gate=m.down.gate)
            m.down.subscribe(keys.actuation(self.fleet, m.id), self._on_actuation(m), accept=("twin",),
                             rule=own_dbs(m.id))
        self.presence = ep.greet(lockstep, on_change=on_twin, on_mismatch=lambda text: echo(f"physical: {text}"))
        self._twin_present = twin_present or self.presence.present
        ep.lead(lockstep, self._twin_present, on_slow=lambda text: echo(f"physical: {text}"))
        self.lockstep, self.announcer = ep.lockstep, ep.announcer
        self.summaries: list[dict] = []

    # ------------------------------------------------------------------ receiving
    def _on_sensing(self, key: str, msg: Any) -> None:
        if isinstance(msg, WindReport):
            self.perception.add_wind(msg.flight, msg.station, msg.t_local, msg.wind_u, msg.wind_v)
        elif isinstance(msg, RequestReport):
            self.perception.add_requests(msg.flight, msg.t_local, msg.cluster, msg.users, msg.request_times,
                                         msg.sizes_bits)

    def _on_actuation(self, m: Member) -> Callable[[str, Any], None]:
        """DBS m's receiver, after its gate (an actuation naming another DBS than its key's is
        refused there, :func:`own_dbs`): the freshness rules (:class:`bridge.auth.ActuationRules`)."""
        def keep(key: str, msg: Any) -> None:
            with self._lock:
                self._inbox[(m.id, msg.flight, msg.step)] = msg
                self.counters["actuations"] += 1
            self._arrived.set()

        return m.verifier.guard(keep)

    def _take_actuation(self, m: Member, flight: int, step: int):
        with self._lock:
            return self._inbox.pop((m.id, flight, step), None)

    # ------------------------------------------------------------------ sending
    def _telemetry(self, f: Flight, m: Member) -> None:
        st = f.state
        node = int(st.node[0])
        xy = f.truth.nodes_xy[0, node]
        from .core import home_leg

        _, e_home = home_leg(f.truth, st)
        msg = Telemetry(dbs=m.id, flight=f.flight, step=f.step_no, node=node, x=float(xy[0]), y=float(xy[1]),
                        energy_used_j=float(st.e[0]), energy_return_j=float(e_home[0]), t_decide=float(f.decide_at),
                        visited=[int(v) for v in st.visited[0]], served=[float(v) for v in st.served[0]])
        m.up.send(keys.telemetry(self.fleet, m.id), self.stamp(msg))
        self.counters["telemetry"] += 1

    def _demo(self, flight: int, world) -> None:
        """Each DBS's expert flight of ``world`` (alone, with its own intent), on its air link."""
        exs = [expert_flight(world, m.weights, m.origin, m.battery_j) for m in self.members]
        if flight < 0:  # a historical flight: the twin gets its archive with it
            self.sensors.archive(flight, world, -np.inf, [t for ex in exs for t in ex.times])
        for m, ex in zip(self.members, exs):
            self._send_demo(flight, world, m, ex)

    def _send_demo(self, flight: int, world, m: Member, ex) -> None:
        msg = Demonstration(dbs=m.id, flight=flight, world_seed=int(world.seed), nodes=[int(a) for a in ex.actions],
                            observations=[[float(x) for x in o] for o in ex.observations],
                            actions=[int(a) for a in ex.actions], masks=[[int(m) for m in row] for row in ex.masks],
                            times=ex.times, energies=ex.energies, served=ex.served)
        m.up.send(keys.demo(self.fleet, m.id), self.stamp(msg))
        self.counters["demos"] += 1

    # ------------------------------------------------------------------ time
    def _advance(self, t_next: float, wake: bool = False) -> None:
        """Move the clock to ``t_next``: lockstep, one barrier step; realtime, wait for the wall
        clock, or with ``wake`` (a flight's step) until an actuation comes in, whichever is first
        (a DBS waiting for the twin takes its answer when it arrives, not at its next event)."""
        if t_next > self.clock.now():
            self.clock.set(t_next) if hasattr(self.clock, "set") else None
        if self.lockstep is not None:
            self.lockstep.sync()
        else:  # realtime: announce the clock, wait for the wall clock
            self.announcer.publish()
            while self.clock.now() < t_next:
                left = min(0.02, max(0.0, (t_next - self.clock.now()) / max(self.sc.live.time_scale, 1e-9)))
                if not wake:
                    time.sleep(left)
                elif self._arrived.wait(left):
                    break
            self._arrived.clear()

    def _next_time(self, t: float, candidates: list[float], origin: float) -> float:
        """The next step (flight-local time): the earliest own event, link delivery (ours or,
        in lockstep, the follower's; those are in scenario time, shifted by ``origin``), or
        ``max_step_s`` ahead."""
        cands = [c for c in candidates if c is not None and math.isfinite(c) and c > t + 1e-9]
        dues = [self.clock.next_due() if hasattr(self.clock, "next_due") else None]
        if self.lockstep is not None:
            dues.append(self.lockstep.follower_next_due)
        for d in dues:
            if d is not None and math.isfinite(d) and d - origin > t + 1e-9:
                cands.append(d - origin)
        cands.append(t + self.sc.live.max_step_s)
        return min(cands)

    # ------------------------------------------------------------------ running
    def run(self) -> list[dict]:
        sc = self.sc
        lv = sc.live
        base = sc.scenario.seed + lv.world_seed_offset
        self.echo(f"physical: publishing {self.n_hist} historical expert flights as demonstrations")
        for i, seed in enumerate(historical_seeds(sc, self.n_hist)):
            self._demo(-1 - i, make_world(sc, seed))
        history = sc.wind.history_s
        interval = lv.report_interval_s
        launch = self.clock.now() + history
        for fi in range(self.n_flights):
            launch = self._catch_up(launch, history)
            self.sense.time_origin = launch  # the sensing link's contact windows count from launch
            world = make_world(sc, base + fi)
            fs = self._flights(fi, world)
            self.perception.forget_before(fi)
            last_report = -np.inf
            next_report = -history
            telemetry_at = -lv.launch_lead_s
            while not all(f.done for f in fs):
                now_local = self.clock.now() - launch
                if now_local >= next_report - 1e-9:
                    self.sensors.report(fi, world, now_local, last_report)
                    last_report, next_report = now_local, next_report + interval
                if telemetry_at is not None and now_local >= telemetry_at - 1e-9:
                    for f, m in zip(fs, self.members):
                        self._telemetry(f, m)
                    telemetry_at = None
                for f in fs:
                    if f.phase == "pre" and now_local >= -1e-9:
                        f.phase = "deciding"
                # the events due, the earliest first (the same instant: the lower DBS first, as
                # in physical.fleet; with the realtime clock several may be due at one wake-up);
                # an arrival may make a decision due at once; a decision waiting for its
                # actuation is tried once per step
                tried: set = set()
                while True:
                    due = [(f.arrive_at, i, 0) for i, f in enumerate(fs)
                           if f.phase == "enroute" and now_local >= f.arrive_at - 1e-9]
                    due += [(f.decide_at, i, 1) for i, f in enumerate(fs)
                            if f.phase == "deciding" and i not in tried and now_local >= f.decide_at - 1e-9]
                    if not due:
                        break
                    _, i, decision = min(due)
                    f, m = fs[i], self.members[i]
                    if not decision:
                        f.arrived()
                        if not f.done:
                            self._telemetry(f, m)
                    else:
                        tried.add(i)
                        self._decide(f, m, now_local)
                targets = [next_report, telemetry_at]
                for f in fs:
                    targets += [f.arrive_at, f.decide_at]
                    if f.phase == "deciding":
                        targets.append(f.decide_at - f.waited + lv.actuation_timeout_s)
                if all(f.done for f in fs):
                    break
                nxt = self._next_time(now_local, [x for x in targets if x is not None], launch)
                self._advance(launch + nxt, wake=any(f.phase == "deciding" for f in fs))
            self._finish(fs)
            self.sensors.archive(fi, world, last_report)  # the rest of the flight's requests, for the twin
            if lv.hindsight_demos:
                self._demo(fi, world)
            launch = launch + max(float(f.state.t[0]) for f in fs) + history
            self._advance(launch - history)
        self._advance(self.clock.now() + 5.0)  # let the last messages go out
        return self.summaries

    def _catch_up(self, launch: float, history: float) -> float:
        """Lockstep, between flights: a twin whose clock is ahead (it outlived an earlier
        physical process) would find every actuation stale; start the next flight from its
        time instead (time never goes back for the twin)."""
        if self.lockstep is None or not self._twin_present():
            return launch
        ahead = self.presence.peer_t - (launch - history)
        if ahead > 0:
            self.clock.set(self.clock.now() + ahead)
            self.echo(f"physical: the twin's clock is {ahead:.0f} s ahead (an earlier run): flying from its time")
            return launch + ahead
        return launch

    def _settle_sensing(self, wait_s: float = 10.0) -> None:
        """Wait until every `sensing` report this process has put on the wire has reached its
        own onboard perception (the loop goes through zenoh: without this, whether a zero-delay
        report is seen before a decision at the same instant would be a race)."""
        want = self.sense.count("transmitted_intact")
        deadline = time.monotonic() + wait_s
        while self.sense.received_from("physical") < want and time.monotonic() < deadline:
            time.sleep(0.0002)

    def _flights(self, fi: int, world) -> list[Flight]:
        """Flight ``fi`` of every DBS of the fleet, in one world over the same users."""
        from .fleet import Fleet, Sim

        truth = Batch.stack([View.truth(world)])
        ms = self.members
        fleet = Fleet.of(truth, [m.weights for m in ms], [m.origin for m in ms] if ms[0].origin is not None else None,
                         [m.battery_j for m in ms] if ms[0].battery_j is not None else None)
        sim = Sim(fleet)
        return [Flight(fi, world, np.asarray(m.weights, float), sim=sim, dbs=m.id) for m in ms]

    def _decide(self, f: Flight, m: Member, now_local: float) -> None:
        lv = self.sc.live
        self._settle_sensing()
        if now_local > f.decide_at + 1e-9:
            f.hold_until(now_local)
        act = self._take_actuation(m, f.flight, f.step_no)
        if act is not None:
            f.decide(int(act.next_node), "twin", now_local - float(act.perception_t))
            return
        timed_out = f.waited >= lv.actuation_timeout_s - 1e-9
        # no twin (its liveliness token is not there): nothing to wait for, the onboard
        # controller decides at once; a twin that is there but silent gets the timeout
        no_twin = self._twin_present is not None and not self._twin_present()
        if timed_out or no_twin or not f.home_still_feasible_after(lv.max_step_s):
            # its own perception, from where it flies; it does not know what the others served
            # (live.onboard_view = "truth": the world as it is, perfect knowledge through no link)
            truth = lv.onboard_view == "truth"
            view = m.seen(Batch.stack([View.truth(f.world) if truth else self.perception.view(f.flight)]))
            a = m.onboard.decide(view, f.state)
            f.decide(a, "onboard", 0.0 if truth else now_local - self.perception.newest(f.flight))

    def auth_stats(self) -> dict:
        """The actuation receivers' counts (:meth:`bridge.auth.ActuationRules.stats`), summed over the fleet."""
        per = [m.verifier.stats() for m in self.members]
        return {k: sum(p[k] for p in per) for k in per[0]}

    def _finish(self, fs: list[Flight]) -> dict:
        """A flight's summary (one JSON line in flights.jsonl).  A fleet's adds ``dbs`` (each
        DBS's own summary, its ``dbs`` id in it) and ``twice`` (visits to a cluster another DBS
        had visited before in that flight); ``utility`` and the decision counts are then the
        fleet's sums, and ``decisions`` carry their DBS."""
        s = fs[0].summary()
        if len(fs) > 1:
            per = [dict(f.summary(), dbs=m.id) for f, m in zip(fs, self.members)]
            s = dict(per[0], utility=round(sum(p["utility"] for p in per), 6),
                     **{k: sum(p[k] for p in per) for k in ("twin", "onboard", "overridden")},
                     energy_wh=round(sum(p["energy_wh"] for p in per), 3),
                     duration_s=max(p["duration_s"] for p in per),
                     decisions=[dict(d, dbs=p["dbs"]) for p in per for d in p["decisions"]],
                     nodes=[p["nodes"] for p in per], twice=int(fs[0].sim.flight().twice()[0]), dbs=per)
        s["links"] = {link_id(l): {k: v for k, v in l.stats().items() if isinstance(v, (int, float)) or k == "rejected"}
                      for l in self.links}
        s["plane"] = self.control.plane_stats()  # link control, clock and hello: accepted and refused
        s["auth"] = self.auth_stats()
        self.summaries.append(s)
        with open(self.out / "flights.jsonl", "a") as fh:
            fh.write(json.dumps(s) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self.echo(flight_line(s))
        return s

    def close(self) -> None:
        self.endpoint.close()
