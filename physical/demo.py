"""The main job until the live system runs: solve the paper scenario and compare baselines.

``python -m physical.demo --scenario scenarios/paper.toml`` draws world realisations, plans
each with the exact planner (perfect knowledge, the paper's brute force), flies greedy and
random baselines, and the planner replanning on a perception delayed by the scenario's
default sensing delay, then prints a table and a summary.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from bridge.cliargs import Parser, first_paragraph, positive_int

from .core import Batch, State, step, utility_of
from .planner import solve
from .policies import greedy, make_random, rollout
from .scenario import load_or_exit
from .world import View, make_world


def seen_at(world, info=None, wind_noise=0.0, time_noise=0.0, forecast=None, seed=0):
    """What a perceiver holds of ``world`` for a decision at flight-local time ``t``, as a
    function of ``t`` returning a Batch of one world: a snapshot of the reports made by the
    information time ``info(t)`` (default ``t``: fresh reports), optionally with value noise
    (drawn anew at each call, from one stream seeded ``seed``) and a ``forecast`` (a
    :class:`physical.forecast.Pattern`) of the requests not yet announced.  The view at each
    decision uses only what is known then (a snapshot, not a view that learns as a plan on it
    unfolds)."""
    from dataclasses import replace

    rng = np.random.default_rng(seed)

    def view(t: float) -> Batch:
        v = View.snapshot(world, float(t) if info is None else float(info(float(t))), wind_noise, time_noise, rng)
        return Batch.stack([v if forecast is None else replace(v, forecast=forecast)])

    return view


def replan(world, weights, info=None, wind_noise=0.0, time_noise=0.0, forecast=None, seed=0) -> float:
    """The exact planner replanning at every hop (receding horizon) on what a perceiver holds at
    each decision (:func:`seen_at`), flown in the truth."""
    truth = Batch.stack([View.truth(world)])
    st = State.start([0], world.n_clusters)
    view_at = seen_at(world, info, wind_noise, time_noise, forecast, seed)
    while not st.done[0]:
        plan = solve(view_at(float(st.t[0])), weights, b=0, start=st)
        a = plan.sequence[0] + 1 if plan.sequence else 0
        st, _, _ = step(truth, st, np.array([a]))
    return float(utility_of(truth, weights, st)[0])


def replan_delayed(world, weights, delay_s, wind_noise=0.0, time_noise=0.0, seed=0) -> float:
    """:func:`replan` on a perception ``delay_s`` old (optionally noisy)."""
    return replan(world, weights, lambda t: t - delay_s, wind_noise, time_noise, seed=seed)


def replan_through(sc, world, weights, link: str, forecast=None, wind_noise=0.0, time_noise=0.0, seed=0) -> float:
    """:func:`replan` on what link ``link`` of the scenario holds at each decision (its delay and
    contact windows, reports every ``live.report_interval_s``: :class:`physical.perception.Schedule`),
    with a ``forecast`` pattern and value noise if given."""
    return replan(world, weights, link_info(sc, link), wind_noise, time_noise, forecast, seed)


def link_info(sc, link: str):
    """The information time of what link ``link`` of the scenario holds for a decision at ``t``
    (its delay and contact windows, reports every ``live.report_interval_s``:
    :class:`physical.perception.Schedule`), as a function of ``t``."""
    from .perception import Schedule

    sched = Schedule.of_link(sc, link)
    return lambda t: float(sched.info(np.array([t]))[0])


def main(argv=None) -> int:
    ap = Parser(prog="python -m physical.demo", description=first_paragraph(__doc__))
    ap.add_argument("--scenario", default="scenarios/paper.toml", metavar="FILE",
                    help="scenario file (default scenarios/paper.toml)")
    ap.add_argument("--worlds", type=positive_int, default=50, metavar="N", help="world realisations (default 50)")
    args = ap.parse_args(argv)
    sc = load_or_exit("demo", args.scenario)
    print(sc.summary())
    w = np.asarray(sc.intent.weights)
    t0 = time.time()
    worlds = [make_world(sc, sc.scenario.seed + i) for i in range(args.worlds)]
    truth = Batch.stack([View.truth(x) for x in worlds])
    plans = [solve(truth, w, b=i) for i in range(len(worlds))]
    g, _ = rollout(truth, greedy)
    r, _ = rollout(truth, make_random(np.random.default_rng(0)))
    d = sc.sensing_delay_s
    delayed = [replan_delayed(x, w, d) for x in worlds]
    print(f"\n{'world':>5} {'plan':<16} {'planner':>8} {'greedy':>7} {'random':>7} {'delayed':>8} {'energy Wh':>9} {'min':>5}")
    for i, p in enumerate(plans[:10]):
        print(f"{worlds[i].seed:>5} {str(p.sequence):<16} {p.utility:8.3f} {utility_of(truth, w, g)[i]:7.3f} "
              f"{utility_of(truth, w, r)[i]:7.3f} {delayed[i]:8.3f} {p.energy_j / 3600:9.1f} {p.duration_s / 60:5.1f}")
    pu = np.mean([p.utility for p in plans])
    print(f"\nsummary over {len(worlds)} worlds ({time.time() - t0:.1f} s): mean normalised utility "
          f"planner {pu:.3f}, greedy {utility_of(truth, w, g).mean():.3f}, random {utility_of(truth, w, r).mean():.3f}, "
          f"planner on {d:g} s old perception {np.mean(delayed):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
