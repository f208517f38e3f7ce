"""Exact planner vs plain enumeration at 10 clusters (9,864,100 candidate sequences).

Run: ``.venv/bin/python bench/bench_planner.py [--worlds N] [--plain-worlds M]``.
Both solvers run in this one process on the same worlds; the table gives each one's wall
time, their ratio, and checks they find the same optimum.  Goal: the planner under 1 s.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from physical import core, planner
from physical.scenario import load
from physical.world import View, make_world
from bridge.cliargs import Parser, first_paragraph

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "clusters10.toml"),
                    help="scenario file (default scenarios/clusters10.toml)")
    ap.add_argument("--worlds", type=int, default=20, help="worlds solved by the planner")
    ap.add_argument("--plain-worlds", type=int, default=1, help="worlds also solved by plain enumeration")
    args = ap.parse_args()
    sc = load(args.scenario)
    w = np.asarray(sc.intent.weights)
    C = sc.clusters.count
    print(f"{C} clusters: {planner.count_sequences(C):,} candidate sequences per world")
    rows = []
    for i in range(args.worlds):
        truth = core.Batch.stack([View.truth(make_world(sc, sc.scenario.seed + i))])
        t0 = time.perf_counter()
        p = planner.solve(truth, w)
        tp = time.perf_counter() - t0
        tq = None
        same = ""
        if i < args.plain_worlds:
            t0 = time.perf_counter()
            q = planner.enumerate_all(truth, w)
            tq = time.perf_counter() - t0
            same = "yes" if abs(q.utility - p.utility) < 1e-9 else "NO"
        rows.append((i, p, tp, tq, same))
        print(f"world {i:3d}: planner {tp * 1000:8.1f} ms, {p.expanded:8,d} partial trajectories, utility "
              f"{p.utility:.3f}, plan {p.sequence}" + (f" | plain {tq:7.2f} s, ratio {tq / tp:7.0f}x, same optimum "
                                                        f"{same}" if tq is not None else ""), flush=True)
    tps = np.array([r[2] for r in rows])
    ratios = [r[3] / r[2] for r in rows if r[3] is not None]
    print(f"\nplanner wall time: median {np.median(tps) * 1000:.0f} ms, max {tps.max() * 1000:.0f} ms "
          f"(goal < 1000 ms: {'met' if tps.max() < 1 else 'NOT met'})")
    if ratios:
        print(f"plain enumeration / planner: median {np.median(ratios):.0f}x over {len(ratios)} worlds; "
              f"same optimum on all: {all(r[4] == 'yes' for r in rows if r[3] is not None)}")


if __name__ == "__main__":
    main()
