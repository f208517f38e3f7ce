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

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from physical.core import Batch, State, action_mask, evaluate_targets, step, utility_of
from physical.observation import Encoder, obs_dim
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


@dataclass(frozen=True)
class Perception:
    """How a decision maker perceives a world.

    ``kind="truth"``: perfect knowledge (every request, the true wind: the planner's view).
    ``kind="link"``: what arrives through a link (:meth:`through`): at each decision, the
    reports made every ``report_interval_s`` from ``-history_s`` that have arrived by then
    (the link's ``delay_s`` and contact windows, :class:`physical.perception.Schedule`), so
    the requests announced by that time and the wind held as last reported, with Gaussian
    value noise ``wind_noise_mps`` / ``time_noise_s`` (``noise_seed`` seeds it per world:
    ``[world seed, noise_seed]``), and with ``forecast`` (a :class:`physical.forecast.Pattern`)
    the requests not yet announced, forecast: the view a policy has live, so it is trained on
    it.  ``kind="snapshot"``: the reports made ``delay_s`` before launch, fixed for the flight.
    """

    kind: str = "truth"
    delay_s: float = 0.0
    wind_noise_mps: float = 0.0
    time_noise_s: float = 0.0
    noise_seed: int = 0
    contact_period_s: float = 0.0
    contact_window_s: float = 0.0
    report_interval_s: float = 60.0
    history_s: float = 1800.0
    forecast: Any = None
    """A :class:`physical.forecast.Pattern`, or ``"world"``: each world's own (synthetic worlds,
    whose generator knows the pattern it drew)."""
    _scenario: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if self.kind not in ("truth", "link", "snapshot"):
            raise ValueError(f"perception kind must be 'truth', 'link' or 'snapshot', not {self.kind!r}")

    @classmethod
    def through(cls, scenario, spec=None, forecast=None, noise_seed: int = 0) -> "Perception":
        """What arrives through a link of :class:`bridge.faults.LinkSpec` ``spec`` (None: a
        perfect one) with the scenario's report interval and history: its delay, contact
        windows and value noise (``wind_u`` / ``wind_v``, ``request_times``)."""
        from bridge.faults import LinkSpec

        spec = spec or LinkSpec()
        noise = spec.noise_map
        return cls("link", spec.delay, max(noise.get("wind_u", 0.0), noise.get("wind_v", 0.0)),
                   noise.get("request_times", 0.0), noise_seed, spec.contact_period, spec.contact_window,
                   scenario.live.report_interval_s, scenario.wind.history_s, forecast,
                   scenario if forecast == "world" else None)

    NAMED = ("truth", "live", "delayed", "erroneous")
    """The views :meth:`named` gives, by the onboard method that decides on each."""

    @classmethod
    def named(cls, scenario, kind: str) -> "Perception":
        """The onboard view of a method: ``truth`` everything, ``live`` what a perfect sensing
        link brings (current reports), ``delayed`` the scenario's own sensing link,
        ``erroneous`` current reports with the scenario's value noise."""
        if kind == "truth":
            return cls()
        if kind == "live":
            return cls.through(scenario)
        if kind == "delayed":
            return cls.delayed(scenario)
        if kind == "erroneous":
            return cls.erroneous(scenario)
        raise ValueError(f"unknown perception {kind!r} (one of {', '.join(cls.NAMED)})")

    @classmethod
    def delayed(cls, scenario, noise_seed: int = 0) -> "Perception":
        """The scenario's onboard perception: what its ``sensing`` link delivers."""
        from bridge.faults import spec_for

        return cls.through(scenario, spec_for(scenario.links, "sensing", "up"), noise_seed=noise_seed)

    @classmethod
    def erroneous(cls, scenario, noise_seed: int = 0) -> "Perception":
        """Current reports with the scenario's value noise (``[perception]``)."""
        from bridge.faults import LinkSpec

        p = scenario.perception
        spec = LinkSpec(noise={"wind_u": p.wind_noise_mps, "wind_v": p.wind_noise_mps,
                               "request_times": p.request_time_noise_s})
        return cls.through(scenario, spec, noise_seed=noise_seed)

    def schedule(self):
        from bridge.faults import LinkSpec
        from physical.perception import Schedule

        spec = LinkSpec(delay=self.delay_s, contact_period=self.contact_period_s,
                        contact_window=self.contact_window_s)
        return Schedule(spec, self.report_interval_s, self.history_s)

    def _rng(self, world):
        return np.random.default_rng([int(world.seed), int(self.noise_seed), 0x9E7])

    def view(self, world) -> View:
        """The view of one world (a fixed snapshot; "link" views are :meth:`batch`)."""
        if self.kind == "truth":
            return View.truth(world)
        if self.kind == "link":
            if self.wind_noise_mps > 0 or self.time_noise_s > 0:
                return View.noisy(world, self.wind_noise_mps, self.time_noise_s, self._rng(world))
            return View.truth(world)
        return View.snapshot(world, -float(self.delay_s), self.wind_noise_mps, self.time_noise_s, self._rng(world))

    def batch(self, worlds, truth=None) -> Batch:
        """The perceived batch of ``worlds`` (``truth``: their truth batch, reused when it is
        the same data)."""
        if self.kind == "truth":
            return truth if truth is not None else Batch.stack([View.truth(w) for w in worlds])
        if self.kind == "snapshot":
            return Batch.stack([self.view(w) for w in worlds])
        noisy = self.wind_noise_mps > 0 or self.time_noise_s > 0
        base = Batch.stack([self.view(w) for w in worlds]) if noisy or truth is None else truth
        from physical.core import ForecastTable

        if self.forecast is None:
            fc = None
        elif isinstance(self.forecast, str):  # "world": the pattern each world was drawn from
            from physical.forecast import Pattern

            fc = ForecastTable.stack([Pattern.of_world(self._scenario, w) for w in worlds], worlds[0].n_clusters)
        else:
            fc = ForecastTable.of(self.forecast, len(worlds))
        return base.perceived(self.schedule(), fc)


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
