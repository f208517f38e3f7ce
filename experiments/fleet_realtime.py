"""The planned twin in realtime against the same twin in lockstep, on the same worlds.

``python -m experiments.fleet_realtime --run results/medium_fleet [--sizes 2,3] [--seed 0]
[--flights 10] [--out DIR] [--time-scale X]``

A fleet run (``python -m experiments fleet``) flies its planned twin (``twin_planned``) in
lockstep: each DBS waits at a decision until the twin has made the fleet's whole plan.  Here,
for each fleet size, the first ``--flights`` worlds of that run's seed are flown again through
the live system with the realtime clock, as two processes on a loopback port: the physical
process (``physical --clock realtime --historical 0``, the run's own scenario file for that
method, each DBS's onboard PPO on the delayed view as its fallback, as in the run) beside the
twin (``twin --clock realtime --coordinate planned``) restored from the run's trained learners
(the same checkpoints the lockstep flights restored; no more training).  A DBS waits for an
answer at most ``live.actuation_timeout_s``, then decides onboard.

Reported per size, paired on the same worlds (bootstrap over them): the fleet's utility in
realtime over lockstep's and over the joint plan's, lockstep's over the joint plan's, and the
realtime decisions answered by the twin / onboard.  Writes ``OUT/realtime.json`` (default
``RUN/fleet_realtime``; ``--kept`` compares the flights an earlier invocation left there without
flying); bad input exits 2 with one line naming the file.  SIGTERM or Ctrl-C stops the flights
with both processes (exit 143 / 130).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from bridge.cliargs import Parser, first_paragraph, positive_int

from .output import Stopped, UsageError, ensure_key, free_port, log, stop_on_signals
from .stats import fmt_ci, paired_ratio


def paths(run: Path, n: int, seed: int) -> dict:
    """The run's files this size and seed fly from; UsageError naming the first one missing."""
    live = run / "live" / "fleet" / f"n{n}" / f"s{seed}" / "twin_planned"
    got = {"scenario": live / "scenario.toml", "twin": run / "models" / f"fleet_twin_s{seed}",
           "onboard": [run / "models" / (f"ppo_fleet_delayed_s{seed}" + (f"_dbs{d}" if d else "")) / "policy.pt"
                       for d in range(n)]}
    for p in [got["scenario"], got["twin"] / "meta.json", *got["onboard"]]:
        if not p.is_file():
            raise UsageError(f"{p}: not found (a fleet run of {n} DBSs, seed {seed}, made by "
                             f"`python -m experiments fleet`)")
    from physical.scenario import ScenarioError, load

    try:  # a run's scenario files extend those of the checkout that made it
        load(got["scenario"])
    except ScenarioError as e:
        raise UsageError(str(e)) from None
    return got


def lockstep(flights_csv: Path, n: int, seed: int, k: int) -> dict:
    """The run's fleet utility per flight of the lockstep planned twin and of the joint plan, and
    their worlds, for its first ``k`` flights of size ``n`` and ``seed``."""
    out: dict = {"twin_planned": {}, "joint": {}}
    with open(flights_csv, newline="") as f:
        for row in csv.DictReader(f):
            if int(row["fleet_size"]) == n and int(row["seed"]) == seed and row["method"] in out:
                out[row["method"]][int(row["world_seed"])] = float(row["fleet_utility"])
    worlds = sorted(out["twin_planned"])[:k]
    return {"worlds": worlds, **{m: [v[w] for w in worlds] for m, v in out.items()}}


def fly(run: Path, n: int, seed: int, flights: int, out: Path, time_scale: float | None) -> list[dict]:
    """The realtime flights of ``n`` DBSs: the physical process and the restored twin, live;
    -> the physical process's flight lines (``flights.jsonl``)."""
    from physical.scenario import load

    from .harness import TwinOptions, _twin_state

    p = paths(run, n, seed)
    d = out / f"n{n}"
    state = d / "twin"
    for sub in (state, d / "physical"):
        shutil.rmtree(sub, ignore_errors=True)
    state.mkdir(parents=True)
    meta = json.loads((p["twin"] / "meta.json").read_text())  # the trained learners: their state, their epochs
    _twin_state(state, TwinOptions(restore_fleet=Path(meta["state"])), load(p["scenario"]))
    epochs = int(meta["epochs"])
    ensure_key()
    port = free_port()
    scale = [] if time_scale is None else ["--time-scale", str(time_scale)]
    twin = [sys.executable, "-m", "twin.cli", "--scenario", str(p["scenario"]), "--state", str(state),
            "--connect", f"tcp/127.0.0.1:{port}", "--clock", "realtime", "--coordinate", "planned",
            "--warmup-epochs", "0", "--max-epochs", str(epochs), "--min-demos", "1", "--steps-per-epoch", "200",
            "--train-worlds", "16", "--seed", str(seed), *scale]
    phys = [sys.executable, "-m", "physical.cli", "--scenario", str(p["scenario"]), "--listen",
            f"tcp/127.0.0.1:{port}", "--out", str(d / "physical"), "--flights", str(flights), "--historical", "0",
            "--wait-twin", "60", "--clock", "realtime", *[a for o in p["onboard"] for a in ("--onboard", str(o))],
            *scale]
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    with open(d / "twin.log", "w") as tl, open(d / "physical.log", "w") as pl:
        tw = subprocess.Popen(twin, stdout=tl, stderr=subprocess.STDOUT, env=env)
        try:
            r = subprocess.run(phys, stdout=pl, stderr=subprocess.STDOUT, env=env)
        finally:
            time.sleep(1.0)
            tw.send_signal(signal.SIGINT)
            try:
                tw.wait(timeout=60)
            except subprocess.TimeoutExpired:
                tw.kill()
    if r.returncode != 0:
        raise RuntimeError(f"physical exited {r.returncode}: see {d / 'physical.log'}")
    return [json.loads(line) for line in (d / "physical" / "flights.jsonl").read_text().splitlines() if line.strip()]


def main(argv=None) -> int:
    ap = Parser(prog="python -m experiments.fleet_realtime", description=first_paragraph(__doc__))
    ap.add_argument("--run", required=True, metavar="DIR", help="a fleet run directory (python -m experiments fleet)")
    ap.add_argument("--sizes", default="2,3", help="fleet sizes (default 2,3)")
    ap.add_argument("--seed", type=int, default=0, help="the run's training seed whose learners and worlds fly "
                    "(default 0)")
    ap.add_argument("--flights", type=positive_int, default=10, help="flights per size (default 10)")
    ap.add_argument("--out", metavar="DIR", help="output directory (default RUN/fleet_realtime)")
    ap.add_argument("--time-scale", type=float, help="scenario seconds per wall second (default: the scenario's)")
    ap.add_argument("--kept", action="store_true", help="fly nothing: compare the realtime flights an earlier "
                    "invocation left in OUT (e.g. one made before the fleet run had finished)")
    args = ap.parse_args(argv)
    run = Path(args.run)
    out = Path(args.out) if args.out else run / "fleet_realtime"
    try:
        sizes = [int(x) for x in args.sizes.split(",")]
        if min(sizes) < 2:
            raise ValueError
    except ValueError:
        ap.error(f"--sizes: fleet sizes of 2 or more, comma-separated, not {args.sizes!r}")
    from .common import allow_scenarios_under

    allow_scenarios_under(run)  # the run's scenario files extend one another
    try:
        for n in sizes:
            paths(run, n, args.seed)
    except UsageError as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    stop_on_signals()  # SIGTERM / SIGINT unwind through fly()'s finally: no process of it is left running
    flown = {}
    try:
        for n in sizes:
            kept = out / f"n{n}" / "physical" / "flights.jsonl"
            if args.kept:
                if not kept.is_file():
                    print(f"{ap.prog}: error: {kept}: not found (--kept reads the flights of an earlier run)",
                          file=sys.stderr)
                    return 2
                flown[n] = [json.loads(x) for x in kept.read_text().splitlines() if x.strip()]
                continue
            log(f"fleet_realtime: {n} DBSs, {args.flights} flights in realtime")
            flown[n] = fly(run, n, args.seed, args.flights, out, args.time_scale)
    except Stopped as e:
        return e.exit_code
    if not (run / "fleet" / "flights.csv").is_file():  # the run is still going: its flights.csv comes at its end
        print(f"{ap.prog}: error: {run / 'fleet' / 'flights.csv'}: not found (the fleet run has not finished); "
              f"the realtime flights are in {out}", file=sys.stderr)
        return 2
    rows = {}
    for n, lines in flown.items():
        ls = lockstep(run / "fleet" / "flights.csv", n, args.seed, len(lines))
        if [int(f["world_seed"]) for f in lines] != ls["worlds"]:
            raise RuntimeError(f"{n} DBSs: the realtime flights flew other worlds than the lockstep ones")
        rt = [float(f["utility"]) for f in lines]
        src: dict = {}
        for f in lines:
            for dec in f["decisions"]:
                src[dec["source"]] = src.get(dec["source"], 0) + 1
        rows[str(n)] = {"worlds": ls["worlds"], "realtime": rt, "lockstep": ls["twin_planned"], "joint": ls["joint"],
                        "realtime_over_lockstep": paired_ratio(rt, ls["twin_planned"]),
                        "realtime_over_joint": paired_ratio(rt, ls["joint"]),
                        "lockstep_over_joint": paired_ratio(ls["twin_planned"], ls["joint"]), "sources": src,
                        "longest_wait_s": max((float(dec["waited"]) for f in lines for dec in f["decisions"]),
                                              default=0.0)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "realtime.json").write_text(json.dumps({"run": str(run), "seed": args.seed, "rows": rows}, indent=1))
    print(f"{'DBSs':>4} {'flights':>7} {'realtime / lockstep':>22} {'realtime / joint':>22} {'lockstep / joint':>22}"
          f"  decisions (source: count), longest wait")
    for n, r in rows.items():
        print(f"{n:>4} {len(r['worlds']):>7} {fmt_ci(r['realtime_over_lockstep']):>22} "
              f"{fmt_ci(r['realtime_over_joint']):>22} {fmt_ci(r['lockstep_over_joint']):>22}  "
              f"{json.dumps(r['sources'])}, {r['longest_wait_s']:.1f} s")
    print(f"wrote {out / 'realtime.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
