"""Hand-made onboard policies and the rollout loop every sequential decision maker uses.

A policy is a callable ``policy(view, state, targets, mask) -> actions`` over N episodes:
``view`` is the :class:`~physical.core.Batch` the decision maker perceives, ``targets`` what
:func:`~physical.core.evaluate_targets` says on that view, ``mask`` the allowed actions
(``0`` home, ``k + 1`` cluster k).  :func:`rollout` decides on the view and flies in the
truth, so a stale or noisy view costs utility exactly as it would in the field.

The greedy policy is also the onboard fallback of the physical process when no trained
policy file is given.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .core import Batch, State, Targets, action_mask, evaluate_targets, step

Policy = Callable[[Batch, State, Targets, np.ndarray], np.ndarray]


def greedy(view: Batch, state: State, targets: Targets, mask: np.ndarray) -> np.ndarray:
    """Nearest feasible unvisited cluster; home when none is left."""
    src = view.nodes_xy[state.b, state.node]
    d = np.linalg.norm(view.centers[state.b] - src[:, None, :], axis=-1)
    d = np.where(mask[:, 1:], d, np.inf)
    a = d.argmin(axis=1) + 1
    return np.where(np.isfinite(d.min(axis=1)), a, 0)


def make_random(rng: np.random.Generator) -> Policy:
    """Uniformly random feasible unvisited cluster; home when none is left."""

    def random_policy(view, state, targets, mask):
        m = mask[:, 1:]
        u = np.where(m, rng.random(m.shape), -1.0)
        a = u.argmax(axis=1) + 1
        return np.where(m.any(axis=1), a, 0)

    return random_policy


def greedy_sequence(view: Batch, start: State) -> tuple:
    """The greedy flight from a single-episode state, as a cluster sequence (0-based)."""
    st = start.copy()
    seq = []
    while not st.done[0]:
        tg = evaluate_targets(view, st)
        a = greedy(view, st, tg, action_mask(tg))
        st, _, _ = step(view, st, a, tg)
        if a[0]:
            seq.append(int(a[0] - 1))
    return tuple(seq)


def rollout(truth: Batch, policy: Policy, view: Batch | Callable[[State], Batch] | None = None,
            b=None, max_steps: int | None = None):
    """Fly N episodes (worlds ``b`` of ``truth``) deciding on ``view`` (default: the truth).

    ``view`` may be a function of the current state returning a Batch (a perception that
    changes during the flight, e.g. delayed by d seconds).  Returns (final state, list of
    per-episode (node, overridden) decisions).
    """
    n = truth.size if b is None else len(b)
    b = np.arange(n) if b is None else np.asarray(b, np.int64)
    state = State.start(b, truth.n_clusters)
    log: list[list[tuple[int, bool]]] = [[] for _ in range(n)]
    limit = max_steps if max_steps is not None else truth.n_clusters + 1
    for _ in range(limit):
        if state.done.all():
            break
        v = truth if view is None else (view(state) if callable(view) else view)
        tg_v = evaluate_targets(v, state)
        act = policy(v, state, tg_v, action_mask(tg_v))
        tg_t = tg_v if v is truth else evaluate_targets(truth, state)
        live = ~state.done
        state, _, over = step(truth, state, act, tg_t)
        for i in np.flatnonzero(live):
            log[i].append((int(act[i]), bool(over[i])))
    if not state.done.all():  # every cluster visited: fly home
        state, _, _ = step(truth, state, np.zeros(n, np.int64))
    return state, log
