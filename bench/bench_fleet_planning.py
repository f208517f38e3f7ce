"""The planned twin's cost per decision: a fleet's plan afresh vs from the last plan.

Run: ``.venv/bin/python bench/bench_fleet_planning.py [--worlds N]``.  On the first 2, 3 and 4
DBSs of scenarios/fleet4.toml (5 clusters), for each world: the plan at launch, from nothing
(best response over every sequence, :func:`physical.fleet.solve_best_response` with ``flown``),
then, after DBS 0's first hop, the replan from that plan (local moves only), as
``twin --coordinate planned`` does at each decision (docs/learning.md).  Both in this one
process on the same worlds; the table gives each one's median wall time and their ratio, and
checks that the replan never does worse than the plan it starts from.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bridge.cliargs import Parser, first_paragraph
from physical.core import Batch
from physical.fleet import Fleet, solve_best_response
from physical.scenario import load
from physical.world import View, make_world

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--worlds", type=int, default=5, help="worlds per fleet size (default 5)")
    args = ap.parse_args()
    sc = load(ROOT / "scenarios" / "fleet4.toml")
    print(f"{'DBSs':>4} {'afresh (s)':>11} {'from the last plan (s)':>23} {'ratio':>6} {'replan >= start':>15}")
    for n in (2, 3, 4):
        fresh, warm, ok = [], [], True
        for i in range(args.worlds):
            full = Fleet.from_scenario(sc, Batch.stack([View.truth(make_world(sc, sc.scenario.seed + i))]))
            fleet = Fleet(full.truths[:n], full.weights[:n])
            t0 = time.perf_counter()
            plan = solve_best_response(fleet, flown=[()] * n, done=[False] * n)
            fresh.append(time.perf_counter() - t0)
            flown = [plan.sequences[0][:1]] + [()] * (n - 1)
            t0 = time.perf_counter()
            again = solve_best_response(fleet, flown=flown, done=[False] * n, start=plan.sequences)
            warm.append(time.perf_counter() - t0)
            ok &= again.total >= plan.total - 1e-12
        f, w = float(np.median(fresh)), float(np.median(warm))
        print(f"{n:>4} {f:>11.3f} {w:>23.3f} {f / w:>5.1f}x {'yes' if ok else 'NO':>15}", flush=True)


if __name__ == "__main__":
    main()
