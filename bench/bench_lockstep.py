"""Live lockstep flights: wall time per flight in a short and a long run, with every
per-step counter read (the lockstep barrier's, and the DBS's wait for its own `sensing`
reports) done by ``FaultyLink.count`` and, side by side, by the whole ``FaultyLink.stats()``
as before (which copies the delay and age sample windows and takes their quantiles: the
windows fill up as a run goes on, so every step of a long run got slower).

Both ways fly the same worlds (greedy onboard controller, no twin, `paper.toml`) through
zenoh on loopback, after one warm-up run (imports, first zenoh session), in alternating order
over ``--repeat`` rounds so machine drift hits both; the best of the rounds is kept.  Prints
the wall time per flight and the ratios.  Run: ``python bench/bench_lockstep.py [--flights N]``.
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

from bridge.link import FaultyLink  # noqa: E402
from bridge.cliargs import Parser, first_paragraph

PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


@contextlib.contextmanager
def counter_read(kind: str):
    """``count()``: as the code is; ``stats()``: every counter read goes through ``stats()``."""
    orig = FaultyLink.count
    if kind == "stats()":
        FaultyLink.count = lambda self, name: int(self.stats()[name])
    try:
        yield
    finally:
        FaultyLink.count = orig


def per_flight(n: int, kind: str, tmp: Path) -> float:
    from experiments.harness import run_live

    with counter_read(kind):
        t0 = time.monotonic()
        r = run_live(PAPER, tmp / f"{kind}{n}", n)
        wall = time.monotonic() - t0
    assert len(r.summaries) == n
    return wall / n


def main(argv=None) -> int:
    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--flights", type=int, default=80, help="flights of the long run (the short one flies 5)")
    ap.add_argument("--repeat", type=int, default=2, help="rounds, in alternating order")
    args = ap.parse_args(argv)
    if args.flights < 6 or args.repeat < 1:
        print("bench_lockstep: error: --flights must be at least 6 and --repeat at least 1", file=sys.stderr)
        return 2
    os.environ.setdefault("DRONETWIN_KEY", "hex:" + "5a" * 32)
    kinds = ("count()", "stats()")
    res: dict = {}
    with tempfile.TemporaryDirectory() as d:
        per_flight(2, "count()", Path(d))  # warm-up: imports, the first zenoh session
        for r in range(args.repeat):
            for n in (5, args.flights):
                for kind in (kinds if r % 2 == 0 else kinds[::-1]):
                    t = per_flight(n, kind, Path(d))
                    res[(kind, n)] = min(t, res.get((kind, n), float("inf")))
                    print(f"round {r + 1}: {kind:8s} {n:4d} flights: {t:.3f} s per flight", flush=True)
    long_ = args.flights
    for kind in kinds:
        print(f"{kind}: {res[(kind, 5)]:.3f} s per flight in 5 flights, {res[(kind, long_)]:.3f} in {long_} "
              f"(long / short x{res[(kind, long_)] / res[(kind, 5)]:.2f})")
    print(f"stats() / count() per flight: short run x{res[('stats()', 5)] / res[('count()', 5)]:.2f}, "
          f"long run x{res[('stats()', long_)] / res[('count()', long_)]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
