"""Fig. 3 (paper Fig. "DBS utility CDF"): the CDF of utility per method over many live
realisations; P(G > 0.8) and the mean per method.

Every training seed flies its own block of distinct worlds (``cdf_flights`` in total), the five
methods on the same worlds.  Means get a t-interval across the training seeds; probabilities a
bootstrap interval over the pooled flights.  Because our utility scale is lower than the paper's
(the exact planner averages about 0.41 on this scenario), P(G / G_brute-force > 0.8) is reported
beside P(G > 0.8).
"""

from __future__ import annotations

import math

import numpy as np

from .common import Context, evaluate_methods, plt, write_csv
from .harness import LABELS, METHODS, bootstrap_ci, fmt_ci, log, mean_ci, progress_bar

NAME = "fig3_cdf"


def run(ctx: Context) -> dict:
    sz = ctx.size
    per_seed = math.ceil(sz.cdf_flights / len(sz.seeds))
    res = {}
    for s in progress_bar(sz.seeds, desc=NAME, unit="seed"):
        log(f"[{NAME}] training seed {s}: {per_seed} live flights per method")
        res[s] = evaluate_methods(ctx, "cdf", s, per_seed, world_block=s)
    d = ctx.fig_dir(NAME)
    rows = []
    for s in sz.seeds:
        bf = res[s]["brute_force"]["utilities"]
        for m in METHODS:
            for ws, u, b in zip(res[s][m]["world_seeds"], res[s][m]["utilities"], bf):
                rows.append((m, s, ws, float(u), float(b)))
    write_csv(d / "utilities.csv", ["method", "training_seed", "world_seed", "utility", "brute_force"], rows)
    pooled = {m: np.concatenate([res[s][m]["utilities"] for s in sz.seeds]) for m in METHODS}
    bfp = pooled["brute_force"]
    nums = {"flights_per_method": int(len(bfp)), "seeds": list(sz.seeds), "methods": {}}
    for m in METHODS:
        u = pooled[m]
        ratio = np.where(bfp > 0, u / np.where(bfp > 0, bfp, 1), 1.0)
        nums["methods"][m] = {
            "mean": mean_ci([res[s][m]["utilities"].mean() for s in sz.seeds]),
            "p_gt_0.8": bootstrap_ci(u, lambda x: float(np.mean(x > 0.8))),
            "p_ratio_gt_0.8": bootstrap_ci(ratio, lambda x: float(np.mean(x > 0.8))),
            "mean_ratio_to_brute_force": mean_ci([res[s][m]["utilities"].mean() / max(res[s]["brute_force"]
                                                  ["utilities"].mean(), 1e-9) for s in sz.seeds]),
            "twin_decisions": int(sum(res[s][m].get("twin_decisions", 0) for s in sz.seeds)),
            "onboard_decisions": int(sum(res[s][m].get("onboard_decisions", 0) for s in sz.seeds)),
        }
    p = plt()
    fig, ax = p.subplots(figsize=(6, 4.2))
    for m in METHODS:
        x = np.sort(pooled[m])
        ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", label=LABELS[m])
    ax.axvline(0.8, color="grey", ls=":", lw=1)
    ax.set_xlabel("DBS utility G (normalised eq. 7)")
    ax.set_ylabel("CDF")
    ax.set_title(f"Utility CDF, {len(bfp)} live realisations per method")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(d / "fig3_cdf.png", dpi=120)
    p.close(fig)
    lines = [f"## Fig. 3: utility CDF ({len(bfp)} live realisations per method, training seeds "
             f"{list(sz.seeds)})", "", f"![CDF]({NAME}/fig3_cdf.png)", "",
             "| method | mean utility (95% CI over seeds) | P(G > 0.8) | P(G / G_bf > 0.8) | mean / brute force |"
             " decisions twin / onboard |", "|---|---|---|---|---|---|"]
    for m in METHODS:
        q = nums["methods"][m]
        lines.append(f"| {LABELS[m]} | {fmt_ci(q['mean'])} | {fmt_ci(q['p_gt_0.8'])} | "
                     f"{fmt_ci(q['p_ratio_gt_0.8'])} | {fmt_ci(q['mean_ratio_to_brute_force'])} | "
                     f"{q['twin_decisions']} / {q['onboard_decisions']} |")
    lines += ["", f"Data: `{NAME}/utilities.csv`.", ""]
    ctx.record(NAME, nums, "\n".join(lines))
    return nums
