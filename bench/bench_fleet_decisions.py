"""The planned twin's decision path against fleet size: the fleet's plan at every decision, as
the realtime twin makes it, for 1, 2, 4, 8 and 16 simulated DBSs; and what each way of planning
a decision keeps of the joint plan.

Run: ``.venv/bin/python bench/bench_fleet_decisions.py [--flights N] [--sizes 1,2,4,8,16]
[--worlds N] [--quality-sizes 2,3,4]`` (about 15 min).  Each fleet flies scenarios/fleet4.toml's
worlds (5 clusters, 20 km square): the DBSs start spread evenly along the area's edge (four: at
the corners), with weights drawn from a fixed seed.  The flights are flown event by event
(:class:`physical.fleet.Sim`, on the truth) and every decision is answered by the twin's
planner as ``twin --coordinate planned --clock realtime`` calls it
(:meth:`twin.coordinator.Coordinator.planned`): one DBS's exact plan (``Planner.solo_hop``), or
the fleet's plan with the realtime deadline (``Planner.next_hop``, ``deadline=``
:data:`twin.coordinator.PLAN_SHARE` of the actuation timeout over the time scale, ``late=``
:data:`~twin.coordinator.ANSWER_SHARE` of it).

The first table: the twin answers one decision at a time (its serving loop); a decision arrives
at its scenario time over ``live.time_scale`` and waits for those before it (at a launch every
DBS decides at once).  Between decisions the loop makes its plan ahead (``ahead`` rows,
:meth:`twin.fleet.Planner.step_ahead`, until the soonest arrival it sent a DBS to) or idles
(``at once``); idle time is skipped.  Per size: the decisions, the p50 / p99 / max answer time
(wait and plan), CPU per decision (the steps ahead included), the plans cut at their deadline,
the decisions answered from the plan of the same instant (``shared``), from a plan made ahead
to its end (``ready``) or from their start with no time to search (``start``), the answers later than the actuation timeout (the DBS would have
decided onboard), and, up to ``--full-upto`` DBSs, the fleet's utility over the same flights
planned without a deadline.  Only the plan is timed: the mirror's view and the signing around
it cost the same at any size.  Wall times depend on the machine and its load.

The second table (:func:`quality_table`, deterministic): each way of planning of
:data:`PLANNERS` over the joint plan, paired on the same worlds.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bridge.cliargs import Parser, first_paragraph

ROOT = Path(__file__).resolve().parent.parent


def origins(n: int, side: float) -> list:
    """``n`` points spread evenly along the square's edge, from a corner (four: the corners)."""
    out = []
    for i in range(n):
        s = 4.0 * side * i / n  # distance along the edge, counter-clockwise from (0, 0)
        edge, f = int(s // side), s % side
        out.append([(f, 0.0), (side, f), (side - f, side), (0.0, side - f)][edge])
    return [list(map(float, p)) for p in out]


class Clock:
    """Wall seconds since a flight's start, with the time in which nothing runs skipped (the
    decisions' arrivals are on the scenario clock over the time scale)."""

    def __init__(self):
        self.t0, self.skipped = time.perf_counter(), 0.0

    def now(self) -> float:
        return time.perf_counter() - self.t0 + self.skipped

    def wait(self, until: float, planner, ahead: bool, due: float) -> None:
        """Until ``until``: the twin's serving loop, idle, makes its plan ahead one step at a time
        (``ahead``) while no DBS is ``due`` (its soonest arrival, on this clock) before a step
        would be done; once it has nothing to do, the time is skipped."""
        while self.now() < until:
            if not (ahead and planner.step_ahead(until=time.monotonic() + due - self.now())):
                self.skipped += max(until - self.now(), 0.0)
                return


def fly(sc, n: int, world: int, weights: list, deadline_share: float | None, ahead: bool = True,
        planner=None) -> tuple[list, float]:
    """One flight of ``n`` DBSs, every decision planned by the twin (``deadline_share``: of the
    actuation timeout, as the realtime twin, with its plan made ahead if ``ahead``; None: no
    deadline, as the lockstep twin; ``planner``: the twin's, kept from flight to flight, the
    flight's number ``world``); -> per decision (answer time, CPU since the last answer, cut,
    shared, ready, from the start: see :meth:`twin.fleet.Planner.next_hop`), and the fleet's
    utility (the sum of each DBS's own)."""
    from physical.core import evaluate_targets
    from physical.fleet import Sim
    from twin.coordinator import ANSWER_SHARE
    from twin.fleet import Planner

    view, members, fleet = world_fleet(sc, n, world, weights)
    planner = Planner(members, view.n_clusters) if planner is None else planner
    sim, scale = Sim(fleet, [0]), float(sc.live.time_scale)
    budget = None if deadline_share is None else deadline_share * float(sc.live.actuation_timeout_s) / scale
    answer = ANSWER_SHARE * float(sc.live.actuation_timeout_s) / scale
    out, clock, cpu0 = [], Clock(), time.process_time()
    while True:
        who, live = sim.pending()
        if not live[0]:
            return out, float(sim.flight().utilities(fleet).sum())
        d = int(who[0])
        st = sim.state(d, [0])
        flown, done = sim.under_way(d)
        arrive = float(st.t[0]) / scale
        # the twin steps ahead only until the soonest arrival it sent a DBS to (one already past,
        # a DBS at its cluster, stops it: it may decide at any moment): on the way, or the last
        due = min([float(sim.arrive[m, 0]) if sim.going[m, 0] else
                   max([ta for (o, _, ta, _) in sim.visits[0] if o == m], default=0.0)
                   for m in range(n) if not sim.states[m].done[0] or m == d]) / scale
        clock.wait(arrive, planner, ahead and budget is not None, due)
        cut0, shared0, ready0, start0 = planner.cut, planner.shared, planner.ready, planner.unsearched
        if n == 1:
            a = planner.solo_hop(view, weights[0], st)
        else:
            dl = None if budget is None else time.monotonic() + max(arrive + budget - clock.now(), 0.0)
            late = None if budget is None else time.monotonic() + arrive + answer - clock.now()
            a = planner.next_hop(view, world, d, weights, flown, done, deadline=dl, t=float(st.t[0]), late=late)
        cpu = time.process_time()
        out.append((clock.now() - arrive, cpu - cpu0, planner.cut > cut0, planner.shared > shared0,
                    planner.ready > ready0, planner.unsearched > start0))
        cpu0 = cpu
        tg = evaluate_targets(fleet.truths[d], st)
        sim.decide(d, [0], [a], tg)


PLANNERS = ("cut, as before", "cut", "cut, planned ahead", "no deadline", "no deadline, inferred intents")
"""How the twin plans each decision, beside the joint plan: with no time to plan (the realtime
twin when the deadline has passed: the deciding DBS's own best response only) from the flight's
last plan if the same DBSs are done, else afresh (the rule before the launch plan and the whole
start); from a whole plan (:meth:`twin.fleet.Planner.whole_start`); the same with the plan made
ahead to its end between decisions (:meth:`~twin.fleet.Planner.step_ahead`, as if the DBSs flew
long enough); without a deadline (the lockstep twin); and the same on the intents the twin
infers (:func:`twin.fleet.fit_intent` on 32 of each DBS's own optimal flights from its origin)
instead of the true ones."""


def world_fleet(sc, n: int, world: int, weights: list):
    from physical.core import Batch
    from physical.fleet import Fleet
    from physical.world import View, make_world

    view = Batch.stack([View.truth(make_world(sc, sc.scenario.seed + world))])
    members = [(o, None) for o in origins(n, float(sc.area.size_m))]
    return view, members, Fleet.of(view, np.stack(weights), [m[0] for m in members])


def inferred(sc, n: int, weights: list) -> list:
    """Each DBS's intent as the twin infers it from 32 of its own optimal flights (its origin,
    its true weights; the demonstration worlds, not the flown ones)."""
    from learning.experts import expert_demos
    from twin.fleet import fit_intent

    return [fit_intent(expert_demos(sc.with_overrides(weights=list(map(float, w)), area={"origin_m": o}), n=32),
                       len(w)) for w, o in zip(weights, origins(n, float(sc.area.size_m)))]


def quality(sc, n: int, world: int, weights: list, how: str, plan_weights: list | None = None) -> float:
    """The fleet's utility (the sum of each DBS's own, under its true weights) when the twin plans
    each decision ``how`` (one of :data:`PLANNERS`, or "joint plan": the fleet's plan made at the
    launch, coordinate-wise best response, :func:`physical.fleet.solve_best_response`), on the
    truth, with ``plan_weights`` (default the true ones); deterministic."""
    import math

    from physical.fleet import Plans, fly, solve_best_response
    from twin.fleet import Planner, fly_planned

    view, members, fleet = world_fleet(sc, n, world, weights)
    if how == "joint plan":
        return float(fly(fleet, [Plans([s]) for s in solve_best_response(fleet).sequences]).utilities(fleet).sum())
    planner = Planner(members, view.n_clusters)
    if how == "cut, as before":
        def before(fleet, flight, flown, done):
            f, last, was_done, _ = planner._last
            return last if f == flight and was_done == tuple(done) else None
        planner.whole_start = before
    return float(fly_planned(fleet, planner, list(weights if plan_weights is None else plan_weights),
                             deadline=None if how.startswith("no deadline") else -math.inf,
                             ahead=how == "cut, planned ahead").utilities(fleet).sum())


def quality_table(sc, sizes, worlds: int) -> None:
    """Each planner's fleet utility over the joint plan's, paired on the same worlds, with a
    bootstrap interval over them."""
    from experiments.stats import paired_ratio

    print(f"\nplan quality: the fleet's utility over the joint plan's (best response at the launch), {worlds} worlds "
          f"per size, on the truth (mean [95% interval])")
    print(f"{'DBSs':>4} " + " ".join(f"{h:>30}" for h in PLANNERS))
    for n in sizes:
        rng = np.random.default_rng(100 + n)
        got = {h: [] for h in ("joint plan",) + PLANNERS}
        for w in range(worlds):
            weights = [rng.uniform(0.1, 1.0, 5) for _ in range(n)]
            guess = inferred(sc, n, weights)
            for h in got:
                got[h].append(quality(sc, n, w, weights, h, guess if h.endswith("inferred intents") else None))
        cells = [paired_ratio(got[h], got["joint plan"]) for h in PLANNERS]
        print(f"{n:>4} " + " ".join(f"{'%.3f [%.3f, %.3f]' % c:>30}" for c in cells), flush=True)


def main() -> None:
    import torch

    from physical.scenario import load
    from twin.coordinator import PLAN_SHARE
    from twin.fleet import Planner

    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--flights", type=int, default=3, help="flights per fleet size (default 3)")
    ap.add_argument("--sizes", default="1,2,4,8,16", help="fleet sizes (default 1,2,4,8,16)")
    ap.add_argument("--worlds", type=int, default=12, help="worlds per size for the plan quality table (default 12)")
    ap.add_argument("--quality-sizes", default="2,3,4", help="fleet sizes of the plan quality table (default 2,3,4)")
    ap.add_argument("--full-upto", type=int, default=4, help="also fly the same flights without a deadline (the "
                    "lockstep twin's full plans) up to this fleet size, for the utility's ratio (default 4)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = load(ROOT / "scenarios" / "fleet4.toml")
    timeout = float(sc.live.actuation_timeout_s) / float(sc.live.time_scale)
    print(f"realtime: time scale {sc.live.time_scale:g}, actuation timeout {timeout * 1e3:.0f} ms of wall time, "
          f"plan deadline {PLAN_SHARE * timeout * 1e3:.0f} ms after the decision; {args.flights} flights per size")
    print(f"{'DBSs':>4} {'plan':>8} {'decisions':>9} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'CPU ms':>7} "
          f"{'cut':>5} {'shared':>6} {'ready':>5} {'start':>5} {'late':>5}  utility / no deadline")
    for n in (int(x) for x in args.sizes.split(",")):
        for ahead in ((False,) if n == 1 else (False, True)):
            rng = np.random.default_rng(n)
            rows, ratio = [], []
            planner = Planner([(o, None) for o in origins(n, float(sc.area.size_m))], sc.clusters.count)  # one twin
            for f in range(args.flights):
                weights = [rng.uniform(0.1, 1.0, 5) for _ in range(n)]
                dec, u = fly(sc, n, f, weights, PLAN_SHARE, ahead, planner)
                rows += dec
                if n <= args.full_upto:
                    ratio.append(u / fly(sc, n, f, weights, None)[1])
            a = np.array([r[0] for r in rows])
            print(f"{n:>4} {'ahead' if ahead else 'at once':>8} {len(a):>9} {np.median(a) * 1e3:>7.1f} "
                  f"{np.percentile(a, 99) * 1e3:>7.1f} {a.max() * 1e3:>7.1f} {np.mean([r[1] for r in rows]) * 1e3:>7.1f} "
                  f"{sum(r[2] for r in rows):>5} {sum(r[3] for r in rows):>6} {sum(r[4] for r in rows):>5} {sum(r[5] for r in rows):>5} {int((a > timeout).sum()):>5}  "
                  + (f"{np.mean(ratio):.3f} [{min(ratio):.3f}, {max(ratio):.3f}]" if ratio else ""), flush=True)

    quality_table(sc, [int(x) for x in args.quality_sizes.split(",")], args.worlds)


if __name__ == "__main__":
    main()
