"""``physical``: validate a scenario and (with the live system) run the physical world.

Exit codes: 0 success, 2 bad input (one line on stderr naming the file and the key).
"""

from __future__ import annotations

import argparse
import sys

from .scenario import ScenarioError, load


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="physical", description="The physical world of dronetwin: DBS, users, "
                                 "requests, wind field. Validate a scenario with --check.")
    ap.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file (e.g. scenarios/paper.toml)")
    ap.add_argument("--check", action="store_true", help="validate the scenario, print a summary and exit")
    ap.add_argument("--seed", type=int, default=None, help="world realisation to describe with --check")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        sc = load(args.scenario, role="physical")
    except ScenarioError as e:
        print(f"physical: error: {e}", file=sys.stderr)
        return 2
    if args.check:
        print(sc.summary())
        from .world import make_world

        seed = sc.scenario.seed if args.seed is None else args.seed
        w = make_world(sc, seed)
        n = w.requesting()
        print(f"  world seed {seed}: requesting users per cluster {n.tolist()}, "
              f"max wind {w.wind.max_speed():.1f} m/s, "
              f"hover-binding clusters {int((w.transfer_s > 2 * sc.clusters.radius_m / sc.dbs.ground_speed_mps).sum())}")
        print("ok")
        return 0
    print("physical: error: nothing to do; pass --check (the live process is started by the demo)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
