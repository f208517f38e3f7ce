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

from .fig_shift import less_loss_text
from .harness import fmt_ci, fmt_pct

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


def claims(n: dict, sset: str = "paper") -> list[tuple[str, str, str, str]]:
    """(claim, paper, ours, why) rows; "not run" where the figure is missing.  The "why" text
    quotes measured numbers of the same run; where it names a cause it says so as a reading.
    ``sset``: the run's scenario set (the mechanisms its scenarios have differ)."""
    dt = sset == "paper_dt"
    rows = []
    na = "not run"
    f2, f3, f4, f5, f6, f7 = (n.get(k) for k in ("fig2_shift", "fig3_cdf", "fig4_convergence", "fig5_clusters",
                                                 "fig6_reliability", "fig7_scalability"))
    if f2:
        pl = f2["planner"]
        q, g = f2["ppo"], f2["proposed"]
        small = max(q["drop"][0], g["drop"][0]) < 0.05
        carry = ("Both learners carry over to the changed world almost at once, so there is little loss to "
                 "compare: the observation encodes each cluster's pending requests, so a moved peak is seen "
                 "rather than learned (our reading)." if small else
                 "The proposed method also receives demonstrations of the changed world; PPO only its reward.")
        if dt and not small:
            carry = ("PPO decides on its onboard view (contact windows, requests known 2 min ahead), which shows "
                     "little of what is coming, so it flies the pattern it learned in training; when the pattern "
                     f"moves it is wrong (R {q['r_pre'][0]:.2f} -> plateau {q['plateau_post'][0]:.2f}) until its "
                     "reward retrains it. The twin's predictor watches the new flights, its forecast moves with "
                     "them and its policy, trained on varied patterns, reads the forecast (R "
                     f"{g['r_pre'][0]:.2f} -> plateau {g['plateau_post'][0]:.2f}); what it still loses at the "
                     "change is the old demonstrations it keeps imitating (our reading).")
        rows.append(("less performance loss across an environment change (area)", "85%",
                     less_loss_text(f2),
                     f"Loss area on R = U / U_planner (the change moves the exact planner's utility from {pl['before']:.3f} "
                     f"to {pl['after']:.3f}). Areas: PPO {_ci(q['area_loss'])}, proposed {_ci(g['area_loss'])}. "
                     + carry))
        rows.append(("utility drop at the change: PPO vs proposed", "40% vs 6%",
                     f"{_ci(q['drop'], True)} vs {_ci(g['drop'], True)}",
                     f"Drop of R; the raw drop of U (which includes the environment's own loss) is "
                     f"{fmt_pct(q['drop_raw'][0])} vs {fmt_pct(g['drop_raw'][0])}. The paper does not define its measure."))
        rows.append(("epochs to recover: PPO vs proposed", "30 vs 15",
                     f"{_ci(q['recover_epochs'], d=1)} vs {_ci(g['recover_epochs'], d=1)}",
                     "Epochs until R is back to 95% of the lower of R before and the new plateau (0: it never fell "
                     "below)."))
    else:
        rows += [("less loss across a change", "85%", na, ""), ("drop PPO vs proposed", "40% vs 6%", na, ""),
                 ("recovery PPO vs proposed", "30 vs 15", na, "")]
    f2b = n.get("fig2b_intent_shift")
    if f2b:
        q, g = f2b["ppo"], f2b["proposed"]
        rows.append(("the same three across an intent change (Fig. 2b, not the paper's change): less loss; drop "
                     "PPO vs proposed; epochs to recover", "85%; 40% vs 6%; 30 vs 15",
                     less_loss_text(f2b) + f"; {_ci(q['drop'], True)} vs "
                     f"{_ci(g['drop'], True)}; {_ci(q['recover_epochs'], d=1)} vs {_ci(g['recover_epochs'], d=1)}",
                     f"Areas of loss (R x epochs): PPO {_ci(q['area_loss'])}, proposed {_ci(g['area_loss'])}"
                     + (f", proposed training on its most recent demonstrations only {_ci(f2b['proposed_window']['area_loss'])}"
                        f" (less loss than PPO: {less_loss_text(f2b, 'less_loss_window', 'proposed_window')})"
                        if "proposed_window" in f2b else "")
                     + (f", proposed finding the change in its demonstrations itself (`detect_change`) "
                        f"{_ci(f2b['proposed_detect']['area_loss'])} (less loss than PPO: "
                        f"{less_loss_text(f2b, 'less_loss_detect', 'proposed_detect')}; changes found in "
                        f"{sum(1 for v in f2b['changes_found'].values() if v)} of {len(f2b['changes_found'])} seeds, "
                        "one test: every seed receives the same demonstrations)"
                        if "proposed_detect" in f2b else "")
                     + ". A change that makes the learned policy wrong, which the request shift did not."
                     + (_lasting(f2b) if "post_points" in f2b else "")))
    if f5:
        r = f5["proposed_over"]
        mm = f5["mean"]
        ks = list(mm["ppo"])
        loss_d = 1 - sum(mm["ppo_delayed"][k][0] for k in ks) / max(sum(mm["ppo"][k][0] for k in ks), 1e-9)
        loss_e = 1 - sum(mm["ppo_erroneous"][k][0] for k in ks) / max(sum(mm["ppo"][k][0] for k in ks), 1e-9)
        why = (f"A 2.5x gain needs baselines that lose most of their utility to perception. Ours lose "
               f"{fmt_pct(loss_d)} (delayed) and {fmt_pct(loss_e)} (erroneous) against the same policy with perfect "
               "sensing (means over cluster counts), so the gain over them is bounded by that. "
               + ("Requests are announced 2 min ahead, so even perfect sensing tells little; a twin's edge is "
                  "its forecast, and an onboard PPO trained on a recurring pattern has learned much of it "
                  "implicitly: without a change it keeps it (our reading; the regime map says where this "
                  "changes)." if dt else
                  "Requests are announced about 15 min ahead (users.announce_lead_s), a likely reason a late "
                  "view still holds most of them."))
        rows.append(("up to x better than PPO with erroneous / delayed perception (max over cluster counts)", "2.5x",
                     f"{r['ppo_erroneous']['max']:.2f}x / {r['ppo_delayed']['max']:.2f}x", why))
        rows.append(("higher mean utility than PPO delayed / erroneous (mean over cluster counts)", "137% / 62%",
                     f"{fmt_pct(r['ppo_delayed']['mean'] - 1, True)} / {fmt_pct(r['ppo_erroneous']['mean'] - 1, True)}",
                     "Ratio of means per cluster count, averaged; the same bound as the row above."))
        rows.append(("proposed >= 90% of PPO for every cluster count", ">= 90%",
                     f"min {r['ppo']['min']:.3f}x at {min(r['ppo']['per_n'], key=r['ppo']['per_n'].get)} clusters "
                     f"(mean {r['ppo']['mean']:.2f}x)",
                     "Ratio of the mean live utilities per cluster count, over the same worlds; the paired "
                     "intervals are in the Fig. 5 section. " + (
                         "Below 0.90 at " + ", ".join(f"{k} clusters ({v:.3f})" for k, v in r["ppo"]["per_n"].items()
                                                      if v < 0.9)
                         + ": the twin imitates a fixed number of demonstrations whatever the size of the "
                           "problem, PPO optimises the utility itself (our reading)."
                         if r["ppo"]["min"] < 0.9 else "The claim holds at every count.")))
        deg = {m: 1 - mm[m][ks[-1]][0] / max(mm[m][ks[0]][0], 1e-9) for m in ("proposed", "ppo_delayed", "ppo_erroneous")}
        rows.append((f"less degradation from {ks[0]} to {ks[-1]} clusters than PPO delayed / erroneous",
                     "6% / 22%",
                     f"{fmt_pct(deg['ppo_delayed'] - deg['proposed'], unit='')} / "
                     f"{fmt_pct(deg['ppo_erroneous'] - deg['proposed'], unit='')} points",
                     f"Utility lost from {ks[0]} to {ks[-1]} clusters (seed means): proposed {fmt_pct(deg['proposed'])}, "
                     f"PPO delayed {fmt_pct(deg['ppo_delayed'])}, PPO erroneous {fmt_pct(deg['ppo_erroneous'])}. The paper "
                     "does not say whether its figures are points or relative; ours are points."))
    else:
        rows += [("vs erroneous / delayed (max)", "2.5x", na, ""), ("vs delayed / erroneous (mean)", "137% / 62%", na, "")]
    if f3:
        m = f3["methods"]
        rows.append(("P(G > 0.8), proposed", "84%", _ci(m["proposed"]["p_gt_0.8"], True),
                     f"Our utility scale is lower: the exact planner with perfect knowledge averages "
                     f"{m['brute_force']['mean'][0]:.2f} and has P(G > 0.8) = {fmt_pct(m['brute_force']['p_gt_0.8'][0])} "
                     "(100 Wh battery, wind, request timing: not every requesting user can be reached). On the "
                     f"utility relative to brute force, P(G / G_bf > 0.8) = {_ci(m['proposed']['p_ratio_gt_0.8'], True)} "
                     "for the proposed method."))
        pd, pe, pp = (m[k]["p_ratio_gt_0.8"][0] for k in ("ppo_delayed", "ppo_erroneous", "proposed"))
        rows.append(("P(G > 0.8) of proposed higher than PPO delayed / erroneous", "+80% / +79%",
                     f"{fmt_pct(pp / max(pd, 1e-9) - 1, True)} / {fmt_pct(pp / max(pe, 1e-9) - 1, True)} "
                     "(on P(G / G_bf > 0.8))",
                     f"P(G / G_bf > 0.8): delayed {fmt_pct(pd)}, erroneous {fmt_pct(pe)}, proposed {fmt_pct(pp)}, "
                     f"PPO {fmt_pct(m['ppo']['p_ratio_gt_0.8'][0])}. On P(G > 0.8) itself every method is near 0 (row "
                     "above). The gap is smaller than the paper's for the reason of the Fig. 5 rows: our baselines "
                     "lose less to perception."))
        rows.append(("mean live utility: brute force / PPO / PPO erroneous / PPO delayed / proposed", "n/a",
                     " / ".join(f"{m[k]['mean'][0]:.3f}" for k in ("brute_force", "ppo", "ppo_erroneous",
                                                                   "ppo_delayed", "proposed")),
                     "Live flights over zenoh; 95% intervals in the Fig. 3 section."))
    else:
        rows.append(("P(G > 0.8), proposed", "84%", na, ""))
    if f4:
        rows.append(("mean utility of the proposed method at convergence", "0.69",
                     _ci(f4["proposed"]["final_utility"], d=3),
                     "Held-out worlds; the same scale difference as for P(G > 0.8)" + (
                         f" (brute force {f3['methods']['brute_force']['mean'][0]:.2f} on the live worlds)." if f3
                         else ".")))
        rows.append(("proposed below PPO at convergence", "2%", _ci(f4["proposed_below_ppo"], True),
                     "GAIL has only the DBS's flights that crossed the `air` link (the size's historical "
                     "demonstrations), PPO the task reward on every training world; both see the same "
                     "observation encoding (docs/learning.md)."))
        rows.append(("epochs to converge, proposed (slower than PPO by)", "175 (17%)",
                     f"{_ci(f4['proposed']['epochs_to_converge'], d=1)} ({_ci(f4['proposed_slower'], True)})",
                     f"PPO: {_ci(f4['ppo']['epochs_to_converge'], d=1)}. Epochs to 95% of the run's own plateau, "
                     "bounded by the epochs trained in this run. Our epoch is one update round of the trainer's "
                     "steps per epoch, not the paper's iteration, so only the ratio compares; GAIL learns its "
                     "reward (the discriminator) while PPO is given it, a likely reason it needs more of them "
                     "(our reading)."))
    else:
        rows.append(("mean utility proposed", "0.69", na, ""))
    if f6:
        mm = f6["mean"]
        ks = list(mm["proposed"])
        bf0, bf1 = mm["brute_force"][ks[0]][0], mm["brute_force"][ks[-1]][0]
        rows.append(("proposed utility, 0% -> 100% clusters changed", "0.64 -> 0.25 (-61%)",
                     f"{mm['proposed'][ks[0]][0]:.3f} -> {mm['proposed'][ks[-1]][0]:.3f} "
                     f"(-{fmt_pct(f6['degradation']['proposed'])})",
                     f"The exact planner (perfect knowledge) falls from {bf0:.3f} to {bf1:.3f} "
                     f"(-{fmt_pct(1 - bf1 / max(bf0, 1e-9))}) on the same worlds: most of the fall is the changed "
                     "environment itself."))
        dg = f6["degradation"]
        learners = [k for k in dg if k != "brute_force"]
        rows.append(("degradation of proposed vs PPO", "3% lower",
                     f"{fmt_pct(dg['proposed'])} vs {fmt_pct(dg['ppo'])}",
                     f"Every method degrades by {fmt_pct(min(dg[k] for k in learners), unit='')}-{fmt_pct(max(dg[k] for k in learners))}"
                     f", the exact planner by {fmt_pct(dg['brute_force'])}: "
                     + ("the moved pattern misleads every learner alike live: within a point's flights neither the "
                        "onboard PPO nor the twin's predictor and policy catch up with it (our reading; Fig. 2's "
                        "offline curves show the twin's recovery)." if dt else
                        "our change (request peaks moved later) mostly removes servable requests for every method "
                        "rather than misleading the learned ones, so there is little left to tell them apart "
                        "(our reading).")))
        gap3 = ""
        if f3:
            m3 = f3["methods"]
            gap3 = (f"; in Fig. 3 it is {fmt_pct(1 - m3['ppo_delayed']['mean'][0] / max(m3['proposed']['mean'][0], 1e-9))} "
                    "below")
        rows.append(("PPO delayed below proposed", "28%",
                     f"{fmt_pct(f6['delayed_below_proposed'])} (mean over portions)",
                     "Bounded, as in Figs. 3 and 5, by what the delayed view costs our onboard PPO" + gap3 + "."))
    else:
        rows.append(("0.64 -> 0.25", "0.64 -> 0.25", na, ""))
    if f7:
        g = f7["growth"]
        rows.append((f"convergence slowdown from {f7['from']} to {f7['to']} clusters, proposed (PPO)",
                     "2.36x (46% more than PPO)", f"{g['proposed']:.2f}x ({g['ppo']:.2f}x)" + (
                         f"; per seed {_ci(f7['growth_per_seed']['proposed'])} ({_ci(f7['growth_per_seed']['ppo'])})"
                         if "growth_per_seed" in f7 else ""),
                     "Ratio of the seed means of the epochs to 95% of each short run's own plateau, interpolated "
                     "between evaluations (Fig. 7 section); the plateau is the end of a run of the size's sweep "
                     "epochs, not a converged policy." + _growth_why(f7)))
    else:
        rows.append(("2.36x", "2.36x", na, ""))
    reg = n.get("regime")
    if reg:
        parts = []
        for p in reg["panels"].values():
            b = p["best"]
            parts.append(f"{p['baseline'].replace('_', ' ')} {b['ratio'][0]:.2f}x [{b['ratio'][1]:.2f}, "
                         f"{b['ratio'][2]:.2f}] at (lead, {p['x']}) = ({b['cell']})")
        rows.append(("where the twin's gain reaches 2.5x (regime map, beyond the paper)", "2.5x (Fig. 5)",
                     "; ".join(parts),
                     "The largest live ratio over the map's cells, paired on the same worlds (Regime map section). "
                     + ("Some cell reaches it." if any(p["reaches_claim"] for p in reg["panels"].values()) else
                        "No cell reaches it: the gain is bounded by what the onboard view loses and what the "
                        "twin's view and forecast recover, in every cell of the map.")))
    if f3 and "live_vs_held_out" in f3:
        gap = f3["live_vs_held_out"]
        worst = min(gap, key=lambda k: gap[k]["ratio"][0])
        rows.append(("live utility within 3% of the same policy offline on the same worlds (train as you fly; "
                     "not the paper's)", "n/a",
                     ", ".join(f"{k.replace('_', ' ')} {v['ratio'][0]:.3f}" for k, v in gap.items()),
                     f"Live / offline, paired on the live worlds (Fig. 3 section); the furthest from 1 is {worst} "
                     f"[{gap[worst]['ratio'][1]:.3f}, {gap[worst]['ratio'][2]:.3f}]. Every policy was trained on "
                     "the view it flies on."))
    return rows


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
    from .harness import LABELS, METHODS

    lines = ["## Utility relative to brute force", "",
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
    lines += [f"## The paper's numbers beside ours (scenario set {sset})", "",
             "Intervals are 95%: t over training seeds for means, bootstrap over flights for probabilities.",
             "",
             "Terms: G (or U) is a flight's utility, eq. (7) normalised to [0, 1]: sum_k w_k served_k / sum_k w_k "
             "n_k (docs/model.md; eqs. (6)-(7) taken literally cap G at max w / K, 0.2 with five clusters, so the "
             "paper's G of 0.8 cannot be eq. (7) as written). Brute force is "
             "the exact planner: the best flight with perfect knowledge of the world and the intent; G_bf its "
             "utility on the same world, U_planner its mean on the same worlds, R = U / U_planner. The onboard "
             "PPO baselines perceive the world through the `sensing` link (delayed, or with value noise); the "
             "proposed method is the DBS (drone base station) following the twin's actuations over the `air` "
             "link. An epoch is one update round of a trainer.", "",
             "| claim | paper | ours | why they differ |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in claims(n, sset)]
    lines.append("")
    for name in ORDER:
        p = out / name / "section.md"
        if p.is_file():
            lines += [p.read_text(), ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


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
    from .harness import UsageError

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

    from .harness import UsageError, log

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
