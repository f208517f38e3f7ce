"""Delay matters: the DBS on its onboard policy with its delayed `sensing` perception, against
the DBS following the twin, on the same worlds, both through the live system in lockstep.

``python -m experiments.delay_matters --onboard PPO/policy.pt [--flights 50]``

Run A: the physical process alone (no twin): every decision is the onboard policy's, on what
came over the `sensing` link (the scenario's delay). Run B: the same worlds with the twin
process, which learns from the DBS's demonstrations and actuates over `air`. The report is
the paired difference of per-flight utilities with a 95% interval, in
``OUT/report.md``; both flight logs stay in ``OUT/`` (the twin's output in ``OUT/twin.log``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bridge.cliargs import Parser, first_paragraph, nonneg_int, positive_float, positive_int

from .live import DEMO, free_port, start


def paired(a: list[dict], b: list[dict]) -> dict:
    n = min(len(a), len(b))
    if [f["world_seed"] for f in a[:n]] != [f["world_seed"] for f in b[:n]]:
        raise ValueError("the two runs did not fly the same worlds")
    ua = np.array([f["utility"] for f in a[:n]])
    ub = np.array([f["utility"] for f in b[:n]])
    d = ub - ua
    return {"flights": n, "onboard": float(ua.mean()), "twin": float(ub.mean()), "diff": float(d.mean()),
            "ci95": float(1.96 * d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
            "twin_decisions": sum(f["twin"] for f in b[:n]), "onboard_decisions_with_twin": sum(f["onboard"] for f in b[:n])}


def main(argv=None) -> int:
    ap = Parser(prog="python -m experiments.delay_matters", description=first_paragraph(__doc__))
    ap.add_argument("--scenario", default="scenarios/paper.toml", metavar="FILE",
                    help="scenario file (default scenarios/paper.toml)")
    ap.add_argument("--onboard", required=True, metavar="POLICY.pt", help="the onboard TorchScript policy (PPO)")
    ap.add_argument("--flights", type=positive_int, default=50, metavar="N", help="flights per run (default 50)")
    ap.add_argument("--historical", type=nonneg_int, default=64, metavar="N",
                    help="run B: historical expert flights before the first (default 64)")
    every = DEMO.train_every_s
    ap.add_argument("--warmup-epochs", type=nonneg_int, default=DEMO.warmup_epochs, metavar="N",
                    help=f"run B: the twin's GAIL epochs before its first actuation (default {DEMO.warmup_epochs})")
    ap.add_argument("--steps-per-epoch", type=positive_int, default=DEMO.steps_per_epoch, metavar="N",
                    help=f"run B: the twin's generator steps per epoch (default {DEMO.steps_per_epoch})")
    ap.add_argument("--train-every", type=positive_float, default=every, metavar="S",
                    help=f"run B: scenario seconds between the twin's later epochs (default {every:g})")
    ap.add_argument("--out", default="results/delay_matters", metavar="DIR",
                    help="output directory (replaced; default results/delay_matters)")
    args = ap.parse_args(argv)
    if not Path(args.onboard).is_file():
        print(f"delay_matters: error: {args.onboard}: no such policy file", file=sys.stderr)
        return 2
    from physical.scenario import load_or_exit

    sc = load_or_exit("delay_matters", args.scenario)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    from bridge.auth import new_keys

    new_keys(out / "keys")  # this run's key
    py = sys.executable
    phys = [py, "-m", "physical.cli", "--scenario", args.scenario, "--keys", str(out / "keys"), "--flights",
            str(args.flights), "--onboard", args.onboard]
    t0 = time.time()
    ep = f"tcp/127.0.0.1:{free_port()}"
    print(f"delay_matters: run A, onboard only ({args.flights} flights)", flush=True)
    a = start(phys + ["--listen", ep, "--out", str(out / "onboard"), "--historical", "0", "--wait-twin", "0"], env)
    for line in a.stdout:
        print("  A", line.rstrip(), flush=True)
    if a.wait() != 0:
        print("delay_matters: run A failed", file=sys.stderr)
        return 1
    ep = f"tcp/127.0.0.1:{free_port()}"
    print("delay_matters: run B, following the twin", flush=True)
    twin_log = open(out / "twin.log", "w")
    tw = subprocess.Popen([py, "-m", "twin.cli", "--scenario", args.scenario, "--state", str(out / "twin_state"),
                           "--keys", str(out / "keys"), "--connect", ep, "--warmup-epochs", str(args.warmup_epochs), "--steps-per-epoch",
                           str(args.steps_per_epoch), "--train-every", str(args.train_every)],
                          env=env, stdout=twin_log, stderr=subprocess.STDOUT)
    b = start(phys + ["--listen", ep, "--out", str(out / "twin"), "--historical", str(args.historical),
                      "--wait-twin", "120"], env)
    for line in b.stdout:
        print("  B", line.rstrip(), flush=True)
    rc = b.wait()
    tw.terminate()
    tw.wait(60)
    twin_log.close()
    if rc != 0:
        print("delay_matters: run B failed", file=sys.stderr)
        return 1
    load_fl = lambda p: [json.loads(l) for l in (p / "flights.jsonl").read_text().splitlines() if l.strip()]  # noqa
    r = paired(load_fl(out / "onboard"), load_fl(out / "twin"))
    d = sc.raw_links.get("sensing", {}).get("delay", 0.0)
    text = (f"# Delay matters ({sc.scenario.name}, sensing delay {d:g} s)\n\n"
            f"Command: `python -m experiments.delay_matters --onboard {args.onboard} --flights {args.flights} "
            f"--historical {args.historical} --warmup-epochs {args.warmup_epochs} --steps-per-epoch "
            f"{args.steps_per_epoch}`\n\n"
            f"| run | mean utility |\n|---|---|\n| A: onboard policy on delayed sensing | {r['onboard']:.3f} |\n"
            f"| B: following the twin | {r['twin']:.3f} |\n\n"
            f"Paired difference B - A over {r['flights']} flights: {r['diff']:+.3f} ± {r['ci95']:.3f} (95%). "
            f"Decisions in B: {r['twin_decisions']} from the twin, {r['onboard_decisions_with_twin']} onboard. "
            f"Wall time {time.time() - t0:.0f} s.\n")
    (out / "report.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
