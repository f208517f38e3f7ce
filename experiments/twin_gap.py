"""What the twin's policy reaches of what its view allows, offline and paired.

``python -m experiments.twin_gap --scenario scenarios/paper.toml --demos 64 --epochs 60 --steps-per-epoch 1000``

The twin's pipeline without the link (:class:`twin.offline.OfflineTwin`, what the live twin does):
it learns the request pattern from the demonstrations' flights, encodes each demonstration in
its view (the backhaul's reports plus its forecast) and trains GAIL in its world model.  Beside
it, on the same view: a PPO trained with the intent (the task reward) on the scenario's own
worlds, seen as the twin sees them, which is what a learner on the twin's view can reach with
the intent; and the exact planner replanning at every hop on that view (the view's value, no
learning at all).  Every policy is scored on the same held-out worlds (``learning``'s
evaluation range), seen the same way; the ratios are paired on them, with a bootstrap interval
over the worlds.  With ``--seeds`` several training seeds, each ratio also gets a t-interval
across the seeds.

Writes ``OUT/gap.json`` (every number) and prints a table.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from bridge.cliargs import Parser, first_paragraph, nonneg_int, positive_int

from .output import log, progress_bar
from .stats import fmt_ci, mean_ci, paired_ratio


def replan_on(sc, seeds, pattern) -> np.ndarray:
    """The exact planner replanning at every hop on the twin's view (what the backhaul holds at
    each decision, and the forecast of ``pattern``), flying each hop in the truth
    (:func:`physical.demo.replan_through`); utilities per world."""
    from physical.demo import replan_through
    from physical.world import make_world

    w = np.asarray(sc.intent.weights, float)
    return np.array([replan_through(sc, make_world(sc, int(s)), w, "backhaul", pattern)
                     for s in progress_bar(seeds, desc="replanning", unit="world")])


def one_seed(sc, twin_sc, seed: int, demos: int, epochs: int, steps: int, worlds: int, eval_n: int,
             gail: dict | None = None) -> dict:
    """GAIL (the twin's) and PPO (with the intent) on the twin's view, trained with ``seed``, and
    both scored on the first ``eval_n`` held-out worlds: ``{"gail", "ppo", ...: utilities}``.
    ``gail``: GAILConfig fields other than the generator's (e.g. ``bc_epochs``)."""
    from learning.evaluate import eval_pool, evaluate_act
    from learning.gail import GAILConfig, GailTrainer
    from learning.ppo import PPOConfig, PPOTrainer
    from learning.vec_env import demo_seeds
    from twin.offline import OfflineTwin

    t0 = time.monotonic()
    tw = OfflineTwin(sc, twin_sc)
    tw.watch(demo_seeds(sc, demos))  # the live twin learns each demonstration's flight first
    view = tw.view()
    cfg = dataclasses.replace(PPOConfig(), epochs=epochs, steps_per_epoch=steps, train_worlds=worlds)
    gail = GailTrainer(twin_sc, GAILConfig(ppo=cfg, **(gail or {})), seed=seed)
    tw.train_in_world(gail)
    gail.add_demonstrations(tw.demos(n=demos))
    ppo = PPOTrainer(sc, cfg, seed=seed, perception=view)
    for name, tr in (("gail", gail), ("ppo", ppo)):
        for _ in progress_bar(range(epochs), desc=f"{name} seed {seed}", unit="epoch"):
            tr.train_epoch()
    pool = eval_pool(sc, eval_n, view)
    out = {"gail": evaluate_act(gail.policy_act, pool), "ppo": evaluate_act(ppo.policy_act, pool)}
    log(f"seed {seed}: GAIL {out['gail'].mean():.4f}, PPO with the intent {out['ppo'].mean():.4f} on the twin's "
        f"view ({time.monotonic() - t0:.0f} s)")
    return out


def main(argv=None) -> int:
    from learning.evaluate import eval_pool, evaluate_baseline
    from learning.vec_env import eval_seeds
    from physical.scenario import load_or_exit

    ap = Parser(prog="python -m experiments.twin_gap", description=first_paragraph(__doc__))
    ap.add_argument("--scenario", default="scenarios/paper.toml", metavar="FILE",
                    help="scenario file (default scenarios/paper.toml)")
    ap.add_argument("--demos", type=positive_int, default=64, metavar="N",
                    help="demonstrations the twin learns from (default 64, the demo's)")
    ap.add_argument("--epochs", type=positive_int, default=60, metavar="N", help="training epochs of both (default 60)")
    ap.add_argument("--steps-per-epoch", type=positive_int, default=1000, metavar="N",
                    help="generator / PPO steps per epoch (default 1000, the demo's)")
    ap.add_argument("--train-worlds", type=positive_int, default=4096, metavar="N",
                    help="training worlds of both (default 4096)")
    ap.add_argument("--seeds", type=positive_int, default=1, metavar="N", help="training seeds 0..N-1 (default 1)")
    ap.add_argument("--worlds", type=positive_int, default=200, metavar="N",
                    help="held-out worlds every policy is scored on (default 200)")
    ap.add_argument("--bc-epochs", type=nonneg_int, default=None, metavar="N",
                    help="GAIL: passes of behaviour cloning on the demonstrations before the first epoch "
                         "(default: GAILConfig's)")
    ap.add_argument("--disc-updates", type=positive_int, default=None, metavar="N",
                    help="GAIL: discriminator updates per epoch (default: GAILConfig's)")
    ap.add_argument("--out", default="results/twin_gap", metavar="DIR", help="output directory (default results/twin_gap)")
    args = ap.parse_args(argv)
    sc = load_or_exit("twin_gap", args.scenario)
    twin_sc = load_or_exit("twin_gap", args.scenario, role="twin")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    gail_cfg = {k: v for k, v in (("bc_epochs", args.bc_epochs), ("disc_updates", args.disc_updates)) if v is not None}
    runs = [one_seed(sc, twin_sc, s, args.demos, args.epochs, args.steps_per_epoch, args.train_worlds, args.worlds,
                     gail_cfg) for s in range(args.seeds)]
    from twin.offline import OfflineTwin
    from learning.vec_env import demo_seeds

    tw = OfflineTwin(sc, twin_sc)
    tw.watch(demo_seeds(sc, args.demos))
    seeds = eval_seeds(sc, args.worlds)
    planner = evaluate_baseline("planner", eval_pool(sc, args.worlds))
    replan = replan_on(sc, seeds, tw.pattern)
    gail, ppo = (np.concatenate([r[k] for r in runs]) for k in ("gail", "ppo"))
    res = {"scenario": args.scenario, "gail_config": gail_cfg, "demos": args.demos, "epochs": args.epochs, "steps_per_epoch": args.steps_per_epoch,
           "train_worlds": args.train_worlds, "seeds": args.seeds, "worlds": [int(seeds[0]), int(seeds[-1])],
           "planner": float(planner.mean()), "replan_twin_view": float(replan.mean()),
           "gail": [float(r["gail"].mean()) for r in runs], "ppo": [float(r["ppo"].mean()) for r in runs],
           "gail_over_ppo": paired_ratio(gail, ppo),
           "gail_over_ppo_per_seed": mean_ci([r["gail"].mean() / max(r["ppo"].mean(), 1e-12) for r in runs]),
           "gail_over_planner": paired_ratio(gail, np.tile(planner, args.seeds)),
           "gail_over_replan": paired_ratio(gail, np.tile(replan, args.seeds)),
           "ppo_over_replan": paired_ratio(ppo, np.tile(replan, args.seeds)),
           "replan_over_planner": paired_ratio(replan, planner), "wall_s": time.monotonic() - t0}
    (out / "gap.json").write_text(json.dumps(res, indent=2))
    print(f"twin_gap: {args.scenario}, {args.demos} demonstrations, {args.epochs} epochs x {args.steps_per_epoch} steps, "
          f"{args.seeds} seed(s), {args.worlds} held-out worlds ({res['wall_s']:.0f} s)")
    print(f"  planner, perfect knowledge        {res['planner']:.4f}")
    print(f"  planner replanning, twin's view   {res['replan_twin_view']:.4f}  ({fmt_ci(res['replan_over_planner'])} of it)")
    print(f"  PPO with the intent, twin's view  {np.mean(res['ppo']):.4f}  ({fmt_ci(res['ppo_over_replan'])} of the replanner)")
    print(f"  the twin's GAIL                   {np.mean(res['gail']):.4f}  ({fmt_ci(res['gail_over_ppo'])} of that PPO; "
          f"{fmt_ci(res['gail_over_planner'])} of the planner)")
    print(f"wrote {out / 'gap.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
