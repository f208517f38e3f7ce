"""The regime map (beyond the paper): where a digital twin pays off, and where it does not.

Live utility of the proposed method over PPO with delayed perception, as a heatmap over the
staleness of the onboard view (the `sensing` link's contact period: the DBS hears the sensors
for ``contact_window`` s at the start of every period, so its view is up to a period old) and
the announcement lead of requests (``users.announce_lead_s``: how long before a request starts
anyone can know of it); and over PPO with erroneous perception, over the noise level (a
multiple of the scenario's ``[perception]`` sigmas on the `sensing` link) and the lead.

Every cell is its own scenario (the run's base with that lead and that sensing link), and every
policy is trained on the view it flies on: PPO delayed / erroneous on that cell's onboard view,
the twin live on that lead's world (the twin's view, the backhaul, does not depend on the
onboard link).  All methods fly the same live worlds; the ratio of means is paired on them, with
a bootstrap interval over the flights (pooled across the training seeds).  Brute force flies
them too, so each cell also has G / G_bf.

Where the paper's 2.5x would lie: the figure draws the 2.5 contour where the map reaches it and
says so where it does not (with the largest ratio and its cell).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .common import Context, legend_below, plt, read_csv, save, scenario_key, write_csv, write_flights_csv
from .harness import LABELS, fmt_ci, paired_ratio, write_scenario

NAME = "regime"
PAPER_CLAIM = 2.5
"""The paper's largest gain of the twin over an onboard baseline (its Fig. 5)."""
PANELS = {"delayed": ("ppo_delayed", "contact_period_s", "sensing contact period (s): the onboard view's age, at most"),
          "erroneous": ("ppo_erroneous", "noise_x", "sensing noise (x the scenario's [perception] sigmas)")}


def variant(ctx: Context, lead: float, panel: str | None = None, x: float | None = None) -> Path:
    """The cell's scenario: the run's base with ``announce_lead_s = lead`` and, for a panel, its
    sensing link (a contact period, 0: always connected) or its noise level."""
    from physical.scenario import load

    base = load(ctx.base)
    tables: dict[str, dict] = {"scenario": {"name": f"regime-L{lead:g}"}, "users": {"announce_lead_s": float(lead)}}
    name = f"L{lead:g}"
    if panel == "delayed":
        w = ctx.size.regime_window
        tables["links.sensing"] = {"contact_period": float(x), "contact_window": float(min(w, x)) if x > 0 else 0.0}
        name += f"_P{x:g}"
    elif panel == "erroneous":
        p = base.perception
        tables["perception"] = {"wind_noise_mps": p.wind_noise_mps * x, "request_time_noise_s": p.request_time_noise_s * x}
        name += f"_N{x:g}"
    tables["scenario"]["name"] = f"regime-{name}"
    return write_scenario(ctx.out / "scenarios" / f"regime_{name}.toml", ctx.base, tables)


def sweep(ctx: Context) -> dict:
    """Train and fly every cell: ``{(panel, lead, x, seed): {method: result}}``."""
    from .common import evaluate_many

    sz = ctx.size
    spec = dataclasses.replace(sz.ppo, epochs=sz.sweep_epochs, eval_every=sz.sweep_eval_every)
    cells = [(p, lead, x, s) for p, xs in (("delayed", sz.regime_periods), ("erroneous", sz.regime_noises))
             for lead in sz.regime_leads for x in xs for s in sz.regime_seeds]
    specs, paths = [], []
    for p, lead, x, s in cells:
        world, path = variant(ctx, lead), variant(ctx, lead, p, x)
        paths.append(path)
        specs += [{"kind": "twin", "seed": s, "scenario": world, "tag": world.stem, "epochs": sz.sweep_epochs,
                   "historical": sz.sweep_demos, "eval_every": sz.sweep_epochs},
                  {"kind": "ppo", "seed": s, "scenario": path, "tag": path.stem, "spec": spec, "perception": p},
                  # the proposed method's fallback flies on the cell's own sensing link: the delayed panel
                  # changes it (the cell's PPO delayed), the erroneous panel does not (the lead's)
                  {"kind": "ppo", "seed": s, "scenario": path if p == "delayed" else world,
                   "tag": (path if p == "delayed" else world).stem, "spec": spec, "perception": "delayed"}]
    models = ctx.trained(specs, f"{NAME}: models")
    calls = []
    for j, ((p, lead, x, s), path) in enumerate(zip(cells, paths)):
        tw, ppo, fallback = models[3 * j:3 * j + 3]
        base_method = PANELS[p][0]
        calls.append({"tag": f"regime/{path.stem}", "seed": s, "flights": sz.regime_flights, "scenario": path,
                      "world_block": s, "methods": ("brute_force", base_method, "proposed"),
                      "ppo_info": {base_method: ppo, "proposed": fallback}, "twin_info": tw})
    return dict(zip(cells, evaluate_many(ctx, calls, NAME)))


def run(ctx: Context) -> dict:
    sz = ctx.size
    data = sweep(ctx)
    d = ctx.fig_dir(NAME)
    write_flights_csv(d / "flights.csv", ["panel", "lead_s", "x", "seed"], data)
    rows, nums = [], {"scenario": scenario_key(ctx.base), "panels": {}, "paper_claim": PAPER_CLAIM,
                      "seeds": list(sz.regime_seeds), "flights": sz.regime_flights}
    for p, (base_method, xkey, _) in PANELS.items():
        xs = sz.regime_periods if p == "delayed" else sz.regime_noises
        cells = {}
        for lead in sz.regime_leads:
            for x in xs:
                def pooled(m):
                    return np.concatenate([data[(p, lead, x, s)][m]["utilities"] for s in sz.regime_seeds])

                prop, base, bf = pooled("proposed"), pooled(base_method), pooled("brute_force")
                c = {"ratio": paired_ratio(prop, base), "proposed_over_bf": paired_ratio(prop, bf),
                     "baseline_over_bf": paired_ratio(base, bf), "proposed": float(prop.mean()),
                     "baseline": float(base.mean()), "brute_force": float(bf.mean()), "flights": int(len(prop))}
                cells[f"{lead:g},{x:g}"] = c
                rows.append((p, lead, x, *c["ratio"], *c["proposed_over_bf"], *c["baseline_over_bf"], c["flights"]))
        best = max(cells.items(), key=lambda kv: kv[1]["ratio"][0])
        nums["panels"][p] = {"baseline": base_method, "x": xkey, "leads": list(sz.regime_leads), "xs": list(xs),
                             "cells": cells, "best": {"cell": best[0], "ratio": best[1]["ratio"]},
                             "reaches_claim": bool(best[1]["ratio"][0] >= PAPER_CLAIM),
                             "claim_in_interval": sorted(k for k, c in cells.items()
                                                         if c["ratio"][1] <= PAPER_CLAIM <= c["ratio"][2])}
    write_csv(d / "regime.csv", ["panel", "lead_s", "x", "ratio", "ratio_lo", "ratio_hi", "proposed_over_bf",
                                 "proposed_over_bf_lo", "proposed_over_bf_hi", "baseline_over_bf", "baseline_over_bf_lo",
                                 "baseline_over_bf_hi", "flights"], rows)
    ctx.record(NAME, nums, section(nums))
    draw(d, sz)
    return nums


def section(nums: dict) -> str:
    lines = [f"## Regime map: where the twin pays off ({nums['flights']} live flights per cell, method and training "
             f"seed; seeds {nums['seeds']}; base `{nums['scenario']}`)", "", f"![regime]({NAME}/regime.png)", ""]
    for p, panel in nums["panels"].items():
        lab = LABELS[panel["baseline"]]
        lines += [f"**Proposed / {lab}** (rows: announcement lead, s; columns: {PANELS[p][2]}; paired ratio of means "
                  "[95% bootstrap over flights]; then G / G_bf of the proposed method and of the baseline)", "",
                  "| lead \\ " + panel["x"] + " | " + " | ".join(f"{x:g}" for x in panel["xs"]) + " |",
                  "|---" * (len(panel["xs"]) + 1) + "|"]
        for lead in panel["leads"]:
            cs = [panel["cells"][f"{lead:g},{x:g}"] for x in panel["xs"]]
            lines.append(f"| {lead:g} | " + " | ".join(
                f"{fmt_ci(c['ratio'], 2)}; {c['proposed_over_bf'][0]:.2f} vs {c['baseline_over_bf'][0]:.2f}" for c in cs)
                + " |")
        b = panel["best"]
        inside = panel.get("claim_in_interval", [])
        lines += ["", (f"The largest ratio, {fmt_ci(b['ratio'], 2)} at (lead, {panel['x']}) = ({b['cell']}), "
                       + ("reaches" if panel["reaches_claim"] else "falls short of")
                       + f" the paper's {PAPER_CLAIM:g}x"
                       + (f"; {PAPER_CLAIM:g} is inside the interval of cells " + ", ".join(f"({c})" for c in inside)
                          if inside else f"; no cell's interval holds {PAPER_CLAIM:g}") + "."), ""]
    lines += [f"Every flight: `{NAME}/flights.csv`.", ""]
    return "\n".join(lines)


def draw(d: Path, size=None) -> Path:
    """The two heatmaps from ``regime.csv`` and ``numbers.json``: each cell's paired ratio and
    its interval; the 2.5 contour where the map reaches it."""
    from matplotlib.colors import LogNorm

    nums = json.loads((d / "numbers.json").read_text())
    rows = read_csv(d / "regime.csv")
    pl = plt()
    fig, axes = pl.subplots(1, 2, figsize=(12.5, 5.4), layout="constrained")
    ratios = [max(float(r["ratio"]), 1e-3) for r in rows]
    hi = max([PAPER_CLAIM] + ratios + [1 / r for r in ratios])  # symmetric around 1, the claim inside
    norm = LogNorm(vmin=1 / hi, vmax=hi)
    for ax, (p, panel) in zip(axes, nums["panels"].items()):
        leads, xs = panel["leads"], panel["xs"]
        z = np.full((len(leads), len(xs)), np.nan)
        for r in rows:
            if r["panel"] == p:
                z[leads.index(float(r["lead_s"])), xs.index(float(r["x"]))] = float(r["ratio"])
        im = ax.imshow(z, origin="lower", cmap="RdBu", norm=norm, aspect="auto")
        for i, lead in enumerate(leads):
            for j, x in enumerate(xs):
                c = panel["cells"][f"{lead:g},{x:g}"]
                m, lo, h = c["ratio"]
                ax.text(j, i, f"{m:.2f}\n[{lo:.2f}, {h:.2f}]", ha="center", va="center", fontsize=7.5,
                        color="white" if abs(np.log(max(m, 1e-9))) > 0.6 * np.log(hi) else "black")
        if np.nanmax(z) >= PAPER_CLAIM and len(leads) > 1 and len(xs) > 1:
            ax.contour(z, levels=[PAPER_CLAIM], colors="k", linewidths=1.2, linestyles="--")
        ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
        ax.set_yticks(range(len(leads)), [f"{lead:g}" for lead in leads])
        ax.set_xlabel(PANELS[p][2], fontsize=8.5)
        ax.set_ylabel("announcement lead (s)")
        b = panel["best"]
        ax.set_title(f"proposed / {LABELS[panel['baseline']]}\n"
                     + (f"dashed: the paper's {PAPER_CLAIM:g}x" if np.nanmax(z) >= PAPER_CLAIM else
                        f"the paper's {PAPER_CLAIM:g}x lies beyond this map (largest {b['ratio'][0]:.2f})"),
                     fontsize=9.5)
    fig.colorbar(im, ax=axes, shrink=0.8, label="ratio of mean live utility (log scale; 1 = no gain)")
    legend_below(fig, axes, note=(
        f"Each cell: its own scenario (base {nums['scenario']} with that lead and that sensing link), every policy "
        f"trained on the view it flies on; {nums['flights']} live flights per method and training seed "
        f"(seeds {nums['seeds']}) on the same worlds; the ratio of means, paired, [95% bootstrap interval over "
        "the flights]."))
    return save(fig, d / "regime.png")
