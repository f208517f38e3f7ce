"""The ``learning`` command: train, evaluate, solve.

::

    learning train ppo|gail --scenario FILE --out DIR [--epochs N] [--seed S] [--resume]
                            [--demos N] [--eval-seeds N] [--eval-every K] [--shuffle-demos]
                            [--perception truth|live|delayed|erroneous]
    learning evaluate --scenario FILE --policy FILE|planner|greedy|random --seeds N
                      [--perception truth|live|delayed|erroneous] [--json]
    learning solve --scenario FILE --seed S [--json]

``train`` writes into DIR: ``config.json`` (the run: resolved hyperparameters, seeds and
ranges), ``hyperparameters.json`` (the frozen config alone), ``metrics.csv`` (one row per
epoch), ``checkpoint.pt`` (every ``--eval-every`` epochs and at the end; ``--resume``
continues from it), ``policy.pt`` (TorchScript, see :mod:`learning.nets`).  GAIL is built
from the twin-role scenario; only the expert demonstrations and the held-out scoring use the
physical role.  A metrics row is written before the checkpoint of its epoch, and the
checkpoint is replaced atomically, so a run killed at any moment resumes from its last
checkpoint: ``--resume`` drops the rows of the epochs trained after it (they are trained
again) and ``wall_s`` goes on from the last row kept.

Progress bars (rate and time left) go to stderr when it is a terminal.  Bad input (an
argument, a scenario file or key, a policy file, a checkpoint that does not fit the run)
prints one line on stderr naming the option or file and exits with status 2.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import pickle
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from bridge.cliargs import Parser, nonneg_int, positive_int
from physical.scenario import ScenarioError, load

from .vec_env import RANGE, TRAIN_OFFSET

#: size of the held-out evaluation range (:func:`learning.vec_env.eval_seeds` refuses more)
EVAL_WORLDS = 100_000


class UsageError(Exception):
    """Bad command-line input (exit 2)."""


def _at_most(base, hi: int, why: str):
    """An argparse type: ``base`` (a :mod:`bridge.cliargs` int type) and at most ``hi``, ``why``
    saying where the bound comes from."""

    def parse(text: str) -> int:
        v = base(text)
        if v > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {v}{why}")
        return v

    return parse


_EVAL_WHY = (f": the held-out range is {EVAL_WORLDS} worlds (scenario seed + 0..{EVAL_WORLDS - 1}; "
             f"the training range starts at + {TRAIN_OFFSET})")


def _progress(total: int, initial: int, desc: str, unit: str):
    """The one progress bar of the command (rate and time left), on stderr; disabled (no output)
    when stderr is not a terminal."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                disable=None)


def _fmt(v):
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def _load_physical(path, why: str):
    sc = load(path, role="physical")
    if sc.intent is None:
        raise ScenarioError(path, "physical.intent", why)
    return sc


def _read_resume_state(ckpt: Path, algo: str, sc) -> dict:
    """The checkpoint to resume from, refused (UsageError) if it is not one or was made by
    another algorithm or on another number of clusters."""
    from .ppo import checkpoint_kind, read_checkpoint

    if not ckpt.is_file():
        raise UsageError(f"--resume: {ckpt}: no checkpoint to resume from")
    try:
        with warnings.catch_warnings():  # a TorchScript file under that name: refused below, not warned of
            warnings.simplefilter("ignore", UserWarning)
            state = read_checkpoint(ckpt.parent)
    except (RuntimeError, OSError, EOFError, pickle.UnpicklingError) as exc:
        raise UsageError(f"--resume: {ckpt}: not a readable checkpoint ({type(exc).__name__}: "
                         f"{str(exc).strip().splitlines()[0] if str(exc).strip() else 'empty'})") from None
    try:
        kind, n = checkpoint_kind(state) if isinstance(state, dict) else (None, None)
    except (KeyError, ValueError):
        kind = None
    if kind is None:
        raise UsageError(f"--resume: {ckpt}: not a training checkpoint of learning train")
    if kind != algo:
        raise UsageError(f"--resume: {ckpt}: a {kind.upper()} checkpoint, cannot go on as {algo.upper()}")
    if n != sc.clusters.count:
        raise UsageError(f"--resume: {ckpt}: trained on {n} clusters, but {sc.path} has {sc.clusters.count}")
    return state


def _trim_metrics(path: Path, fields: list[str], epoch: int) -> tuple[float, float]:
    """Keep the rows of epochs 1..``epoch`` (those the checkpoint has trained), rewritten
    atomically with the header ``fields``; -> (wall_s of the last row kept, its last
    held-out utility)."""
    kept = []
    if path.is_file():
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                try:  # a row cut short by a kill has too few fields (None) or a torn number
                    ok = None not in row.values() and 1 <= int(row["epoch"]) <= epoch
                except (KeyError, ValueError):
                    ok = False
                if ok and (not kept or int(row["epoch"]) > int(kept[-1]["epoch"])):
                    kept.append(row)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore", restval="")
        w.writeheader()
        w.writerows(kept)
    os.replace(tmp, path)

    def num(r, k):
        try:
            return float(r.get(k) or "nan")
        except ValueError:
            return float("nan")

    wall = num(kept[-1], "wall_s") if kept else 0.0
    evals = [num(r, "eval_utility") for r in kept]
    evals = [v for v in evals if not math.isnan(v)]
    return (0.0 if math.isnan(wall) else wall), (evals[-1] if evals else float("nan"))


def _demonstrations(sc, n: int, chunk: int = 200, perception=None) -> list:
    """``expert_demos(sc, n=n, perception=...)``, flown ``chunk`` worlds at a time under a
    progress bar (each flight is its own world's: the result is the same)."""
    from .experts import expert_demos
    from .vec_env import demo_seeds

    seeds = demo_seeds(sc, n)
    demos = []
    bar = _progress(n, 0, "demonstrations", "flight")
    try:
        for s in range(0, n, chunk):
            demos += expert_demos(sc, seeds=seeds[s:s + chunk], perception=perception)
            bar.update(len(seeds[s:s + chunk]))
    finally:
        bar.close()
    return demos


def _add_demonstrations(trainer, sc_phys, args, seen) -> None:
    """GAIL's expert demonstrations (``--demos``, encoded in the view ``seen``; ``--shuffle-demos``)."""
    from .experts import shuffled_actions

    t0 = time.time()
    demos = _demonstrations(sc_phys, args.demos, perception=seen)
    if args.shuffle_demos:
        demos = shuffled_actions(demos, np.random.default_rng(args.seed))
    trainer.add_demonstrations(demos)
    print(f"{len(demos)} expert demonstrations ({sum(len(d) for d in demos)} decisions) "
          f"in {time.time() - t0:.1f} s", file=sys.stderr)


def _write_run(path: Path, args, cfg, sc_phys) -> None:
    """``config.json``: what the run was made from (its arguments, configuration, worlds, torch)."""
    import torch

    from .vec_env import DEMO_OFFSET, EVAL_OFFSET

    first = int(sc_phys.scenario.seed + EVAL_OFFSET)
    run = {"algo": args.algo, "scenario": str(args.scenario), "seed": args.seed, "config": dataclasses.asdict(cfg),
           "demos": args.demos if args.algo == "gail" else 0, "shuffled_demos": bool(args.shuffle_demos),
           "perception": args.perception, "eval_seeds": [first, first + args.eval_seeds],
           "train_seed_offset": TRAIN_OFFSET, "demo_seed_offset": DEMO_OFFSET, "torch": torch.__version__}
    path.write_text(json.dumps(run, indent=2))


def cmd_train(args) -> int:
    from physical.perception import Perception

    from .evaluate import eval_pool, evaluate_act
    from .gail import GAILConfig, GailTrainer
    from .ppo import PPOConfig, PPOTrainer

    sc_phys = _load_physical(args.scenario, "training and scoring need the intent table")
    sc_twin = load(args.scenario, role="twin") if args.algo == "gail" else None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    ckpt = out / "checkpoint.pt"
    state = _read_resume_state(ckpt, args.algo, sc_phys) if args.resume else None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create the directory ({exc.strerror or exc})") from None
    ppo_cfg = PPOConfig()
    over = {k: v for k, v in (("epochs", args.epochs), ("train_worlds", args.train_worlds),
                              ("steps_per_epoch", args.steps_per_epoch)) if v is not None}
    ppo_cfg = dataclasses.replace(ppo_cfg, **over)
    seen = Perception.named(sc_phys, args.perception)  # trained, and scored, on the view it will fly on
    if args.algo == "ppo":
        cfg = ppo_cfg
        trainer = PPOTrainer(sc_phys, cfg, seed=args.seed, perception=seen)
    else:
        cfg = GAILConfig(ppo=ppo_cfg, reward=args.reward)
        trainer = GailTrainer(sc_twin, cfg, seed=args.seed, perception=seen)
    epochs = ppo_cfg.epochs
    if state is not None:
        trainer.load_state_dict(state)
        del state
        print(f"resumed from {ckpt} at epoch {trainer.epoch}", file=sys.stderr)
    elif args.algo == "gail":
        _add_demonstrations(trainer, sc_phys, args, seen)
    _write_run(out / "config.json", args, cfg, sc_phys)
    pool = eval_pool(sc_phys, args.eval_seeds, seen)
    metrics_path = out / "metrics.csv"
    fields = ["epoch", "wall_s", "eval_utility"] + (
        ["train_utility", "episodes"] if args.algo == "ppo" else
        ["disc_acc", "disc_acc_expert", "disc_acc_policy", "disc_loss", "disc_reward", "expert_agreement",
         "episode_length"]) + ["pg_loss", "v_loss", "entropy", "clipfrac", "approx_kl"]
    wall0, last_eval = _trim_metrics(metrics_path, fields, trainer.epoch) if args.resume else (0.0, float("nan"))
    f = open(metrics_path, "a" if args.resume else "w", newline="")
    w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
    if not args.resume:
        w.writeheader()
    bar = _progress(epochs, min(trainer.epoch, epochs), args.algo, "epoch")
    t0 = time.time() - wall0
    try:
        while trainer.epoch < epochs:
            m = trainer.train_epoch()
            e = trainer.epoch
            scored = e % args.eval_every == 0 or e == epochs
            if scored:
                last_eval = float(evaluate_act(trainer.policy_act, pool).mean())
            m.update(wall_s=round(time.time() - t0, 2), eval_utility=last_eval if scored else float("nan"))
            w.writerow({k: m.get(k, "") for k in fields})
            f.flush()  # the row before the checkpoint: a resume never lacks an epoch's row
            if scored:
                trainer.save(out)
            shown = {k: m[k] for k in ("eval_utility", "disc_acc", "expert_agreement", "train_utility") if k in m
                     and not (isinstance(m[k], float) and math.isnan(m[k]))}
            bar.update(1)
            bar.set_postfix({k: _fmt(v) for k, v in shown.items()})
            if scored or bar.disable:
                bar.write(f"epoch {e}/{epochs} " + " ".join(f"{k}={_fmt(v)}" for k, v in shown.items()),
                          file=sys.stderr)
    finally:
        f.close()
        bar.close()
    trainer.save(out)
    trainer.export_torchscript(out / "policy.pt")
    print(f"{args.algo} seed {args.seed}: {epochs} epochs, held-out utility {last_eval:.4f} on {args.eval_seeds} "
          f"worlds; policy {out / 'policy.pt'}")
    return 0


def cmd_evaluate(args) -> int:
    from physical.perception import Perception
    from physical.policy_file import PolicyFileError, load_torchscript

    from .evaluate import BASELINES, evaluate_held_out
    from .vec_env import eval_seeds

    sc = _load_physical(args.scenario, "evaluation scores with the intent table")
    if args.policy in BASELINES:
        policy = args.policy
    else:
        p = Path(args.policy)
        if p.is_dir():
            hint = " (training writes DIR/policy.pt)" if (p / "policy.pt").is_file() else ""
            raise UsageError(f"--policy {p}: a directory, not a policy file{hint}")
        if not p.is_file():
            raise UsageError(f"--policy {p}: no such file (or one of {', '.join(BASELINES)})")
        try:
            policy = load_torchscript(p, n_clusters=sc.clusters.count)
        except PolicyFileError as exc:
            raise UsageError(f"--policy {exc}") from None
    perc = Perception.named(sc, args.perception)
    seeds = eval_seeds(sc, args.seeds)
    t0 = time.time()
    bar = _progress(args.seeds, 0, "evaluate", "world")
    try:
        u = evaluate_held_out(policy, sc, args.seeds, perc, seed=args.rng_seed, progress=bar.update)
    finally:
        bar.close()
    wall = time.time() - t0
    se = float(u.std(ddof=1) / np.sqrt(len(u))) if len(u) > 1 else 0.0
    if args.json:
        res = {"policy": args.policy, "scenario": str(args.scenario), "mean": float(u.mean()), "se": se,
               "n": int(len(u)), "seeds": [int(seeds[0]), int(seeds[-1])], "perception": args.perception,
               "wall_s": round(wall, 3)}
        if args.policy == "random":
            res["rng_seed"] = args.rng_seed
        print(json.dumps(res))
    else:
        print(f"{args.policy}: mean normalised utility {u.mean():.4f} +- {se:.4f} (s.e.) on {len(u)} held-out "
              f"worlds (seeds {seeds[0]}..{seeds[-1]}), perception {args.perception}, {wall:.1f} s")
    return 0


def cmd_solve(args) -> int:
    from physical.core import Batch
    from physical.planner import solve
    from physical.world import View, make_world

    sc = _load_physical(args.scenario, "the planner needs the intent table")
    world = make_world(sc, args.seed)
    t0 = time.time()
    plan = solve(Batch.stack([View.truth(world)]), world.weights)
    dt = time.time() - t0
    if args.json:
        print(json.dumps({"seed": args.seed, "sequence": [int(k) + 1 for k in plan.sequence],
                          "utility": float(plan.utility), "energy_wh": float(plan.energy_j / 3600),
                          "duration_s": float(plan.duration_s), "expanded": int(plan.expanded),
                          "solve_ms": round(dt * 1000, 3)}))
        return 0
    seq = " -> ".join(["O"] + [f"C{k + 1}" for k in plan.sequence] + ["O"])
    print(f"world seed {args.seed}: {seq}")
    print(f"utility {plan.utility:.4f}, energy {plan.energy_j / 3600:.2f} Wh, duration {plan.duration_s:.0f} s "
          f"({plan.expanded} partial trajectories expanded, {dt * 1000:.0f} ms)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from physical.perception import Perception

    ap = Parser(prog="learning", description="Train, evaluate and solve the DBS task: PPO with the intent, "
                                              "GAIL from expert demonstrations, scored on held-out worlds.")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{train,evaluate,solve}")
    scenario_help = "the scenario file (TOML), read in the physical role (the one with the intent)"
    t = sub.add_parser("train", help="train PPO (with the intent) or GAIL (from demonstrations)",
                       description="Train PPO on the task reward (it knows the intent) or GAIL from expert "
                                   "demonstrations (it does not), writing metrics, checkpoints and a TorchScript "
                                   "policy into --out.")
    t.add_argument("algo", choices=["ppo", "gail"], help="the algorithm: ppo or gail")
    t.add_argument("--scenario", required=True, metavar="FILE", help=scenario_help)
    t.add_argument("--out", required=True, metavar="DIR",
                   help="the run directory (created if needed): config.json, metrics.csv, checkpoint.pt, policy.pt")
    t.add_argument("--epochs", type=positive_int, default=None, metavar="N",
                   help="epochs to train in all, counting those already done on --resume (default: the paper's 300)")
    t.add_argument("--seed", type=nonneg_int, default=0, metavar="S",
                   help="seed of the networks, the environments and the shuffle (default 0)")
    t.add_argument("--resume", action="store_true",
                   help="go on from DIR/checkpoint.pt (same algorithm and cluster count)")
    t.add_argument("--demos", type=_at_most(positive_int, RANGE, ": the demonstration seed range holds that many"),
                   default=2000, metavar="N", help="GAIL: expert flights from the demonstration range (default 2000)")
    t.add_argument("--shuffle-demos", action="store_true", help="GAIL control: permute the expert actions")
    t.add_argument("--eval-seeds", type=_at_most(positive_int, EVAL_WORLDS, _EVAL_WHY), default=200, metavar="N",
                   help="held-out worlds scored at each evaluation (default 200)")
    t.add_argument("--eval-every", type=positive_int, default=10, metavar="K",
                   help="score and checkpoint every K epochs, and at the end (default 10)")
    t.add_argument("--train-worlds", type=_at_most(positive_int, RANGE, ": the training seed range holds that many"),
                   default=None, metavar="N", help="training worlds the episodes are drawn from (default 4096)")
    t.add_argument("--steps-per-epoch", type=positive_int, default=None, metavar="N",
                   help="environment steps per epoch (default: the paper's 4000)")
    t.add_argument("--perception", choices=list(Perception.NAMED), default="truth",
                   help="the view it decides on, in training and scoring (train as you fly): truth, live (a "
                        "perfect sensing link), delayed (the scenario's sensing link), erroneous (its value "
                        "noise); GAIL's demonstrations are encoded in it too (default truth)")
    t.add_argument("--reward", choices=["logit", "positive"], default="positive",
                   help="GAIL reward: positive = -log(1 - D) (default), logit = log D - log(1 - D)")
    t.set_defaults(fn=cmd_train)
    e = sub.add_parser("evaluate", help="mean utility of a policy on held-out worlds",
                       description="Score a policy (an exported TorchScript file or a baseline) by its mean "
                                   "normalised utility on the first --seeds held-out worlds.")
    e.add_argument("--scenario", required=True, metavar="FILE", help=scenario_help)
    e.add_argument("--policy", required=True, metavar="FILE|planner|greedy|random",
                   help="a TorchScript policy file (a run's policy.pt), or the baseline planner, greedy or random")
    e.add_argument("--seeds", type=_at_most(positive_int, EVAL_WORLDS, _EVAL_WHY), default=200, metavar="N",
                   help="held-out worlds to score (default 200)")
    e.add_argument("--perception", choices=list(Perception.NAMED), default="truth",
                   help="what the policy decides on: the truth, the scenario's delayed reports or its noisy "
                        "ones (default truth)")
    e.add_argument("--rng-seed", type=nonneg_int, default=0, metavar="S",
                   help="seed of the random baseline (default 0)")
    e.add_argument("--json", action="store_true",
                   help="print one JSON object (policy, scenario, mean, se, n, seeds, perception, wall_s)")
    e.set_defaults(fn=cmd_evaluate)
    s = sub.add_parser("solve", help="the exact planner's flight on one world",
                       description="Print the exact planner's flight (brute force) on one world and its utility.")
    s.add_argument("--scenario", required=True, metavar="FILE", help=scenario_help)
    s.add_argument("--seed", type=nonneg_int, default=0, metavar="S", help="the world seed (default 0)")
    s.add_argument("--json", action="store_true",
                   help="print one JSON object (seed, sequence of 1-based clusters, utility, energy_wh, "
                        "duration_s, expanded, solve_ms)")
    s.set_defaults(fn=cmd_solve)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ScenarioError, UsageError) as exc:  # as the parser's own errors: "learning CMD: error: ..."
        print(f"learning {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"learning {args.cmd}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
