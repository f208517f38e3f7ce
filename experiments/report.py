"""``results/<run>/report.md``: the paper's numeric claims beside ours, then every figure's
section.  Every number comes from the run's ``*/numbers.json`` (measured in that run).

``python -m experiments.report --redraw DIR [DIR ...]`` draws every figure of a run directory
again from the CSVs and ``numbers.json`` beside each PNG (no training, no flight; nothing but
the PNGs is written, and Fig. 1's map for a run that kept none: ``fig_trajectory.flown_map``).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from dataclasses import dataclass

from .fig_shift import less_loss_text
from .methods import LABELS
from .stats import fmt_ci, fmt_pct

ORDER = ["fig1_trajectory", "fig2_shift", "fig2b_intent_shift", "fig3_cdf", "fig4_convergence", "fig5_clusters", "fig6_reliability",
         "fig7_scalability", "fig8_links", "regime", "fleet"]


def _load(out: Path) -> dict:
    nums = {}
    for name in ORDER:
        p = out / name / "numbers.json"
        if p.is_file():
            nums[name] = json.loads(p.read_text())
    return nums


def _ci(t, pct=False, d=2):
    if pct:
        m, lo, hi = t
        return fmt_pct(m) + (" (one value: no interval)" if lo != lo else f" [{fmt_pct(lo, unit='')}, {fmt_pct(hi, unit='')}]")
    return fmt_ci(t, d)


def _lasting(f: dict) -> str:
    """Fig. 2b's why: how much of each area is a new plateau below R before the change."""
    ms = [k for k in ("ppo", "proposed", "proposed_window") if k in f]
    name = {"ppo": "PPO", "proposed": "proposed", "proposed_window": "the window"}
    return (" R before the change -> plateau after: " + ", ".join(
        f"{name[k]} {f[k]['r_pre'][0]:.2f} -> {f[k]['plateau_post'][0]:.2f}" for k in ms)
        + f". Of each area, the lasting gap (R before - plateau) x the {f['post_points']} evaluations from "
          "the change on makes "
        + ", ".join(f"{name[k]} {f[k]['area_lasting'][0]:.2f}" for k in ms)
        + ": the area measures mostly how far below its own start a learner settles, the recovery "
          "epochs only how soon it reaches 95% of its new plateau.")


def _growth_why(f7: dict) -> str:
    """Fig. 7's why: a growth ratio is only as good as its smallest-size value."""
    ep = {a: {int(k): v[0] for k, v in f7["epochs"][a].items()} for a in f7["epochs"]}
    lo, out = f7["from"], []
    p = ep["proposed"]
    n_min = min(p, key=p.get)
    if p[lo] > p[n_min]:
        out.append(f"The proposed method's {lo}-cluster value ({p[lo]:.1f} epochs) is above its smallest "
                   f"({p[n_min]:.1f} at {n_min}): the measure dates a curve that reaches the 95% line early and "
                   "dips below it later by its last dip, which can inflate the denominator (docs/experiments.md)")
    out.append(f"PPO's {lo}-cluster value is {ep['ppo'][lo]:.1f} epochs, which a ratio magnifies")
    return " " + "; ".join(out) + "."


@dataclass(frozen=True)
class Claim:
    """One row of the claims table: the paper's number beside ours."""

    claim: str
    paper: str
    ours: str
    """Measured against the paper's definitions (its PPO trained with full knowledge; its delayed and
    erroneous baselines that same policy on the `sensing` link's view)."""
    beside: str
    """The same measure against ours beyond the paper: the baselines retrained on their own view,
    the twin planning on its inferred intent ("" where none applies)."""
    why: str


NA = "not run"


def _get(d, *keys):
    """``d[k0][k1]...``, or None where any is missing."""
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _x(v) -> str:
    return "n/a" if v is None else f"{v:.2f}x"


def _shift_claims(n: dict, dt: bool) -> list[Claim]:
    f2 = n.get("fig2_shift")
    if not f2 or not {"ppo", "proposed"} <= set(f2):
        return [Claim("less loss across a change", "85%", NA, "", ""),
                Claim("drop PPO vs proposed", "40% vs 6%", NA, "", ""),
                Claim("recovery PPO vs proposed", "30 vs 15", NA, "", "")]
    pl, q, g = f2["planner"], f2["ppo"], f2["proposed"]
    own = f2.get("ppo_delayed_own")
    small = max(q["drop"][0], g["drop"][0]) < 0.05
    carry = ("Both learners carry over to the changed world almost at once, so there is little loss to compare: "
             "the observation encodes each cluster's pending requests, so a moved peak is seen rather than learned "
             "(our reading)." if small else
             "The proposed method also receives demonstrations of the changed world; PPO only its reward.")
    beside = ""
    if own:
        a_o = own["area_loss"][0]
        beside = (f"PPO trained on its onboard view: area {_ci(own['area_loss'])}, drop {_ci(own['drop'], True)}; "
                  f"less loss with the proposed method than it: "
                  + (fmt_pct(1 - g["area_loss"][0] / a_o) if a_o > 1e-9 else "undefined (it lost nothing)"))
    return [
        Claim("less performance loss across an environment change (area)", "85%", less_loss_text(f2), beside,
              f"Loss area on R = U / U_planner (the change moves the exact planner's utility from {pl['before']:.3f} "
              f"to {pl['after']:.3f}). Areas: PPO {_ci(q['area_loss'])}, proposed {_ci(g['area_loss'])}. The "
              "paper's PPO sees the truth (full knowledge)" + (", the twin its own view (backhaul and forecast). "
                                                                if dt else ", as the twin does here. ") + carry),
        Claim("utility drop at the change: PPO vs proposed", "40% vs 6%",
              f"{_ci(q['drop'], True)} vs {_ci(g['drop'], True)}", "",
              f"Drop of R; the raw drop of U (which includes the environment's own loss) is "
              f"{fmt_pct(q['drop_raw'][0])} vs {fmt_pct(g['drop_raw'][0])}. The paper does not define its measure."),
        Claim("epochs to recover: PPO vs proposed", "30 vs 15",
              f"{_ci(q['recover_epochs'], d=1)} vs {_ci(g['recover_epochs'], d=1)}", "",
              "Epochs until R is back to 95% of the lower of R before and the new plateau (0: it never fell below)."),
    ]


def _intent_claims(n: dict, dt: bool) -> list[Claim]:
    f2b = n.get("fig2b_intent_shift")
    if not f2b or not {"ppo", "proposed"} <= set(f2b):
        return []
    q, g = f2b["ppo"], f2b["proposed"]
    window = (f", proposed training on its most recent demonstrations only {_ci(f2b['proposed_window']['area_loss'])}"
              f" (less loss than PPO: {less_loss_text(f2b, 'less_loss_window', 'proposed_window')})"
              if "proposed_window" in f2b else "")
    detect = (f", proposed finding the change in its demonstrations itself (`detect_change`) "
              f"{_ci(f2b['proposed_detect']['area_loss'])} (less loss than PPO: "
              f"{less_loss_text(f2b, 'less_loss_detect', 'proposed_detect')}; changes found in "
              f"{sum(1 for v in f2b['changes_found'].values() if v)} of {len(f2b['changes_found'])} seeds, one test: "
              "every seed receives the same demonstrations)" if "proposed_detect" in f2b else "")
    return [Claim("the same three across an intent change (Fig. 2b, not the paper's change): less loss; drop PPO vs "
                  "proposed; epochs to recover", "85%; 40% vs 6%; 30 vs 15",
                  less_loss_text(f2b) + f"; {_ci(q['drop'], True)} vs {_ci(g['drop'], True)}; "
                  f"{_ci(q['recover_epochs'], d=1)} vs {_ci(g['recover_epochs'], d=1)}", "",
                  f"Areas of loss (R x epochs): PPO {_ci(q['area_loss'])}, proposed {_ci(g['area_loss'])}" + window
                  + detect + ". A change that makes the learned policy wrong."
                  + (_lasting(f2b) if "post_points" in f2b else ""))]


def _keeps(mm: dict, m: str, ks: list) -> float:
    """The share of the paper's PPO's utility (sums over the cluster counts) method ``m`` keeps."""
    return sum(mm[m][k][0] for k in ks) / max(sum(mm["ppo"][k][0] for k in ks), 1e-9)


def _cluster_claims(n: dict, dt: bool) -> list[Claim]:
    f5 = n.get("fig5_clusters")
    if not f5 or not {"ppo", "ppo_delayed", "ppo_erroneous"} <= set(f5.get("proposed_over", {})):
        return [Claim("vs erroneous / delayed (max)", "2.5x", NA, "", ""),
                Claim("vs delayed / erroneous (mean)", "137% / 62%", NA, "", "")]
    r, mm = f5["proposed_over"], f5["mean"]
    pl = f5.get("planned_over", {})
    ks = list(mm["brute_force"])
    own = all(f"{b}_own" in r for b in ("ppo_erroneous", "ppo_delayed"))

    def beside(key: str, fmt, order: tuple) -> str:
        """Ours beside the paper's, in the ``order`` of the paper's two baselines the row names."""
        parts = []
        if own:
            parts.append("over the baselines retrained on their own view " + " / ".join(
                fmt(r[f"{b}_own"][key]) for b in order))
        if all(b in pl for b in order):
            parts.append("the planning twin over the paper's " + " / ".join(fmt(pl[b][key]) for b in order))
        return "; ".join(parts)

    keep = ", ".join(f"{LABELS[m]} {_keeps(mm, m, ks):.2f}" for m in ("ppo_delayed", "ppo_erroneous", "proposed",
                                                                       "ppo_delayed_own", "ppo_erroneous_own",
                                                                       "proposed_planned") if m in mm)
    why = ("The gain over a baseline is bounded by what its perception costs it. Of the paper's PPO's utility "
           f"(full knowledge; means over cluster counts) these keep: {keep}.")
    md = {b: r[b]["mean"] - 1 for b in r}
    rows = [
        Claim("up to x better than PPO with erroneous / delayed perception (max over cluster counts)", "2.5x",
              f"{r['ppo_erroneous']['max']:.2f}x / {r['ppo_delayed']['max']:.2f}x",
              beside("max", _x, ("ppo_erroneous", "ppo_delayed")), why),
        Claim("higher mean utility than PPO delayed / erroneous (mean over cluster counts)", "137% / 62%",
              f"{fmt_pct(md['ppo_delayed'], True)} / {fmt_pct(md['ppo_erroneous'], True)}",
              beside("mean", lambda v: fmt_pct(v - 1, True), ("ppo_delayed", "ppo_erroneous")) if own else "",
              "Ratio of means per cluster count, averaged; the same bound as the row above."),
    ]
    per = r["ppo"]["per_n"]
    cur = _get(r, "ppo_current", "min")
    rows.append(Claim("proposed >= 90% of PPO for every cluster count", ">= 90%",
                      f"min {r['ppo']['min']:.3f}x at {min(per, key=per.get)} clusters (mean {r['ppo']['mean']:.2f}x)",
                      "; ".join(x for x in (
                          f"over the PPO on a perfect current link: min {cur:.3f}x" if cur is not None else "",
                          f"the planning twin over the paper's PPO: min {pl['ppo']['min']:.3f}x"
                          if "ppo" in pl else "") if x),
                      "Ratio of the mean live utilities per cluster count, over the same worlds; the paired intervals "
                      "are in the Fig. 5 section. The paper's PPO decides on the truth, every request of the flight "
                      "included; the twin on what the backhaul and its forecast tell. " + (
                          "Below 0.90 at " + ", ".join(f"{k} clusters ({v:.3f})" for k, v in per.items() if v < 0.9) + "."
                          if r["ppo"]["min"] < 0.9 else "The claim holds at every count.")))
    deg = {m: 1 - mm[m][ks[-1]][0] / max(mm[m][ks[0]][0], 1e-9) for m in mm}
    rows.append(Claim(f"less degradation from {ks[0]} to {ks[-1]} clusters than PPO delayed / erroneous", "6% / 22%",
                      f"{fmt_pct(deg['ppo_delayed'] - deg['proposed'], unit='')} / "
                      f"{fmt_pct(deg['ppo_erroneous'] - deg['proposed'], unit='')} points",
                      f"over the retrained: {fmt_pct(deg['ppo_delayed_own'] - deg['proposed'], unit='')} / "
                      f"{fmt_pct(deg['ppo_erroneous_own'] - deg['proposed'], unit='')} points"
                      if "ppo_delayed_own" in deg and "ppo_erroneous_own" in deg else "",
                      f"Utility lost from {ks[0]} to {ks[-1]} clusters (seed means): " + ", ".join(
                          f"{LABELS[m]} {fmt_pct(v)}" for m, v in deg.items() if m != "brute_force")
                      + ". The paper does not say whether its figures are points or relative; ours are points."))
    return rows


def _cdf_claims(n: dict, dt: bool) -> list[Claim]:
    f3 = n.get("fig3_cdf")
    if not f3 or not {"ppo", "ppo_delayed", "ppo_erroneous", "proposed"} <= set(f3["methods"]):
        return [Claim("P(G > 0.8), proposed", "84%", NA, "", "")]
    m = f3["methods"]
    pd, pe, pp = (m[k]["p_ratio_gt_0.8"][0] for k in ("ppo_delayed", "ppo_erroneous", "proposed"))
    own = [m[k]["p_ratio_gt_0.8"][0] for k in ("ppo_delayed_own", "ppo_erroneous_own") if k in m]
    shown = [k for k in ("brute_force", "ppo", "ppo_erroneous", "ppo_delayed", "proposed") if k in m]
    more = [k for k in m if k not in shown]
    return [
        Claim("P(G > 0.8), proposed", "84%", _ci(m["proposed"]["p_gt_0.8"], True),
              f"planning twin {_ci(m['proposed_planned']['p_gt_0.8'], True)}" if "proposed_planned" in m else "",
              f"Our utility scale is lower: the exact planner with perfect knowledge averages "
              f"{m['brute_force']['mean'][0]:.2f} and has P(G > 0.8) = {fmt_pct(m['brute_force']['p_gt_0.8'][0])} "
              "(100 Wh battery, wind, request timing: not every requesting user can be reached). On the utility "
              f"relative to brute force, P(G / G_bf > 0.8) = {_ci(m['proposed']['p_ratio_gt_0.8'], True)} for the "
              "proposed method."),
        Claim("P(G > 0.8) of proposed higher than PPO delayed / erroneous", "+80% / +79%",
              f"{fmt_pct(pp / max(pd, 1e-9) - 1, True)} / {fmt_pct(pp / max(pe, 1e-9) - 1, True)} "
              "(on P(G / G_bf > 0.8))",
              f"over the retrained: {fmt_pct(pp / max(own[0], 1e-9) - 1, True)} / "
              f"{fmt_pct(pp / max(own[1], 1e-9) - 1, True)}" if len(own) == 2 else "",
              f"P(G / G_bf > 0.8): " + ", ".join(f"{LABELS[k]} {fmt_pct(m[k]['p_ratio_gt_0.8'][0])}" for k in m
                                                 if k != "brute_force")
              + ". On P(G > 0.8) itself every method is near 0 (row above)."),
        Claim("mean live utility: " + " / ".join(LABELS[k] for k in shown), "n/a",
              " / ".join(f"{m[k]['mean'][0]:.3f}" for k in shown),
              " / ".join(f"{LABELS[k]} {m[k]['mean'][0]:.3f}" for k in more),
              "Live flights over zenoh; 95% intervals in the Fig. 3 section."),
    ]


def _convergence_claims(n: dict, dt: bool) -> list[Claim]:
    f3, f4 = n.get("fig3_cdf"), n.get("fig4_convergence")
    if not f4 or not {"ppo", "proposed"} <= set(f4):
        return [Claim("mean utility of the proposed method at convergence", "0.69", NA, "", "")]
    return [
        Claim("mean utility of the proposed method at convergence", "0.69", _ci(f4["proposed"]["final_utility"], d=3),
              "", "Held-out worlds; the same scale difference as for P(G > 0.8)" + (
                  f" (brute force {f3['methods']['brute_force']['mean'][0]:.2f} on the live worlds)." if f3 else ".")),
        Claim("proposed below PPO at convergence", "2%", _ci(f4["proposed_below_ppo"], True), "",
              "Held-out utility at the end of training, each on its view: the paper's PPO on the truth with the task "
              "reward on every training world, the twin's GAIL on its own view (backhaul and forecast) from only the "
              "DBS's flights that crossed the `air` link (the size's historical demonstrations)."),
        Claim("epochs to converge, proposed (slower than PPO by)", "175 (17%)",
              f"{_ci(f4['proposed']['epochs_to_converge'], d=1)} ({_ci(f4['proposed_slower'], True)})", "",
              f"PPO: {_ci(f4['ppo']['epochs_to_converge'], d=1)}. Epochs to 95% of the run's own plateau, bounded by "
              "the epochs trained in this run. Our epoch is one update round of the trainer's steps per epoch, not the "
              "paper's iteration, so only the ratio compares."),
    ]


def _reliability_claims(n: dict, dt: bool) -> list[Claim]:
    f3, f6 = n.get("fig3_cdf"), n.get("fig6_reliability")
    if f3 and "ppo_delayed" not in f3["methods"]:
        f3 = None
    if not f6 or not {"ppo", "ppo_delayed", "proposed"} <= set(f6["mean"]):
        return [Claim("proposed utility, 0% -> 100% clusters changed", "0.64 -> 0.25 (-61%)", NA, "", "")]
    mm, dg = f6["mean"], f6["degradation"]
    ks = list(mm["proposed"])
    bf0, bf1 = mm["brute_force"][ks[0]][0], mm["brute_force"][ks[-1]][0]
    learners = [k for k in dg if k != "brute_force"]
    gap3 = ""
    if f3:
        m3 = f3["methods"]
        gap3 = f"; in Fig. 3 it is {fmt_pct(1 - m3['ppo_delayed']['mean'][0] / max(m3['proposed']['mean'][0], 1e-9))} below"
    return [
        Claim("proposed utility, 0% -> 100% clusters changed", "0.64 -> 0.25 (-61%)",
              f"{mm['proposed'][ks[0]][0]:.3f} -> {mm['proposed'][ks[-1]][0]:.3f} (-{fmt_pct(dg['proposed'])})", "",
              f"The exact planner (perfect knowledge) falls from {bf0:.3f} to {bf1:.3f} "
              f"(-{fmt_pct(1 - bf1 / max(bf0, 1e-9))}) on the same worlds: that much of the fall is the changed "
              "environment itself."),
        Claim("degradation of proposed vs PPO", "3% lower", f"{fmt_pct(dg['proposed'])} vs {fmt_pct(dg['ppo'])}", "",
              f"Every learner degrades by {fmt_pct(min(dg[k] for k in learners), unit='')}-"
              f"{fmt_pct(max(dg[k] for k in learners))}, the exact planner by {fmt_pct(dg['brute_force'])}."),
        Claim("PPO delayed below proposed", "28%", f"{fmt_pct(f6['delayed_below_proposed'])} (mean over portions)",
              f"the retrained PPO delayed: {fmt_pct(f6['delayed_own_below_proposed'])}"
              if "delayed_own_below_proposed" in f6 else "",
              "Bounded, as in Figs. 3 and 5, by what the delayed view costs the onboard PPO" + gap3 + "."),
    ]


def _scalability_claims(n: dict, dt: bool) -> list[Claim]:
    f7 = n.get("fig7_scalability")
    if not f7 or not {"ppo", "proposed"} <= set(f7["growth"]):
        return [Claim("convergence slowdown with more clusters, proposed (PPO)", "2.36x (46% more than PPO)", NA, "", "")]
    g = f7["growth"]
    return [Claim(f"convergence slowdown from {f7['from']} to {f7['to']} clusters, proposed (PPO)",
                  "2.36x (46% more than PPO)", f"{g['proposed']:.2f}x ({g['ppo']:.2f}x)" + (
                      f"; per seed {_ci(f7['growth_per_seed']['proposed'])} ({_ci(f7['growth_per_seed']['ppo'])})"
                      if "growth_per_seed" in f7 else ""), "",
                  "Ratio of the seed means of the epochs to 95% of each short run's own plateau, interpolated between "
                  "evaluations (Fig. 7 section); the plateau is the end of a run of the size's sweep epochs, not a "
                  "converged policy." + _growth_why(f7))]


def _regime_claims(n: dict, dt: bool) -> list[Claim]:
    reg = n.get("regime")
    if not reg:
        return []

    def best(key: str) -> str:
        parts = []
        for p in reg["panels"].values():
            b = p.get(key)
            if b:
                parts.append(f"over {LABELS[p['baseline']]} {b['ratio'][0]:.2f}x [{b['ratio'][1]:.2f}, "
                             f"{b['ratio'][2]:.2f}] at (lead, {p['x']}) = ({b['cell']})")
        return "; ".join(parts)

    held = {p: v.get("aim_held", []) for p, v in reg["panels"].items()}
    return [Claim("where the twin's gain reaches 2.5x (regime map, beyond the paper)", "2.5x (Fig. 5)", best("best"),
                  ("the planning twin: " + best("best_planned")) if any("best_planned" in p
                                                                        for p in reg["panels"].values()) else "",
                  "The largest live ratio over the map's cells, paired on the same worlds (Regime map section), "
                  f"against {' and '.join(sorted({LABELS[p['baseline']] for p in reg['panels'].values()}))}. "
                  + ("Cells whose interval lies above 2x: " + "; ".join(f"{p}: " + ", ".join(f"({c})" for c in v)
                                                                        for p, v in held.items() if v) + "."
                     if any(held.values()) else "No cell's interval lies above 2x."))]


def _gap_claims(n: dict, dt: bool) -> list[Claim]:
    gap = _get(n, "fig3_cdf", "live_vs_held_out")
    if not gap:
        return []
    worst = min(gap, key=lambda k: gap[k]["ratio"][0])
    return [Claim("live utility within 3% of the same policy offline on the same worlds (not the paper's)", "n/a",
                  ", ".join(f"{LABELS.get(k, k)} {v['ratio'][0]:.3f}" for k, v in gap.items()), "",
                  f"Live / offline, paired on the live worlds (Fig. 3 section); the furthest from 1 is {LABELS.get(worst, worst)} "
                  f"[{gap[worst]['ratio'][1]:.3f}, {gap[worst]['ratio'][2]:.3f}]. Offline, each policy sees what it "
                  "sees live.")]


CLAIMS = (_shift_claims, _intent_claims, _cluster_claims, _cdf_claims, _convergence_claims, _reliability_claims,
          _scalability_claims, _regime_claims, _gap_claims)
"""The claims table's parts, one per figure, in the table's order."""


def claims(n: dict, sset: str = "paper") -> list[Claim]:
    """The claims table's rows ("not run" where a figure is missing).  The "why" text quotes
    measured numbers of the same run; where it names a cause it says so as a reading.  ``sset``:
    the run's scenario set (the mechanisms its scenarios have differ)."""
    dt = sset != "paper"
    return [row for part in CLAIMS for row in part(n, dt)]


def claims_table(rows: list[Claim]) -> list[str]:
    """The claims as a Markdown table."""
    out = ["| claim | paper | ours (the paper's definitions) | ours beside (beyond the paper) | why they differ |",
           "|---|---|---|---|---|"]
    return out + [f"| {r.claim} | {r.paper} | {r.ours} | {r.beside or '-'} | {r.why} |" for r in rows]


def _set_of(out: Path) -> str:
    try:
        return json.loads((out / "run.json").read_text()).get("scenario", "paper")
    except (OSError, ValueError):
        return "paper"


def _relative(n: dict) -> list[str]:
    """The report's first table: each method's live utility relative to brute force on the same
    worlds (Fig. 3), then G itself."""
    f3 = n.get("fig3_cdf")
    if not f3:
        return []
    m = f3["methods"]
    from .methods import METHODS

    lines = ["## Utility relative to brute force", "", "![relative](fig3_cdf/relative.png)", "",
             f"Each method's mean live utility over brute force's on the same worlds (Fig. 3: "
             f"{f3['flights_per_method']} live flights per method; 95% t-interval across training seeds), then G.",
             "", "| method | G / G_bf | G | P(G / G_bf > 0.8) |", "|---|---|---|---|"]
    lines += [f"| {LABELS[k]} | {_ci(m[k]['mean_ratio_to_brute_force'])} | {_ci(m[k]['mean'], d=3)} | "
              f"{_ci(m[k]['p_ratio_gt_0.8'], True)} |" for k in METHODS if k in m]
    return lines + [""]


def write(out: Path, header: str) -> Path:
    n = _load(out)
    sset = _set_of(out)
    lines = ["# dronetwin: the paper's evaluation, reproduced through the live system", "", header, ""]
    lines += _relative(n)
    if not set(n) <= {"fleet"}:  # a fleet's run has none of the paper's figures: no claims table of "not run" rows
        lines += _claims_section(n, sset)
    for name in ORDER:
        p = out / name / "section.md"
        if p.is_file():
            lines += [p.read_text(), ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _claims_section(n: dict, sset: str) -> list[str]:
    """The claims table with its heading and terms."""
    lines = [f"## The paper's numbers beside ours (scenario set {sset})", "",
             "Intervals are 95%: t over training seeds for means, bootstrap over flights for probabilities.",
             "",
             "Terms: G (or U) is a flight's utility, eq. (7) normalised to [0, 1]: sum_k w_k served_k / sum_k w_k "
             "n_k (docs/model.md; eqs. (6)-(7) taken literally cap G at max w / K, 0.2 with five clusters, so the "
             "paper's G of 0.8 cannot be eq. (7) as written). Brute force is "
             "the exact planner: the best flight with perfect knowledge of the world and the intent; G_bf its "
             "utility on the same world, U_planner its mean on the same worlds, R = U / U_planner. The paper's "
             "PPO is trained with the intent on the truth (every request of the flight and the true wind) and flies "
             "on it; its PPO with delayed / erroneous perception is that same policy, unchanged, deciding on the "
             "`sensing` link's delayed or noisy view (the paper's definitions). Beside them, beyond the paper: PPOs "
             "retrained on those views (train as you fly), a PPO on a perfect current link, and the twin planning on "
             "the intent it inferred. The proposed method is the DBS (drone base station) following the twin's "
             "actuations over the `air` link. An epoch is one update round of a trainer.", ""]
    rows = claims(n, sset)
    shown = [r for r in rows if r.ours != NA]
    left = [r.claim for r in rows if r.ours == NA]
    note = [f"Not in this run (the figures they come from were not flown): {'; '.join(left)}.", ""] if left else []
    return lines + claims_table(shown) + [""] + note


def drawers() -> dict:
    """Each figure directory's drawing function (``draw(d, size)``, see the figure modules)."""
    from . import (fig_cdf, fig_clusters, fig_convergence, fig_fleet, fig_links, fig_reliability, fig_shift,
                   fig_trajectory, regime)

    return {"fig1_trajectory": fig_trajectory.draw,
            "fig2_shift": lambda d, size: fig_shift.draw(d, size, "requests"),
            "fig2b_intent_shift": lambda d, size: fig_shift.draw(d, size, "intent"),
            "fig3_cdf": fig_cdf.draw, "fig4_convergence": fig_convergence.draw, "fig5_clusters": fig_clusters.draw5,
            "fig6_reliability": fig_reliability.draw, "fig7_scalability": fig_clusters.draw7,
            "fig8_links": fig_links.draw, "regime": regime.draw, "fleet": lambda d, size: fig_fleet.draw(d)}


def size_of(out: Path) -> str | None:
    """The size a run directory was made at, as its ``report.md`` names it (``Size **S**``)."""
    try:
        m = re.search(r"^Size \*\*(\w+)\*\*", (out / "report.md").read_text(), re.M)
    except OSError:
        return None
    return m.group(1) if m else None


def redraw(out: Path, size: str | None = None) -> tuple[list[Path], dict[str, str]]:
    """Draw every figure of the run directory ``out`` again from its own CSVs and numbers.json
    (the size, for the few labels the data do not hold, from ``report.md`` unless given).
    Returns the PNGs written and, per figure the kept data cannot draw, why (its PNG is left as
    it was)."""
    from .common import SIZES
    from .fig_trajectory import Undrawable
    from .output import UsageError

    out = Path(out)
    if not out.is_dir():
        raise UsageError(f"{out}: no such directory")
    name = size or size_of(out)
    if name is None:
        raise UsageError(f"{out}: no report.md naming its size: give --size")
    if name not in SIZES:
        raise UsageError(f"--size: unknown size {name!r} (one of {', '.join(SIZES)})")
    todo = [n for n in ORDER if (out / n / "numbers.json").is_file()]
    if not todo:
        raise UsageError(f"{out}: no figure's output (*/numbers.json) to draw")
    draw = drawers()
    written, not_drawn = [], {}
    for n in todo:
        try:
            written.append(draw[n](out / n, SIZES[name]))
        except Undrawable as e:
            not_drawn[n] = str(e)
    return written, not_drawn


def main(argv=None) -> int:
    import time

    from bridge.cliargs import Parser

    from .output import UsageError, log

    ap = Parser(prog="python -m experiments.report",
                description="Draw every figure of run directories again from the CSVs and numbers.json beside "
                            "each PNG (no training, no flight). Exit 1 if a figure's kept data cannot draw it "
                            "(named, with why; its PNG is left as it was), 2 on bad input.")
    ap.add_argument("--redraw", nargs="+", required=True, metavar="DIR", help="run directories (e.g. docs/results/full)")
    ap.add_argument("--size", default=None, help="the size the runs were made at (default: the one report.md names)")
    args = ap.parse_args(argv)
    missing = 0
    try:
        for out in args.redraw:
            t0 = time.monotonic()
            pngs, not_drawn = redraw(Path(out), args.size)
            log(f"{out}: {len(pngs)} figures drawn in {time.monotonic() - t0:.1f} s")
            for name, why in not_drawn.items():
                log(f"{out}: {name} not drawn (its PNG left as it was): {why}")
            missing += len(not_drawn)
    except (UsageError, OSError, ValueError) as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
