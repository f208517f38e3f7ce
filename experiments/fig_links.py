"""Beyond the paper: live utility of every method vs the `sensing` delay, vs the value-noise
sigma on `sensing` (a multiple of the scenario's ``[perception]`` sigmas: wind 3 m/s, request
times 600 s), and vs the loss rate of the `air` link (both directions).  Models: the paper
scenario's, training seed by seed."""

from __future__ import annotations

from .common import Context, errorbar_ci, evaluate_methods, plt, write_csv, write_flights_csv
from .harness import LABELS, METHODS, fmt_ci, progress_bar, seed_ci

NAME = "fig8_links"


def _sweep(ctx, kind, values):
    sz = ctx.size
    res = {}
    for v, s in progress_bar([(v, s) for v in values for s in sz.live_seeds], desc=f"{NAME} {kind}", unit="point"):
        if kind == "delay":
            r = evaluate_methods(ctx, f"links/delay{v:g}", s, sz.flights, world_block=s, delay=v,
                                 methods=("brute_force", "ppo", "proposed"))
            r["ppo_delayed"], r["ppo_erroneous"] = r["ppo"], None
        elif kind == "noise":
            r = evaluate_methods(ctx, f"links/noise{v:g}", s, sz.flights, world_block=s, noise=v,
                                 methods=("brute_force", "ppo_erroneous", "proposed"),
                                 extra_tables={"links.sensing": {"noise": _noise(ctx, v)}})
            r["ppo"], r["ppo_delayed"] = None, None
        else:
            r = evaluate_methods(ctx, f"links/airloss{v:g}", s, sz.flights, world_block=s,
                                 extra_tables={"links.air": {"loss": float(v)}})
        res[(v, s)] = r
    return res


def _noise(ctx, k):
    from physical.scenario import load

    from .common import PAPER

    p = load(PAPER).perception
    return {"wind_u": p.wind_noise_mps * k, "wind_v": p.wind_noise_mps * k, "request_times": p.request_time_noise_s * k}


def run(ctx: Context) -> dict:
    sz = ctx.size
    sweeps = {"delay": sz.delays, "noise": sz.noises, "air_loss": sz.air_losses}
    d = ctx.fig_dir(NAME)
    nums, rows, flights = {}, [], {}
    pl = plt()
    fig, axes = pl.subplots(1, 3, figsize=(13, 4))
    lines = [f"## Beyond the paper: utility vs link faults (seeds {list(sz.live_seeds)}, {sz.flights} live flights per "
             "point and method)", "", f"![links]({NAME}/fig8_links.png)", "",
             "In the delay sweep the onboard PPO flies with that `sensing` delay (so 'PPO' and 'PPO delayed' are "
             "one curve); in the noise sweep with that noise and no delay; the proposed method keeps the twin and "
             "its `sensing` link (fallback only) gets the same fault. In the `air` loss sweep only the proposed "
             "method uses `air` (the twin's actuations), so the onboard baselines do not change with it. Values: "
             "delay in s, noise in multiples of the scenario's sigmas (`perception.wind_noise_mps`, "
             "`perception.request_time_noise_s`), `air` loss as the probability a message is dropped.", ""]
    for ax, (kind, vals) in zip(axes, sweeps.items()):
        res = _sweep(ctx, kind, vals)
        flights.update({(kind, v, s): {m: x for m, x in r.items() if not (kind == "delay" and m == "ppo_delayed")}
                        for (v, s), r in res.items()})  # the delay sweep's PPO is PPO delayed: one row each
        nums[kind] = {}
        shown = [m for m in METHODS if res[(vals[0], sz.live_seeds[0])].get(m) is not None]
        if kind == "delay":
            shown = [m for m in shown if m != "ppo_delayed"]
        for m in shown:
            mc = {v: seed_ci([res[(v, s)][m]["utilities"] for s in sz.live_seeds]) for v in vals}
            nums[kind][m] = {str(v): x for v, x in mc.items()}
            rows += [(kind, v, m, mc[v][0], mc[v][1], mc[v][2]) for v in vals]
            errorbar_ci(ax, vals, [mc[v] for v in vals],
                        label=LABELS[m] if kind != "delay" or m != "ppo" else "PPO (onboard)")
        ax.set_xlabel({"delay": "sensing delay (s)", "noise": "noise (x scenario sigmas)",
                       "air_loss": "air loss rate"}[kind])
        ax.set_ylabel("mean live utility")
        ax.legend(fontsize=7)
        lines += [f"**{kind}**", "", "| value | " + " | ".join(LABELS[m] for m in shown) + " |",
                  "|---" * (len(shown) + 1) + "|"]
        lines += [f"| {v:g} | " + " | ".join(fmt_ci(tuple(nums[kind][m][str(v)])) for m in shown) + " |" for v in vals]
        lines.append("")
    fig.tight_layout()
    fig.savefig(d / "fig8_links.png", dpi=120)
    pl.close(fig)
    write_csv(d / "utility_vs_faults.csv", ["sweep", "value", "method", "mean", "ci_lo", "ci_hi"], rows)
    write_flights_csv(d / "flights.csv", ["sweep", "value", "seed"], flights)
    lines += [f"Every flight: `{NAME}/flights.csv`.", ""]
    ctx.record(NAME, nums, "\n".join(lines))
    return nums
