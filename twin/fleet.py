"""The twin's side of a fleet: who goes where, without reading any intent.

The twin never sees a DBS's weights.  What it has of each DBS is its demonstrations: the
clusters each of its flights visited, in order (``Demonstration`` messages carry observations,
actions and masks, and so the visited clusters).  From them :func:`inferred_weights` estimates
how much each DBS cares for each cluster: how often its demonstrated flights visited it (with
one pseudo-visit and one pseudo-skip per cluster, so an unseen cluster is not worth 0).  The
twin then plans the fleet jointly (:func:`physical.fleet.solve_best_response`) with those
weights in place of the intents, and each DBS flies the plan the twin gives it.

Nothing here can leak an intent: the estimate is a function of the demonstrated actions only,
the same information GAIL imitates, and the plans it makes are actuations, which the DBS's
own intent then scores.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def inferred_weights(sequences: Sequence[Sequence[int]], n_clusters: int) -> np.ndarray:
    """(C,) a DBS's weight per cluster as its demonstrations show it: the smoothed fraction of its
    demonstrated flights that visited the cluster, ``(visits + 1) / (flights + 2)``."""
    counts = np.zeros(n_clusters)
    for seq in sequences:
        for k in set(int(x) for x in seq):
            if not 0 <= k < n_clusters:
                raise ValueError(f"cluster {k} outside 0..{n_clusters - 1}")
            counts[k] += 1
    return (counts + 1.0) / (len(sequences) + 2.0)


def coordinate(fleet, demos: Sequence[Sequence[Sequence[int]]], b: int = 0):
    """The twin's joint plan for world ``b`` of a fleet's truth (``fleet.weights`` are not read):
    each DBS's weights inferred from its demonstrated sequences (``demos[d]``), then coordinate-
    wise best response on them.  Returns the plans (a sequence per DBS)."""
    from physical.fleet import Fleet, solve_best_response

    guess = np.stack([inferred_weights(d, fleet.n_clusters) for d in demos])
    return solve_best_response(Fleet(fleet.truths, guess), b).sequences
