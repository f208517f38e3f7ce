"""Fig. 6 (paper "Reliability"): live utility of every method as the portion of clusters whose
properties changed grows from 0 to 100%.  Models are trained on the unchanged
``scenarios/paper.toml``; in the flown worlds the request peak of the first round(p K) clusters
moves ``PEAK_SHIFT_S`` later from ``SHIFT_T_S`` on (a ``request_shift`` event), which the
onboard controller perceives through `sensing` and the twin through `backhaul`."""

from __future__ import annotations

import numpy as np

from .common import PAPER, Context, errorbar_ci, evaluate_methods, plt, write_csv, write_flights_csv
from .harness import LABELS, METHODS, fmt_ci, fmt_pct, progress_bar, seed_ci

NAME = "fig6_reliability"
SHIFT_T_S, PEAK_SHIFT_S = 600.0, 1200.0


def run(ctx: Context) -> dict:
    from physical.scenario import load

    sz = ctx.size
    K = load(PAPER).clusters.count
    res = {}
    for p, s in progress_bar([(p, s) for p in sz.portions for s in sz.live_seeds], desc=NAME, unit="point"):
        k = int(round(p * K))
        ev = [{"kind": "request_shift", "t_s": SHIFT_T_S, "clusters": list(range(k)), "peak_shift_s": PEAK_SHIFT_S}] \
            if k else None
        res[(p, s)] = evaluate_methods(ctx, f"reliability/p{int(p * 100)}", s, sz.flights, world_block=s, events=ev)
    d = ctx.fig_dir(NAME)
    write_csv(d / "utility_vs_portion.csv", ["portion", "seed", "method", "mean_utility"],
              [(p, s, m, float(np.mean(res[(p, s)][m]["utilities"]))) for p in sz.portions for s in sz.live_seeds
               for m in METHODS])
    write_flights_csv(d / "flights.csv", ["portion", "seed"], res)
    mean = {m: {p: seed_ci([res[(p, s)][m]["utilities"] for s in sz.live_seeds]) for p in sz.portions}
            for m in METHODS}
    p0, p1 = sz.portions[0], sz.portions[-1]
    deg = {m: 1 - mean[m][p1][0] / max(mean[m][p0][0], 1e-9) for m in METHODS}
    nums = {"mean": {m: {str(p): v for p, v in mean[m].items()} for m in METHODS}, "degradation": deg,
            "delayed_below_proposed": float(np.mean([1 - mean["ppo_delayed"][p][0] / max(mean["proposed"][p][0], 1e-9)
                                                     for p in sz.portions]))}
    pl = plt()
    fig, ax = pl.subplots(figsize=(6, 4))
    for m in METHODS:
        errorbar_ci(ax, [100 * p for p in sz.portions], [mean[m][p] for p in sz.portions], label=LABELS[m])
    ax.set_xlabel("clusters with changed request times (%)")
    ax.set_ylabel("mean live utility")
    ax.set_title("Reliability under changed PNO properties")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(d / "fig6_reliability.png", dpi=120)
    pl.close(fig)
    lines = [f"## Fig. 6: reliability vs portion of changed clusters (seeds {list(sz.live_seeds)}, {sz.flights} live "
             f"flights per point and method; peaks moved {PEAK_SHIFT_S:g} s from t = {SHIFT_T_S:g} s)", "",
             f"![reliability]({NAME}/fig6_reliability.png)", "",
             "| changed | " + " | ".join(LABELS[m] for m in METHODS) + " |", "|---" * (len(METHODS) + 1) + "|"]
    lines += [f"| {100 * p:.0f}% | " + " | ".join(fmt_ci(mean[m][p]) for m in METHODS) + " |" for p in sz.portions]
    lines += ["", "Degradation from 0% to 100%: " + ", ".join(f"{LABELS[m]} {fmt_pct(deg[m])}" for m in METHODS) + ".",
              "", f"Every flight: `{NAME}/flights.csv`.", ""]
    ctx.record(NAME, nums, "\n".join(lines))
    return nums
