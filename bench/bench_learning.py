"""Benchmarks of the learning package on this machine.

1. Steps per second of the vectorized env core (:class:`learning.vec_env.VecEnv`) with
   N parallel episodes and autoreset (every slot is a live step), a uniformly random
   allowed action per step drawn in numpy (drawing is timed separately, not counted).
   Measured side by side: the whole env step (flight, mask and the observation encoding
   with its two-hop and third-hop lookahead) and the flight alone (targets, mask and step,
   no encoding).
2. Wall time for GAIL (paper hyperparameters, ``--demos`` planner demonstrations, reward
   ``--reward``) to reach the goal of 0.93 x the exact planner's mean utility on 200
   held-out worlds, evaluated every ``--eval-every`` epochs, capped at ``--gail-minutes``;
   prints the best reached otherwise.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_learning.py [--skip-gail] [--gail-minutes 10]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from physical import scenario as scn  # noqa: E402
from learning.vec_env import VecEnv, WorldPool, train_seeds  # noqa: E402
from bridge.cliargs import Parser, first_paragraph

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


def bench_env(sc, n_envs: int, iters: int, pool_worlds: int = 256) -> float:
    pool = WorldPool(sc, train_seeds(sc, pool_worlds), weights=sc.intent.weights)
    env = VecEnv(pool, n_envs, seed=0)
    _, mask = env.reset()
    rng = np.random.default_rng(0)
    spent = 0.0
    for i in range(iters + 2):
        a = np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)
        t0 = time.perf_counter()
        _, mask, _, _, _ = env.step(a)
        if i >= 2:  # warm-up steps not timed
            spent += time.perf_counter() - t0
    return n_envs * iters / spent


def bench_flight(sc, n_envs: int, iters: int, pool_worlds: int = 256) -> float:
    """The same random flights as :func:`bench_env` without the observation encoding."""
    from physical.core import State, action_mask, evaluate_targets, step

    pool = WorldPool(sc, train_seeds(sc, pool_worlds), weights=sc.intent.weights)
    rng = np.random.default_rng(0)
    C = pool.n_clusters
    state = State.start(rng.integers(0, len(pool), n_envs), C)
    spent = 0.0
    for i in range(iters + 2):
        t0 = time.perf_counter()
        tg = evaluate_targets(pool.truth, state)
        mask = action_mask(tg)
        t1 = time.perf_counter()
        a = np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)
        t2 = time.perf_counter()
        state, _, _ = step(pool.truth, state, a, tg)
        if state.done.any():  # autoreset, as VecEnv does
            idx = np.flatnonzero(state.done)
            state.put(idx, State.start(rng.integers(0, len(pool), len(idx)), C))
        if i >= 2:
            spent += (t1 - t0) + (time.perf_counter() - t2)
    return n_envs * iters / spent


def bench_gail(sc_phys, twin, minutes: float, eval_every: int, seed: int = 0, demos: int = 2000,
               reward: str = "positive"):
    import torch

    from learning.evaluate import eval_pool, evaluate_act, evaluate_baseline
    from learning.experts import expert_demos
    from learning.gail import GAILConfig, GailTrainer

    torch.set_num_threads(1)
    pool = eval_pool(sc_phys, 200)
    planner = float(evaluate_baseline("planner", pool).mean())
    goal = 0.93 * planner
    t0 = time.perf_counter()
    trainer = GailTrainer(twin, GAILConfig(reward=reward), seed=seed)
    trainer.add_demonstrations(expert_demos(sc_phys, n=demos))
    best, best_epoch = -1.0, 0
    while time.perf_counter() - t0 < minutes * 60:
        trainer.train_epoch()
        if trainer.epoch % eval_every == 0:
            u = float(evaluate_act(trainer.policy_act, pool).mean())
            wall = time.perf_counter() - t0
            print(f"  gail epoch {trainer.epoch}: held-out utility {u:.4f} (goal {goal:.4f}), {wall:.0f} s", flush=True)
            if u > best:
                best, best_epoch = u, trainer.epoch
            if u >= goal:
                return planner, goal, wall, trainer.epoch, u
    return planner, goal, None, best_epoch, best


def main(argv=None) -> int:
    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--skip-gail", action="store_true", help="measure the environment and PPO only")
    ap.add_argument("--gail-minutes", type=float, default=10.0,
                    help="wall-time budget of the GAIL-to-goal run, minutes (default 10)")
    ap.add_argument("--eval-every", type=int, default=10, help="epochs between held-out evaluations (default 10)")
    ap.add_argument("--demos", type=int, default=2000, help="GAIL: planner demonstrations (default 2000)")
    ap.add_argument("--reward", choices=("logit", "positive"), default="positive", help="GAIL reward (default positive)")
    args = ap.parse_args(argv)
    sc = scn.load(PAPER)
    print("vectorized env core (paper scenario, 256-world pool, random allowed actions):")
    for n in (1024, 16384, 65536):
        iters = 20 if n < 65536 else 8
        sps = bench_env(sc, n, iters)
        fly = bench_flight(sc, n, iters)
        print(f"  N = {n:6d}: {sps:10.0f} env steps/s with the encoding, {fly:10.0f} flight only "
              f"(encoding costs {fly / sps:.1f}x)")
    if not args.skip_gail:
        print(f"GAIL ({args.demos} demonstrations, {args.reward} reward) to 0.93 x planner on 200 held-out "
              f"worlds (cap {args.gail_minutes:g} min):")
        planner, goal, wall, epoch, u = bench_gail(sc, scn.load(PAPER, role="twin"), args.gail_minutes,
                                                   args.eval_every, demos=args.demos, reward=args.reward)
        if wall is None:
            print(f"  goal {goal:.4f} (planner {planner:.4f}) NOT reached in {args.gail_minutes:g} min; "
                  f"best {u:.4f} at epoch {epoch}")
        else:
            print(f"  goal {goal:.4f} (planner {planner:.4f}) reached at epoch {epoch} in {wall:.0f} s "
                  f"(utility {u:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
