"""The DBS task as a PettingZoo ``ParallelEnv`` and a single-agent Gymnasium ``Env``.

Both are thin views over the one vectorized core, :class:`learning.vec_env.VecEnv`.

============  ========================================================================
agents        ``"dbs_0" .. "dbs_{n-1}"`` (the paper has one).  All agents of an episode
              fly in the same world realisation, independently (the flight core does
              not model interaction between DBSs).
action        ``Discrete(C + 1)``: ``0`` = fly home to the origin O (ends the agent's
              episode), ``k + 1`` = fly to cluster k and serve it.
action mask   ``infos[agent]["action_mask"]``: int8 ``(C + 1,)`` (1 = allowed; the dtype
              ``Discrete.sample(mask=)`` takes), home always allowed,
              a cluster when unvisited and the DBS can serve it and still get home within
              E and T (PettingZoo's info-mask convention; Gymnasium: ``info["action_mask"]``).
              A masked action is overridden by the DBS's energy guard: it flies home.
observation   ``Box(-1000, 1000, (obs_dim(C),), float32)``: :func:`physical.observation.observe`
              on the perceived view (the one encoding; see its table).  No weights in it.
reward        with ``weights`` given: ``w_{a-1} * served_now / sum_k w_k n_k`` (the
              per-step share of eq. 7's normalised utility; sums to it; 0 for home).
              Without weights (the twin's GAIL environment): always 0.
termination   an agent terminates when it flies home (by choice or override); an episode
              has at most C + 1 steps.  No truncation.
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

from .vec_env import Perception, VecEnv, WorldPool, train_seeds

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
    """The DBS task for PettingZoo (see the module table).

    ``weights``: the intent (reward on) or None (reward 0).  ``seeds``: world seeds to draw
    from (None: a fresh training-range seed per reset).  ``perception``: what the agents
    perceive (default perfect knowledge).
    """

    metadata = {"name": "dronetwin_dbs_v0", "render_modes": []}

    def __init__(self, scenario, weights=None, n_agents: int = 1, seeds=None, perception: Perception | None = None):
        self.possible_agents = [f"dbs_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self._core = _Core(scenario, n_agents, weights, seeds, perception)
        self._obs_space, self._act_space = _spaces(scenario.clusters.count)
        self._seed = None
        self.render_mode = None

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._act_space

    def _out(self, idx):
        v = self._core.vec
        return {a: v.obs[i].copy() for i, a in idx}, {
            a: {"action_mask": v.mask[i].astype(np.int8), "world_seed": self._seed} for i, a in idx}

    def reset(self, seed=None, options=None):
        _, _, self._seed = self._core.reset(seed)
        self.agents = list(self.possible_agents)
        return self._out(list(enumerate(self.agents)))

    def step(self, actions):
        v = self._core.vec
        act = np.zeros(v.n_envs, np.int64)
        for i, a in enumerate(self.possible_agents):
            if a in actions and a in self.agents:
                act[i] = int(actions[a])
        live = [(i, a) for i, a in enumerate(self.possible_agents) if a in self.agents]
        _, _, reward, done, info = v.step(act)
        obs, infos = self._out(live)
        rewards = {a: float(reward[i]) for i, a in live}
        terms = {a: bool(done[i]) for i, a in live}
        truncs = {a: False for _, a in live}
        for i, a in live:
            if done[i]:
                infos[a]["length"] = int(info["length"][i])
                if v.has_reward:
                    infos[a]["utility"] = float(info["utility"][i])
        self.agents = [a for i, a in live if not done[i]]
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
