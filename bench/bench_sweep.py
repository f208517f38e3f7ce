"""Wall time of the quick evaluation (``python -m experiments all --quick``) on one executor
against another, side by side in one run: by default serial, then ``--executor local --jobs
2``, each from an empty run directory, and their ratio.

    .venv/bin/python bench/bench_sweep.py [--what all] [--jobs 2] [--also ray] [--keep DIR]

Each run is a fresh ``python -m experiments`` process (OMP_NUM_THREADS=1, its own run directory,
the same seeds); the bench also checks that the runs' CSVs and numbers.json are byte for byte
the same, and says so.  The quick sweep takes about 6 min serial on two cores.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def outputs(out: Path) -> dict[str, bytes]:
    """Every CSV and numbers.json a run wrote (its figures' data), by path in the run."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.glob("*/*"))
            if p.suffix == ".csv" or p.name == "numbers.json"}


def run(what: list[str], out: Path, executor: list[str]) -> float:
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "experiments", *what, "--quick", "--out", str(out), *executor], cwd=ROOT,
                       env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       text=True)
    wall = time.monotonic() - t0
    if p.returncode != 0:
        sys.exit(f"bench_sweep: {' '.join(executor)} failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
    return wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench/bench_sweep.py", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--what", default="all", help="the figures to run (as python -m experiments takes them; "
                                                  "comma-separated; default all)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes of the local executor (default 2)")
    ap.add_argument("--also", choices=["ray"], default=None, help="also time --executor ray (a new local cluster)")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the run directories under DIR")
    args = ap.parse_args(argv)
    what = args.what.split(",")
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    runs = {"serial": ["--executor", "serial"], f"local --jobs {args.jobs}": ["--executor", "local", "--jobs",
                                                                             str(args.jobs)]}
    if args.also == "ray":
        runs["ray"] = ["--executor", "ray"]
    walls, data = {}, {}
    try:
        for name, ex in runs.items():
            out = base / name.split()[0]
            shutil.rmtree(out, ignore_errors=True)
            print(f"{name}: running {' '.join(what)} --quick ...", flush=True)
            walls[name] = run(what, out, ex)
            data[name] = outputs(out)
            print(f"{name}: {walls[name]:.1f} s", flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)
    from experiments.executor import cores

    print(f"\nquick sweep ({' '.join(what)}) on {cores()} cores")
    print(f"{'executor':<18}{'wall s':>10}{'serial / it':>14}")
    for name, w in walls.items():
        print(f"{name:<18}{w:>10.1f}{walls['serial'] / w:>14.2f}")
    same = all(d == data["serial"] for d in data.values())
    print(f"outputs ({len(data['serial'])} CSV and numbers.json files): "
          + ("byte-identical on every executor" if same else "DIFFER between executors"))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
