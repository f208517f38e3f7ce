"""Fig. 2 (paper Fig. "Training performance under environment shift"): utility per epoch for
PPO and the proposed method across an environment change after ``shift_pre`` epochs.

Before the change both learn on ``scenarios/paper.toml``; at the change the world becomes
``scenarios/shift_requests.toml`` (the request peaks of clusters 0 and 2 move 20 min later):
PPO's training worlds switch to the shifted scenario (it keeps learning from the task reward);
the twin's synthetic worlds switch too (it mirrors the changed PNO properties) and it receives
``shift_demos`` new demonstrations, the DBS's expert flights in the changed world.  Utility is
measured every epoch on held-out worlds of the *current* environment.  Both learners are the
same trainers the live system uses, driven here epoch by epoch (the shift needs the training
loop, not the link).  The epochs before the change are trained once per learner and seed and
every curve of that learner goes on from their checkpoint (:func:`before_change`): the
variants are compared on the same model at the change, and the run does not train the shared
part seven times.

The change lowers what any policy can reach (the exact planner's mean falls from about 0.41 to
0.32 on these worlds), so the curves are also taken relative to the planner on the current
environment's held-out worlds, R = U / U_planner, and the shift metrics are computed on R: per
seed, R_pre = mean of the last 5 pre-change epochs; drop = (R_pre - min of the first 10
post-change epochs) / R_pre; steps to recover = post-change epochs until R is back to 95% of
the lower of R_pre and the post-change plateau (mean of the last 5 epochs); area of loss = sum
over post-change epochs of max(0, R_pre - R).  The raw drop in U is reported beside it, and
the part of the area a lasting shortfall makes, max(0, R_pre - plateau) x the post-change
evaluations (``shift_post`` + 1: the first is right at the change):
a learner whose new plateau stays below R_pre accrues area at every epoch, however fast it
recovered to 95% of that plateau.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np

from .common import REFERENCE, STYLE, Context, _request, legend_below, plt, read_csv, save, write_csv
from .harness import TwinOptions
from .output import did_work, log, progress_bar, write_json
from .stats import fmt_ci, fmt_pct, mean_ci

NAME = "fig2_shift"
NAME_INTENT = "fig2b_intent_shift"


def intent_after(sc):
    """The intent after the change of Fig. 2b: every cluster takes its next cluster's weight
    (``numpy.roll(w, -1)``)."""
    return sc.with_intent(list(np.roll(np.asarray(sc.intent.weights, float), -1)))


def scenarios(ctx: Context, kind: str):
    """(before, after) physical-role scenarios of the run's scenario set (its base, and its
    changed one: ``ctx.scenarios.shift``) and the twin-role scenario after the change."""
    from physical.scenario import load

    base, shift = ctx.scenarios.base, ctx.scenarios.shift
    if kind == "requests":
        return load(base), load(shift), load(shift, role="twin")
    before = load(base)
    return before, intent_after(before), load(base, role="twin")  # the world itself does not change


LEARNERS = {"ppo": "ppo", "ppo_delayed_own": "ppo_delayed_own", "proposed": "gail", "proposed_window": "gail",
            "proposed_detect": "gail"}
"""The learner behind each curve: the GAIL variants differ only in what they do with the
demonstrations that arrive at the change.  ``ppo`` is the paper's (it sees the truth);
``ppo_delayed_own`` (beyond the paper, in a set whose learners see their live views) decides on
its onboard view (``ScenarioSet.shift_ppo``)."""


def learners_of(ctx: Context) -> list[str]:
    """The run's learners: PPO trained on its onboard view only where the set's learners see
    their live views."""
    return [lr for lr in sorted(set(LEARNERS.values())) if lr != "ppo_delayed_own" or ctx.scenarios.offline_views]


class Sight:
    """How a learner of Fig. 2 sees its worlds.  Where the run's scenario set trains each
    learner on its live view (``ScenarioSet.offline_views``), the PPO trained on its onboard view
    decides on it (the scenario's sensing link, ``ScenarioSet.shift_ppo``) and the twin on the backhaul plus
    the forecast of the pattern it learned from the demonstrations' flights
    (:class:`twin.offline.OfflineTwin`: it watches the flights before the change, and the
    demonstrations' flights after it), and trains in synthetic worlds of that pattern.
    Otherwise both see the truth (the paper set, as the paper's Fig. 2).  The paper's PPO
    (``ppo``) sees the truth in every set."""

    def __init__(self, ctx: Context, algo: str):
        from learning.vec_env import demo_seeds
        from physical.scenario import load

        self.ctx, self.on = ctx, ctx.scenarios.offline_views
        self.ppo = LEARNERS[algo] in ("ppo", "ppo_delayed_own")
        self.view = ctx.scenarios.shift_ppo if LEARNERS[algo] == "ppo_delayed_own" else "truth"
        self.twin = None
        if self.on and not self.ppo:
            from twin.offline import OfflineTwin

            sc = load(ctx.scenarios.base)
            self.twin = OfflineTwin(sc, load(ctx.scenarios.base, role="twin"))
            self.twin.watch(demo_seeds(sc, ctx.size.shift_demos))

    def of(self, sc):
        """The perception on worlds of ``sc`` (None: the truth)."""
        from .methods import perception_of

        if not self.on:
            return None
        return perception_of(sc, self.view) if self.ppo else self.twin.view(sc)

    def demos(self, sc):
        """The ``shift_demos`` demonstrations flown in ``sc``, as the twin sees them."""
        from learning.experts import expert_demos
        from learning.vec_env import demo_seeds

        n = self.ctx.size.shift_demos
        if self.twin is None:
            return expert_demos(sc, n=n)
        if sc.scenario.name != self.twin.sc.scenario.name:  # the twin watches new flights before it encodes them
            self.twin.sc = sc
            self.twin.watch(demo_seeds(sc, n))
        return self.twin.demos(n=n)


def _trainer(algo: str, seed: int, ctx: Context):
    """A fresh trainer of ``algo`` on the world before the change (the twin's with the
    ``shift_demos`` demonstrations of the current intent added by the caller) and its
    :class:`Sight`."""
    from learning.gail import GAILConfig, GailTrainer
    from learning.ppo import PPOConfig, PPOTrainer
    from physical.scenario import load

    sz = ctx.size
    sight = Sight(ctx, algo)
    base = ctx.scenarios.base
    cfg = dataclasses.replace(PPOConfig(), epochs=sz.shift_pre + sz.shift_post, steps_per_epoch=sz.ppo.steps_per_epoch,
                              train_worlds=sz.ppo.train_worlds)
    if sight.ppo:
        return PPOTrainer(load(base), cfg, seed=seed, perception=sight.of(load(base))), sight
    window = sz.shift_demos if algo == "proposed_window" else 0
    tr = GailTrainer(load(base, role="twin"), GAILConfig(ppo=cfg, reward=TwinOptions.reward, demo_window=window,
                                                         detect_change=algo == "proposed_detect"), seed=seed)
    if sight.twin is not None:
        sight.twin.train_in_world(tr)
    return tr, sight


def _settings(ctx: Context, seed: int) -> dict:
    sz = ctx.size
    return {"seed": seed, "shift_pre": sz.shift_pre, "shift_demos": sz.shift_demos, "eval_seeds": sz.eval_seeds,
            "steps_per_epoch": sz.ppo.steps_per_epoch, "train_worlds": sz.ppo.train_worlds,
            "views": ctx.scenarios.offline_views, "ppo_view": ctx.scenarios.shift_ppo, "paper_ppo_sees": "truth"}


def _before_dir(ctx: Context, learner: str, seed: int):
    return ctx.models / f"shift_before_{learner}_s{seed}"


def before_change(learner: str, seed: int, ctx: Context) -> dict:
    """The ``shift_pre`` epochs before the change, which every curve of a learner shares (the
    world, the demonstrations and the seed are the same; the GAIL variants only differ after
    it): trained once per run and kept as a checkpoint the curves branch from
    (``models/shift_before_<learner>_s<seed>/ckpt``).  ``{"curve": held-out utility per epoch
    before the change}``."""
    d = _before_dir(ctx, learner, seed)
    request = _request(ctx.scenarios.base, learner=learner, **_settings(ctx, seed))
    with ctx.locked(d):
        return _before_change(ctx, d, request, learner, seed)


def _before_change(ctx: Context, d: Path, request: dict, learner: str, seed: int) -> dict:
    from learning.evaluate import eval_pool, evaluate_act
    from physical.scenario import load

    sz = ctx.size
    base = ctx.scenarios.base
    kept = ctx._kept(d, request)
    if kept is not None:
        return {**kept, "curve": [(int(e), float(u)) for e, u in kept["curve"]]}
    did_work()
    shutil.rmtree(d, ignore_errors=True)
    # the twin's epochs before the change are the same with or without the change test (its
    # first batch of demonstrations has nothing to be compared with): train them with it, so
    # that the checkpoint knows those demonstrations were tested, and the other variants ignore that
    tr, sight = _trainer(learner if learner != "gail" else "proposed_detect", seed, ctx)
    if learner == "gail":
        tr.add_demonstrations(sight.demos(load(base)))
    pool = eval_pool(load(base), sz.eval_seeds, sight.of(load(base)))
    out = []
    for e in progress_bar(range(sz.shift_pre), desc=f"{learner} seed {seed}, before the change", unit="epoch"):
        out.append((e, float(evaluate_act(tr.policy_act, pool).mean())))
        if e % max(1, (sz.shift_pre + sz.shift_post) // 8) == 0:
            log(f"[{NAME}] {learner} seed {seed}: epoch {e} utility {out[-1][1]:.4f} (before the change)")
        tr.train_epoch()
    tr.save(d / "ckpt")
    res = {"curve": out, "request": request}
    write_json(d / "meta.json", res)
    return res


def change(tr, sight: Sight, algo: str, kind: str, ctx: Context):
    """The change, for a trainer of ``algo``: PPO's training worlds become the changed
    environment's; the twin's synthetic worlds become the changed (twin-role) ones (or, where
    it learns the pattern, its model of the world after watching the new flights) and it
    receives ``shift_demos`` demonstrations flown in the changed environment.  Returns the
    changed environment (physical role, to evaluate on)."""
    from learning.vec_env import WorldPool, train_seeds

    _, after, twin_after = scenarios(ctx, kind)
    if sight.ppo:
        tr.env.set_pool(WorldPool(after, train_seeds(after, tr.cfg.train_worlds), sight.of(after), after.intent.weights))
    else:
        demos = sight.demos(after)
        if sight.twin is not None:
            sight.twin.train_in_world(tr)
        else:
            tr.env.set_pool(WorldPool(twin_after, train_seeds(twin_after, tr.cfg.ppo.train_worlds), None, None))
        tr.add_demonstrations(demos)
    tr.env.reset()
    return after


def curve(algo: str, seed: int, ctx: Context, kind: str = "requests",
          found: list | None = None) -> list[tuple[int, float]]:
    """Held-out utility per epoch of ``algo`` (``ppo``, ``proposed``, ``proposed_window``: trains
    on the ``shift_demos`` most recent demonstrations only, ``proposed_detect``: finds the change
    in its demonstrations itself, ``GAILConfig.detect_change``); the changes a detecting twin
    found are appended to ``found``.  The epochs before the change are :func:`before_change`'s;
    the curve goes on from its checkpoint in a fresh trainer of ``algo``.  Kept in the run
    directory (``models/shift_<kind>_<algo>_s<seed>``) for the same request."""
    sz = ctx.size
    d = ctx.models / f"shift_{kind}_{algo}_s{seed}"
    after_text = ctx.scenarios.shift.read_text() if kind == "requests" else "weights rolled by one cluster"
    request = _request(ctx.scenarios.base, algo=algo, kind=kind, after=after_text, shift_post=sz.shift_post,
                       **_settings(ctx, seed))
    with ctx.locked(d):
        kept = _curve(ctx, d, request, algo, seed, kind)
    if found is not None and algo == "proposed_detect":
        found += kept["found"]
    return [(int(e), float(u)) for e, u in kept["curve"]]


def _curve(ctx: Context, d: Path, request: dict, algo: str, seed: int, kind: str) -> dict:
    from learning.evaluate import eval_pool, evaluate_act

    sz = ctx.size
    kept = ctx._kept(d, request)
    if kept is None:
        pre = before_change(LEARNERS[algo], seed, ctx)
        did_work()
        tr, sight = _trainer(algo, seed, ctx)
        tr.load(_before_dir(ctx, LEARNERS[algo], seed) / "ckpt")  # the model, optimisers, generators and (GAIL) demonstrations at the change
        after = change(tr, sight, algo, kind, ctx)
        pool = eval_pool(after, sz.eval_seeds, sight.of(after))
        out = list(pre["curve"])
        for e in progress_bar(range(sz.shift_pre, sz.shift_pre + sz.shift_post + 1), desc=f"{kind}: {algo} seed {seed}",
                              unit="epoch"):
            out.append((e, float(evaluate_act(tr.policy_act, pool).mean())))
            if e % max(1, (sz.shift_pre + sz.shift_post) // 8) == 0:
                log(f"[{NAME}:{kind}] {algo} seed {seed}: epoch {e} utility {out[-1][1]:.4f}")
            if e < sz.shift_pre + sz.shift_post:
                tr.train_epoch()
        kept = {"curve": out, "found": list(getattr(tr, "changes", [])), "request": request}
        write_json(d / "meta.json", kept)
    return kept


def _before_unit(ctx: Context, item: tuple) -> dict:
    """A unit: :func:`before_change` of ``(learner, seed)``."""
    return before_change(*item, ctx)


def _curve_unit(ctx: Context, item: tuple) -> tuple[list, list]:
    """A unit: :func:`curve` of ``(algo, seed, kind)``; ``(curve, changes found)``."""
    found: list = []
    c = curve(*item[:2], ctx, item[2], found)
    return c, found


def planner_levels(ctx: Context, kind: str = "requests") -> dict:
    """The exact planner's mean utility on the held-out worlds before and after the change."""
    from learning.evaluate import eval_pool, evaluate_baseline

    before, after, _ = scenarios(ctx, kind)
    return {k: float(evaluate_baseline("planner", eval_pool(sc, ctx.size.eval_seeds)).mean())
            for k, sc in (("before", before), ("after", after))}


def shift_metrics(c: list[tuple[int, float]], pre: int, levels: dict) -> dict:
    u = np.array([x for _, x in c])
    r = u / np.where(np.arange(len(u)) < pre, levels["before"], levels["after"])
    r_pre = float(r[max(0, pre - 5):pre].mean())
    post = r[pre:]
    plateau = float(post[-5:].mean())
    target = 0.95 * min(r_pre, plateau)
    rec = next((i for i, x in enumerate(post) if x >= target), len(post))
    u_pre = float(u[max(0, pre - 5):pre].mean())
    return {"r_pre": r_pre, "drop": float((r_pre - post[:10].min()) / r_pre), "recover_epochs": int(rec),
            "area_loss": float(np.clip(r_pre - post, 0, None).sum()), "plateau_post": plateau, "u_pre": u_pre,
            "drop_raw": float((u_pre - u[pre:pre + 10].min()) / u_pre),
            "area_lasting": float(max(r_pre - plateau, 0.0) * len(post))}


def loss_measurable(nums: dict, a: str = "proposed", b: str = "ppo") -> bool:
    """Whether "less loss" (1 - area_a / area_b) means anything: at least one of the two areas
    of loss has an interval above 0 (else both learners lost nothing measurable)."""
    return nums[a]["area_loss"][1] > 0 or nums[b]["area_loss"][1] > 0


def less_loss_text(nums: dict, key: str = "less_loss", a: str = "proposed") -> str:
    """``nums[key]`` (1 - area_a / area_PPO, seed means) as text, where it means something."""
    if not loss_measurable(nums, a):
        return "not measurable (neither area's interval is above 0)"
    return "undefined (PPO lost nothing)" if nums[key] != nums[key] else fmt_pct(nums[key])


def algos_of(kind: str, ctx: Context | None = None) -> tuple:
    own = ("ppo_delayed_own",) if ctx is not None and ctx.scenarios.offline_views else ()
    return ("ppo",) + own + ("proposed",) + (("proposed_window",) if kind == "intent" else ()) + ("proposed_detect",)


def run(ctx: Context) -> dict:
    """Both changes: the learners' epochs before the change (one unit per learner and seed),
    then every curve of both changes (one unit per change, algorithm and seed)."""
    sz = ctx.size
    ctx.map(_before_unit, [(lr, s) for lr in learners_of(ctx) for s in sz.seeds], f"{NAME}: before the change")
    items = [(a, s, kind) for kind in ("requests", "intent") for a in algos_of(kind, ctx) for s in sz.seeds]
    got = dict(zip(items, ctx.map(_curve_unit, items, f"{NAME}: curves")))
    return {kind: run_kind(ctx, kind, {k[:2]: v for k, v in got.items() if k[2] == kind}) for kind in ("requests", "intent")}


def run_kind(ctx: Context, kind: str, got: dict | None = None) -> dict:
    """One change's figure from its curves (``{(algo, seed): (curve, changes found)}``; None:
    made here, one after the other)."""
    sz = ctx.size
    name = NAME if kind == "requests" else NAME_INTENT
    algos = algos_of(kind, ctx)
    found = {s: [] for s in sz.seeds}
    cs = {}
    for a in algos:
        for s in sz.seeds:
            if got is None:
                cs.setdefault(a, {})[s] = curve(a, s, ctx, kind, found[s])
            else:
                cs.setdefault(a, {})[s] = got[(a, s)][0]
                found[s] += got[(a, s)][1]
    d = ctx.fig_dir(name)
    write_csv(d / "curves.csv", ["method", "seed", "epoch", "eval_utility"],
              [(a, s, e, u) for a in cs for s in cs[a] for e, u in cs[a][s]])
    levels = planner_levels(ctx, kind)
    per = {a: {s: shift_metrics(cs[a][s], sz.shift_pre, levels) for s in sz.seeds} for a in cs}
    nums = {a: {k: mean_ci([per[a][s][k] for s in sz.seeds]) for k in per[a][sz.seeds[0]]} for a in per}
    # 1 - A_proposed / A_PPO on the seed means (undefined when PPO loses nothing)
    a_p, a_q = nums["proposed"]["area_loss"][0], nums["ppo"]["area_loss"][0]
    nums["less_loss"] = 1 - a_p / a_q if a_q > 1e-9 else float("nan")
    for a, key in (("proposed_window", "less_loss_window"), ("proposed_detect", "less_loss_detect")):
        if a in nums:
            nums[key] = 1 - nums[a]["area_loss"][0] / a_q if a_q > 1e-9 else float("nan")
    nums["changes_found"] = {str(s): found[s] for s in sz.seeds}
    nums["planner"] = levels
    nums["post_points"] = len(cs["ppo"][sz.seeds[0]]) - sz.shift_pre  # evaluations from the change on
    nums["per_seed"] = per
    labels = {"ppo": "PPO", "ppo_delayed_own": "PPO trained on its onboard view", "proposed": "proposed (GAIL twin)",
              "proposed_window": f"proposed, last {sz.shift_demos} demos only",
              "proposed_detect": "proposed, finds the change itself"}
    rows = [("drop", "drop of R = U / U_planner (fraction of R_pre)"), ("recover_epochs", "epochs to recover (R)"),
            ("area_loss", "area of loss (R x epochs)"), ("r_pre", "R before the change"),
            ("plateau_post", "R plateau after the change"), ("u_pre", "U before the change"),
            ("drop_raw", "drop of U itself (includes the environment's own loss)"),
            ("area_lasting", "of the area: lasting gap, (R_pre - plateau) x evaluations after")]
    detect = ("the detecting variant is told nothing: it tests each batch of new demonstrations against its "
              "earlier ones, `GAILConfig.detect_change`")
    title = (f"## Fig. 2: environment shift after epoch {sz.shift_pre} (seeds {list(sz.seeds)}; {detect})"
             if kind == "requests"
             else f"## Fig. 2b (beyond the paper's change): intent change after epoch {sz.shift_pre} (seeds "
                  f"{list(sz.seeds)}; weights rolled by one cluster; PPO's reward takes the new weights, the twin "
                  f"receives {sz.shift_demos} demonstrations flown under them and keeps its old ones; the window variant trains on "
                  f"the {sz.shift_demos} most recent only; {detect})")
    lines = [title, "", f"![shift]({name}/{name}.png)", "", "| quantity | " + " | ".join(labels[a] for a in algos) + " |",
             "|---" * (len(algos) + 1) + "|"]
    lines += [f"| {lab} | " + " | ".join(fmt_ci(nums[a][k]) for a in algos) + " |" for k, lab in rows]
    lines += ["", f"Exact planner: {levels['before']:.3f} before, {levels['after']:.3f} after the change. "
              f"Less loss with the proposed method (1 - area_proposed / area_PPO, seed means): "
              + less_loss_text(nums)
              + "." + (f" With the window ({labels['proposed_window']}, `GAILConfig.demo_window`): "
                       f"{less_loss_text(nums, 'less_loss_window', 'proposed_window')}." if "less_loss_window" in nums else "")
              + f" Finding the change itself ({labels['proposed_detect']}): "
              f"{less_loss_text(nums, 'less_loss_detect', 'proposed_detect')}; "
              + "changes found (seed: epoch of the test, demonstrations kept from index, p; every seed "
              "receives the same demonstrations, so the test is the same in every seed and only the learner "
              "differs): "
              + ("; ".join(f"{s}: " + (", ".join(f"epoch {c['epoch']}, from {c['regime_start']}, p {c['p']:.4f}"
                                                  for c in found[s]) or "none") for s in sz.seeds)) + ".", ""]
    ctx.record(name, nums, "\n".join(lines))
    draw(d, sz, kind)
    return nums


def draw(d: Path, size, kind: str = "requests") -> Path:
    """Each curve's mean over the seeds with its min-max band, and the exact planner's level
    before and after the change, from ``curves.csv`` and ``numbers.json`` (its ``planner``)."""
    rows = read_csv(d / "curves.csv")
    levels = json.loads((d / "numbers.json").read_text())["planner"]
    algos = list(dict.fromkeys(r["method"] for r in rows))
    seeds = sorted({int(r["seed"]) for r in rows})
    pre, n_ep = size.shift_pre, size.shift_pre + size.shift_post
    p = plt()
    fig, ax = p.subplots(figsize=(6.8, 5.2), layout="constrained")
    means = {}
    for i, a in enumerate(algos):
        by = {s: sorted((int(r["epoch"]), float(r["eval_utility"])) for r in rows
                        if r["method"] == a and int(r["seed"]) == s) for s in seeds}
        ep = np.array([e for e, _ in by[seeds[0]]])
        if ep[-1] != n_ep:
            raise ValueError(f"{d}: curves end at epoch {ep[-1]}, the {size.name} size's at {n_ep}")
        u = np.array([[x for _, x in c] for c in by.values()])
        means[a] = u.mean(0)
        every = max(1, len(ep) // 10)
        lab = STYLE[a].label + (f" (the last {size.shift_demos})" if a == "proposed_window" else "")
        ax.fill_between(ep, u.min(0), u.max(0), color=STYLE[a].color, alpha=0.15, lw=0)
        ax.plot(ep, means[a], lw=1.6, ms=5, markevery=(i * every // len(algos), every), label=lab, **STYLE[a].kw())
    ax.step([0, pre, n_ep], [levels["before"], levels["after"], levels["after"]], where="post", lw=1.3, ms=5,
            label=f"{STYLE['brute_force'].label} (exact planner), its mean", **STYLE["brute_force"].kw())
    ax.axvline(pre, color=REFERENCE, ls="-", lw=0.8)
    ax.annotate("change", (pre, 0.02), xycoords=("data", "axes fraction"), xytext=(3, 0), textcoords="offset points",
                fontsize=7.5, color=REFERENCE)
    ax.set_xlabel(f"training epoch (the change after epoch {pre})")
    ax.set_ylabel(f"held-out utility ({size.eval_seeds} worlds)")
    ax.set_title("Training across an environment shift (requests)" if kind == "requests" else
                 "Training across an intent change (weights rolled by one cluster)")
    same = [(a, b) for i, a in enumerate(algos) for b in algos[i + 1:] if np.array_equal(means[a], means[b])]
    before = [a for a in algos if a.startswith("proposed") and np.array_equal(means[a][:pre], means["proposed"][:pre])]
    note = (f"Lines: the mean over the {len(seeds)} training seeds of the held-out utility on the current "
            "environment's worlds; bands: the lowest and highest seed at each epoch (min-max, not a confidence "
            "interval)."
            + (f" Before the change the {len(before)} proposed curves are one (they go on from one checkpoint)."
               if any(not np.array_equal(means[a], means["proposed"]) for a in before) else "")
            + "".join(f' "{STYLE[a].label}" and "{STYLE[b].label}" coincide at every epoch (the second is drawn '
                      "over the first)." for a, b in same))
    legend_below(fig, ax, note=note, ncol=2)
    return save(fig, d / f"{d.name}.png")
