"""Beyond the paper: live utility of every method vs the `sensing` delay, vs the value-noise
sigma on `sensing` (a multiple of the scenario's ``[perception]`` sigmas: wind 3 m/s, request
times 600 s), and vs the loss rate of the `air` link (both directions).  Models: the paper
scenario's, training seed by seed."""

from __future__ import annotations

import json
from pathlib import Path

from .common import (Context, ci_note, dodge, errorbar_ci, evaluate_many, kept_flights, legend_below, plt, save,
                     write_csv, write_flights_csv)
from .methods import ALL_METHODS, LABELS, SWEEP_METHODS
from .stats import fmt_ci, seed_ci

METHODS = ALL_METHODS

NAME = "fig8_links"


def _calls(ctx, kind, values) -> list[tuple[tuple, dict]]:
    """The points of one sweep, ``((value, seed), evaluate_methods keyword arguments)``."""
    sz = ctx.size
    out = []
    for v, s in [(v, s) for v in values for s in sz.live_seeds]:
        call = {"seed": s, "flights": sz.flights, "world_block": s}
        if kind == "delay":
            call.update(tag=f"links/delay{v:g}", delay=v,
                        methods=("brute_force", "ppo_delayed", "ppo_delayed_own", "proposed"))
        elif kind == "noise":
            call.update(tag=f"links/noise{v:g}", noise=v,
                        methods=("brute_force", "ppo_erroneous", "ppo_erroneous_own", "proposed"),
                        extra_tables={"links.sensing": {"noise": _noise(ctx, v)}})
        else:
            call.update(tag=f"links/airloss{v:g}", extra_tables={"links.air": {"loss": float(v)}},
                        methods=SWEEP_METHODS)
        out.append(((v, s), call))
    return out


def _sweeps(ctx, sweeps: dict) -> dict:
    """Every point of every sweep, flown in one fan-out: ``{kind: {(value, seed): {method:
    result or None (not flown in that sweep)}}}``."""
    calls = [(kind, key, call) for kind, vals in sweeps.items() for key, call in _calls(ctx, kind, vals)
             if ctx.chosen(call.get("methods") or METHODS) != ("brute_force",)]
    got = evaluate_many(ctx, [c for _, _, c in calls], NAME)
    res: dict = {kind: {} for kind in sweeps}
    for (kind, key, _), r in zip(calls, got):
        res[kind][key] = {m: r.get(m) for m in METHODS}
    return res


def _noise(ctx, k):
    from physical.scenario import load

    p = load(ctx.base).perception
    return {"wind_u": p.wind_noise_mps * k, "wind_v": p.wind_noise_mps * k, "request_times": p.request_time_noise_s * k}


def run(ctx: Context) -> dict:
    sz = ctx.size
    sweeps = {"delay": sz.delays, "noise": sz.noises, "air_loss": sz.air_losses}
    d = ctx.fig_dir(NAME)
    nums, rows, flights = {}, [], {}
    lines = [f"## Beyond the paper: utility vs link faults (seeds {list(sz.live_seeds)}, {sz.flights} live flights per "
             "point and method)", "", f"![links]({NAME}/fig8_links.png)", "",
             "In the delay sweep PPO delayed (the paper's: the PPO trained on the truth) and PPO delayed trained on "
             "its view (the scenario's own sensing view) fly with that `sensing` delay; in the noise sweep the two PPO "
             "erroneous with that noise and no delay; the proposed method keeps the twin and its `sensing` link "
             "(fallback only) gets the same fault. In the `air` loss sweep only the proposed "
             "method uses `air` (the twin's actuations), so the onboard baselines do not change with it. Values: "
             "delay in s, noise in multiples of the scenario's sigmas (`perception.wind_noise_mps`, "
             "`perception.request_time_noise_s`), `air` loss as the probability a message is dropped.", ""]
    every = _sweeps(ctx, sweeps)
    for kind, vals in sweeps.items():
        res = every[kind]
        if not res:  # nothing but brute force chosen for this sweep (--methods)
            continue
        flights.update({(kind, v, s): {m: x for m, x in r.items() if x is not None} for (v, s), r in res.items()})
        nums[kind] = {}
        shown = [m for m in METHODS if res[(vals[0], sz.live_seeds[0])].get(m) is not None]
        for m in shown:
            mc = {v: seed_ci([res[(v, s)][m]["utilities"] for s in sz.live_seeds]) for v in vals}
            nums[kind][m] = {str(v): x for v, x in mc.items()}
            rows += [(kind, v, m, mc[v][0], mc[v][1], mc[v][2]) for v in vals]
        lines += [f"**{kind}**", "", "| value | " + " | ".join(LABELS[m] for m in shown) + " |",
                  "|---" * (len(shown) + 1) + "|"]
        lines += [f"| {v:g} | " + " | ".join(fmt_ci(tuple(nums[kind][m][str(v)])) for m in shown) + " |" for v in vals]
        lines.append("")
    write_csv(d / "utility_vs_faults.csv", ["sweep", "value", "method", "mean", "ci_lo", "ci_hi"], rows)
    write_flights_csv(d / "flights.csv", ["sweep", "value", "seed"], flights)
    lines += [f"Every flight: `{NAME}/flights.csv`.", ""]
    ctx.record(NAME, nums, "\n".join(lines))
    draw(d, sz)
    return nums


TITLES = {"delay": "(a) sensing delay: both PPO delayed fly with it",
          "noise": "(b) sensing noise: both PPO erroneous fly with it",
          "air_loss": "(c) air loss: only the proposed method uses air"}
XLABELS = {"delay": "sensing delay (s)", "noise": "noise (x scenario sigmas)", "air_loss": "air loss rate"}


def draw(d: Path, size) -> Path:
    """The three sweeps, each method's mean live utility per value, from ``numbers.json``."""
    nums = json.loads((d / "numbers.json").read_text())
    seeds, flights = kept_flights(d / "flights.csv", ["sweep", "value", "seed"]) or (len(size.live_seeds), size.flights)
    pl = plt()
    fig, axes = pl.subplots(1, 3, figsize=(13.5, 4.9), layout="constrained")
    for ax, kind in zip(axes, ("delay", "noise", "air_loss")):
        shown = [m for m in METHODS if m in nums.get(kind, {})]
        if not shown:
            ax.set_axis_off()
            continue
        vals = sorted(float(v) for v in nums[kind][shown[0]])
        dx = dict(zip(METHODS, dodge(vals, len(METHODS))))  # a method sits at the same side in every panel
        for m in shown:
            by = {float(v): x for v, x in nums[kind][m].items()}
            errorbar_ci(ax, vals, [by[v] for v in vals], m, dx=dx[m])
        ax.set_xticks(vals)
        ax.set_xlabel(XLABELS[kind])
        ax.set_ylabel("mean live utility")
        ax.set_title(TITLES[kind], fontsize=9.5)
    legend_below(fig, axes, ncol=5, note=(
        f"Bars: {ci_note(seeds, flights)}. Points at one value are spread sideways so that every interval "
        "shows. The onboard baselines do not use air, so in (c) they are flat by construction."))
    return save(fig, d / "fig8_links.png")
