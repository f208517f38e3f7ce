"""Fig. 4 (paper Fig. "Convergence"): held-out utility per training epoch of PPO (offline, with
the intent) and of the proposed twin's GAIL (trained live from the demonstrations that crossed
the `air` link); epochs to converge and the final utility, across training seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import STYLE, Context, legend_below, plt, read_csv, save, write_csv
from .stats import epochs_to_converge, fmt_ci, mean_ci

NAME = "fig4_convergence"


def run(ctx: Context) -> dict:
    sz = ctx.size
    models = ctx.trained([{"kind": k, "seed": s} for k in ("ppo", "twin") for s in sz.seeds], f"{NAME}: models")
    n = len(sz.seeds)
    curves = {"ppo": {s: m["curve"] for s, m in zip(sz.seeds, models[:n])},
              "proposed": {s: m["curve"] for s, m in zip(sz.seeds, models[n:])}}
    d = ctx.fig_dir(NAME)
    write_csv(d / "curves.csv", ["method", "seed", "epoch", "eval_utility"],
              [(m, s, e, u) for m, cs in curves.items() for s, c in cs.items() for e, u in c])
    nums = {}
    for m, cs in curves.items():
        nums[m] = {"epochs_to_converge": mean_ci([epochs_to_converge(c) for c in cs.values()]),
                   "final_utility": mean_ci([c[-1][1] for c in cs.values()])}
    fin_p = np.array([curves["proposed"][s][-1][1] for s in sz.seeds])
    fin_q = np.array([curves["ppo"][s][-1][1] for s in sz.seeds])
    nums["proposed_below_ppo"] = mean_ci(1 - fin_p / fin_q)
    ep_p = np.array([epochs_to_converge(curves["proposed"][s]) for s in sz.seeds], float)
    ep_q = np.array([epochs_to_converge(curves["ppo"][s]) for s in sz.seeds], float)
    nums["proposed_slower"] = mean_ci(ep_p / np.maximum(ep_q, 1) - 1)
    lines = [f"## Fig. 4: convergence (seeds {list(sz.seeds)}, held-out utility on {sz.eval_seeds} worlds)", "",
             f"![convergence]({NAME}/fig4_convergence.png)", "",
             "| method | epochs to converge (95% of plateau) | final utility |", "|---|---|---|",
             f"| PPO | {fmt_ci(nums['ppo']['epochs_to_converge'], 1)} | {fmt_ci(nums['ppo']['final_utility'])} |",
             f"| proposed | {fmt_ci(nums['proposed']['epochs_to_converge'], 1)} | "
             f"{fmt_ci(nums['proposed']['final_utility'])} |", "",
             f"Proposed below PPO (final): {fmt_ci(nums['proposed_below_ppo'])}; proposed slower to converge: "
             f"{fmt_ci(nums['proposed_slower'])} (fractions).", ""]
    ctx.record(NAME, nums, "\n".join(lines))
    draw(d, sz)
    return nums


def draw(d: Path, size) -> Path:
    """Mean and min-max band over the seeds of each learner's held-out curve, from ``curves.csv``."""
    rows = read_csv(d / "curves.csv")
    seeds = sorted({int(r["seed"]) for r in rows})
    p = plt()
    fig, ax = p.subplots(figsize=(6.4, 4.8), layout="constrained")
    methods = list(dict.fromkeys(r["method"] for r in rows))  # PPO, then the twin
    for i, m in enumerate(methods):
        by = {s: [(int(r["epoch"]), float(r["eval_utility"])) for r in rows if r["method"] == m and int(r["seed"]) == s]
              for s in seeds}
        ep = np.array([e for e, _ in by[seeds[0]]])
        u = np.array([[x for _, x in sorted(c)] for c in by.values()])
        every = max(1, len(ep) // 10)
        ax.fill_between(ep, u.min(0), u.max(0), color=STYLE[m].color, alpha=0.2, lw=0)
        ax.plot(ep, u.mean(0), lw=1.6, ms=5, markevery=(i * every // 2, every), label=STYLE[m].label, **STYLE[m].kw())
    ax.set_xlabel("training epoch")
    ax.set_ylabel(f"held-out utility ({size.eval_seeds} worlds)")
    ax.set_title(f"Convergence (mean, min-max over seeds {seeds})")
    legend_below(fig, ax, ncol=2, note=(
        f"Lines: the mean over the {len(seeds)} training seeds of the held-out utility; bands: the lowest and "
        "highest seed at each evaluation (min-max, not a confidence interval). PPO trains offline with the "
        "intent; the twin's GAIL trains live on the demonstrations that crossed the air link."))
    return save(fig, d / "fig4_convergence.png")
