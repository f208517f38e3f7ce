"""Evaluation on held-out worlds: learned policies and the baselines (exact planner, greedy,
random), all scored with the normalised eq. 7 utility in the truth.

Evaluation needs the intent to score, so it takes a physical-role scenario; the policies
evaluated never see it.  A learned policy is any ``act(obs (N, D) float32, mask (N, C+1)
bool) -> actions (N,)``; it decides on the pool's view (perfect knowledge, or a
:class:`~physical.perception.Perception` snapshot) and flies in the truth.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from physical.core import utility_of
from physical.perception import Perception
from physical.planner import solve
from physical.policies import greedy, make_random, rollout

from .vec_env import VecEnv, WorldPool, eval_seeds

ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def eval_pool(scenario, n_seeds: int, perception: Perception | None = None, dbs: int = 0) -> WorldPool:
    """The first ``n_seeds`` held-out worlds of a physical-role scenario (``dbs``: as DBS ``dbs``
    of its fleet flies them alone, scored with its intent)."""
    if scenario.intent is None:
        raise ValueError("evaluation scores with the intent: load the scenario in the physical role")
    from physical.fleet import member

    return WorldPool(scenario, eval_seeds(scenario, n_seeds), perception, member(scenario, dbs)[2], dbs)


def evaluate_act(act: ActFn, pool: WorldPool) -> np.ndarray:
    """Utilities (one per pool world) of the policy ``act`` flown once on every world."""
    env = VecEnv(pool, len(pool), autoreset=False)
    obs, mask = env.reset(worlds=np.arange(len(pool)))
    util = np.full(len(pool), np.nan)
    for _ in range(pool.n_clusters + 1):
        a = np.asarray(act(obs, mask), dtype=np.int64)
        obs, mask, _, done, info = env.step(a)
        util = np.where(done, info["utility"], util)
        if not np.isnan(util).any():
            break
    if np.isnan(util).any():  # every cluster visited and home never chosen: fly home
        _, _, _, done, info = env.step(np.zeros(len(pool), np.int64))
        util = np.where(done, info["utility"], util)
    return util


BASELINES = ("planner", "greedy", "random")


def evaluate_baseline(name: str, pool: WorldPool, seed: int | np.random.Generator = 0,
                      progress: Callable[[int], object] | None = None) -> np.ndarray:
    """Utilities of ``planner`` (exact optimum on the pool's view, flown in the truth), ``greedy``
    or ``random`` (drawing from ``seed``, an int or a Generator) on every pool world.  The
    planner, one world at a time, calls ``progress(1)`` after each."""
    if name == "planner":
        from physical.core import fly_sequences

        seqs = []
        for i in range(len(pool)):
            seqs.append(list(solve(pool.view, pool.weights, b=i).sequence))
            if progress is not None:
                progress(1)
        state, _ = fly_sequences(pool.truth, seqs, b=np.arange(len(pool)))
        return utility_of(pool.truth, pool.weights, state)
    if name == "greedy":
        pol = greedy
    elif name == "random":
        pol = make_random(np.random.default_rng(seed))
    else:
        raise ValueError(f"unknown baseline {name!r} (planner, greedy, random)")
    view = None if pool.view is pool.truth else pool.view
    state, _ = rollout(pool.truth, pol, view=view)
    return utility_of(pool.truth, pool.weights, state)


def evaluate_held_out(policy: ActFn | str, scenario, n_seeds: int, perception: Perception | None = None,
                      seed: int = 0, chunk: int = 500, progress: Callable[[int], object] | None = None) -> np.ndarray:
    """Utilities of ``policy`` (an ``act`` function or a baseline name) on the first ``n_seeds``
    held-out worlds, built and flown ``chunk`` worlds at a time so that memory stays bounded
    and ``progress(k)`` can be told of every ``k`` worlds done.  Each world's utility is the one
    a single pool of all of them gives, except the random baseline's draws beyond the first
    chunk (its generator runs on across chunks)."""
    if isinstance(policy, str) and policy not in BASELINES:
        raise ValueError(f"unknown baseline {policy!r} (planner, greedy, random)")
    seeds = eval_seeds(scenario, n_seeds)
    if scenario.intent is None:
        raise ValueError("evaluation scores with the intent: load the scenario in the physical role")
    rng = np.random.default_rng(seed)
    if policy == "planner" and perception is not None and perception.kind != "truth":
        return replan_held_out(scenario, seeds, perception, progress)
    out = []
    for s in range(0, len(seeds), chunk):
        pool = WorldPool(scenario, seeds[s:s + chunk], perception, scenario.intent.weights)
        if policy == "planner":
            out.append(evaluate_baseline(policy, pool, progress=progress))
            continue
        out.append(evaluate_baseline(policy, pool, seed=rng) if isinstance(policy, str) else evaluate_act(policy, pool))
        if progress is not None:
            progress(len(pool))
    return np.concatenate(out)


def replan_held_out(scenario, seeds, perception: Perception, progress: Callable[[int], object] | None = None) -> np.ndarray:
    """The exact planner replanning at every hop on what ``perception`` holds at each decision
    (:func:`physical.demo.replan`: a snapshot of the reports made by the decision's information
    time, the perception's value noise, its forecast), each hop flown in the truth, on the worlds
    ``seeds``; a planner on a view that is not the truth plans afresh at each decision with what
    it knows then, rather than flying one plan of the flight open loop."""
    from physical.demo import replan
    from physical.forecast import Pattern
    from physical.world import make_world

    w = np.asarray(scenario.intent.weights, float)
    if perception.kind == "snapshot":  # the view fixed at launch: reports delay_s before it
        def info(t, d=float(perception.delay_s)):
            return -d
    else:
        sched = perception.schedule()

        def info(t):
            return float(sched.info(np.array([t]))[0])
    out = []
    for i, s in enumerate(seeds):
        world = make_world(scenario, int(s))
        fc = perception.forecast
        if isinstance(fc, str):  # "world": the pattern this world was drawn from
            fc = Pattern.of_world(scenario, world)
        out.append(replan(world, w, info, perception.wind_noise_mps, perception.time_noise_s, fc,
                          seed=[int(s), int(perception.noise_seed)]))
        if progress is not None:
            progress(1)
    return np.asarray(out, float)
