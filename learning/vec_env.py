"""The vectorized environment core: N DBS episodes stepped at once in numpy.

Everything that trains or evaluates a learned policy steps episodes through this module;
the PettingZoo view (:mod:`learning.env`) and the single-agent Gymnasium view are thin
layers over :class:`VecEnv`, not second implementations.

* A :class:`WorldPool` holds P realisations of one scenario, stacked: the truth
  (:class:`physical.core.Batch`) the DBS flies in and the view a decision maker perceives
  (perfect knowledge, or a :class:`Perception` snapshot: reports ``delay_s`` old at launch,
  with value noise).  The view of a world is fixed for the episode.
* A :class:`VecEnv` runs N episodes on worlds drawn from the pool (uniformly, from its own
  seeded generator).  Observations and masks are computed on the view by the pool's
  :class:`physical.observation.Encoder` (the encoding of :func:`physical.observation.observe`,
  with leg tables and the launch and first-hop observations of each world remembered:
  the same numbers), :func:`physical.core.action_mask`; actions are flown in the truth
  (:func:`physical.core.step`, legs from the truth's table; an action infeasible in the
  truth is overridden to home).  :meth:`VecEnv.advance` is :meth:`VecEnv.step` without the
  info dict, for the training loops.  With ``autoreset`` a finished episode's slot starts a new episode
  in the same call; the returned observation is then the new episode's first.
* Reward is ``w[a-1] * served_now / sum_k w_k n_k`` (the per-step share of the normalised
  eq. 7 utility; it sums to the episode's utility) when weights are given, else 0.

Seeds: the world seeds of a pool are explicit.  :data:`EVAL_SEEDS` (scenario seed + 0..)
are held out for evaluation; :func:`train_seeds` and :func:`demo_seeds` draw from disjoint
ranges far above them.
"""

from __future__ import annotations

import numpy as np

from physical.core import Batch, State, action_mask, evaluate_targets, step, utility_of
from physical.observation import Encoder, obs_dim
from physical.perception import Perception
from physical.world import View, make_world

#: offsets of the seed ranges, added to the scenario's ``scenario.seed``
EVAL_OFFSET = 0  # held-out evaluation worlds: [0, 100_000)
TRAIN_OFFSET = 1_000_000  # generator / PPO training worlds: [1e6, 2e6)
DEMO_OFFSET = 2_000_000  # expert demonstration worlds: [2e6, 3e6)
RANGE = 1_000_000


def eval_seeds(scenario, n: int) -> np.ndarray:
    """The first ``n`` held-out evaluation world seeds of a scenario."""
    if n > 100_000:
        raise ValueError("at most 100000 evaluation seeds")
    return scenario.scenario.seed + EVAL_OFFSET + np.arange(n)


def train_seeds(scenario, n: int, start: int = 0) -> np.ndarray:
    """``n`` training world seeds (disjoint from evaluation and demonstration seeds)."""
    if start + n > RANGE:
        raise ValueError("training seed range exhausted")
    return scenario.scenario.seed + TRAIN_OFFSET + start + np.arange(n)


def demo_seeds(scenario, n: int, start: int = 0) -> np.ndarray:
    """``n`` expert-demonstration world seeds (disjoint from evaluation and training)."""
    if start + n > RANGE:
        raise ValueError("demonstration seed range exhausted")
    return scenario.scenario.seed + DEMO_OFFSET + start + np.arange(n)


class WorldPool:
    """P realisations of a scenario stacked for vectorized stepping.

    ``truth`` is what the DBS flies in, ``view`` what the decision maker perceives (the
    same object as ``truth`` under perfect knowledge).  ``den`` is ``sum_k w_k n_k`` per
    world when ``weights`` are given (the normaliser of eq. 7), else None.
    """

    def __init__(self, scenario, seeds, perception: Perception | None = None, weights=None, dbs: int = 0):
        self.seeds = np.asarray(seeds, dtype=np.int64)
        if len(self.seeds) == 0:
            raise ValueError("a world pool needs at least one seed")
        self.perception = perception or Perception()
        worlds = [make_world(scenario, int(s)) for s in self.seeds]
        self.truth = Batch.stack([View.truth(w) for w in worlds])
        self.view = self.perception.batch(worlds, self.truth)
        if dbs or scenario.fleet.origins_m or scenario.fleet.batteries_wh:  # as DBS dbs of the fleet flies alone
            from physical.fleet import member, seen_by

            origin, battery, _ = member(scenario, dbs)
            same = self.view is self.truth
            self.truth = seen_by(self.truth, origin, battery)
            self.view = self.truth if same else seen_by(self.view, origin, battery)
        self.n_clusters = self.truth.n_clusters
        self.weights = None if weights is None else np.asarray(weights, dtype=float)
        if self.weights is not None:
            if self.weights.shape != (self.n_clusters,):
                raise ValueError(f"weights must have one entry per cluster ({self.n_clusters})")
            den = (self.weights[None, :] * self.truth.requesting).sum(axis=1)
            self.den = np.where(den > 0, den, 1.0)
        else:
            self.den = None
        self._encoder = None

    def __len__(self) -> int:
        return len(self.seeds)

    @property
    def encoder(self) -> Encoder:
        """The view's :class:`physical.observation.Encoder` (its tables and remembered launch
        observations serve every env and evaluation on this pool)."""
        if self._encoder is None:
            self._encoder = Encoder(self.view, tables=True)
        return self._encoder

    def truth_targets(self, state: State):
        """The targets of ``state`` in the truth (what an action does), from its leg table."""
        if self.view is self.truth:
            return self.encoder.targets(state)
        return evaluate_targets(self.truth, state, legs=self.truth.legs)


class VecEnv:
    """N episodes on worlds of a :class:`WorldPool`; see the module docstring."""

    def __init__(self, pool: WorldPool, n_envs: int, autoreset: bool = True, seed: int | None = None):
        self.pool = pool
        self.n_envs = int(n_envs)
        self.autoreset = autoreset
        self.n_clusters = pool.n_clusters
        self.n_actions = self.n_clusters + 1
        self.obs_dim = obs_dim(self.n_clusters)
        self.rng = np.random.default_rng(seed)
        self.state: State | None = None
        self._targets = None
        self.obs = None
        self.mask = None

    @property
    def has_reward(self) -> bool:
        return self.pool.weights is not None

    def set_pool(self, pool: WorldPool) -> None:
        """Switch to another pool of the same scenario (takes effect at the next reset)."""
        if pool.n_clusters != self.n_clusters:
            raise ValueError("the new pool has another number of clusters")
        self.pool = pool

    def _draw(self, n: int) -> np.ndarray:
        return self.rng.integers(0, len(self.pool), size=n)

    def reset(self, seed: int | None = None, worlds=None):
        """Start N new episodes (on pool indices ``worlds``, default drawn); -> (obs, mask)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        b = self._draw(self.n_envs) if worlds is None else np.asarray(worlds, dtype=np.int64)
        if len(b) != self.n_envs:
            raise ValueError(f"need {self.n_envs} world indices")
        self.state = State.start(b, self.n_clusters)
        self._observe()
        return self.obs, self.mask

    def _observe(self):
        enc = self.pool.encoder
        self._targets = enc.targets(self.state)
        self.mask = action_mask(self._targets)
        self.obs = enc.observe(self.state, self._targets)

    def step(self, actions):
        """Fly one action per episode -> (obs, mask, reward, done, info).

        ``info`` holds ``utility`` (N,) (the finished episodes' normalised utility, NaN
        elsewhere; NaN everywhere without weights), ``length`` (N,) steps of finished
        episodes (0 elsewhere), ``overridden`` (N,) and ``world`` (N,) pool indices the
        actions were flown in.  Finished episodes do not move until reset (or autoreset).
        """
        world = None if self.state is None else self.state.b.copy()
        reward, done, util, length, over = self.advance(actions)
        info = {"utility": util, "length": length, "overridden": over, "world": world}
        return self.obs, self.mask, reward, done, info

    def advance(self, actions):
        """:meth:`step` without the info dict (the training loop's form): -> (reward, done,
        utility, length, overridden), the new observations and masks in ``obs`` and ``mask``."""
        if self.state is None:
            raise RuntimeError("call reset() first")
        a = np.asarray(actions, dtype=np.int64).reshape(self.n_envs)
        st = self.state
        tg = self._targets if self.pool.view is self.pool.truth else self.pool.truth_targets(st)
        live = ~st.done
        new, served, over = step(self.pool.truth, st, a, tg, legs=self.pool.truth.legs)
        done = new.done & live
        n = self.n_envs
        util = np.full(n, np.nan)
        if self.has_reward:
            w = self.pool.weights[np.clip(a - 1, 0, self.n_clusters - 1)]
            reward = np.where(a > 0, w * served, 0.0) / self.pool.den[st.b]
            if done.any():
                util[done] = utility_of(self.pool.truth, self.pool.weights, new.take(done))
        else:
            reward = np.zeros(n)
        length = np.where(done, new.steps, 0)
        if self.autoreset and done.any():
            idx = np.flatnonzero(done)
            new.put(idx, State.start(self._draw(len(idx)), self.n_clusters))
        self.state = new
        self._observe()
        return reward.astype(np.float64), done, util, length, over
