"""Figs. 5 and 7 (paper "Sensitivity" and "Scalability"): every method's live utility vs the
number of clusters (2..10, the first n sites and weights of ``scenarios/clusters10.toml``), and
PPO's / the twin's epochs to converge vs the number of clusters.

For each n: PPO is trained on the n-cluster scenario, the twin is trained live from the DBS's
demonstrations over `air`, then all methods fly the same live worlds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .common import (Context, ci_note, dodge, errorbar_ci, evaluate_many, kept_flights, legend_below,
                     plt, read_csv, save, write_csv, write_flights_csv)
from .harness import write_scenario
from .methods import ALL_METHODS, LABELS, METHODS
from .output import log
from .stats import epochs_to_converge, fmt_ci, mean_ci, seed_ci

#: the baselines the twin's methods are compared with, the paper's first
BASELINES = ("ppo_delayed", "ppo_erroneous", "ppo", "ppo_delayed_own", "ppo_erroneous_own", "ppo_current")
#: the twin's methods and the key of their ratios over the baselines in numbers.json
TWINS = {"proposed": "proposed_over", "proposed_planned": "planned_over"}

NAME5, NAME7 = "fig5_clusters", "fig7_scalability"


def variant(ctx: Context, n: int):
    from physical.scenario import load

    base = ctx.scenarios.clusters
    w = load(base).intent.weights[:n]
    peaks = load(base).users.peak_times_s[:n]
    users = {"users": {"peak_times_s": list(peaks)}} if peaks else {}
    return write_scenario(ctx.out / "scenarios" / f"clusters{n}.toml", base,
                          {"scenario": {"name": f"clusters{n}"}, "clusters": {"count": n}, **users,
                           "physical.intent": {"weights": list(w)}})


def sweep(ctx: Context) -> dict:
    import dataclasses

    sz = ctx.size
    spec = dataclasses.replace(sz.ppo, epochs=sz.sweep_epochs, eval_every=sz.sweep_eval_every)
    points = [(n, s) for n in sz.clusters for s in sz.sweep_seeds]
    paths = {n: variant(ctx, n) for n in sz.clusters}
    # each PPO flown (its training view), and the paper's (Fig. 7's curve) whatever is flown
    views = sorted({METHODS[m].policy for m in ctx.chosen(METHODS)} - {None} | {"truth"})
    specs = []
    for n, s in points:
        specs += [{"kind": "ppo", "seed": s, "scenario": paths[n], "tag": f"c{n}", "spec": spec, "perception": v}
                  for v in views]
        specs.append({"kind": "twin", "seed": s, "scenario": paths[n], "tag": f"c{n}", "epochs": sz.sweep_epochs,
                      "historical": sz.sweep_demos, "eval_every": sz.sweep_eval_every})
    log(f"[clusters] {len(points)} points (clusters {list(sz.clusters)} x seeds {list(sz.sweep_seeds)})")
    models = ctx.trained(specs, "clusters: models")
    calls, kept = [], {}
    k = len(views) + 1
    for j, (n, s) in enumerate(points):
        got = models[j * k:(j + 1) * k]
        ppo = dict(zip(views, got[:-1]))
        kept[(n, s)] = (ppo, got[-1])
        calls.append({"tag": f"clusters/c{n}", "seed": s, "flights": sz.cluster_flights, "scenario": paths[n],
                      "world_block": s, "ppo_info": ppo, "twin_info": got[-1]})
    live = evaluate_many(ctx, calls, "clusters")
    # Fig. 7: the paper's PPO (trained on the truth) beside the twin
    return {k: {"ppo_curve": kept[k][0]["truth"]["curve"], "twin_curve": kept[k][1]["curve"], "live": r}
            for k, r in zip(points, live)}


def run(ctx: Context, data: dict | None = None) -> dict:
    data = data or sweep(ctx)
    return {"fig5": _fig5(ctx, data), "fig7": _fig7(ctx, data)}


def _fig5(ctx: Context, data: dict) -> dict:
    """Fig. 5 from the sweep: utility per cluster count and method, and the twin's ratios."""
    sz = ctx.size
    d5 = ctx.fig_dir(NAME5)

    def u(n, s, m):  # the live utilities of method m, n clusters, training seed s
        return data[(n, s)]["live"][m]["utilities"]

    methods = [m for m in ALL_METHODS if all(m in data[k]["live"] for k in data)]
    rows = [(n, s, m, float(np.mean(u(n, s, m)))) for n in sz.clusters for s in sz.sweep_seeds
            for m in methods]
    write_csv(d5 / "utility_vs_clusters.csv", ["clusters", "seed", "method", "mean_utility"], rows)
    write_flights_csv(d5 / "flights.csv", ["clusters", "seed"], {k: v["live"] for k, v in data.items()})
    mean = {m: {n: seed_ci([u(n, s, m) for s in sz.sweep_seeds]) for n in sz.clusters} for m in methods}

    # each seed flies its own worlds, so the intervals above include how hard those worlds were;
    # a ratio on the same worlds (per seed, then t across seeds) leaves that out
    def paired(m, b, n):
        return mean_ci([np.mean(u(n, s, m)) / max(np.mean(u(n, s, b)), 1e-9) for s in sz.sweep_seeds])

    over = {}
    for t, key in TWINS.items():
        if t not in methods:
            continue
        over[key] = {}
        for b in (b for b in BASELINES if b in methods):
            r = [mean[t][n][0] / max(mean[b][n][0], 1e-9) for n in sz.clusters]
            over[key][b] = {"per_n": dict(zip(sz.clusters, r)), "mean": float(np.mean(r)), "max": float(np.max(r)),
                            "min": float(np.min(r)), "paired": {str(n): paired(t, b, n) for n in sz.clusters}}
    rel = {m: {n: paired(m, "brute_force", n) for n in sz.clusters} for m in methods if m != "brute_force"}
    nums5 = {"mean": {m: {str(n): v for n, v in mean[m].items()} for m in methods}, **over,
             "over_brute_force": {m: {str(n): v for n, v in rel[m].items()} for m in rel}}
    ratio = over.get("proposed_over", {})
    lines = [f"## Fig. 5: utility vs number of clusters (seeds {list(sz.sweep_seeds)}, {sz.cluster_flights} live flights "
             f"per point and method)", "", f"![clusters]({NAME5}/fig5_clusters.png)", "",
             "| clusters | " + " | ".join(LABELS[m] for m in methods) + " |", "|---" * (len(methods) + 1) + "|"]
    lines += [f"| {n} | " + " | ".join(fmt_ci(mean[m][n]) for m in methods) + " |" for n in sz.clusters]
    for t, key in TWINS.items():
        if key in over:
            lines += ["", f"{LABELS[t]} / baseline (ratio of the means above; mean over n, min..max): " + "; ".join(
                f"{LABELS[b]} {over[key][b]['mean']:.2f} ({over[key][b]['min']:.2f}..{over[key][b]['max']:.2f})"
                for b in over[key])]
    lines += ["", "On the same worlds: each seed's mean utility over its own brute force's, and the proposed "
              "method's over each baseline's (95% t across seeds; each seed flies its own worlds, which widens "
              "the intervals of the table above but not these):", "",
              "| clusters | " + " | ".join(f"{LABELS[m]} / brute force" for m in rel) + " | "
              + " | ".join(f"proposed / {LABELS[b]}" for b in ratio) + " |",
              "|---" * (len(rel) + len(ratio) + 1) + "|"]
    lines += [f"| {n} | " + " | ".join(fmt_ci(rel[m][n], 2) for m in rel) + " | "
              + " | ".join(fmt_ci(ratio[b]["paired"][str(n)], 2) for b in ratio) + " |" for n in sz.clusters]
    lines += ["", f"Every flight: `{NAME5}/flights.csv`.", ""]
    ctx.record(NAME5, nums5, "\n".join(lines))
    draw5(d5, sz)
    return nums5


def _fig7(ctx: Context, data: dict) -> dict:
    """Fig. 7 from the same sweep: epochs to converge per cluster count."""
    sz = ctx.size
    d7 = ctx.fig_dir(NAME7)
    conv = {a: {n: [epochs_to_converge(data[(n, s)][key]) for s in sz.sweep_seeds] for n in sz.clusters}
            for a, key in (("ppo", "ppo_curve"), ("proposed", "twin_curve"))}
    write_csv(d7 / "epochs_to_converge.csv", ["method", "clusters", "seed", "epochs"],
              [(a, n, s, conv[a][n][i]) for a in conv for n in sz.clusters for i, s in enumerate(sz.sweep_seeds)])
    write_csv(d7 / "learning_curves.csv", ["method", "clusters", "seed", "epoch", "eval_utility"],
              [(a, n, s, e, u) for a, key in (("ppo", "ppo_curve"), ("proposed", "twin_curve")) for n in sz.clusters
               for s in sz.sweep_seeds for e, u in data[(n, s)][key]])
    lo, hi = sz.clusters[0], sz.clusters[-1]
    growth = {a: float(np.mean(conv[a][hi]) / max(np.mean(conv[a][lo]), 1)) for a in conv}
    # per training seed (a floor of one epoch under the denominator): the interval of the growth
    growth_ci = {a: mean_ci([x / max(y, 1.0) for x, y in zip(conv[a][hi], conv[a][lo])]) for a in conv}
    nums7 = {"epochs": {a: {str(n): mean_ci(v) for n, v in conv[a].items()} for a in conv}, "growth": growth,
             "growth_per_seed": growth_ci, "from": lo, "to": hi}
    lines = [f"## Fig. 7: epochs to converge vs number of clusters (seeds {list(sz.sweep_seeds)}, "
             f"{sz.sweep_epochs} epochs per point, evaluated every {sz.sweep_eval_every})", "",
             f"![scalability]({NAME7}/fig7_scalability.png)", "", "| clusters | PPO | proposed |", "|---|---|---|"]
    lines += [f"| {n} | {fmt_ci(nums7['epochs']['ppo'][str(n)], 1)} | {fmt_ci(nums7['epochs']['proposed'][str(n)], 1)} |"
              for n in sz.clusters]
    lines += ["", f"Growth from {lo} to {hi} clusters (ratio of the seed means; per-seed ratios with 95% interval): "
              f"PPO x{growth['ppo']:.2f} ({fmt_ci(growth_ci['ppo'])}), proposed x{growth['proposed']:.2f} "
              f"({fmt_ci(growth_ci['proposed'])}). Epochs to converge: where a run's held-out utility reaches 95% "
              f"of its own plateau (the mean of its last three evaluations) for good, interpolated between "
              f"evaluations (`stats.epochs_to_converge`); a later dip below that level moves it past the dip, "
              f"and in the per-seed ratios the denominator is floored at one epoch. With {sz.sweep_epochs} epochs "
              f"per run the plateau is the end of a short run. Intervals are t over {len(sz.sweep_seeds)} seeds, "
              f"so they can reach past the epochs trained. Every held-out curve: "
              f"`{NAME7}/learning_curves.csv`.", ""]
    ctx.record(NAME7, nums7, "\n".join(lines))
    draw7(d7, sz)
    return nums7


def draw5(d: Path, size) -> Path:
    """Fig. 5 from ``numbers.json``: each method's mean utility per cluster count, and its
    utility over brute force's on the same worlds (a run that kept no ``over_brute_force``:
    the same ratio from each seed's means in ``utility_vs_clusters.csv``)."""
    nums = json.loads((d / "numbers.json").read_text())
    methods = [m for m in ALL_METHODS if m in nums["mean"]]
    mean = {m: {int(n): v for n, v in nums["mean"][m].items()} for m in methods}
    ns = sorted(mean["brute_force"])
    if "over_brute_force" in nums:
        rel = {m: {int(n): v for n, v in nums["over_brute_force"][m].items()} for m in nums["over_brute_force"]}
    else:
        per = {(int(r["clusters"]), r["seed"], r["method"]): float(r["mean_utility"])
               for r in read_csv(d / "utility_vs_clusters.csv")}
        seeds = sorted({s for _, s, _ in per})
        rel = {m: {n: mean_ci([per[(n, s, m)] / max(per[(n, s, "brute_force")], 1e-9) for s in seeds]) for n in ns}
               for m in methods if m != "brute_force"}
    n_seeds, flights = kept_flights(d / "flights.csv", ["clusters", "seed"]) or \
        (len({r["seed"] for r in read_csv(d / "utility_vs_clusters.csv")}), size.cluster_flights)
    p = plt()
    fig, (ax, ax2) = p.subplots(1, 2, figsize=(11.5, 4.9), layout="constrained")
    dx = dict(zip(methods, dodge(ns, len(methods))))  # a method sits at the same side in both panels
    for a, src in ((ax, mean), (ax2, rel)):
        for m in (m for m in methods if m in src):
            errorbar_ci(a, ns, [src[m][n] for n in ns], m, dx=dx[m])
        a.set_xlabel("number of clusters")
        a.set_xticks(ns)
    ax.set_ylabel(f"mean live utility ({flights} flights x {n_seeds} seeds)")
    ax.set_title("Sensitivity to the number of clusters", fontsize=10)
    ax2.set_ylabel("utility / brute force's on the same worlds")
    ax2.set_title("Relative to brute force (per seed, t across seeds)", fontsize=10)
    right = ("95% t-intervals across the training seeds of each seed's ratio on its own worlds"
             if n_seeds >= 2 else "no interval from one seed")
    legend_below(fig, [ax], ncol=5, note=(
        f"Left: {ci_note(n_seeds, flights)}; each seed flies its own worlds, "
        f"which widens these. Right: {right}. Points at one cluster count are spread sideways so that every "
        "interval shows."))
    return save(fig, d / "fig5_clusters.png")


def draw7(d: Path, size) -> Path:
    """Fig. 7 from ``numbers.json``: epochs to converge per cluster count (``epochs``)."""
    nums = json.loads((d / "numbers.json").read_text())
    ep = {a: {int(n): v for n, v in nums["epochs"][a].items()} for a in nums["epochs"]}  # PPO, then the twin
    ns = sorted(ep["proposed"])
    n_seeds = len({r["seed"] for r in read_csv(d / "epochs_to_converge.csv")})
    p = plt()
    fig, ax = p.subplots(figsize=(6.4, 4.8), layout="constrained")
    for a, dx in zip(ep, dodge(ns, 2, frac=0.25)):
        errorbar_ci(ax, ns, [ep[a][n] for n in ns], a, dx=dx)
    ax.set_xlabel("number of clusters")
    ax.set_xticks(ns)
    ax.set_ylabel(f"epochs to converge (95% of plateau; {n_seeds} seeds)")
    ax.set_title(f"Scalability ({size.sweep_epochs} epochs trained per point)")
    interval = (f"Bars: 95% t-intervals across the {n_seeds} training seeds (t over {n_seeds} values: they can "
                "reach past the epochs trained)" if n_seeds >= 2 else "One training seed: no interval")
    legend_below(fig, ax, ncol=2, note=interval + "; the two methods' points are moved slightly apart so that "
                 "both intervals show.")
    return save(fig, d / "fig7_scalability.png")
