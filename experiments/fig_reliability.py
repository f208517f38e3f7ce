"""Fig. 6 (paper "Reliability"): live utility of every method as the portion of clusters whose
properties changed grows from 0 to 100%.  Models are trained on the run's unchanged base
scenario; in the flown worlds the request peak of the first round(p K) clusters moves
``PEAK_SHIFT_S`` later from ``ScenarioSet.change_t_s`` on (a ``request_shift`` event; from 0
on, the recurring pattern itself moves), which the onboard controller perceives through
`sensing` and the twin through `backhaul`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .common import (Context, ci_note, dodge, errorbar_ci, evaluate_many, kept_flights, legend_below, plt,
                     read_csv, save, write_csv, write_flights_csv)
from .methods import ALL_METHODS, LABELS, SWEEP_METHODS
from .stats import fmt_ci, fmt_pct, seed_ci

NAME = "fig6_reliability"
PEAK_SHIFT_S = 1200.0


def run(ctx: Context) -> dict:
    from physical.scenario import load

    sz = ctx.size
    K = load(ctx.base).clusters.count
    t_change = ctx.scenarios.change_t_s
    points = [(p, s) for p in sz.portions for s in sz.live_seeds]
    calls = []
    for p, s in points:
        k = int(round(p * K))
        ev = [{"kind": "request_shift", "t_s": t_change, "clusters": list(range(k)), "peak_shift_s": PEAK_SHIFT_S}] \
            if k else None
        calls.append({"tag": f"reliability/p{int(p * 100)}", "seed": s, "flights": sz.flights, "world_block": s,
                      "events": ev, "methods": SWEEP_METHODS})
    res = dict(zip(points, evaluate_many(ctx, calls, NAME)))
    d = ctx.fig_dir(NAME)
    METHODS = [m for m in SWEEP_METHODS if all(m in r for r in res.values())]
    write_csv(d / "utility_vs_portion.csv", ["portion", "seed", "method", "mean_utility"],
              [(p, s, m, float(np.mean(res[(p, s)][m]["utilities"]))) for p in sz.portions for s in sz.live_seeds
               for m in METHODS])
    write_flights_csv(d / "flights.csv", ["portion", "seed"], res)
    mean = {m: {p: seed_ci([res[(p, s)][m]["utilities"] for s in sz.live_seeds]) for p in sz.portions}
            for m in METHODS}
    p0, p1 = sz.portions[0], sz.portions[-1]
    deg = {m: 1 - mean[m][p1][0] / max(mean[m][p0][0], 1e-9) for m in METHODS}
    nums = {"mean": {m: {str(p): v for p, v in mean[m].items()} for m in METHODS}, "degradation": deg,
            **{f"{b.removeprefix('ppo_')}_below_proposed": float(np.mean(
                [1 - mean[b][p][0] / max(mean["proposed"][p][0], 1e-9) for p in sz.portions]))
               for b in ("ppo_delayed", "ppo_delayed_own") if b in mean and "proposed" in mean}}
    lines = [f"## Fig. 6: reliability vs portion of changed clusters (seeds {list(sz.live_seeds)}, {sz.flights} live "
             f"flights per point and method; peaks moved {PEAK_SHIFT_S:g} s "
             + (f"from t = {t_change:g} s)" if t_change > 0 else "from launch on: the pattern moved)"), "",
             f"![reliability]({NAME}/fig6_reliability.png)", "",
             "| changed | " + " | ".join(LABELS[m] for m in METHODS) + " |", "|---" * (len(METHODS) + 1) + "|"]
    lines += [f"| {100 * p:.0f}% | " + " | ".join(fmt_ci(mean[m][p]) for m in METHODS) + " |" for p in sz.portions]
    lines += ["", "Degradation from 0% to 100%: " + ", ".join(f"{LABELS[m]} {fmt_pct(deg[m])}" for m in METHODS) + ".",
              "", f"Every flight: `{NAME}/flights.csv`.", ""]
    ctx.record(NAME, nums, "\n".join(lines))
    draw(d, sz)
    return nums


def draw(d: Path, size) -> Path:
    """Each method's mean live utility per portion of changed clusters, from ``numbers.json``."""
    nums = json.loads((d / "numbers.json").read_text())
    methods = [m for m in ALL_METHODS if m in nums["mean"]]
    mean = {m: {float(p): v for p, v in nums["mean"][m].items()} for m in methods}
    portions = sorted(mean["brute_force"])
    seeds, flights = kept_flights(d / "flights.csv", ["portion", "seed"]) or \
        (len({r["seed"] for r in read_csv(d / "utility_vs_portion.csv")}), size.flights)
    xs = [100 * p for p in portions]
    pl = plt()
    fig, ax = pl.subplots(figsize=(6.8, 5.0), layout="constrained")
    for m, dx in zip(methods, dodge(xs, len(methods))):
        errorbar_ci(ax, xs, [mean[m][p] for p in portions], m, dx=dx)
    ax.set_xticks(xs)
    ax.set_xlabel("clusters with changed request times (%)")
    ax.set_ylabel("mean live utility")
    ax.set_title("Reliability under changed PNO properties")
    legend_below(fig, ax, ncol=3, note=f"Bars: {ci_note(seeds, flights)}. Points at one portion are spread "
                 "sideways so that every interval shows.")
    return save(fig, d / "fig6_reliability.png")
