"""The ``learning`` command: train, evaluate, solve.

::

    learning train ppo|gail --scenario FILE --out DIR [--epochs N] [--seed S] [--resume]
                            [--demos N] [--eval-seeds N] [--eval-every K] [--shuffle-demos]
    learning evaluate --scenario FILE --policy FILE|planner|greedy|random --seeds N
                      [--perception truth|delayed|erroneous]
    learning solve --scenario FILE --seed S

``train`` writes into DIR: ``config.json`` (the run: resolved hyperparameters, seeds and
ranges), ``hyperparameters.json`` (the frozen config alone), ``metrics.csv`` (one row per epoch), ``checkpoint.pt`` (every ``--eval-every``
epochs and at the end; ``--resume`` continues from it), ``policy.pt`` (TorchScript,
see :mod:`learning.nets`).  GAIL is built from the twin-role scenario; only the expert
demonstrations and the held-out scoring use the physical role.

Bad input (scenario file or key, missing policy file, resume without a checkpoint) prints
one line naming the file and key and exits with status 2.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from physical.scenario import ScenarioError, load


class UsageError(Exception):
    """Bad command-line input (exit 2)."""


def _progress(total, initial, desc):
    try:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, file=sys.stderr, dynamic_ncols=True)
    except ImportError:  # pragma: no cover - tqdm is optional
        return None


def _fmt(v):
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def cmd_train(args) -> int:
    import torch

    from .evaluate import eval_pool, evaluate_act
    from .experts import expert_demos, shuffled_actions
    from .gail import GAILConfig, GailTrainer
    from .ppo import PPOConfig, PPOTrainer
    from .vec_env import DEMO_OFFSET, EVAL_OFFSET, TRAIN_OFFSET

    sc_phys = load(args.scenario, role="physical")
    if sc_phys.intent is None:
        raise ScenarioError(args.scenario, "physical.intent", "training and scoring need the intent table")
    out = Path(args.out)
    ckpt = out / "checkpoint.pt"
    if args.resume and not ckpt.is_file():
        raise UsageError(f"{ckpt}: --resume given but there is no checkpoint")
    out.mkdir(parents=True, exist_ok=True)
    ppo_cfg = PPOConfig()
    over = {k: v for k, v in (("epochs", args.epochs), ("train_worlds", args.train_worlds),
                              ("steps_per_epoch", args.steps_per_epoch)) if v is not None}
    ppo_cfg = dataclasses.replace(ppo_cfg, **over)
    if args.algo == "ppo":
        cfg = ppo_cfg
        trainer = PPOTrainer(sc_phys, cfg, seed=args.seed)
    else:
        cfg = GAILConfig(ppo=ppo_cfg, reward=args.reward)
        trainer = GailTrainer(load(args.scenario, role="twin"), cfg, seed=args.seed)
    epochs = ppo_cfg.epochs
    if args.resume:
        trainer.load(out)
        print(f"resumed from {ckpt} at epoch {trainer.epoch}", file=sys.stderr)
    elif args.algo == "gail":
        t0 = time.time()
        demos = expert_demos(sc_phys, n=args.demos)
        if args.shuffle_demos:
            demos = shuffled_actions(demos, np.random.default_rng(args.seed))
        trainer.add_demonstrations(demos)
        print(f"{len(demos)} expert demonstrations ({sum(len(d) for d in demos)} decisions) "
              f"in {time.time() - t0:.1f} s", file=sys.stderr)
    run = {"algo": args.algo, "scenario": str(args.scenario), "seed": args.seed, "config": dataclasses.asdict(cfg),
           "demos": args.demos if args.algo == "gail" else 0, "shuffled_demos": bool(args.shuffle_demos),
           "eval_seeds": [int(sc_phys.scenario.seed + EVAL_OFFSET), int(sc_phys.scenario.seed + EVAL_OFFSET +
                                                                    args.eval_seeds)],
           "train_seed_offset": TRAIN_OFFSET, "demo_seed_offset": DEMO_OFFSET,
           "torch": torch.__version__}
    (out / "config.json").write_text(json.dumps(run, indent=2))
    pool = eval_pool(sc_phys, args.eval_seeds)
    metrics_path = out / "metrics.csv"
    fields = ["epoch", "wall_s", "eval_utility"] + (
        ["train_utility", "episodes"] if args.algo == "ppo" else
        ["disc_acc", "disc_acc_expert", "disc_acc_policy", "disc_loss", "disc_reward", "expert_agreement",
         "episode_length"]) + ["pg_loss", "v_loss", "entropy", "clipfrac", "approx_kl"]
    new_file = not (args.resume and metrics_path.is_file())
    f = open(metrics_path, "w" if new_file else "a", newline="")
    w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
    if new_file:
        w.writeheader()
    bar = _progress(epochs, trainer.epoch, args.algo)
    t0 = time.time()
    last_eval = float("nan")
    try:
        while trainer.epoch < epochs:
            m = trainer.train_epoch()
            e = trainer.epoch
            if e % args.eval_every == 0 or e == epochs:
                last_eval = float(evaluate_act(trainer.policy_act, pool).mean())
                trainer.save(out)
            m.update(wall_s=round(time.time() - t0, 2), eval_utility=last_eval if e % args.eval_every == 0 or
                     e == epochs else float("nan"))
            w.writerow({k: m.get(k, "") for k in fields})
            f.flush()
            shown = {k: m[k] for k in ("eval_utility", "disc_acc", "expert_agreement", "train_utility") if k in m
                     and not (isinstance(m[k], float) and math.isnan(m[k]))}
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k: _fmt(v) for k, v in shown.items()})
            if e % args.eval_every == 0 or bar is None:
                msg = f"epoch {e}/{epochs} " + " ".join(f"{k}={_fmt(v)}" for k, v in shown.items())
                (bar.write(msg, file=sys.stderr) if bar is not None else print(msg, file=sys.stderr))
    finally:
        f.close()
        if bar is not None:
            bar.close()
    trainer.save(out)
    trainer.export_torchscript(out / "policy.pt")
    print(f"{args.algo} seed {args.seed}: {epochs} epochs, held-out utility {last_eval:.4f} on {args.eval_seeds} "
          f"worlds; policy {out / 'policy.pt'}")
    return 0


def cmd_evaluate(args) -> int:
    from .evaluate import eval_pool, evaluate_act, evaluate_baseline
    from .perception import load_torchscript
    from .vec_env import Perception

    sc = load(args.scenario, role="physical")
    if sc.intent is None:
        raise ScenarioError(args.scenario, "physical.intent", "evaluation scores with the intent table")
    perc = {"truth": Perception(), "delayed": Perception.delayed(sc), "erroneous": Perception.erroneous(sc)}[
        args.perception]
    t0 = time.time()
    if args.policy in ("planner", "greedy", "random"):
        pool = eval_pool(sc, args.seeds, perc)
        u = evaluate_baseline(args.policy, pool, seed=args.rng_seed)
    else:
        if not Path(args.policy).is_file():
            raise UsageError(f"{args.policy}: --policy: no such file (or planner, greedy, random)")
        act = load_torchscript(args.policy)
        u = evaluate_act(act, eval_pool(sc, args.seeds, perc))
    se = float(u.std(ddof=1) / np.sqrt(len(u))) if len(u) > 1 else 0.0
    print(f"{args.policy}: mean normalised utility {u.mean():.4f} +- {se:.4f} (s.e.) on {len(u)} held-out worlds "
          f"(seeds {sc.scenario.seed}..{sc.scenario.seed + len(u) - 1}), perception {args.perception}, "
          f"{time.time() - t0:.1f} s")
    return 0


def cmd_solve(args) -> int:
    from physical.core import Batch
    from physical.planner import solve
    from physical.world import View, make_world

    sc = load(args.scenario, role="physical")
    if sc.intent is None:
        raise ScenarioError(args.scenario, "physical.intent", "the planner needs the intent table")
    world = make_world(sc, args.seed)
    t0 = time.time()
    plan = solve(Batch.stack([View.truth(world)]), world.weights)
    dt = time.time() - t0
    seq = " -> ".join(["O"] + [f"C{k + 1}" for k in plan.sequence] + ["O"])
    print(f"world seed {args.seed}: {seq}")
    print(f"utility {plan.utility:.4f}, energy {plan.energy_j / 3600:.2f} Wh, duration {plan.duration_s:.0f} s "
          f"({plan.expanded} partial trajectories expanded, {dt * 1000:.0f} ms)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="learning", description="Train, evaluate and solve the DBS task.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train PPO (with the intent) or GAIL (from demonstrations)")
    t.add_argument("algo", choices=["ppo", "gail"])
    t.add_argument("--scenario", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--epochs", type=int, default=None, help="default: the paper's 300")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--resume", action="store_true")
    t.add_argument("--demos", type=int, default=2000,
                   help="GAIL: expert flights from the demonstration range (default 2000)")
    t.add_argument("--shuffle-demos", action="store_true", help="GAIL control: permute the expert actions")
    t.add_argument("--eval-seeds", type=int, default=200, help="held-out worlds scored each evaluation")
    t.add_argument("--eval-every", type=int, default=10)
    t.add_argument("--train-worlds", type=int, default=None, help="default: 4096 training worlds")
    t.add_argument("--steps-per-epoch", type=int, default=None, help="default: the paper's 4000")
    t.add_argument("--reward", choices=["logit", "positive"], default="positive",
                   help="GAIL reward: positive = -log(1 - D) (default), logit = log D - log(1 - D)")
    t.set_defaults(fn=cmd_train)
    e = sub.add_parser("evaluate", help="mean utility of a policy on held-out worlds")
    e.add_argument("--scenario", required=True)
    e.add_argument("--policy", required=True, help="a TorchScript file, or planner, greedy, random")
    e.add_argument("--seeds", type=int, default=200)
    e.add_argument("--perception", choices=["truth", "delayed", "erroneous"], default="truth")
    e.add_argument("--rng-seed", type=int, default=0, help="seed of the random baseline")
    e.set_defaults(fn=cmd_evaluate)
    s = sub.add_parser("solve", help="the exact planner's flight on one world")
    s.add_argument("--scenario", required=True)
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(fn=cmd_solve)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "epochs", None) is not None and args.epochs < 1:
            raise UsageError("--epochs must be >= 1")
        for name in ("eval_every", "train_worlds", "steps_per_epoch", "demos", "eval_seeds", "seeds"):
            v = getattr(args, name, None)
            if v is not None and v < 1:
                raise UsageError(f"--{name.replace('_', '-')} must be >= 1")
        return args.fn(args)
    except ScenarioError as exc:
        print(f"learning: {exc}", file=sys.stderr)
        return 2
    except (UsageError, FileNotFoundError) as exc:
        print(f"learning: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
