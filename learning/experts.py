"""Expert demonstrations: the exact planner's flights, recorded in the policy's encoding.

A demonstration is one completed flight of the DBS: the planner's optimal sequence under
the true intent and perfect knowledge (:func:`physical.planner.solve` on ``View.truth``),
flown with the core, recorded per decision as ``(obs, action, mask)`` with
:func:`physical.observation.observe`, the one encoding every policy sees.  It includes the
final home action (action 0), so when to stop is demonstrated too.

:class:`Demo` carries no utility and no weights: what the twin receives is what it could
have watched.  ``Demo.to_msg()`` / ``Demo.from_msg()`` give a plain dict (lists, ints,
floats, bools) for msgpack transport.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physical.core import State, action_mask, evaluate_targets, step
from physical.observation import observe
from physical.perception import Perception
from physical.planner import solve

from .vec_env import WorldPool, demo_seeds


@dataclass(frozen=True)
class Demo:
    """One flight: ``obs`` (T, D) float32, ``actions`` (T,) int64 (0 home, k+1 cluster k),
    ``masks`` (T, C+1) bool; ``seed`` the world seed (-1 if unknown)."""

    obs: np.ndarray
    actions: np.ndarray
    masks: np.ndarray
    seed: int = -1

    def __post_init__(self):
        T = len(self.actions)
        if self.obs.ndim != 2 or self.obs.shape[0] != T or self.masks.shape[0] != T:
            raise ValueError("a demo needs obs (T, D), actions (T,), masks (T, C+1) of one length T")
        if T == 0 or self.actions[-1] != 0:
            raise ValueError("a demo is a completed flight: its last action is home (0)")

    def __len__(self) -> int:
        return len(self.actions)

    def to_msg(self) -> dict:
        return {"obs": self.obs.astype(np.float32).tolist(), "actions": [int(a) for a in self.actions],
                "masks": self.masks.astype(bool).tolist(), "seed": int(self.seed)}

    @classmethod
    def from_msg(cls, m: dict) -> "Demo":
        return cls(np.asarray(m["obs"], dtype=np.float32), np.asarray(m["actions"], dtype=np.int64),
                   np.asarray(m["masks"], dtype=bool), int(m.get("seed", -1)))


def record_flights(view, truth, sequences, b) -> list[Demo]:
    """Fly cluster sequences (0-based) from launch on worlds ``b`` of ``truth``, encoding each
    decision on ``view``; record (obs, action, mask) per decision including the final home.
    A planned cluster that is infeasible in the truth is skipped (as the DBS would).  On a view
    other than the truth the expert's action is allowed in its mask (the expert knew it was
    feasible), as the live mirror encodes a demonstration."""
    b = np.asarray(b, dtype=np.int64)
    n = len(b)
    state = State.start(b, truth.n_clusters)
    queues = [list(s) for s in sequences]
    rec_o, rec_a, rec_m = [[] for _ in range(n)], [[] for _ in range(n)], [[] for _ in range(n)]
    while not state.done.all():
        tg_t = evaluate_targets(truth, state)
        tg = tg_t if view is truth else evaluate_targets(view, state)
        mask = action_mask(tg)
        obs = observe(view, state, tg)
        act = np.zeros(n, np.int64)
        for i in np.flatnonzero(~state.done):
            q = queues[i]
            while q and not tg_t.feasible[i, q[0]]:
                q.pop(0)
            act[i] = q.pop(0) + 1 if q else 0
            mask[i, act[i]] = True
            rec_o[i].append(obs[i])
            rec_a[i].append(act[i])
            rec_m[i].append(mask[i])
        state, _, _ = step(truth, state, act, tg_t)
    return [Demo(np.array(rec_o[i], np.float32), np.array(rec_a[i], np.int64), np.array(rec_m[i], bool))
            for i in range(n)]


def expert_demos(scenario, seeds=None, n: int | None = None, perception: Perception | None = None) -> list[Demo]:
    """The planner's optimal flights (true intent, perfect knowledge) on worlds ``seeds``
    (default: the first ``n`` demonstration-range seeds), each decision encoded as
    ``perception`` sees that world then (default: the truth; the twin's view for a twin trained
    as it flies).  Needs a physical-role scenario."""
    if scenario.intent is None:
        raise ValueError("experts fly with the true intent: load the scenario in the physical role")
    if seeds is None:
        if n is None:
            raise ValueError("give seeds or n")
        seeds = demo_seeds(scenario, n)
    pool = WorldPool(scenario, seeds, perception or Perception(), scenario.intent.weights)
    seqs = [list(solve(pool.truth, pool.weights, b=i).sequence) for i in range(len(pool))]
    demos = record_flights(pool.view, pool.truth, seqs, np.arange(len(pool)))
    return [Demo(d.obs, d.actions, d.masks, int(s)) for d, s in zip(demos, pool.seeds)]


def stack_demos(demos: list[Demo]):
    """Concatenate demos -> (obs (S, D), actions (S,), masks (S, C+1))."""
    if not demos:
        raise ValueError("no demonstrations")
    return (np.concatenate([d.obs for d in demos]), np.concatenate([d.actions for d in demos]),
            np.concatenate([d.masks for d in demos]))


def shuffled_actions(demos: list[Demo], rng: np.random.Generator) -> list[Demo]:
    """Mismatched demos for the control experiment: the non-final actions of all demos are
    permuted across the whole set (each state keeps a real expert action, from another
    state); the final home action stays, so every demo is still a completed flight."""
    inner = [np.arange(len(d) - 1) for d in demos]
    pooled = np.concatenate([d.actions[:-1] for d in demos])
    perm = rng.permutation(pooled)
    out, k = [], 0
    for d, idx in zip(demos, inner):
        a = d.actions.copy()
        a[idx] = perm[k:k + len(idx)]
        k += len(idx)
        out.append(Demo(d.obs, a, d.masks, d.seed))
    return out
