"""The twin's demonstrations store: wall time per ``DemoStore.append`` as it is (flushed and
fsync'd before it counts, so a ``kill -9`` loses nothing stored) and, side by side, with the
fsync replaced by nothing (what durability costs).

The records are real ones: expert flights of `paper.toml` in the twin's record format
(``twin.process.demo_record``'s keys), written to a fresh store in a temporary directory on
the same disk as ``--dir``.  Alternating order over ``--repeat`` rounds so machine drift hits
both; the best round is kept.  Prints the time per append and the ratio.
Run: ``python bench/bench_store.py [--records N] [--dir DIR]``.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from twin import store  # noqa: E402
from bridge.cliargs import Parser, first_paragraph

PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


@contextlib.contextmanager
def fsync(kind: str):
    orig = store.os.fsync
    if kind == "no fsync":
        store.os.fsync = lambda fd: None
    try:
        yield
    finally:
        store.os.fsync = orig


def per_append(records: list[dict], kind: str, tmp: Path) -> float:
    path = tmp / f"{kind.replace(' ', '_')}_{time.monotonic_ns()}.bin"
    s = store.DemoStore(path)
    try:
        with fsync(kind):
            t0 = time.perf_counter()
            for r in records:
                assert s.append(r)
            wall = time.perf_counter() - t0
    finally:
        s.close()
    back = store.DemoStore(path)
    try:
        assert len(back) == len(records)  # everything reads back
    finally:
        back.close()
    return wall / len(records)


def main(argv=None) -> int:
    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--records", type=int, default=200, help="demonstrations appended per round")
    ap.add_argument("--repeat", type=int, default=3, help="rounds, in alternating order")
    ap.add_argument("--dir", default=None, help="where the temporary stores go (default: the system's temporary directory)")
    args = ap.parse_args(argv)
    if args.records < 1 or args.repeat < 1:
        print("bench_store: error: --records and --repeat must be at least 1", file=sys.stderr)
        return 2
    from learning.experts import expert_demos
    from physical.scenario import load

    sc = load(PAPER)
    demos = expert_demos(sc, n=args.records)
    records = [{"dbs": 0, "flight": i, "world_seed": int(d.seed), **d.to_msg()} for i, d in enumerate(demos)]
    kinds = ["fsync", "no fsync"]
    best = {k: float("inf") for k in kinds}
    with tempfile.TemporaryDirectory(dir=args.dir) as t:
        tmp = Path(t)
        for i in range(args.repeat):
            for k in kinds if i % 2 == 0 else kinds[::-1]:
                best[k] = min(best[k], per_append(records, k, tmp))
    size = sum(len(store.msgpack.packb(r, use_bin_type=True)) for r in records) / len(records)
    print(f"{args.records} records of {size / 1024:.1f} KiB on average, best of {args.repeat} rounds:")
    for k in kinds:
        print(f"  {k:9s} {1e3 * best[k]:8.3f} ms per append")
    print(f"  fsync / no fsync: x{best['fsync'] / best['no fsync']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
