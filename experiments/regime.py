"""The regime map (beyond the paper): where a digital twin pays off, and where it does not.

Live utility of the twin (the paper's proposed method, GAIL; and the twin planning on the intent
it inferred) over the paper's PPO with delayed perception, as a heatmap over the age of the
onboard view (the set's ``ScenarioSet.regime_age``: the `sensing` link's delay, or its contact
period, in which the DBS hears the sensors for ``regime_window`` s at the start of every period)
and the announcement lead of requests (``users.announce_lead_s``: how long before a request
starts anyone can know of it); and over the paper's PPO with erroneous perception, over the
noise level (a multiple of the scenario's ``[perception]`` sigmas on the `sensing` link) and
the lead.

Every cell is its own scenario (the run's base with that lead and that sensing link).  The
baselines are the paper's: one PPO per lead, trained with the intent on the truth of that lead's
world, flown unchanged on each cell's onboard view; the twin trains live on that lead's world
(its view, the backhaul, does not depend on the onboard link).  All methods fly the same live
worlds; each ratio of means is paired on them, with a bootstrap interval over the flights
(pooled across the training seeds).  Brute force flies them too, so each cell also has G / G_bf.

Where the twin reaches 2x (the aim) and the paper's 2.5x: the figure draws those contours where
the map reaches them, and says so where it does not (with the largest ratio and its cell).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .common import Context, legend_below, plt, read_csv, save, scenario_key, write_csv, write_flights_csv
from .harness import write_scenario
from .methods import LABELS
from .stats import fmt_ci, paired_ratio

NAME = "regime"
PAPER_CLAIM = 2.5
"""The paper's largest gain of the twin over an onboard baseline (its Fig. 5)."""
AIM = 2.0
"""The gain over the paper's PPO with delayed perception that shows the mechanism operating."""
PANELS = {"delayed": "ppo_delayed", "erroneous": "ppo_erroneous"}
"""Each panel's baseline."""
XLABEL = {"contact_period_s": "sensing contact period (s): the onboard view's age, at most",
          "delay_s": "sensing delay (s): the onboard view's age",
          "noise_x": "sensing noise (x the scenario's [perception] sigmas)"}
TWINS = {"proposed": "ratio", "proposed_planned": "planned_ratio"}
"""The twin's methods and the key of their ratio in a cell."""


def variant(ctx: Context, lead: float, panel: str | None = None, x: float | None = None) -> Path:
    """The cell's scenario: the run's base with ``announce_lead_s = lead`` and, for a panel, its
    sensing link (the delayed panel: a delay, or a contact period, 0: always connected) or its
    noise level."""
    from physical.scenario import load

    base = load(ctx.base)
    tables: dict[str, dict] = {"scenario": {"name": f"regime-L{lead:g}"}, "users": {"announce_lead_s": float(lead)}}
    name = f"L{lead:g}"
    if panel == "delayed" and ctx.scenarios.regime_age == "contact_period":
        w = ctx.size.regime_window
        tables["links.sensing"] = {"contact_period": float(x), "contact_window": float(min(w, x)) if x > 0 else 0.0}
        name += f"_P{x:g}"
    elif panel == "delayed":
        tables["links.sensing"] = {"delay": float(x)}
        name += f"_D{x:g}"
    elif panel == "erroneous":
        p = base.perception
        tables["perception"] = {"wind_noise_mps": p.wind_noise_mps * x, "request_time_noise_s": p.request_time_noise_s * x}
        name += f"_N{x:g}"
    tables["scenario"]["name"] = f"regime-{name}"
    return write_scenario(ctx.out / "scenarios" / f"regime_{name}.toml", ctx.base, tables)


def ages(ctx: Context) -> tuple:
    """The delayed panel's x values: the size's contact periods or sensing delays."""
    return ctx.size.regime_periods if ctx.scenarios.regime_age == "contact_period" else ctx.size.regime_delays


def sweep(ctx: Context) -> dict:
    """Train and fly every cell: ``{(panel, lead, x, seed): {method: result}}``."""
    from .common import evaluate_many

    sz = ctx.size
    spec = dataclasses.replace(sz.ppo, epochs=sz.sweep_epochs, eval_every=sz.sweep_eval_every)
    cells = [(p, lead, x, s) for p, xs in (("delayed", ages(ctx)), ("erroneous", sz.regime_noises))
             for lead in sz.regime_leads for x in xs for s in sz.regime_seeds if ctx.chosen([PANELS[p]])]
    leads = [(lead, s) for lead in sz.regime_leads for s in sz.regime_seeds]
    specs = []
    for lead, s in leads:  # per lead: its world's twin and the paper's PPO (trained on its truth)
        world = variant(ctx, lead)
        specs += [{"kind": "twin", "seed": s, "scenario": world, "tag": world.stem, "epochs": sz.sweep_epochs,
                   "historical": sz.sweep_demos, "eval_every": sz.sweep_epochs},
                  {"kind": "ppo", "seed": s, "scenario": world, "tag": world.stem, "spec": spec, "perception": "truth"}]
    models = ctx.trained(specs, f"{NAME}: models")
    per_lead = {k: (models[2 * j], models[2 * j + 1]) for j, k in enumerate(leads)}
    calls = []
    for p, lead, x, s in cells:
        tw, ppo = per_lead[(lead, s)]
        path = variant(ctx, lead, p, x)
        calls.append({"tag": f"regime/{path.stem}", "seed": s, "flights": sz.regime_flights, "scenario": path,
                      "world_block": s, "methods": ("brute_force", PANELS[p], *ctx.chosen(TWINS)),
                      "ppo_info": {"truth": ppo}, "twin_info": tw})
    return dict(zip(cells, evaluate_many(ctx, calls, NAME)))


def run(ctx: Context) -> dict:
    sz = ctx.size
    data = sweep(ctx)
    d = ctx.fig_dir(NAME)
    write_flights_csv(d / "flights.csv", ["panel", "lead_s", "x", "seed"], data)
    rows, nums = [], {"scenario": scenario_key(ctx.base), "panels": {}, "paper_claim": PAPER_CLAIM, "aim": AIM,
                      "seeds": list(sz.regime_seeds), "flights": sz.regime_flights}
    for p, base_method in PANELS.items():
        if not ctx.chosen([base_method]):
            continue
        xs = ages(ctx) if p == "delayed" else sz.regime_noises
        xkey = ("contact_period_s" if ctx.scenarios.regime_age == "contact_period" else "delay_s") \
            if p == "delayed" else "noise_x"
        cells = {}
        for lead in sz.regime_leads:
            for x in xs:
                def pooled(m):
                    return np.concatenate([data[(p, lead, x, s)][m]["utilities"] for s in sz.regime_seeds])

                base, bf = pooled(base_method), pooled("brute_force")
                c = {"baseline_over_bf": paired_ratio(base, bf), "baseline": float(base.mean()),
                     "brute_force": float(bf.mean()), "flights": int(len(base))}
                for t, key in TWINS.items():
                    if t not in data[(p, lead, x, sz.regime_seeds[0])]:  # a twin not flown (--methods): no ratio
                        c[key] = c[f"{t}_over_bf"] = (float("nan"),) * 3
                        c[t] = float("nan")
                        continue
                    u = pooled(t)
                    c[key] = paired_ratio(u, base)
                    c[f"{t}_over_bf"] = paired_ratio(u, bf)
                    c[t] = float(u.mean())
                cells[f"{lead:g},{x:g}"] = c
                rows.append((p, lead, x, *c["ratio"], *c["proposed_over_bf"], *c["baseline_over_bf"], c["flights"],
                             *c["planned_ratio"], *c["proposed_planned_over_bf"]))
        best = {key: max(cells.items(), key=lambda kv: np.nan_to_num(kv[1][key][0], nan=-1.0)) for key in TWINS.values()}
        nums["panels"][p] = {"baseline": base_method, "x": xkey, "leads": list(sz.regime_leads), "xs": list(xs),
                             "cells": cells, "best": {"cell": best["ratio"][0], "ratio": best["ratio"][1]["ratio"]},
                             "best_planned": {"cell": best["planned_ratio"][0],
                                              "ratio": best["planned_ratio"][1]["planned_ratio"]},
                             "reaches_claim": bool(best["ratio"][1]["ratio"][0] >= PAPER_CLAIM),
                             "claim_in_interval": sorted(k for k, c in cells.items()
                                                         if c["ratio"][1] <= PAPER_CLAIM <= c["ratio"][2]),
                             "aim_held": sorted(k for k, c in cells.items() if c["ratio"][1] >= AIM),
                             "aim_held_planned": sorted(k for k, c in cells.items() if c["planned_ratio"][1] >= AIM)}
    write_csv(d / "regime.csv", ["panel", "lead_s", "x", "ratio", "ratio_lo", "ratio_hi", "proposed_over_bf",
                                 "proposed_over_bf_lo", "proposed_over_bf_hi", "baseline_over_bf", "baseline_over_bf_lo",
                                 "baseline_over_bf_hi", "flights", "planned_ratio", "planned_ratio_lo",
                                 "planned_ratio_hi", "planned_over_bf", "planned_over_bf_lo", "planned_over_bf_hi"],
              rows)
    ctx.record(NAME, nums, section(nums))
    draw(d, sz)
    return nums


def section(nums: dict) -> str:
    lines = [f"## Regime map: where the twin pays off ({nums['flights']} live flights per cell, method and training "
             f"seed; seeds {nums['seeds']}; base `{nums['scenario']}`)", "", f"![regime]({NAME}/regime.png)", "",
             "The baselines are the paper's: the PPO trained with the intent on the truth of each lead's world, "
             "flown unchanged on the cell's delayed or noisy onboard view.", ""]
    for p, panel in nums["panels"].items():
        lab = LABELS[panel["baseline"]]
        for t, key in ((t, k) for t, k in TWINS.items()
                       if all(k in c and c[k][0] == c[k][0] for c in panel["cells"].values())):
            lines += [f"**{LABELS[t]} / {lab}** (rows: announcement lead, s; columns: {XLABEL[panel['x']]}; paired "
                      "ratio of means [95% bootstrap over flights]; then G / G_bf of the twin and of the baseline)", "",
                      "| lead \\ " + panel["x"] + " | " + " | ".join(f"{x:g}" for x in panel["xs"]) + " |",
                      "|---" * (len(panel["xs"]) + 1) + "|"]
            for lead in panel["leads"]:
                cs = [panel["cells"][f"{lead:g},{x:g}"] for x in panel["xs"]]
                lines.append(f"| {lead:g} | " + " | ".join(
                    f"{fmt_ci(c[key], 2)}; {c[f'{t}_over_bf'][0]:.2f} vs {c['baseline_over_bf'][0]:.2f}" for c in cs)
                    + " |")
            b = panel["best"] if key == "ratio" else panel["best_planned"]
            held = panel.get("aim_held" if key == "ratio" else "aim_held_planned", [])
            lines += ["", (f"The largest ratio, {fmt_ci(b['ratio'], 2)} at (lead, {panel['x']}) = ({b['cell']}), "
                           + ("reaches" if b["ratio"][0] >= PAPER_CLAIM else "falls short of")
                           + f" the paper's {PAPER_CLAIM:g}x; "
                           + (f"the lower end of the interval is at least {AIM:g} in cells "
                              + ", ".join(f"({c})" for c in held) if held
                              else f"no cell's interval lies above {AIM:g}") + "."), ""]
    lines += [f"Every flight: `{NAME}/flights.csv`.", ""]
    return "\n".join(lines)


def draw(d: Path, size=None) -> Path:
    """The heatmaps from ``regime.csv`` and ``numbers.json``: per panel (columns) and twin
    (rows: the proposed method, and the planning twin where the run flew it), each cell's
    paired ratio and its interval; the 2x and 2.5x contours where the map reaches them."""
    from matplotlib.colors import LogNorm

    nums = json.loads((d / "numbers.json").read_text())
    rows = read_csv(d / "regime.csv")
    twins = [(t, k) for t, k in TWINS.items() if k in rows[0] and any(float(r[k]) == float(r[k]) for r in rows)]
    pl = plt()
    fig, axes = pl.subplots(len(twins), 2, figsize=(12.5, 5.0 * len(twins) + 0.4), layout="constrained",
                            squeeze=False)
    ratios = [max(float(r[k]), 1e-3) for r in rows for _, k in twins]
    hi = max([PAPER_CLAIM] + ratios + [1 / r for r in ratios])  # symmetric around 1, the claim inside
    norm = LogNorm(vmin=1 / hi, vmax=hi)
    for (t, key), axrow in zip(twins, axes):
        for ax, (p, panel) in zip(axrow, nums["panels"].items()):
            leads, xs = panel["leads"], panel["xs"]
            z = np.full((len(leads), len(xs)), np.nan)
            for r in rows:
                if r["panel"] == p:
                    z[leads.index(float(r["lead_s"])), xs.index(float(r["x"]))] = float(r[key])
            im = ax.imshow(z, origin="lower", cmap="RdBu", norm=norm, aspect="auto")
            for i, lead in enumerate(leads):
                for j, x in enumerate(xs):
                    m, lo, h = panel["cells"][f"{lead:g},{x:g}"][key]
                    ax.text(j, i, f"{m:.2f}\n[{lo:.2f}, {h:.2f}]", ha="center", va="center", fontsize=7.5,
                            color="white" if abs(np.log(max(m, 1e-9))) > 0.6 * np.log(hi) else "black")
            levels = [v for v in (AIM, PAPER_CLAIM) if np.nanmax(z) >= v]
            if levels and len(leads) > 1 and len(xs) > 1:
                cs = ax.contour(z, levels=levels, colors="k", linewidths=1.2, linestyles=["--", "-"][:len(levels)])
                ax.clabel(cs, fmt=lambda v: f"{v:g}x", fontsize=7.5)
            ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
            ax.set_yticks(range(len(leads)), [f"{lead:g}" for lead in leads])
            ax.set_xlabel(XLABEL.get(panel["x"], panel["x"]), fontsize=8.5)
            ax.set_ylabel("announcement lead (s)")
            best = float(np.nanmax(z))
            ax.set_title(f"{LABELS[t]} / {LABELS[panel['baseline']]}\n"
                         + (f"contours: {', '.join(f'{v:g}x' for v in levels)}" if levels else
                            f"{AIM:g}x lies beyond this map (largest {best:.2f})"), fontsize=9.5)
    fig.colorbar(im, ax=axes, shrink=0.8, label="ratio of mean live utility (log scale; 1 = no gain)")
    legend_below(fig, axes.ravel(), note=(
        f"Each cell: its own scenario (base {nums['scenario']} with that lead and that sensing link); the baselines "
        f"are the paper's (the PPO trained on the truth of that lead's world, flown on the cell's onboard view); "
        f"{nums['flights']} live flights per method and training seed (seeds {nums['seeds']}) on the same worlds; "
        "the ratio of means, paired, [95% bootstrap interval over the flights]."))
    return save(fig, d / "regime.png")
