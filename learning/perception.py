"""Running a trained policy on what a decision maker perceives.

The onboard baselines ("PPO with delayed / erroneous perception") are a policy *input*
transform only: the same trained policy, fed observations encoded from a stale or noisy
view.  Offline, :class:`~learning.vec_env.Perception` snapshots make that view; in live
runs the view is built from the reports that crossed the faulty link, and these helpers
turn it into actions:

* :func:`load_torchscript` (from :mod:`physical.policy_file`, where the onboard controller
  loads its policy too) -> an ``act(obs, mask)`` function from an exported policy file
  (:class:`PolicyFileError` if the file is not one, or was made for another number of
  clusters);
* :func:`act_on_stream` runs ``act`` over a stream of ``(obs, mask)`` pairs (one decision
  each, e.g. what came over the link);
* :func:`as_core_policy` wraps ``act`` as a :mod:`physical.policies` policy
  ``policy(view, state, targets, mask)``, so :func:`physical.policies.rollout` can fly it
  deciding on any view (a Batch, or a function of the state for a perception that changes
  in flight) while flying in the truth;
* :func:`evaluate_perceived` scores it on held-out worlds under a Perception.
"""

from __future__ import annotations

from typing import Callable, Iterable, Iterator

import numpy as np

from physical.observation import observe
from physical.policy_file import PolicyFileError, load_torchscript  # noqa: F401  (the one home; re-exported)

from .evaluate import ActFn, eval_pool, evaluate_act
from .vec_env import Perception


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
