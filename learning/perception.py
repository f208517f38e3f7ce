"""Running a trained policy on what a decision maker perceives.

The onboard baselines ("PPO with delayed / erroneous perception") are a policy *input*
transform only: the same trained policy, fed observations encoded from a stale or noisy
view.  Offline, :class:`~learning.vec_env.Perception` snapshots make that view; in live
runs the view is built from the reports that crossed the faulty link, and these helpers
turn it into actions:

* :func:`load_torchscript` -> an ``act(obs, mask)`` function from an exported policy file;
* :func:`act_on_stream` runs ``act`` over a stream of ``(obs, mask)`` pairs (one decision
  each, e.g. what came over the link);
* :func:`as_core_policy` wraps ``act`` as a :mod:`physical.policies` policy
  ``policy(view, state, targets, mask)``, so :func:`physical.policies.rollout` can fly it
  deciding on any view (a Batch, or a function of the state for a perception that changes
  in flight) while flying in the truth;
* :func:`evaluate_perceived` scores it on held-out worlds under a Perception.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np
import torch

from physical.observation import observe

from .evaluate import ActFn, eval_pool, evaluate_act
from .vec_env import Perception


def load_torchscript(path) -> ActFn:
    """``act(obs (N, D) float32, mask (N, C+1) bool) -> actions (N,) int64`` from an exported file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such policy file")
    mod = torch.jit.load(str(path), map_location="cpu")
    mod.eval()

    @torch.no_grad()
    def act(obs, mask):
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        m = torch.as_tensor(np.asarray(mask, dtype=bool))
        single = o.ndim == 1
        if single:
            o, m = o[None], m[None]
        a = mod(o, m).numpy()
        return a[0] if single else a

    return act


def act_on_stream(act: ActFn, stream: Iterable[tuple[np.ndarray, np.ndarray]]) -> Iterator[int]:
    """One action per ``(obs (D,), mask (C+1,))`` of the stream, as the stream arrives."""
    for obs, mask in stream:
        yield int(np.asarray(act(np.asarray(obs, np.float32)[None], np.asarray(mask, bool)[None]))[0])


def as_core_policy(act: ActFn) -> Callable:
    """A :mod:`physical.policies` policy that encodes the perceived view and calls ``act``."""

    def policy(view, state, targets, mask):
        return np.asarray(act(observe(view, state, targets), mask), dtype=np.int64)

    return policy


def evaluate_perceived(act: ActFn, scenario, n_seeds: int, perception: Perception) -> np.ndarray:
    """Utilities on the first ``n_seeds`` held-out worlds, deciding on ``perception``'s view."""
    return evaluate_act(act, eval_pool(scenario, n_seeds, perception))
