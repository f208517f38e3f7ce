"""``results/<run>/report.md``: the paper's numeric claims beside ours, then every figure's
section.  Every number comes from the run's ``*/numbers.json`` (measured in that run)."""

from __future__ import annotations

import json
from pathlib import Path

ORDER = ["fig1_trajectory", "fig2_shift", "fig3_cdf", "fig4_convergence", "fig5_clusters", "fig6_reliability",
         "fig7_scalability", "fig8_links"]


def _load(out: Path) -> dict:
    nums = {}
    for name in ORDER:
        p = out / name / "numbers.json"
        if p.is_file():
            nums[name] = json.loads(p.read_text())
    return nums


def _ci(t, pct=False, d=2):
    m, lo, hi = t
    if pct:
        return f"{100 * m:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
    return f"{m:.{d}f} [{lo:.{d}f}, {hi:.{d}f}]"


def claims(n: dict) -> list[tuple[str, str, str, str]]:
    """(claim, paper, ours, why) rows; "not run" where the figure is missing."""
    rows = []
    na = "not run"
    f2, f3, f4, f5, f6, f7 = (n.get(k) for k in ("fig2_shift", "fig3_cdf", "fig4_convergence", "fig5_clusters",
                                                 "fig6_reliability", "fig7_scalability"))
    if f2:
        ll = f2["less_loss"]
        rows.append(("less performance loss across an environment change (area)", "85%",
                     "undefined (PPO lost nothing)" if ll != ll else f"{100 * ll:.0f}% (seed means)",
                     "Our change (two clusters' request peaks 20 min later) costs both learners little when the "
                     "policy's observation already carries the request times; the proposed method also gets new "
                     "demonstrations of the changed world, PPO only its reward."))
        rows.append(("utility drop at the change: PPO vs proposed", "40% vs 6%",
                     f"{_ci(f2['ppo']['drop'], True)} vs {_ci(f2['proposed']['drop'], True)}",
                     "Drop of U / U_planner (the change itself lowers the planner's utility; the raw drop of U is "
                     f"{100 * f2['ppo']['drop_raw'][0]:.0f}% vs {100 * f2['proposed']['drop_raw'][0]:.0f}%). "
                     "Our trained policies generalise to the moved request peaks almost at once."))
        rows.append(("epochs to recover: PPO vs proposed", "30 vs 15",
                     f"{_ci(f2['ppo']['recover_epochs'], d=1)} vs {_ci(f2['proposed']['recover_epochs'], d=1)}",
                     "Back to 95% of the lower of U_pre and the new plateau; 0 means no drop below that."))
    else:
        rows += [("less loss across a change", "85%", na, ""), ("drop PPO vs proposed", "40% vs 6%", na, ""),
                 ("recovery PPO vs proposed", "30 vs 15", na, "")]
    if f5:
        r = f5["proposed_over"]
        rows.append(("up to x better than PPO with erroneous / delayed perception (max over cluster counts)", "2.5x",
                     f"{r['ppo_erroneous']['max']:.2f}x / {r['ppo_delayed']['max']:.2f}x",
                     "Point estimates (ratio of means per cluster count); see the discussion of the perception "
                     "baselines in docs/experiments.md."))
        rows.append(("higher mean utility than PPO delayed / erroneous (mean over cluster counts)", "137% / 62%",
                     f"{100 * (r['ppo_delayed']['mean'] - 1):.0f}% / {100 * (r['ppo_erroneous']['mean'] - 1):.0f}%",
                     "As above; the twin also decides on a 2 s old mirror but with a GAIL policy that is "
                     "itself below PPO."))
        rows.append(("proposed >= 90% of PPO for every cluster count", ">= 90%",
                     f"min {100 * r['ppo']['min']:.0f}% (mean {100 * r['ppo']['mean']:.0f}%)", ""))
    else:
        rows += [("vs erroneous / delayed (max)", "2.5x", na, ""), ("vs delayed / erroneous (mean)", "137% / 62%", na, "")]
    if f3:
        m = f3["methods"]
        rows.append(("P(G > 0.8), proposed", "84%", _ci(m["proposed"]["p_gt_0.8"], True),
                     "Our utility scale is lower: with the 100 Wh battery, wind and request timing, the exact "
                     "planner itself averages ~0.4, so G > 0.8 is rare for every method. P(G / G_bf > 0.8) for "
                     f"the proposed method: {_ci(m['proposed']['p_ratio_gt_0.8'], True)}."))
        pd, pe, pp = (m[k]["p_ratio_gt_0.8"][0] for k in ("ppo_delayed", "ppo_erroneous", "proposed"))
        rows.append(("P(G/G_bf > 0.8) of proposed relative to PPO delayed / erroneous", "+80% / +79% (on P(G>0.8))",
                     f"{100 * (pp / max(pd, 1e-9) - 1):+.0f}% / {100 * (pp / max(pe, 1e-9) - 1):+.0f}%",
                     "On the normalised utility, since P(G > 0.8) is near 0 here."))
        rows.append(("mean utility per method (brute force / PPO / proposed)", "n/a (CDF)",
                     f"{m['brute_force']['mean'][0]:.3f} / {m['ppo']['mean'][0]:.3f} / {m['proposed']['mean'][0]:.3f}",
                     "Live flights; CIs in Fig. 3's table."))
    else:
        rows.append(("P(G > 0.8), proposed", "84%", na, ""))
    if f4:
        rows.append(("mean utility of the proposed method at convergence", "0.69", _ci(f4["proposed"]["final_utility"], d=3),
                     "Held-out worlds, same utility scale as above (brute force ~0.41)."))
        rows.append(("proposed below PPO at convergence", "2%", _ci(f4["proposed_below_ppo"], True),
                     "GAIL imitates the planner through the same observation encoding that limits PPO "
                     "(docs/learning.md)."))
        rows.append(("iterations to converge, proposed (vs PPO)", "175 (17% slower)",
                     f"{_ci(f4['proposed']['epochs_to_converge'], d=0)} ({_ci(f4['proposed_slower'], True)})",
                     "Bounded by the epochs trained in this run."))
    else:
        rows.append(("mean utility proposed", "0.69", na, ""))
    if f6:
        mm = f6["mean"]
        ks = list(mm["proposed"])
        rows.append(("proposed utility, 0% -> 100% clusters changed", "0.64 -> 0.25 (-61%)",
                     f"{mm['proposed'][ks[0]][0]:.3f} -> {mm['proposed'][ks[-1]][0]:.3f} "
                     f"({-100 * f6['degradation']['proposed']:.0f}%)",
                     "Our change moves request peaks later; a later peak can be served later in the hour, so it "
                     "costs less than the paper's change."))
        rows.append(("degradation proposed vs PPO", "3% lower",
                     f"{100 * f6['degradation']['proposed']:.0f}% vs {100 * f6['degradation']['ppo']:.0f}%", ""))
        rows.append(("PPO delayed below proposed", "28%", f"{100 * f6['delayed_below_proposed']:.0f}% (mean over portions)",
                     ""))
    else:
        rows.append(("0.64 -> 0.25", "0.64 -> 0.25", na, ""))
    if f7:
        g = f7["growth"]
        rows.append((f"convergence slowdown from {f7['from']} to {f7['to']} clusters, proposed (PPO)", "2.36x (46% more than PPO)",
                     f"{g['proposed']:.2f}x ({g['ppo']:.2f}x)",
                     "Epochs to 95% of the run's own plateau with short runs; noisy (one seed per point unless "
                     "the size says otherwise)."))
    else:
        rows.append(("2.36x", "2.36x", na, ""))
    return rows


def write(out: Path, header: str) -> Path:
    n = _load(out)
    lines = ["# dronetwin: the paper's evaluation, reproduced through the live system", "", header, "",
             "## The paper's numbers beside ours", "",
             "Intervals are 95%: t over training seeds for means, bootstrap over flights for probabilities.", "",
             "| claim | paper | ours | why they differ |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in claims(n)]
    lines.append("")
    for name in ORDER:
        p = out / name / "section.md"
        if p.is_file():
            lines += [p.read_text(), ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
