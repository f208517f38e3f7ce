"""Live lockstep flights: per-flight wall time in a short and a long run, with the barrier
reading one counter per link (``FaultyLink.count``) and, side by side, with it reading the
whole ``FaultyLink.stats()`` (which copies the delay and age sample windows and takes their
quantiles: the windows fill up as a run goes on, so every step of a long run got slower).

Both ways fly the same worlds (greedy onboard controller, no twin, `paper.toml`) through two
zenoh sessions on loopback, interleaved short/long so machine drift hits both.  Prints the wall
time per flight and the ratios.  Run: ``python bench/bench_lockstep.py [--flights N]``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bridge import lockstep  # noqa: E402


def _stats_read(links):
    return {k: int(l.stats()["transmitted_distinct"]) for k, l in links.items()}


@contextlib.contextmanager
def barrier_read(kind: str):
    orig = lockstep.transmitted
    if kind == "stats()":
        lockstep.transmitted = _stats_read
    try:
        yield
    finally:
        lockstep.transmitted = orig


def per_flight(n: int, kind: str, tmp: Path) -> float:
    from experiments.harness import run_live

    with barrier_read(kind):
        t0 = time.monotonic()
        r = run_live(Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml", tmp / f"{kind}{n}", n)
        wall = time.monotonic() - t0
    assert len(r.summaries) == n
    return wall / n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=80, help="flights of the long run (the short one flies 5)")
    args = ap.parse_args(argv)
    if args.flights < 6:
        print("bench_lockstep: error: --flights must be at least 6", file=sys.stderr)
        return 2
    os.environ.setdefault("DRONETWIN_KEY", "hex:" + "5a" * 32)
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for n in (5, args.flights):
            for kind in ("count()", "stats()"):
                res[(kind, n)] = per_flight(n, kind, Path(d))
                print(f"{kind:8s} {n:4d} flights: {res[(kind, n)]:.3f} s per flight", flush=True)
    long_ = args.flights
    for kind in ("count()", "stats()"):
        print(f"{kind}: long / short run per flight x{res[(kind, long_)] / res[(kind, 5)]:.2f}")
    print(f"stats() / count() per flight: short x{res[('stats()', 5)] / res[('count()', 5)]:.2f}, "
          f"long x{res[('stats()', long_)] / res[('count()', long_)]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
