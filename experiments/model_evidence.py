"""Evidence that the model is not a toy: planner vs baselines, and what stale or noisy
perception costs.

``.venv/bin/python -m experiments.model_evidence [--worlds 200] [--out results/model_evidence]``

1. Mean normalised utility over realisations of the scenario: the exact planner (perfect
   knowledge), nearest-neighbour greedy, uniformly random feasible.
2. Staleness: at each hop the DBS replans exactly on the perception it has, reports made
   ``d`` scenario-seconds earlier (announced requests only, wind frozen at that time), and
   flies the first hop in the true world; d in {0, 60, 300, 600, 900}.
3. Noise: the same with Gaussian value noise on perceived wind and request times.
4. Through the scenario's links (a recurring request pattern, ``users.peak_pattern =
   recurring``): the same replanning on what the `sensing` link (the DBS's onboard view) and
   the `backhaul` link (the twin's view) hold at each hop (their delay and contact windows),
   each without and with the forecast of the requests not yet announced from the scenario's
   own pattern (what a perfect predictor would have learned): the value of timely information
   beside the value of prediction.

Writes ``evidence.csv``, ``staleness.png`` and ``report.md`` under ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from physical.core import Batch, utility_of
from physical.demo import replan_delayed, replan_through
from physical.planner import solve
from physical.policies import greedy, make_random, rollout
from physical.scenario import load_or_exit
from physical.world import View, make_world
from bridge.cliargs import Parser, first_paragraph, positive_int


def mean_ci(x) -> tuple[float, float]:
    x = np.asarray(x, dtype=float)
    return float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(len(x)))


def main(argv=None) -> int:
    ap = Parser(prog="python -m experiments.model_evidence", description=first_paragraph(__doc__))
    ap.add_argument("--scenario", default="scenarios/paper.toml", metavar="FILE",
                    help="scenario file (default scenarios/paper.toml)")
    ap.add_argument("--worlds", type=positive_int, default=200, metavar="N",
                    help="world realisations scored by every decision maker (default 200)")
    ap.add_argument("--out", default="results/model_evidence", metavar="DIR",
                    help="output directory (default results/model_evidence)")
    args = ap.parse_args(argv)
    sc = load_or_exit("model_evidence", args.scenario)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    w = np.asarray(sc.intent.weights)
    from learning.vec_env import eval_seeds

    seeds = [int(s) for s in eval_seeds(sc, args.worlds)]  # the held-out worlds learning evaluate scores
    worlds = [make_world(sc, s) for s in seeds]
    truth = Batch.stack([View.truth(x) for x in worlds])
    t0 = time.time()
    rows = {"planner": np.array([solve(truth, w, b=i).utility for i in range(len(worlds))])}
    rows["greedy"] = utility_of(truth, w, rollout(truth, greedy)[0])
    rows["random"] = utility_of(truth, w, rollout(truth, make_random(np.random.default_rng(0)))[0])
    print(f"baselines done in {time.time() - t0:.1f} s", flush=True)
    settings = [(f"delay {d:g} s", d, 0.0, 0.0) for d in (0.0, 60.0, 300.0, 600.0, 900.0)]
    pn = sc.perception
    settings += [(f"wind noise {pn.wind_noise_mps:g} m/s", 0.0, pn.wind_noise_mps, 0.0),
                 (f"time noise {pn.request_time_noise_s:g} s", 0.0, 0.0, pn.request_time_noise_s),
                 ("both noises", 0.0, pn.wind_noise_mps, pn.request_time_noise_s)]
    for name, d, wn, tn in settings:
        rows[f"replan, {name}"] = np.array([replan_delayed(x, w, d, wn, tn, seed=i) for i, x in enumerate(worlds)])
        print(f"{name}: {rows[f'replan, {name}'].mean():.3f} ({time.time() - t0:.0f} s)", flush=True)
    if sc.users.peak_pattern == "recurring":
        from physical.forecast import Pattern

        for name, fc in (("sensing", False), ("sensing", True), ("backhaul", False), ("backhaul", True)):
            key = f"replan, {name} link view" + (" + forecast" if fc else "")
            pat = Pattern.of_scenario(sc) if fc else None
            rows[key] = np.array([replan_through(sc, x, w, name, pat) for x in worlds])
            print(f"{key}: {rows[key].mean():.3f} ({time.time() - t0:.0f} s)", flush=True)
    with open(out / "evidence.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["world_seed", *rows])
        for i, s in enumerate(seeds):
            wr.writerow([s, *(f"{rows[k][i]:.6f}" for k in rows)])
    opt = rows["planner"].mean()
    lines = [f"# Model evidence: {sc.scenario.name}, {len(worlds)} realisations", "",
             f"Command: `python -m experiments.model_evidence --scenario {args.scenario} --worlds {args.worlds}`", "",
             "| decision maker | mean normalised utility (95% CI) | loss vs planner |", "|---|---|---|"]
    for k, v in rows.items():
        m, ci = mean_ci(v)
        lines.append(f"| {k} | {m:.3f} ± {ci:.3f} | {100 * (1 - m / opt):.1f}% |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ds = [0, 60, 300, 600, 900]
        ms = [rows[f"replan, delay {d:g} s"].mean() for d in ds]
        cis = [mean_ci(rows[f"replan, delay {d:g} s"])[1] for d in ds]
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        ax.errorbar(ds, ms, yerr=cis, marker="o", capsize=3, label="replanning on delayed perception")
        ax.axhline(opt, color="k", ls="--", label="planner, perfect knowledge")
        ax.axhline(rows["greedy"].mean(), color="gray", ls=":", label="greedy")
        ax.set_xlabel("perception age d (scenario s)")
        ax.set_ylabel("mean normalised utility")
        ax.set_title(f"Stale perception costs utility ({len(worlds)} worlds)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "staleness.png", dpi=120)
    except ImportError:  # pragma: no cover
        print("matplotlib missing: no figure")
    print(f"wrote {out}/report.md, evidence.csv, staleness.png ({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
