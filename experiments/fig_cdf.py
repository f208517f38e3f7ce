"""Fig. 3 (paper Fig. "DBS utility CDF"): the CDF of utility per method over many live
realisations, beside the CDF of G / G_bf (each flight over brute force's utility on the same
world); P(G > 0.8) and the mean per method.

Every training seed flies its own block of distinct worlds (``cdf_flights`` in total), every
method (the paper's and ours, :data:`methods.METHODS`) on the same worlds.  Means get a
t-interval across the training seeds; probabilities a bootstrap interval over the pooled flights.  Because our utility scale is lower than the paper's
(the exact planner averages about 0.41 on this scenario), P(G / G_brute-force > 0.8) is reported
beside P(G > 0.8).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .common import BACKGROUND, REFERENCE, STYLE, Context, evaluate_many, legend_below, plt, read_csv, save, write_csv
from .methods import ALL_METHODS, LABELS, METHODS
from .output import log
from .stats import bootstrap_ci, fmt_ci, mean_ci

NAME = "fig3_cdf"


def run(ctx: Context) -> dict:
    sz = ctx.size
    per_seed = math.ceil(sz.cdf_flights / len(sz.seeds))
    log(f"[{NAME}] training seeds {list(sz.seeds)}: {per_seed} live flights per method and seed")
    res = dict(zip(sz.seeds, evaluate_many(ctx, [{"tag": "cdf", "seed": s, "flights": per_seed, "world_block": s}
                                                 for s in sz.seeds], NAME)))
    d = ctx.fig_dir(NAME)
    rows = []
    methods = [m for m in ALL_METHODS if all(m in res[s] for s in sz.seeds)]
    for s in sz.seeds:
        bf = res[s]["brute_force"]["utilities"]
        for m in methods:
            for ws, u, b in zip(res[s][m]["world_seeds"], res[s][m]["utilities"], bf):
                rows.append((m, s, ws, float(u), float(b)))
    write_csv(d / "utilities.csv", ["method", "training_seed", "world_seed", "utility", "brute_force"], rows)
    pooled = {m: np.concatenate([res[s][m]["utilities"] for s in sz.seeds]) for m in methods}
    bfp = pooled["brute_force"]
    nums = {"flights_per_method": int(len(bfp)), "seeds": list(sz.seeds), "methods": {}}
    for m in methods:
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
    lines = [f"## Fig. 3: utility CDF ({len(bfp)} live realisations per method, training seeds "
             f"{list(sz.seeds)})", "", f"![CDF]({NAME}/fig3_cdf.png)", "",
             "| method | mean utility (95% CI over seeds) | P(G > 0.8) | P(G / G_bf > 0.8) | mean / brute force |"
             " decisions twin / onboard |", "|---|---|---|---|---|---|"]
    for m in methods:
        q = nums["methods"][m]
        lines.append(f"| {LABELS[m]} | {fmt_ci(q['mean'])} | {fmt_ci(q['p_gt_0.8'])} | "
                     f"{fmt_ci(q['p_ratio_gt_0.8'])} | {fmt_ci(q['mean_ratio_to_brute_force'])} | "
                     f"{q['twin_decisions']} / {q['onboard_decisions']} |")
    nums["live_vs_held_out"] = gap = live_vs_held_out(ctx, res)
    lines += ["", "**Live vs held-out, paired on the live worlds**: each policy flown offline on the worlds it flew "
              "live, seen as it sees live (a PPO its onboard view: the truth, its sensing link's; the twin the "
              "backhaul and its learned forecast); live / offline, ratio of means [95% bootstrap over flights]. "
              "Live, the proposed method's twin learns on (its pattern from each flight) and its DBS falls back "
              "to its onboard PPO on its delayed view where an actuation comes late.", "",
              "| method | live | offline, same worlds | live / offline |", "|---|---|---|---|"]
    lines += [f"| {LABELS[m]} | {g['live']:.3f} | {g['offline']:.3f} | {fmt_ci(g['ratio'])} |" for m, g in gap.items()]
    lines += ["", f"Data: `{NAME}/utilities.csv`.", ""]
    ctx.record(NAME, nums, "\n".join(lines))
    draw(d)
    return nums


def live_vs_held_out(ctx: Context, res: dict) -> dict:
    """Each learned method's live utility beside the same policy's offline utility on the same
    worlds (:func:`training.held_out_on`): ``{method: {live, offline, ratio (paired)}}``."""
    from physical.scenario import load

    from .methods import perception_of
    from .stats import paired_ratio
    from .training import held_out_on, twin_view

    sc = load(ctx.base, role="physical")
    out = {}
    # every policy file flown (the planning twin has none: it plans at each decision)
    learned = [m for m in METHODS if m in res[ctx.size.seeds[0]] and METHODS[m].policy and METHODS[m].twin != "planned"]
    for m in learned:
        live, off = [], []
        for s in ctx.size.seeds:
            seeds = res[s][m]["world_seeds"]
            if METHODS[m].twin:
                ck = Path(ctx.twin(s)["ckpt_dir"])
                u = held_out_on(ctx.base, seeds, ck / "policy.pt", twin_view(ctx.base, ck))
            else:
                u = held_out_on(ctx.base, seeds, ctx.ppo(s, perception=METHODS[m].policy)["policy"],
                                perception_of(sc, METHODS[m].view))
            live.append(np.asarray(res[s][m]["utilities"], float))
            off.append(u)
        live, off = np.concatenate(live), np.concatenate(off)
        out[m] = {"live": float(live.mean()), "offline": float(off.mean()), "ratio": paired_ratio(live, off)}
    return out


def draw_relative(d: Path) -> Path:
    """``relative.png``: each method's mean live utility over brute force's on the same worlds
    (``numbers.json``'s ``mean_ratio_to_brute_force``, a t-interval across the training seeds),
    the paper's methods as it defines them first, ours beside them (hatched): the report's and the
    README's headline."""
    import json

    from .methods import METHODS

    nums = json.loads((d / "numbers.json").read_text())
    m = nums["methods"]
    shown = [k for k in METHODS if k in m and k != "brute_force"]
    p = plt()
    fig, ax = p.subplots(figsize=(7.4, 0.42 * len(shown) + 1.9), layout="constrained")
    for i, k in enumerate(shown):
        mean, lo, hi = m[k]["mean_ratio_to_brute_force"]
        err = None if lo != lo else [[mean - lo], [hi - mean]]
        ax.barh(i, mean, color=STYLE[k].color, hatch=None if METHODS[k].paper else "//",
                edgecolor=BACKGROUND if METHODS[k].paper else STYLE[k].color, alpha=1.0 if METHODS[k].paper else 0.55)
        if err is not None:
            ax.errorbar(mean, i, xerr=err, fmt="none", color=REFERENCE, ecolor=REFERENCE, capsize=3)
        ax.annotate(f"{mean:.2f}", (mean if lo != lo else hi, i), xytext=(5, 0), textcoords="offset points",
                    va="center", fontsize=8)
    ax.set_yticks(range(len(shown)), [STYLE[k].label + ("" if METHODS[k].paper else " (ours)") for k in shown],
                  fontsize=8.5)
    ax.invert_yaxis()
    ax.axvline(1.0, color=REFERENCE, ls=":", lw=1)
    from matplotlib.patches import Patch

    ax.set_xlim(0, 1.18)
    n = len(nums.get("seeds", []))
    ax.set_xlabel("mean live utility / brute force's on the same worlds", fontsize=8.5)
    ax.set_title(f"Utility relative to brute force ({nums['flights_per_method']} live flights per method)",
                 fontsize=10)
    handles = [Patch(facecolor=REFERENCE, label="the paper's methods, as it defines them"),
               Patch(facecolor=BACKGROUND, edgecolor=REFERENCE, hatch="//", label="ours, beside them")]
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=8, frameon=False, title_fontsize=7.5,
               title=(f"Bars: 95% t-intervals across the {n} training seeds (each seed's ratio on its own worlds)"
                      if n >= 2 else "One training seed: no interval"))
    return save(fig, d / "relative.png")


def draw(d: Path, size=None) -> Path:
    """The CDF of G and the CDF of G / G_bf (each flight's utility over the brute-force
    planner's on the same world; a world where that is 0 counts as 1, as in numbers.json), from
    ``utilities.csv``."""
    rows = read_csv(d / "utilities.csv")
    methods = [m for m in ALL_METHODS if any(r["method"] == m for r in rows)]
    u = {m: np.array([float(r["utility"]) for r in rows if r["method"] == m]) for m in methods}
    bf = {m: np.array([float(r["brute_force"]) for r in rows if r["method"] == m]) for m in methods}
    seeds = sorted({int(r["training_seed"]) for r in rows})
    n = len(u["brute_force"])
    p = plt()
    fig, (ax, ax2) = p.subplots(1, 2, figsize=(11, 4.6), sharey=True, layout="constrained")
    for i, m in enumerate(methods):
        ratio = np.where(bf[m] > 0, u[m] / np.where(bf[m] > 0, bf[m], 1), 1.0)
        for a, x in ((ax, u[m]), (ax2, ratio)):
            if a is ax2 and m == "brute_force":
                continue  # 1 on every world, by definition
            x = np.sort(x)
            every = max(1, len(x) // 8)
            a.step(x, np.arange(1, len(x) + 1) / len(x), where="post", lw=1.4, ms=5, label=STYLE[m].label,
                   markevery=(i * every // len(methods), every), **STYLE[m].kw())
    for a, what in ((ax, "G = 0.8"), (ax2, "G / G_bf = 0.8")):
        a.axvline(0.8, color=REFERENCE, ls=":", lw=1)
        a.annotate(what, (0.8, 0.03), xycoords=("data", "axes fraction"), rotation=90, ha="right", va="bottom",
                   fontsize=7.5, color=REFERENCE, xytext=(-2, 0), textcoords="offset points")
    ax.set_xlabel("DBS utility G (normalised eq. 7)")
    ax.set_ylabel("CDF (fraction of flights)")
    ax.set_title("CDF of G", fontsize=10)
    ax2.set_xlabel("G / G_bf (utility over the brute-force planner's on the same world)")
    ax2.set_title("CDF of G / G_bf", fontsize=10)
    fig.suptitle(f"Utility CDF, {n} live realisations per method (training seeds {seeds} pooled)", fontsize=11)
    legend_below(fig, [ax], ncol=5, note=(
        "Empirical CDFs of the pooled flights (no interval drawn); every method flew the same worlds. G_bf: the "
        "brute-force planner's utility on that world (a world where it is 0 counts as G / G_bf = 1); brute force "
        "itself is 1 everywhere on the right, so it is not drawn there. P(G > 0.8) and P(G / G_bf > 0.8), with "
        "bootstrap intervals, are in the Fig. 3 table of the report."))
    path = save(fig, d / "fig3_cdf.png")
    draw_relative(d)
    return path
