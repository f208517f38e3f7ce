"""The DBS task as a PettingZoo ``ParallelEnv`` and a single-agent Gymnasium ``Env``.

The Gymnasium view is a thin view over the one vectorized core, :class:`learning.vec_env.VecEnv`;
the PettingZoo view over the fleet's (:class:`physical.fleet.Sim`, which steps the same core).

============  ========================================================================
agents        ``"dbs_0" .. "dbs_{n-1}"`` (the paper has one; default the scenario's
              ``fleet.size``).  The agents of an episode are a fleet in one world
              realisation over shared users (:mod:`physical.fleet`): a request one
              serves is gone for the others, and arrival order decides.  One agent acts
              per step (the one at the fleet's earliest decision point:
              ``infos[agent]["acting"]``); the others' actions are ignored.
action        ``Discrete(C + 1)``: ``0`` = fly home to the origin O (ends the agent's
              episode), ``k + 1`` = fly to cluster k and serve it.
action mask   ``infos[agent]["action_mask"]``: int8 ``(C + 1,)`` (1 = allowed; the dtype
              ``Discrete.sample(mask=)`` takes), home always allowed,
              a cluster when unvisited and the DBS can serve it and still get home within
              E and T (PettingZoo's info-mask convention; Gymnasium: ``info["action_mask"]``).
              A masked action is overridden by the DBS's energy guard: it flies home.
              An agent that is not acting has a mask of zeros.
observation   ``Box(-1000, 1000, (obs_dim(C),), float32)``: :func:`physical.observation.observe`
              on the perceived view (the one encoding; see its table).  No weights in it.
reward        with ``weights`` given (one intent for all, or one per agent): ``w_{k} *
              served / sum_k w_k n_k`` when the agent's DBS arrives at cluster k in
              the step (the share of its eq. 7 normalised utility; sums to it).
              Without weights (the twin's GAIL environment): always 0.
termination   an agent terminates when it flies home (by choice or override); it acts at
              most C + 1 times (an episode of n agents has at most n (C + 1) steps).
              No truncation.
infos         ``action_mask``, ``world_seed``; on termination also ``utility`` (only with
              weights) and ``length``.
seeding       only ``reset(seed=)``: it seeds the draw of the world (from ``seeds``, or a
              fresh seed from the training range when ``seeds`` is None).
============  ========================================================================

Spaces are built once and the same objects are returned on every call.
"""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from physical.observation import obs_dim
from physical.perception import Perception

from .vec_env import VecEnv, WorldPool, train_seeds

OBS_BOUND = 1000.0


def _spaces(n_clusters: int):
    obs = spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(obs_dim(n_clusters),), dtype=np.float32)
    return obs, spaces.Discrete(n_clusters + 1)


class _Core:
    """A VecEnv of ``n`` slots over either a fixed pool or a fresh world per reset."""

    def __init__(self, scenario, n, weights, seeds, perception):
        self.scenario = scenario
        self.weights = None if weights is None else np.asarray(weights, dtype=float)
        self.perception = perception or Perception()
        self.fixed = seeds is not None
        self.pool = WorldPool(scenario, seeds if self.fixed else train_seeds(scenario, 1), self.perception,
                              self.weights)
        self.vec = VecEnv(self.pool, n, autoreset=False)
        self.rng = np.random.default_rng()

    def reset(self, seed):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        if self.fixed:
            i = int(self.rng.integers(len(self.pool)))
        else:
            s = int(train_seeds(self.scenario, 1, start=int(self.rng.integers(0, 1_000_000 - 1)))[0])
            self.vec.set_pool(WorldPool(self.scenario, [s], self.perception, self.weights))
            i = 0
        obs, mask = self.vec.reset(worlds=np.full(self.vec.n_envs, i))
        return obs, mask, int(self.vec.pool.seeds[i])


class DBSParallelEnv(ParallelEnv):
    """The DBS task for PettingZoo (see the module table): a fleet of ``n_agents`` DBSs flying
    one world over shared users (:class:`physical.fleet.Sim`, the fleet's one implementation).

    ``weights``: the intent, one list for every agent or one per agent (reward on), or None
    (reward 0).  ``n_agents``: default the scenario's ``fleet.size``; when it is that size, each
    agent has the scenario's origin and battery of its DBS (``[fleet]``), else all have the
    scenario's.  ``seeds``: world seeds to draw from (None: a fresh training-range seed per
    reset).  ``perception``: what the agents perceive (default perfect knowledge).

    One agent acts per step: the one whose DBS is at the fleet's earliest decision point
    (``infos[agent]["acting"]``; the others' actions are ignored and their action masks are all
    0).  A step then happens every arrival before the next decision; each arriving agent's
    reward is its share of its own normalised utility (it sums to it).  One agent is exactly
    the single DBS flight.
    """

    metadata = {"name": "dronetwin_dbs_v1", "render_modes": []}

    def __init__(self, scenario, weights=None, n_agents: int | None = None, seeds=None,
                 perception: Perception | None = None):
        n_agents = int(scenario.fleet.size if n_agents is None else n_agents)
        self.possible_agents = [f"dbs_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.scenario = scenario
        C = scenario.clusters.count
        w = None if weights is None else np.asarray(weights, dtype=float)
        if w is not None and w.ndim == 1:
            w = np.broadcast_to(w, (n_agents, C))
        if w is not None and w.shape != (n_agents, C):
            raise ValueError(f"weights: one list of {C} for every agent or one per agent ({n_agents}), got shape {w.shape}")
        self._weights = w
        from physical.fleet import member

        own = [member(scenario, d) for d in range(n_agents)] if scenario.fleet.size == n_agents else []
        self._origins = [m[0] for m in own] if own and scenario.fleet.origins_m else None
        self._batteries = [m[1] for m in own] if own and scenario.fleet.batteries_wh else None
        self.perception = perception or Perception()
        self._fixed = None if seeds is None else WorldPool(scenario, seeds, self.perception, None)
        self._rng = np.random.default_rng()
        self._obs_space, self._act_space = _spaces(C)
        self._seed = None
        self._sim = None
        self.render_mode = None

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._act_space

    def _fleets(self, pool: WorldPool):
        """The fleet in the pool's truth, and as the agents perceive it (their views)."""
        from physical.fleet import Fleet

        w = self._weights if self._weights is not None else np.ones((len(self.possible_agents), pool.n_clusters))
        truth = Fleet.of(pool.truth, w, self._origins, self._batteries)
        view = truth if pool.view is pool.truth else Fleet.of(pool.view, w, self._origins, self._batteries)
        return truth, view

    def reset(self, seed=None, options=None):
        from physical.fleet import Sim

        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self._fixed is not None:
            pool, i = self._fixed, int(self._rng.integers(len(self._fixed)))
        else:
            s = int(train_seeds(self.scenario, 1, start=int(self._rng.integers(0, 1_000_000 - 1)))[0])
            pool, i = WorldPool(self.scenario, [s], self.perception, None), 0
        self._seed = int(pool.seeds[i])
        self._fleet, self._views = self._fleets(pool)
        self._sim = Sim(self._fleet, b=[i])
        self._who, _ = self._sim.pending()
        self.agents = list(self.possible_agents)
        return self._out(self.agents)

    def _out(self, agents):
        from physical.core import action_mask, evaluate_targets
        from physical.observation import observe

        obs, infos = {}, {}
        for a in agents:
            d = self.possible_agents.index(a)
            st = self._sim.state(d, [0])
            view = self._views.truths[d]
            tg = evaluate_targets(view, st)
            obs[a] = observe(view, st, tg)[0]
            acting = bool(d == self._who[0] and not st.done[0])
            mask = action_mask(tg)[0].astype(np.int8) if acting else np.zeros(self._act_space.n, np.int8)
            infos[a] = {"action_mask": mask, "acting": acting, "world_seed": self._seed}
        return obs, infos

    def step(self, actions):
        sim = self._sim
        live = list(self.agents)
        d = int(self._who[0])
        actor = self.possible_agents[d]
        if actor in live:
            sim.decide(d, [0], [int(actions.get(actor, 0))])
        self._who, _ = sim.pending()
        obs, infos = self._out(live)
        rewards = {a: float(sim.reward_w[self.possible_agents.index(a), 0]) if self._weights is not None else 0.0
                   for a in live}
        terms, truncs = {}, {a: False for a in live}
        for a in live:
            i = self.possible_agents.index(a)
            st = sim.states[i]
            terms[a] = bool(st.done[0])
            if terms[a]:
                infos[a]["length"] = int(st.steps[0])
                if self._weights is not None:
                    from physical.core import utility_of

                    infos[a]["utility"] = float(utility_of(self._fleet.truths[i], self._weights[i], st)[0])
        self.agents = [a for a in live if not terms[a]]
        return obs, rewards, terms, truncs, infos

    def close(self):
        pass


class DBSGymEnv(gymnasium.Env):
    """Single-agent Gymnasium view of the same core (one DBS); mask in ``info["action_mask"]``."""

    metadata = {"render_modes": []}

    def __init__(self, scenario, weights=None, seeds=None, perception: Perception | None = None):
        self._core = _Core(scenario, 1, weights, seeds, perception)
        self.observation_space, self.action_space = _spaces(scenario.clusters.count)
        self._seed = None
        self._done = True

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        obs, mask, self._seed = self._core.reset(seed)
        self._done = False
        return obs[0].copy(), {"action_mask": mask[0].astype(np.int8), "world_seed": self._seed}

    def step(self, action):
        if self._done:
            raise RuntimeError("episode is over: call reset()")
        obs, mask, reward, done, info = self._core.vec.step(np.array([int(action)]))
        inf = {"action_mask": mask[0].astype(np.int8), "world_seed": self._seed}
        if done[0]:
            self._done = True
            inf["length"] = int(info["length"][0])
            if self._core.vec.has_reward:
                inf["utility"] = float(info["utility"][0])
        return obs[0].copy(), float(reward[0]), bool(done[0]), False, inf
